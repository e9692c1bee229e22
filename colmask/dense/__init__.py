"""Dense reconstruction: MVS backends (built-in ``patchmatch``) and mask-consistent fusion.

``run`` is the stage function the pipeline chains: a COLMAP undistorted
workspace in, ``workspace/stereo`` (depth and normal maps) out.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from colmask.files import write_json


def run(
    workspace: str | Path,
    masks_dir: str | Path | None = None,
    backend: str = "patchmatch",
    **options: Any,
) -> Path:
    """Depth and normal maps for every image of ``workspace``; returns ``workspace/stereo``.

    ``options`` are :func:`make_backend`'s. Images whose maps are already complete are
    skipped unless ``overwrite``. A backend's non-empty
    :meth:`~colmask.interfaces.Component.report` becomes ``workspace/mvs_report.json``.
    """
    instance = make_backend(backend, **options)
    stereo = instance.run(Path(workspace), None if masks_dir is None else Path(masks_dir))
    report = instance.report()
    if report:
        write_json(Path(workspace) / "mvs_report.json", {"backend": backend, **report})
    return stereo


#: what the mvs stage gives a backend whose Options declares it (MVSOptions: all built-in
#: ones); the rest of make_backend's arguments only when set, and an undeclared one raises
STAGE_OPTIONS = ("preset", "device", "overwrite")


def make_backend(
    backend: str = "patchmatch",
    *,
    preset: str = "default",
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
    options: dict[str, Any] | None = None,
):
    """The registered MVS backend ``backend`` built through
    ``colmask.plugins.create("mvs_backend", ...)``, which checks every option before any
    work; options left at None are the backend's own defaults.

    ``options``: any option the backend declares (``--option KEY=VALUE``; ``colmask plugins
    NAME`` lists them), on top of the flags below. ``depth_range`` (m) replaces the range
    taken from the sparse points; ``threads`` sets torch's CPU threads per job, ``jobs`` the
    views matched at once (default: the backend's choice; the built-in one runs one view per
    core on the CPU); ``compile`` asks the backend to torch.compile its matching cost;
    ``seed`` is the base of the built-in backend's per-image random seeds (another seed
    shows the run-to-run spread); ``mask_margin`` how far the built-in backend grows the
    masks' occluders, px at a 640 px longest side (default
    ``colmask.dense.validity.MASK_MARGIN``); ``normal_smoothing`` its normal smoothing
    radius, px at the matching scale (default the preset's; 0 = the planes' own normals);
    ``kernel`` its matching cost's implementation (``auto``, ``native`` or ``torch``;
    default ``auto``: native on the CPU where it builds); ``scheduler`` where the built-in
    backend's tasks run: None = ``$COLMASK_SCHEDULER``, else local job processes;
    ``local:N`` or a Dask scheduler's address (colmask.executors).
    """
    from colmask import plugins

    stage = {"preset": preset, "device": device, "overwrite": overwrite}
    given = {
        "depth_range": None if depth_range is None else tuple(depth_range),
        "threads": threads, "jobs": jobs, "compile": True if compile else None, "seed": seed,
        "mask_margin": mask_margin, "normal_smoothing": normal_smoothing, "kernel": kernel,
        "scheduler": scheduler,
    }
    raw = {k: v for k, v in stage.items() if plugins.takes("mvs_backend", backend, k)}
    raw.update({k: v for k, v in given.items() if v is not None})
    raw.update(options or {})
    return plugins.create("mvs_backend", backend, **raw)


__all__ = ["make_backend", "run"]
