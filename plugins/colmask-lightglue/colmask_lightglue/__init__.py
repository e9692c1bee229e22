"""colmask-lightglue: the ``lightglue`` matcher (kornia LightGlue + DISK or ALIKED).

Importing this package is cheap: torch and kornia load when the matcher is built.
"""

__version__ = "0.1.0"
