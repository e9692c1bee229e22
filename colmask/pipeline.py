"""End to end: masks -> sparse -> dense -> fusion -> report (``colmask run``, ``colmask demo``).

``WORK`` layout::

    WORK/masks/          validity masks (colmask masks)
    WORK/sfm/            database.db, sparse/0, dense/ (colmask sfm)
    WORK/dense_masks/    masks undistorted for the dense stage, when SfM ran without them
    WORK/cloud.ply       fused cloud (colmask fuse), fuse_report.json beside it
    WORK/run_report.json per-stage times and resources (the paper's Table 7 columns)
    WORK/report.md       tables and figures (WORK/figures/)

Each stage is skipped when its report says it finished, so an interrupted
run resumes where it stopped. ``sparse_masks`` / ``dense_masks`` switch the
masks off per stage: the paper's Table 5 ablation.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from colmask import masks as mask_stage
from colmask.errors import ColmaskError
from colmask.files import finish_output, is_incomplete, prepare_output, write_json
from colmask.report import StageTimer, gpu_peak_mib, peak_rss_mib

MASKS, SFM, DENSE_MASKS, CLOUD = "masks", "sfm", "dense_masks", "cloud.ply"
RUN_REPORT = "run_report.json"
#: the stages' own reports (CONTRACTS)
SFM_REPORT, MVS_REPORT, FUSE_REPORT = "sfm_report.json", "mvs_report.json", "fuse_report.json"


@dataclass(frozen=True, kw_only=True)
class RunOptions:
    """What ``colmask run`` does; every method in ``colmask compare`` shares one of these."""

    segmenter: str = "geometry"  # mask generator (`colmask plugins`)
    segmenter_options: dict[str, Any] | None = None  # e.g. {"masks_from": ...} for `folder`
    mask_preset: str = "paper"  # prompt / segmentation preset
    sfm_preset: str = "paper"  # COLMAP settings, Table A1
    mvs_preset: str = "paper"  # PatchMatch settings, Table A1 (`fast` for quick runs)
    backend: str = "patchmatch"  # MVS backend
    device: str = "cpu"  # cpu or cuda, for the MVS backend
    sparse_masks: bool = True  # feature + correspondence filtering in SfM (section 3.3)
    dense_masks: bool = True  # masked cost, anchors and fusion in MVS (section 3.4)
    mask_margin: float | None = None  # dense-stage occluder growth (None: 3, docs/dense.md)
    camera_model: str | None = None  # e.g. PINHOLE; None = the preset's
    camera_params: str | None = None  # "fx,fy,cx,cy"; None = estimated
    fuse_dynamic: bool = True  # APD's dynamic-consistency test in fusion (Table A1)
    fuse_average: bool = False  # fused points: mean of their supporting pixels (ACMM)


def finished(folder: Path, report: str) -> bool:
    """A stage's output is complete: its report exists and no incomplete marker remains."""
    return (folder / report).is_file() and not is_incomplete(folder)


