"""colmask: occluder masks from multi-view geometric anomalies, for COLMAP/OpenMVS workflows.

Nothing heavy is imported here: plugins load lazily on first registry use.
"""

from colmask.hookspecs import hookimpl

__version__ = "0.1.0"
__all__ = ["__version__", "hookimpl"]
