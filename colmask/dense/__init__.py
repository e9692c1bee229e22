"""Dense reconstruction: MVS backends (built-in ``patchmatch``) and mask-consistent fusion.

``run`` is the stage function the pipeline chains: a COLMAP undistorted
workspace in, ``workspace/stereo`` (depth and normal maps) out.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from colmask.errors import ColmaskError


def run(
    workspace: str | Path,
    masks_dir: str | Path | None = None,
    backend: str = "patchmatch",
    **options: Any,
) -> Path:
    """Depth and normal maps for every image of ``workspace``; returns ``workspace/stereo``.

    ``options`` are :func:`make_backend`'s (preset, device, overwrite, depth_range,
    threads, jobs, compile, seed, mask_margin, normal_smoothing, kernel, scheduler). Images
    whose maps are already complete are skipped unless ``overwrite``.
    """
    instance = make_backend(backend, **options)
    return instance.run(Path(workspace), None if masks_dir is None else Path(masks_dir))


def make_backend(
    backend: str = "patchmatch",
    *,
    preset: str = "paper",
    device: str = "cpu",
    overwrite: bool = False,
    depth_range: tuple[float, float] | None = None,
    threads: int | None = None,
    jobs: int | None = None,
    compile: bool = False,
    seed: int | None = None,
    mask_margin: float | None = None,
    normal_smoothing: int | None = None,
    kernel: str | None = None,
    scheduler: str | None = None,
):
    """The registered MVS backend ``backend`` with these options, which it checks here,
    before any work; options left at None are the backend's own defaults.

    ``depth_range`` (m) replaces the range taken from the sparse points; ``threads``
    sets torch's CPU threads per job, ``jobs`` the views matched at once (default: the
    backend's choice; the built-in one runs one view per core on the CPU); ``compile`` asks
    the backend to torch.compile its matching cost; ``seed`` is the base of the built-in
    backend's per-image random seeds (another seed shows the run-to-run spread);
    ``mask_margin`` how far the built-in backend grows the masks' occluders, px at a
    640 px longest side (default ``colmask.dense.validity.MASK_MARGIN``);
    ``normal_smoothing`` its normal smoothing radius, px at the matching scale (default
    the preset's; 0 = the planes' own normals); ``kernel`` its matching cost's implementation
    (``auto``, ``native`` or ``torch``; default ``auto``: native on the CPU where it builds);
    ``scheduler`` where the built-in backend's tasks run: None = ``$COLMASK_SCHEDULER``, else
    local job processes; ``local:N`` or a Dask scheduler's address (colmask.executors).
    """
    from colmask import plugins

    cls = plugins.get("mvs_backend", backend)
    options = {"preset": preset, "device": device, "overwrite": overwrite}
    given = {
        "depth_range": None if depth_range is None else tuple(depth_range),
        "threads": threads, "jobs": jobs, "compile": True if compile else None, "seed": seed,
        "mask_margin": mask_margin, "normal_smoothing": normal_smoothing, "kernel": kernel,
        "scheduler": scheduler,
    }
    options.update({k: v for k, v in given.items() if v is not None})
    try:
        return cls(**options)
    except TypeError as exc:
        raise ColmaskError(f"MVS backend {backend!r} does not take these options: {exc}") from exc


__all__ = ["make_backend", "run"]
