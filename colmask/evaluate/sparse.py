"""Camera poses of a COLMAP model against ground truth (``colmask eval sparse``).

Images are matched by name. The model is brought into the ground-truth frame
by a Sim(3) on camera centres (SfM has no metric scale or datum): LO-RANSAC
with a threshold of 2% of the scene extent, then a least-squares refit on its
inliers, so a few badly placed cameras do not drag the others. When fewer
than half the cameras are inliers (a broken model) the fit is least squares
over all of them, which keeps the errors of a collapsed model meaningful.

- ``fraction_registered``: ground-truth images registered in the model.
- ``rotation_error_deg``: angle of R_gt * R_aligned^T per image.
- ``center_error``: camera-centre distance in ground-truth units;
  ``center_error_rel`` divides it by the scene extent.
- Scene extent: diagonal of the axis-aligned box around the ground-truth
  camera centres and, when the model has them, the 2nd-98th percentile box of
  its 3D points (so a crane track over a site counts the site, not only the
  track, and stray points do not inflate it).

Statistics are ``median``, ``mean`` and ``max`` over the registered images.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from colmask.errors import ColmaskError

RANSAC_THRESHOLD_REL = 0.02  # of the scene extent


def _load(path: Path, what: str) -> pycolmap.Reconstruction:
    path = Path(path)
    if not (path / "cameras.bin").is_file() and not (path / "cameras.txt").is_file():
        raise ColmaskError(f"{what} model not found: {path} (no cameras.bin / cameras.txt)")
    from colmask.io.colmap_model import read_model

    return read_model(path)


def _poses(model: pycolmap.Reconstruction) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """name -> (R cam_from_world [3 x 3], centre [3]) of every registered image."""
    out = {}
    for image in model.images.values():
        if image.has_pose:
            out[image.name] = (image.cam_from_world().rotation.matrix(),
                               np.asarray(image.projection_center()).ravel())
    return out


def scene_extent(gt: pycolmap.Reconstruction, centres: np.ndarray) -> float:
    boxes = [centres]
    if gt.num_points3D() >= 10:
        xyz = np.array([p.xyz for p in gt.points3D.values()])
        boxes.append(np.percentile(xyz, [2, 98], axis=0))
    pts = np.concatenate(boxes)
    return float(np.linalg.norm(pts.max(0) - pts.min(0)))


def _stats(values: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(values)), "mean": float(np.mean(values)),
            "max": float(np.max(values))}


def align(src: np.ndarray, tgt: np.ndarray, threshold: float) -> tuple[pycolmap.Sim3d, np.ndarray]:
    """tgt_from_src Sim(3) from [N x 3] point pairs; returns it and the inlier mask."""
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = threshold
    ransac.random_seed = 0
    sim = pycolmap.estimate_sim3d_robust(src, tgt, ransac)
    if sim is not None:
        sim = sim["tgt_from_src"] if isinstance(sim, dict) else sim
        residual = np.linalg.norm(_apply(sim, src) - tgt, axis=1)
        inliers = residual <= threshold
        # a fit to a small minority can extrapolate the rest to absurd errors; below half,
        # least squares over all cameras (its error is bounded by the ground truth's spread)
        if inliers.sum() >= max(3, len(src) / 2):
            refit = pycolmap.estimate_sim3d(src[inliers], tgt[inliers])
            if refit is not None:
                return refit, inliers
    sim = pycolmap.estimate_sim3d(src, tgt)
    if sim is None:
        raise ColmaskError("cannot align the model to the ground truth (degenerate centres)")
    return sim, np.ones(len(src), bool)


def _apply(sim: pycolmap.Sim3d, xyz: np.ndarray) -> np.ndarray:
    m = np.asarray(sim.matrix())  # [3 x 4] = [s R | t]
    return xyz @ m[:, :3].T + m[:, 3]


def evaluate(model: str | Path, gt_model: str | Path) -> dict[str, Any]:
    """Registration and pose errors of ``model`` against ``gt_model`` (module docstring)."""
    est, gt = _load(Path(model), "estimated"), _load(Path(gt_model), "ground-truth")
    est_poses, gt_poses = _poses(est), _poses(gt)
    if not gt_poses:
        raise ColmaskError(f"ground-truth model {gt_model} has no posed images")
    gt_centres = np.array([c for _, c in gt_poses.values()])
    extent = scene_extent(gt, gt_centres)
    common = [name for name in gt_poses if name in est_poses]
    result: dict[str, Any] = {
        "gt_images": len(gt_poses),
        "registered_images": len(common),
        "fraction_registered": round(len(common) / len(gt_poses), 6),
        "extra_images": sorted(set(est_poses) - set(gt_poses)),
        "scene_extent": extent,
    }
    if len(common) < 3:
        result.update(aligned=False, rotation_error_deg=None, center_error=None,
                      center_error_rel=None)
        return result
    src = np.array([est_poses[n][1] for n in common])
    tgt = np.array([gt_poses[n][1] for n in common])
    sim, inliers = align(src, tgt, RANSAC_THRESHOLD_REL * extent)
    m = np.asarray(sim.matrix())
    scale = float(np.cbrt(np.linalg.det(m[:, :3])))
    r_sim = m[:, :3] / scale
    centre_err = np.linalg.norm(_apply(sim, src) - tgt, axis=1)
    rot_err = []
    for name in common:
        # aligned cam_from_world rotation = R_est * R_sim^T
        r_rel = gt_poses[name][0] @ (est_poses[name][0] @ r_sim.T).T
        cos = np.clip((np.trace(r_rel) - 1) / 2, -1.0, 1.0)
        rot_err.append(np.degrees(np.arccos(cos)))
    result.update(
        aligned=True,
        alignment_inliers=int(inliers.sum()),
        sim3_scale=scale,
        rotation_error_deg=_stats(np.array(rot_err)),
        center_error=_stats(centre_err),
        center_error_rel=_stats(centre_err / extent) if extent > 0 else None,
        per_image={n: {"rotation_error_deg": round(float(r), 6),
                       "center_error": round(float(c), 6)}
                   for n, r, c in zip(common, rot_err, centre_err, strict=True)},
    )
    return result
