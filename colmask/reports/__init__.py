"""Reports beside every output.

stage timing, Markdown/HTML, figures, the run report, the mask review page.
"""
