"""Source-view selection and depth ranges from the sparse model.

The score follows the MVSNet-style converter that APD-MVS is fed with: every
point two views share adds a piecewise-Gaussian weight of its triangulation
angle (peak at ``theta0``), and a pair whose 75th-percentile angle is below
``min_angle_deg`` scores 0 (too small a baseline to measure depth).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colmask.dense.workspace import View, Workspace
from colmask.errors import ColmaskError


@dataclass(frozen=True, kw_only=True)
class ViewSelectionOptions:
    max_candidates: int = 32  # views ranked per reference (Table A1: at most 32)
    num_sources: int = 4  # sources matched per reference (Table A1: 4)
    theta0_deg: float = 5.0  # deg, preferred triangulation angle (MVSNet converter)
    sigma_low_deg: float = 1.0  # deg, spread below theta0 (MVSNet converter)
    sigma_high_deg: float = 10.0  # deg, spread above theta0 (MVSNet converter)
    min_angle_deg: float = 1.0  # deg, 75th-percentile angle below this scores 0 (APD converter)
    min_shared_points: int = 3  # fewer shared points: not a source


def rank_sources(
    ws: Workspace, ref: View, options: ViewSelectionOptions
) -> list[tuple[int, float]]:
    """``[(view index, score)]`` best first, score > 0, at most ``max_candidates``."""
    ref_points = set(ref.point_ids.tolist())
    if not ref_points:
        return _rank_by_pose(ws, ref, options)
    scored = []
    for src in ws.views:
        if src.index == ref.index:
            continue
        shared = np.array(sorted(ref_points.intersection(src.point_ids.tolist())), np.int64)
        if len(shared) < options.min_shared_points:
            continue
        xyz = ws.point_xyz[np.searchsorted(ws.point_ids, shared)]
        ray_ref = xyz - ref.center
        ray_src = xyz - src.center
        cos = np.sum(ray_ref * ray_src, 1) / (
            np.linalg.norm(ray_ref, axis=1) * np.linalg.norm(ray_src, axis=1) + 1e-12
        )
        theta = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        if np.percentile(theta, 75) < options.min_angle_deg:
            continue
        sigma = np.where(theta <= options.theta0_deg, options.sigma_low_deg, options.sigma_high_deg)
        score = float(np.sum(np.exp(-((theta - options.theta0_deg) ** 2) / (2 * sigma**2))))
        if score > 0:
            scored.append((src.index, score))
    scored.sort(key=lambda s: -s[1])
    return scored[: options.max_candidates]


def _rank_by_pose(
    ws: Workspace, ref: View, options: ViewSelectionOptions
) -> list[tuple[int, float]]:
    """Without sparse points (``--depth-range`` given): views looking the same way, apart."""
    axis_ref = ref.R[2]
    scored = []
    for src in ws.views:
        baseline = np.linalg.norm(src.center - ref.center)
        cos = float(axis_ref @ src.R[2])
        if src.index != ref.index and baseline > 1e-9 and cos > np.cos(np.radians(60)):
            scored.append((src.index, cos))
    scored.sort(key=lambda s: -s[1])
    return scored[: options.max_candidates]


def depth_range(
    ws: Workspace, ref: View, scale: tuple[float, float] = (0.6, 1.2)
) -> tuple[float, float] | None:
    """Working depth range (m) of ``ref``: ``[0.6 dmin, 1.2 dmax]`` (APD) of its sparse points.

    dmin / dmax are the 1st / 99th percentiles of the depths of the points the
    view observes; with fewer than 5 of those, every model point that projects
    into the image is used. None when nothing is in front of the camera.
    """
    z = ref.points_in_cam(ws.points_of(ref))[:, 2] if len(ref.point_ids) else np.zeros(0)
    z = z[z > 0]
    if len(z) < 5 and len(ws.point_xyz):
        cam = ref.points_in_cam(ws.point_xyz)
        front = cam[:, 2] > 0
        uv = cam[front] @ ref.K.T
        uv = uv[:, :2] / uv[:, 2:]
        inside = (
            (uv[:, 0] >= 0) & (uv[:, 0] < ref.width) & (uv[:, 1] >= 0) & (uv[:, 1] < ref.height)
        )
        z = cam[front][inside, 2]
    if len(z) == 0:
        return None
    dmin, dmax = np.percentile(z, 1), np.percentile(z, 99)
    return float(scale[0] * dmin), float(scale[1] * dmax)


def require_points(ws: Workspace) -> None:
    if len(ws.point_xyz) == 0:
        raise ColmaskError(
            f"the model in {ws.root / 'sparse'} has no 3D points, so the depth range is unknown; "
            "pass --depth-range MIN MAX (m)"
        )
