"""The built-in ``patchmatch`` MVS backend.

options, frames, the estimator, its cost kernels and jobs.
"""
