"""MVS backends that drive external programs: COLMAP (pycolmap, CUDA), APD-MVS, OpenMVS.

Each module imports its heavy parts only when it runs; registering them costs
nothing. See docs/external-backends.md for what each one does with masks.
"""

from __future__ import annotations

from colmask.hookspecs import hookimpl


@hookimpl
def register_mvs_backends(register) -> None:
    from colmask.dense.external.apd_mvs import ApdMvsBackend
    from colmask.dense.external.colmap_pm import ColmapPatchMatchBackend
    from colmask.dense.external.openmvs import OpenMVSBackend

    register(ColmapPatchMatchBackend)
    register(ApdMvsBackend)
    register(OpenMVSBackend)
