"""The tables of ``colmask compare``: one row per method, read from its run folder.

Every row builder takes a method's work folder (the ``colmask run`` layout of
:mod:`colmask.pipeline.runner`) and returns a dict keyed by the columns below, or
None when the report it needs does not exist (the method failed before that
stage), so a partly failed method keeps the rows it earned.

- ``masks`` (paper Table 2): occluder-class metrics against ``GT/masks``,
  border pixels (``GT/camera_mask.png`` = 0) excluded, since every method
  shares the border.
- ``sparse`` (Table 3, plus pose errors against ``GT/sparse``) and ``graph``
  (Table 4's two-view-graph diagnosis).
- ``runtime`` (Table 7), from ``run_report.json``.
- ``dense``: accuracy / completeness / F1 per tolerance and occluder floaters of
  the cloud brought into the ground-truth frame (:func:`camera_alignment`).
- ``stages`` (Table 5; its total excludes the front end) and ``grid`` (Table 6).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from colmask.io import binary as binary_io
from colmask.masks.generate import PROMPTS
from colmask.masks.generate import REPORT as MASKS_REPORT
from colmask.pipeline.layout import MASKS, RUN_REPORT, SFM, SFM_REPORT
from colmask.reports import markdown

#: (key, header) per table; ``method`` is always first
COLUMNS: dict[str, list[tuple[str, str]]] = {
    "masks": [("mIoU", "mIoU"), ("mDice", "mDice"), ("mPrecision", "mPrec."),
              ("mRecall", "mRec."), ("micro_IoU", "Micro IoU"),
              ("pixel_accuracy", "Pixel Acc."), ("n_images", "Images")],
    "sparse": [("registered_images", "Registered images"), ("points3D", "Sparse 3D points"),
               ("mean_track_length", "Avg. track length"),
               ("mean_reprojection_error_px", "Avg. reproj. error (px)"),
               ("sfm_seconds", "SfM time (s)"), ("fraction_registered", "Registered / GT"),
               ("rotation_error_deg", "Rot. error median (deg)"),
               ("center_error_rel", "Centre error median / extent")],
    "graph": [("images", "Images in graph"), ("components", "Components"),
              ("largest_component", "Largest component"), ("verified_edges", "Verified edges"),
              ("weighted_inlier_ratio", "Weighted inlier ratio"),
              ("weakest_after", "Weakest boundary after"),
              ("weakest_edges", "Cross edges there"),
              ("weakest_ratio", "Boundary inlier ratio")],
    "runtime": [("frontend", "Frontend (s)"), ("sfm", "SfM (s)"), ("depth", "Depth (s)"),
                ("fusion", "Fusion (s)"), ("total", "Total (s)"),
                ("seconds_per_image", "s/image"), ("peak_rss_mib", "Peak RSS (MiB)"),
                ("gpu_peak_mib", "GPU peak (MiB)"), ("output_gib", "Output (GiB)")],
    "stages": [("sfm_mask", "SfM mask"), ("mvs_mask", "MVS mask"),
               ("registered_images", "Reg. images"), ("points3D", "Sparse points"),
               ("sfm", "SfM (s)"), ("depth", "Depth (s)"), ("fusion", "Fusion (s)"),
               ("total", "Total excl. frontend (s)")],
    "grid": [("prompts", "Number of prompts"),
             ("raw_foreground_ratio", "Avg. raw foreground ratio"),
             ("retained_masks", "Retained non-border masks"), ("mIoU", "mIoU"),
             ("mDice", "mDice"), ("mRecall", "mRecall"), ("frontend", "Frontend (s)")],
}


def read_json(path: Path) -> dict | None:
    """A report or ``prompts.json`` read back; None if absent, ColmaskError if corrupt."""
    return binary_io.read_json(path, "report") if path.is_file() else None


def mask_row(work: Path, gt: Path | None) -> dict[str, Any] | None:
    """Table 2 columns of the method's masks against ``gt/masks``."""
    from colmask.evaluate.masks import METRIC_KEYS, evaluate

    masks = work / MASKS
    if gt is None or not (gt / "masks").is_dir() or read_json(masks / MASKS_REPORT) is None:
        return None
    ignore = gt / "camera_mask.png"
    result = evaluate(masks, gt / "masks", ignore if ignore.is_file() else None)
    return {k: result[k] for k in METRIC_KEYS}


