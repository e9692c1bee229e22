"""Speckles: the small isolated segments of a depth map, which fusion leaves out
(docs/dense.md, "Speckles")."""

from __future__ import annotations

import cv2
import numpy as np

#: px: a speckle size is given at a map whose longest side is this; it scales with the area
SPECKLE_SIDE = 640


def speckles(depth: np.ndarray, size: float, step: float) -> np.ndarray:
    """[H x W] bool: the pixels of ``depth`` [H x W] (0 = none) that lie in a segment of
    fewer than ``size`` px (given at a ``SPECKLE_SIDE`` px longest side, scaled with the
    map's area). 4-connected neighbours whose log depths, quantised in steps of ``step``,
    are at most one step apart are one segment (about ``step`` relative depth apart).

    A surface gives large smooth segments, unreliable matches (sky, glare, a shadow's edge)
    small isolated ones; OpenMVS removes them from its depth maps too (``RemoveSmallSegments``,
    ``nSpeckleSize`` 100 px)."""
    ok = depth > 0
    if size <= 0 or not ok.any():
        return np.zeros(depth.shape, bool)
    area = size * (max(depth.shape) / SPECKLE_SIDE) ** 2
    logs = np.log(depth[ok].astype(np.float64))
    q = np.zeros(depth.shape, np.int16)
    q[ok] = np.clip(np.round((logs - logs.min()) / step) + 1, 1, np.iinfo(np.int16).max)
    cv2.filterSpeckles(q, 0, max(1, int(round(area))), 1)
    return ok & (q == 0)
