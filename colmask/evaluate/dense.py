"""Dense-cloud quality against ground truth, ETH3D style, plus occluder floaters.

- accuracy(tau): fraction of cloud points within tau (m) of the ground-truth
  surface sample (``gt/scene.ply``);
- completeness(tau): fraction of ground-truth points within tau of the cloud;
- F1(tau): their harmonic mean (0 when both are 0);
- occluder floaters: cloud points within the middle tolerance of the occluder
  sample (``gt/occluder.ply``, the occluders over the whole sequence) and
  farther than it from the scene: what the masks are there to remove;
- far points: cloud points farther than the largest tolerance from both the
  scene and the occluders (noise floating in empty space);
- with the ground-truth masks and the cloud's reference pixels
  (``<cloud>.ref.npz``, written by ``colmask fuse``): ``occluder_pixel_points``,
  the points fused from a pixel that the mask marks invalid (an occluder, the
  frame border), and ``occluder_pixel_floaters``, those of them farther than the
  middle tolerance from the scene. The distance test alone cannot see floaters
  of an occluder that moves on its own: they lie at a wrong depth along its
  pixels' rays, near neither the scene nor the occluder's surface, and an
  occluder moving on the ground sweeps a volume that noisy scene points fall
  into.

ETH3D also ignores cloud points in space its scanner did not observe; the
synthetic ground truth observes everything the cameras see, so every point
counts here. Both samples should be denser than the smallest tolerance.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from colmask.errors import ColmaskError
from colmask.io.ply import read_points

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


def masked_references(refs: Path, masks_dir: Path) -> np.ndarray:
    """[N] bool: the fused points whose reference pixel is invalid (0) in ``masks_dir``'s mask
    of that image (``<image name>.png``, image resolution; the pixel scaled from the map's)."""
    from colmask.io.mask_files import find_masks, read_mask

    if not refs.is_file():
        raise ColmaskError(f"{refs} not found: --masks needs the reference pixels that "
                           "colmask fuse writes beside its cloud")
    with np.load(refs) as data:
        names, image, xy = [str(n) for n in data["names"]], data["image"], data["xy"]
        image_size, map_size = data["image_size"], data["map_size"]
    paths = find_masks(masks_dir, names)
    invalid = np.zeros(len(image), bool)
    for i, path in enumerate(paths):
        sel = np.nonzero(image == i)[0]
        if not len(sel):
            continue
        w, h = (int(v) for v in image_size[i])
        valid = read_mask(path, size=(w, h))
        scale = image_size[i] / map_size[i]
        x = np.clip(((xy[sel, 0] + 0.5) * scale[0]).astype(int), 0, w - 1)
        y = np.clip(((xy[sel, 1] + 0.5) * scale[1]).astype(int), 0, h - 1)
        invalid[sel] = ~valid[y, x]
    return invalid


def evaluate(
    cloud: str | Path,
    gt: str | Path,
    occluder: str | Path | None = None,
    tolerances=DEFAULT_TOLERANCES,
    masks: str | Path | None = None,
) -> dict[str, Any]:
    """Metrics of the PLY ``cloud`` against the PLY ``gt`` (and the occluder PLY, if given;
    with ``masks``, the ground-truth masks, the points fused from masked pixels)."""
    points, scene = read_points(cloud), read_points(gt)
    result = evaluate_points(
        points, scene, None if occluder is None else read_points(occluder), tolerances
    )
    result.update(
        cloud=str(cloud), gt=str(gt), occluder=None if occluder is None else str(occluder)
    )
    if masks is not None:
        from colmask.dense.fusion import reference_path

        refs = reference_path(Path(cloud))
        invalid = masked_references(refs, Path(masks))
        if len(invalid) != len(points):
            raise ColmaskError(f"{refs} holds {len(invalid)} points, "
                               f"{cloud} {len(points)}: not the same fusion run")
        off = cKDTree(scene).query(points[invalid])[0] > result["middle_tolerance"]
        result.update(occluder_pixel_points=int(invalid.sum()),
                      occluder_pixel_floaters=int(off.sum()), masks=str(masks))
    return result