def sparse_row(work: Path, gt: Path | None) -> dict[str, Any] | None:
    """Table 3 columns from ``sfm_report.json``; pose errors when ``gt/sparse`` exists."""
    report = read_json(work / SFM / SFM_REPORT)
    if report is None:
        return None
    row = {k: report.get(k) for k in ("registered_images", "points3D", "mean_track_length",
                                       "mean_reprojection_error_px", "sfm_seconds")}
    model = work / SFM / "sparse" / "0"
    if gt is not None and (gt / "sparse").is_dir() and model.is_dir():
        from colmask.evaluate.sparse import evaluate

        poses = evaluate(model, gt / "sparse")
        row["fraction_registered"] = poses["fraction_registered"]
        if poses["aligned"]:
            row["rotation_error_deg"] = poses["rotation_error_deg"]["median"]
            row["center_error_rel"] = (poses["center_error_rel"] or {}).get("median")
    return row


def graph_row(work: Path) -> dict[str, Any] | None:
    """Table 4 columns of the method's two-view graph (``sfm_report.json``)."""
    graph = (read_json(work / SFM / SFM_REPORT) or {}).get("two_view_graph")
    if graph is None:
        return None
    weakest = graph.get("weakest_boundary") or {}
    return {
        **{k: graph.get(k) for k in ("images", "components", "largest_component",
                                     "verified_edges", "weighted_inlier_ratio")},
        "weakest_after": weakest.get("after"),
        "weakest_edges": weakest.get("verified_edges"),
        "weakest_ratio": weakest.get("weighted_inlier_ratio"),
    }


def runtime_row(work: Path) -> dict[str, Any] | None:
    """Table 7 columns from ``run_report.json``."""
    report = read_json(work / RUN_REPORT)
    if report is None:
        return None
    return {**{k: report["seconds"].get(k) for k in ("frontend", "sfm", "depth", "fusion",
                                                     "total")},
            **{k: report.get(k) for k in ("seconds_per_image", "peak_rss_mib", "gpu_peak_mib",
                                          "output_gib")}}


def stages_row(work: Path) -> dict[str, Any] | None:
    """Table 5 columns: which stages used masks, sparse size, runtime without the front end."""
    report = read_json(work / RUN_REPORT)
    if report is None:
        return None
    seconds = report["seconds"]
    options = report.get("options", {})
    return {
        "sfm_mask": "Yes" if options.get("sparse_masks") else "No",
        "mvs_mask": "Yes" if options.get("dense_masks") else "No",
        "registered_images": report.get("registered_images"),
        "points3D": report.get("points3D"),
        **{k: seconds.get(k) for k in ("sfm", "depth", "fusion")},
        "total": round(sum(seconds.get(k) or 0.0 for k in ("sfm", "depth", "fusion")), 3),
    }


def grid_row(work: Path, gt: Path | None) -> dict[str, Any] | None:
    """Table 6 columns from the mask stage's reports (and mask quality when ``gt``)."""
    report, prompts = read_json(work / MASKS / MASKS_REPORT), read_json(work / MASKS / PROMPTS)
    if report is None or prompts is None:
        return None
    per_image = prompts.get("images", [])
    quality = mask_row(work, gt) or {}
    return {
        "prompts": sum(len(p.get("prompts", [])) for p in per_image),
        "raw_foreground_ratio": float(np.mean([p.get("raw_foreground_ratio", 0.0)
                                               for p in per_image])) if per_image else None,
        "retained_masks": sum(p.get("screening") == "accepted" and p.get("foreground_ratio", 0) > 0
                              for p in per_image),
        **{k: quality.get(k) for k in ("mIoU", "mDice", "mRecall")},
        "frontend": report.get("seconds", {}).get("total"),
    }


# ---------------------------------------------------------------- alignment and the dense table


def camera_centres(model_dir: Path) -> dict[str, np.ndarray]:
    """Image name -> camera centre [3] of every posed image of a COLMAP model."""
    from colmask.io.colmap_model import read_model

    model = read_model(model_dir)
    return {im.name: np.asarray(im.projection_center()).ravel()
            for im in model.images.values() if im.has_pose}


def camera_alignment(model_dir: Path, ref_model_dir: Path) -> np.ndarray | None:
    """ref_from_model Sim(3), [3 x 4] = [s R | t], from camera centres matched by image name.

    The same robust fit as ``colmask eval sparse`` (threshold 2% of the reference
    scene extent); None with fewer than 3 images in common.
    """
    from colmask.evaluate.sparse import RANSAC_THRESHOLD_REL, align, scene_extent
    from colmask.io.colmap_model import read_model

    src_c, ref_c = camera_centres(model_dir), camera_centres(ref_model_dir)
    common = [n for n in ref_c if n in src_c]
    if len(common) < 3:
        return None
    src = np.array([src_c[n] for n in common])
    tgt = np.array([ref_c[n] for n in common])
    extent = scene_extent(read_model(ref_model_dir), tgt)
    sim, _ = align(src, tgt, RANSAC_THRESHOLD_REL * max(extent, 1e-9))
    return np.asarray(sim.matrix())


