"""colmask-text: the ``text-prompt`` baseline segmenter (open-vocabulary, e.g. "hook").

Importing this package is cheap: transformers loads when the segmenter is built.
"""

__version__ = "0.1.0"
