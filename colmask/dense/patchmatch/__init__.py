"""The built-in ``patchmatch`` MVS backend: an undistorted workspace in, COLMAP depth and
normal maps (with cost, confidence and weak maps) out.

``options`` (PatchMatchOptions, presets) -> ``frames`` (images per scale, the state of
one estimate) -> ``estimator`` (the search) over ``kernels`` (the matching cost: PyTorch
or ``ncc.c``, one protocol) -> ``jobs`` (job processes, Dask tasks) -> ``maps`` (the
files) -> ``backend`` (the registered MVSBackend).
"""