def transform_cloud(src_ply: Path, out_ply: Path, ref_from_model: np.ndarray) -> Path:
    """Write ``src_ply`` moved by a [3 x 4] Sim(3) (normals rotated) to ``out_ply``."""
    import open3d as o3d

    from colmask.files import atomic_path

    cloud = o3d.io.read_point_cloud(str(src_ply))
    transform = np.vstack([ref_from_model, [0, 0, 0, 1]])
    cloud.transform(transform)  # open3d rotates normals with the linear part
    if cloud.has_normals():
        cloud.normalize_normals()
    with atomic_path(out_ply) as tmp:
        if not o3d.io.write_point_cloud(str(tmp), cloud):
            raise OSError(f"could not write {out_ply}")
    return Path(out_ply)


def dense_row(cloud: Path, gt: Path, tolerances: tuple[float, ...] | None) -> dict[str, Any]:
    """Accuracy / completeness / F1 per tolerance and floaters of ``cloud`` (GT frame)."""
    from colmask.evaluate.dense import evaluate

    occluder = gt / "occluder.ply"
    kwargs: dict[str, Any] = {"occluder": occluder if occluder.is_file() else None}
    if tolerances is not None:
        kwargs["tolerances"] = tuple(tolerances)
    return flatten_dense(evaluate(cloud, gt / "scene.ply", **kwargs))


#: the dense table's columns after the per-tolerance ones
DENSE_COUNTS = [("points", "Points"), ("median_distance_m", "Median distance (m)"),
                ("occluder_floaters", "Occluder floaters"),
                ("floaters_removed", "Floaters removed vs no mask"),
                ("far_points", "Far points")]
PER_TOLERANCE = ("accuracy", "completeness", "f1")


def flatten_dense(result: dict[str, Any]) -> dict[str, Any]:
    """A :func:`colmask.evaluate.dense.evaluate` result -> one flat row:
    ``accuracy@t``, ``completeness@t``, ``f1@t`` per tolerance t (m), then ``DENSE_COUNTS``."""
    row: dict[str, Any] = {}
    for entry in result["per_tolerance"]:
        for key in PER_TOLERANCE:
            row[f"{key}@{entry['tolerance']:g}"] = entry[key]
    row.update({k: result[k] for k, _ in DENSE_COUNTS if k in result})
    return row


def add_floaters_removed(rows: list[dict[str, Any]], baselines=("no mask", "none")) -> None:
    """``floaters_removed`` = 1 - floaters / the no-mask method's floaters, in place.

    The baseline is the first of ``baselines`` among the rows; nothing is added
    without one, or when it has no floaters to remove.
    """
    by_label = {row["method"]: row for row in rows}
    base = next((by_label[b] for b in baselines if b in by_label), None)
    if base is None or not base.get("occluder_floaters"):
        return
    for row in rows:
        if row.get("occluder_floaters") is not None:
            row["floaters_removed"] = 1 - row["occluder_floaters"] / base["occluder_floaters"]


def _tolerances(rows: list[dict[str, Any]]) -> list[str]:
    return list(dict.fromkeys(k.split("@")[1] for row in rows for k in row if "@" in k))


def dense_columns(rows: list[dict[str, Any]]) -> list[tuple[str, str]]:
    """Columns of the dense table: accuracy, completeness, F1 per tolerance, then the counts."""
    per_tol = [(f"{key}@{t}", f"{key} @ {t} m") for t in _tolerances(rows) for key in PER_TOLERANCE]
    return per_tol + DENSE_COUNTS


def dense_markdown(rows: list[dict[str, Any]]) -> str:
    """The dense table with one ``accuracy / completeness / F1`` cell per tolerance."""
    def cell(row: dict, t: str) -> str | None:
        values = [row.get(f"{key}@{t}") for key in PER_TOLERANCE]
        return None if None in values else " / ".join(f"{v:.3f}" for v in values)

    merged = [{"method": r["method"], **{f"@{t}": cell(r, t) for t in _tolerances(rows)},
               **{k: r.get(k) for k, _ in DENSE_COUNTS}} for r in rows]
    columns = [(f"@{t}", f"Acc. / compl. / F1 @ {t} m") for t in _tolerances(rows)]
    return to_markdown(merged, columns + DENSE_COUNTS)


# ---------------------------------------------------------------- rendering


def to_markdown(rows: list[dict[str, Any]], columns: list[tuple[str, str]]) -> str:
    """A pipe table: ``Method`` then ``columns``; absent values as em dashes.

    Columns that no row has are left out (e.g. pose errors without ground truth).
    """
    present = [(k, h) for k, h in columns if any(row.get(k) is not None for row in rows)]
    headers = ["Method"] + [h for _, h in present]
    body = [[row["method"]] + [row.get(k) for k, _ in present] for row in rows]
    return markdown.table(headers, body, digits=4)