def _read_json(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def _as_json(obj: Any) -> Any:
    """``obj`` as it reads back from a report (paths become strings, tuples lists)."""
    return json.loads(json.dumps(obj, default=str))


def _folder_gib(path: Path) -> float:
    if path.is_file():
        return path.stat().st_size / 2**30
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 2**30


def run(
    images: str | Path,
    work: str | Path,
    options: RunOptions | None = None,
    *,
    overwrite: bool = False,
) -> Path:
    """Masks, mask-constrained SfM, masked MVS and mask-consistent fusion; returns ``work``."""
    from colmask import dense, sparse
    from colmask.dense.fusion import FusionOptions, fuse
    from colmask.undistort import undistort_masks

    options = options or RunOptions()
    images, work = Path(images), Path(work)
    previous = _read_json(work / RUN_REPORT)
    if previous and not overwrite and not is_incomplete(work):
        # a run written before an option existed ran with its default
        recorded = {**_as_json(vars(RunOptions())), **previous.get("options", {})}
        if recorded == _as_json(vars(options)):
            return work  # the same run, already complete: nothing to redo
        raise ColmaskError(f"{work} holds a finished run with other options; pass --overwrite")
    work = prepare_output(work, overwrite=overwrite, inputs=[images])
    timer = StageTimer()
    masks_dir, sfm_dir = work / MASKS, work / SFM

    with timer("frontend"):
        if not finished(masks_dir, mask_stage.REPORT):
            mask_stage.generate(
                images, masks_dir, segmenter=options.segmenter,
                segmenter_options=options.segmenter_options, preset=options.mask_preset,
            )
    with timer("sfm"):
        if not finished(sfm_dir, SFM_REPORT):
            sparse.reconstruct(
                images, sfm_dir, masks_dir if options.sparse_masks else None,
                preset=options.sfm_preset, camera_model=options.camera_model,
                camera_params=options.camera_params,
            )
    workspace = sfm_dir / "dense"
    dense_masks = None
    if options.dense_masks:
        dense_masks = workspace / "masks"
        if not options.sparse_masks:  # SfM ran unmasked, so it undistorted no masks
            dense_masks = work / DENSE_MASKS
            if not dense_masks.is_dir() or is_incomplete(dense_masks):
                shutil.rmtree(dense_masks, ignore_errors=True)
                undistort_masks(workspace, masks_dir, sfm_dir / "sparse" / "0", out=dense_masks)
    with timer("depth"):
        if not finished(workspace, MVS_REPORT):
            dense.run(
                workspace, dense_masks, backend=options.backend, preset=options.mvs_preset,
                device=options.device, mask_margin=options.mask_margin,
            )
    with timer("fusion"):
        cloud = work / CLOUD
        if not cloud.is_file():
            fusion = FusionOptions(dynamic=options.fuse_dynamic, average=options.fuse_average)
            fuse(workspace, cloud, masks_dir=dense_masks, options=fusion,
                 mask_margin=options.mask_margin)

    write_run_report(work, images, options, timer)
    finish_output(work)
    return work


def write_run_report(work: Path, images: Path, options: RunOptions, timer: StageTimer) -> Path:
    """Table 7 columns from this process's timings and the stages' own reports.

    A resumed stage took no time in this process; its own report's total is used.
    """
    stage_reports = {
        "frontend": _read_json(work / MASKS / mask_stage.REPORT),
        "sfm": _read_json(work / SFM / SFM_REPORT),
        "depth": _read_json(work / SFM / "dense" / MVS_REPORT),
        "fusion": _read_json(work / FUSE_REPORT),
    }
    seconds = {}
    for stage, report in stage_reports.items():
        own = report.get("seconds", {})
        total = own.get("total") if isinstance(own, dict) else None
        if total is None:
            total = timer.seconds.get(stage, 0.0)
        seconds[stage] = round(float(total), 3)
    seconds["total"] = round(sum(seconds.values()), 3)
    n_images = int(stage_reports["frontend"].get("images", 0)) or 1
    peaks = [r.get("peak_rss_mib") for r in stage_reports.values() if r.get("peak_rss_mib")]
    report = {
        "images": n_images,
        "seconds": seconds,
        "seconds_per_image": round(seconds["total"] / n_images, 3),
        "registered_images": stage_reports["sfm"].get("registered_images"),
        "points3D": stage_reports["sfm"].get("points3D"),
        "points": stage_reports["fusion"].get("points"),
        "peak_rss_mib": max(peaks + [peak_rss_mib()]),
        "gpu_peak_mib": gpu_peak_mib(),
        "output_gib": round(_folder_gib(work / SFM) + _folder_gib(work / CLOUD), 4),
        "options": vars(options),
    }
    return write_json(work / RUN_REPORT, report)


def demo(
    out: str | Path = "colmask-demo",
    *,
    preset: str = "crane-easy",
    mvs_preset: str = "fast",
    overwrite: bool = False,
) -> Path:
    """Synthesise ``preset`` into ``out/scene``, run everything into ``out/work``, and
    evaluate against the ground truth; returns the report's path."""
    from colmask import run_report, synth

    out = Path(out)
    scene, work = out / "scene", out / "work"
    if overwrite:
        shutil.rmtree(out, ignore_errors=True)
    if not finished(scene / "gt", "meta.json") or is_incomplete(scene):
        synth.generate(scene, preset=preset, seed=0)
    # the synthetic camera is calibrated: use its intrinsics, as a calibrated rig would
    model, params = synth.calibration(scene / "gt")
    options = RunOptions(mvs_preset=mvs_preset, sfm_preset="calibrated", camera_model=model,
                         camera_params=params)
    run(scene / "images", work, options)
    return run_report.write(work, scene / "images", evaluate_against_gt(work, scene / "gt"))


def evaluate_against_gt(work: Path, gt: Path) -> dict[str, str]:
    """Markdown tables of mask, sparse and dense quality against a synthetic sequence's GT.

    The fused cloud is moved into the GT frame by the Sim(3) that aligns the camera
    centres (``WORK/cloud_gt_frame.ply``), then compared with ``gt/scene.ply``.
    """
    from colmask import compare_tables as ct

    rows = {"masks": ct.mask_row(work, gt), "sparse": ct.sparse_row(work, gt)}
    sim = ct.camera_alignment(work / SFM / "sparse" / "0", gt / "sparse")
    if sim is not None:
        aligned = ct.transform_cloud(work / CLOUD, work / "cloud_gt_frame.ply", sim)
        rows["dense"] = ct.dense_row(aligned, gt, None)
    write_json(work / "evaluation.json", rows)
    titles = {
        "masks": "Mask quality vs ground truth (paper Table 2 columns, border excluded)",
        "sparse": "Sparse reconstruction vs ground truth (paper Table 3 columns)",
        "dense": "Dense cloud vs ground truth (accuracy, completeness, F1 per tolerance in m)",
    }
    out = {}
    for kind, row in rows.items():
        if row is not None:
            columns = ct.COLUMNS.get(kind) or ct.dense_columns([row])
            out[titles[kind]] = ct.to_markdown([{"method": "this run", **row}], columns)
    return out
