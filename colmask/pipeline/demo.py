"""``colmask demo``: a synthetic crane sequence, the whole pipeline, and its evaluation."""

from __future__ import annotations

import shutil
from pathlib import Path

from colmask.files import is_incomplete, write_json
from colmask.pipeline.layout import CLOUD, SFM, finished
from colmask.pipeline.runner import run
from colmask.pipeline.state import RunOptions


def demo(
    out: str | Path = "colmask-demo",
    *,
    preset: str = "crane-easy",
    mvs_preset: str = "fast",
    overwrite: bool = False,
) -> Path:
    """Synthesise ``preset`` into ``out/scene``, run everything into ``out/work``, and
    evaluate against the ground truth; returns the report's path."""
    from colmask import synth
    from colmask.reports import run_report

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
    from colmask.compare import tables as ct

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
