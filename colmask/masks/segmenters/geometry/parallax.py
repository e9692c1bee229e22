"""The scene's motion between two frames as plane + parallax, for the ``geometry`` segmenter.

One homography H describes a planar scene (a crane camera looking down at the ground).
On ground-level footage the scene has depth: a facade, the trees behind it and the
sky move differently, and under H alone the parts that move less than the dominant
plane look "still", like an occluder riding with the camera (docs/masks.md, "Parallax").
Plane + parallax adds what H leaves over: every pixel's scene position in the other
frame is ``H x + r(x)``, with the residual field ``r`` interpolated from the pair's
scene matches (epipolar inliers that are not stationary) by normalised convolution.
Where no scene match is near, ``r`` shrinks to 0 and H alone remains. Stationary
matches, the occluder candidates, never shape ``r``: a still rig is never explained
away by its own matches.

Positions maps are [h x w x 2] float32 work px (x, y) in the other frame, the form
``cv2.remap`` takes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Step:
    """The scene's motion from one frame to a neighbour (work px).

    H: [3 x 3] dominant homography; field: [gh x gw x 2] float32 residual (x' - H x) on a
    grid of ``cell`` px cells, or None for H alone.
    """

    H: np.ndarray
    field: np.ndarray | None = None
    cell: int = 8

    def apply(self, positions: np.ndarray) -> np.ndarray:
        """Where the scene points at ``positions`` ([h x w x 2] px in this frame) go."""
        h, w = positions.shape[:2]
        moved = cv2.perspectiveTransform(positions.reshape(1, -1, 2).astype(np.float64), self.H)
        moved = moved.reshape(h, w, 2).astype(np.float32)
        if self.field is None:
            return moved
        # field cell (i, j) holds the residual at pixel centre ((j + 0.5) c - 0.5, ...)
        gx = (positions[..., 0] + 0.5) / self.cell - 0.5
        gy = (positions[..., 1] + 0.5) / self.cell - 0.5
        residual = cv2.remap(self.field, gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return moved + residual


def identity(size: tuple[int, int]) -> np.ndarray:
    """The positions map of no motion: [h x w x 2] float32 for ``size`` = (w, h)."""
    w, h = size
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    return np.dstack([xs, ys])


def residual_field(
    points_this: np.ndarray, points_other: np.ndarray, H: np.ndarray, size: tuple[int, int],
    sigma: float, cell: int = 8, prior: float = 0.5,
) -> np.ndarray | None:
    """The residual x' - H x of scene matches, interpolated: [gh x gw x 2] float32, or None.

    points_*: [M x 2] work px of the scene matches; size = (w, h) work px; sigma: px,
    the Gaussian of the normalised convolution; prior: matches' worth of zero residual
    everywhere, so that the field fades to H alone where matches are sparse.
    """
    if len(points_this) == 0 or sigma <= 0:
        return None
    w, h = size
    gw, gh = -(-w // cell), -(-h // cell)
    predicted = cv2.perspectiveTransform(points_this[None].astype(np.float64), H)[0]
    residual = (points_other - predicted).astype(np.float32)
    gx = np.clip((points_this[:, 0] // cell).astype(int), 0, gw - 1)
    gy = np.clip((points_this[:, 1] // cell).astype(int), 0, gh - 1)
    sums = np.zeros((gh, gw, 3), np.float32)
    np.add.at(sums, (gy, gx), np.column_stack([residual, np.ones(len(residual), np.float32)]))
    s = sigma / cell
    sums = cv2.GaussianBlur(sums, (0, 0), s, borderType=cv2.BORDER_CONSTANT)
    # a Gaussian's peak weight is 1 / (2 pi s^2) per match at the centre of its cell
    weight = sums[..., 2:] + prior / (2 * np.pi * s * s)
    return (sums[..., :2] / weight).astype(np.float32)


def scene_step(H: np.ndarray, this: np.ndarray, other: np.ndarray, inlier: np.ndarray,
               size: tuple[int, int], threshold: float, planar: float, min_motion: float,
               sigma: float) -> Step:
    """The scene's motion to a neighbour (work px): H, plus for a strongly non-planar pair
    the parallax of its scene matches.

    this, other: [M x 2] work px of the pair's matches, ``inlier`` [M] bool the epipolar
    ones; a pair where H explains ``planar`` of the inliers within ``threshold`` px keeps H
    alone. Matches that move less than ``min_motion`` of what H predicts are the occluder
    candidates (a rig riding with the camera): they never shape the field, at any speed.
    """
    if not inlier.any():
        return Step(H)
    by_h = cv2.perspectiveTransform(this[None].astype(np.float64), H)[0]
    if np.mean(np.linalg.norm(by_h - other, axis=1)[inlier] <= threshold) >= planar:
        return Step(H)  # near-planar: H alone describes the scene
    lagging = (np.linalg.norm(other - this, axis=1)
               < min_motion * np.linalg.norm(by_h - this, axis=1))
    scene = inlier & ~lagging
    return Step(H, residual_field(this[scene], other[scene], H, size, sigma))


def median_motion(where: np.ndarray, size: tuple[int, int]) -> float:
    """Median displacement px of the frame's corners and centre under ``where``: H
    [3 x 3] or a positions map [h x w x 2]; size = (w, h)."""
    w, h = size
    pts = np.float64([(0, 0), (w - 1, 0), (0, h - 1), (w - 1, h - 1), (w // 2, h // 2)])
    if where.shape == (3, 3):
        moved = cv2.perspectiveTransform(pts[None], where)[0]
    else:
        moved = where[pts[:, 1].astype(int), pts[:, 0].astype(int)].astype(np.float64)
    return float(np.median(np.linalg.norm(moved - pts, axis=1)))


def centre_motion(H: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """[2] px: where H moves the frame's centre."""
    centre = np.float64([[[size[0] / 2, size[1] / 2]]])
    return (cv2.perspectiveTransform(centre, H) - centre)[0, 0]


def reversals(drift: list[np.ndarray], floor: float) -> float | None:
    """Share of consecutive steps, both moving at least ``floor`` px, whose motion turns
    by more than 90 degrees: about 0 for video, about half for shuffled frames."""
    moving = [d for d in drift if np.hypot(*d) >= floor]
    if len(moving) < 5:
        return None
    turns = [float(a @ b) < 0 for a, b in zip(moving, moving[1:], strict=False)]
    return sum(turns) / len(turns)
