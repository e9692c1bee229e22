"""The whole pipeline.

``colmask run`` for one sequence (``runner``) and ``colmask batch`` for many.
"""
