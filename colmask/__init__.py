"""colmask: occluder masks from multi-view geometric anomalies, for COLMAP/OpenMVS workflows.

Nothing heavy is imported here: plugins load lazily on first registry use.
"""

# pycolmap's wheel carries its own zlib; loaded before OpenCV, it takes over the symbols
# that OpenCV's (and Pillow's) PNG encoders use, and the first PNG write aborts the
# process ("free(): invalid pointer"). Loading OpenCV first avoids that, so colmask does,
# before any of its modules can load pycolmap.
import cv2  # noqa: F401, I001  (must stay the first import)

from colmask.hookspecs import hookimpl

__version__ = "0.1.0"
__all__ = ["__version__", "hookimpl"]
