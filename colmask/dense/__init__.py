"""Dense reconstruction: MVS backends (built-in ``patchmatch``) and mask-consistent fusion.

``run`` is the stage function the pipeline chains: a COLMAP undistorted
workspace in, ``workspace/stereo`` (depth and normal maps) out.
"""

from __future__ import annotations

from pathlib import Path

from colmask.errors import ColmaskError


def run(
    workspace: str | Path,
    masks_dir: str | Path | None = None,
    backend: str = "patchmatch",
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
) -> Path:
    """Depth and normal maps for every image of ``workspace``; returns ``workspace/stereo``.

    Images whose maps are already complete are skipped unless ``overwrite``.
    ``depth_range`` (m) replaces the range taken from the sparse points; ``threads``
    sets torch's CPU threads per job, ``jobs`` the views matched at once (default: the
    backend's choice; the built-in one runs one view per core on the CPU); ``compile`` asks
    the backend to torch.compile its matching cost; ``seed`` is the base of the built-in
    backend's per-image random seeds (another seed shows the run-to-run spread);
    ``mask_margin`` how far the built-in backend grows the masks' occluders, px at a
    640 px longest side (default ``colmask.dense.masks.MASK_MARGIN``);
    ``normal_smoothing`` its normal smoothing radius, px at the matching scale (default
    the preset's; 0 = the planes' own normals); ``kernel`` its matching cost's implementation
    (``auto``, ``native`` or ``torch``; default ``auto``: native on the CPU where it builds).
    """
    from colmask import plugins

    cls = plugins.get("mvs_backend", backend)
    options = {"preset": preset, "device": device, "overwrite": overwrite}
    if depth_range is not None:
        options["depth_range"] = tuple(depth_range)
    if threads is not None:
        options["threads"] = threads
    if jobs is not None:
        options["jobs"] = jobs
    if compile:
        options["compile"] = True
    if seed is not None:
        options["seed"] = seed
    if mask_margin is not None:
        options["mask_margin"] = mask_margin
    if normal_smoothing is not None:
        options["normal_smoothing"] = normal_smoothing
    if kernel is not None:
        options["kernel"] = kernel
    try:
        instance = cls(**options)
    except TypeError as exc:
        raise ColmaskError(f"MVS backend {backend!r} does not take these options: {exc}") from exc
    return instance.run(Path(workspace), None if masks_dir is None else Path(masks_dir))


__all__ = ["run"]
