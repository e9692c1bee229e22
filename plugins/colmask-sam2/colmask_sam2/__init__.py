"""colmask-sam2: SAM2.1 segmenters for colmask (``geometry-sam2``, ``manual-sam2``).

Importing this package is cheap: torch and sam2 load when a segmenter is built.
"""

__version__ = "0.1.0"
