"""Dense-cloud quality against ground truth, ETH3D style, plus occluder floaters.

- accuracy(tau): fraction of cloud points within tau (m) of the ground-truth
  surface sample (``gt/scene.ply``);
- completeness(tau): fraction of ground-truth points within tau of the cloud;
- F1(tau): their harmonic mean (0 when both are 0);
- occluder floaters: cloud points within the middle tolerance of the occluder
  sample (``gt/occluder.ply``, the occluders over the whole sequence) and
  farther than it from the scene: what the masks are there to remove;
- far points: cloud points farther than the largest tolerance from both the
  scene and the occluders (noise floating in empty space).

ETH3D also ignores cloud points in space its scanner did not observe; the
synthetic ground truth observes everything the cameras see, so every point
counts here. Both samples should be denser than the smallest tolerance.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from colmask.dense.ply import read_points
from colmask.errors import ColmaskError

#: m; the middle one is the headline (crane scenes: ~7 cm ground pixels at 640 px)
DEFAULT_TOLERANCES = (0.05, 0.1, 0.2, 0.5, 1.0)


def middle(tolerances) -> float:
    tolerances = sorted(tolerances)
    return float(tolerances[len(tolerances) // 2])


def evaluate_points(
    cloud: np.ndarray,
    scene: np.ndarray,
    occluder: np.ndarray | None = None,
    tolerances=DEFAULT_TOLERANCES,
) -> dict[str, Any]:
    """cloud: [N x 3], scene: [M x 3], occluder: [O x 3] or None, all m, world frame."""
    tolerances = sorted(float(t) for t in tolerances)
    if not tolerances or tolerances[0] <= 0:
        raise ColmaskError(f"tolerances must be positive, got {tolerances}")
    for name, pts in (("cloud", cloud), ("ground truth", scene)):
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"{name} points must be [N x 3], got {pts.shape}")
    if len(scene) == 0:
        raise ColmaskError("the ground-truth cloud has no points")
    inf = np.full(len(cloud), np.inf)
    d_acc = cKDTree(scene).query(cloud)[0] if len(cloud) else inf
    d_comp = cKDTree(cloud).query(scene)[0] if len(cloud) else np.full(len(scene), np.inf)
    per_tol = []
    for tau in tolerances:
        acc = float(np.mean(d_acc <= tau)) if len(cloud) else 0.0
        comp = float(np.mean(d_comp <= tau))
        f1 = 0.0 if acc + comp == 0 else 2 * acc * comp / (acc + comp)
        per_tol.append({"tolerance": tau, "accuracy": acc, "completeness": comp, "f1": f1})
    mid, far = middle(tolerances), tolerances[-1]
    result: dict[str, Any] = {
        "points": int(len(cloud)),
        "gt_points": int(len(scene)),
        "tolerances": tolerances,
        "middle_tolerance": mid,
        "per_tolerance": per_tol,
        "accuracy": {str(t["tolerance"]): t["accuracy"] for t in per_tol},
        "completeness": {str(t["tolerance"]): t["completeness"] for t in per_tol},
        "f1": {str(t["tolerance"]): t["f1"] for t in per_tol},
        "median_distance_m": float(np.median(d_acc)) if len(cloud) else None,
    }
    if occluder is not None and len(occluder):
        d_occ = cKDTree(occluder).query(cloud)[0] if len(cloud) else inf
        result["occluder_floaters"] = int(np.sum((d_occ <= mid) & (d_acc > mid)))
        result["far_points"] = int(np.sum((d_acc > far) & (d_occ > far)))
    else:
        result["occluder_floaters"] = None
        result["far_points"] = int(np.sum(d_acc > far))
    return result


def evaluate(
    cloud: str | Path,
    gt: str | Path,
    occluder: str | Path | None = None,
    tolerances=DEFAULT_TOLERANCES,
) -> dict[str, Any]:
    """Metrics of the PLY ``cloud`` against the PLY ``gt`` (and the occluder PLY, if given)."""
    result = evaluate_points(
        read_points(cloud),
        read_points(gt),
        None if occluder is None else read_points(occluder),
        tolerances,
    )
    result.update(
        cloud=str(cloud), gt=str(gt), occluder=None if occluder is None else str(occluder)
    )
    return result
