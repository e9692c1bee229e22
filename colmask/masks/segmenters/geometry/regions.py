"""Region growing, selection and clean-up for the ``geometry`` segmenter.

Working-resolution maps: ``anomaly`` [h x w] float32 in [0, 1], masks [h x w] bool.
"""

from __future__ import annotations

import cv2
import numpy as np


def hysteresis(score: np.ndarray, high: float, low: float) -> np.ndarray:
    """Pixels above ``low`` that are 8-connected to a pixel above ``high``.

    A cable in front of a background of its own colour scores weakly along most
    of its length and strongly where something contrasting passes behind it.
    """
    weak = score > low
    n, labels = cv2.connectedComponents(weak.astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    keep[np.unique(labels[score > high])] = True
    keep[0] = False
    return keep[labels]


def supported_regions(
    candidate: np.ndarray, outliers: np.ndarray, radius: float, min_votes: int
) -> np.ndarray:
    """The parts of ``candidate`` whose region holds at least ``min_votes`` outliers.

    outliers: [K x 2] float (x, y) work px. A region is a connected component of
    ``candidate`` grown by ``radius`` px, so the pieces of one occluder (a cable
    broken where its background matches it) vote together, and features on an
    occluder's edge count for it. This is the grid's vote test applied to a
    whole region instead of a cell.
    """
    if not candidate.any() or len(outliers) == 0:
        return np.zeros_like(candidate)
    h, w = candidate.shape
    r = max(1, int(round(radius)))
    grown = cv2.dilate(candidate.astype(np.uint8), np.ones((2 * r + 1,) * 2, np.uint8))
    n, labels = cv2.connectedComponents(grown, connectivity=8)
    xy = np.round(outliers).astype(int)
    ok = (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)
    votes = np.bincount(labels[xy[ok, 1], xy[ok, 0]], minlength=n)
    keep = votes >= min_votes
    keep[0] = False
    return candidate & keep[labels]


def close(mask: np.ndarray, diameter: int) -> np.ndarray:
    """Morphological closing with an elliptical kernel (joins a cable's two edges)."""
    if diameter <= 1 or not mask.any():
        return mask
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (diameter, diameter))
    return cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, kernel).astype(bool)


def dark_border(image: np.ndarray, threshold: int = 10, grow: int = 3) -> np.ndarray:
    """This frame's black frame border (max(R, G, B) <= ``threshold``, boundary-connected),
    grown by ``grow`` px: it never moves, so the stillness test would call it an occluder."""
    dark = (image.max(axis=2) <= threshold).astype(np.uint8)
    n, labels = cv2.connectedComponents(dark, connectivity=8)
    edge = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    keep = np.zeros(n, bool)
    keep[edge] = True
    keep[0] = False
    border = keep[labels]
    if grow > 0 and border.any():
        border = cv2.dilate(border.astype(np.uint8), np.ones((2 * grow + 1,) * 2, np.uint8)) > 0
    return border


def near_edge(border: np.ndarray, margin: float) -> np.ndarray:
    """[h x w] bool: pixels within ``margin`` px of the image edge or of the frame border."""
    valid = np.pad((~border).astype(np.uint8), 1, constant_values=0)
    dist = cv2.distanceTransform(valid, cv2.DIST_L2, 3)[1:-1, 1:-1]
    return dist <= margin


def fill_holes(mask: np.ndarray, max_area: float) -> np.ndarray:
    """Fill background holes up to ``max_area`` px enclosed by the mask.

    An occluder's flat interior (a label's plain backing) gives no stillness or
    flow evidence; its outline does.
    """
    if max_area <= 0 or not mask.any():
        return mask
    n, labels, stats, _ = cv2.connectedComponentsWithStats((~mask).astype(np.uint8), connectivity=4)
    small = stats[:, cv2.CC_STAT_AREA] <= max_area
    edge = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    small[edge] = False
    small[0] = False  # label 0 is the mask itself
    return mask | small[labels]


def snap_to_colour(
    mask: np.ndarray, image: np.ndarray, valid: np.ndarray, band: int, window: int,
    margin: float = 4.0,
) -> np.ndarray:
    """Re-decide the pixels within ``band`` px of the mask's boundary by their colour.

    The anomaly maps place an occluder's outline only to a few px: their residual
    windows and the blur spread it, and a cable's own edges score weakly. Each band
    pixel takes the class whose local mean colour is nearer to its own: the means of
    the confident pixels of each class within ``window`` px (the mask eroded by 1 px;
    the valid pixels farther than ``band`` + 1 px from it). A pixel keeps its label
    where either class has almost no confident pixel nearby, or where the two
    distances differ by no more than ``margin`` (RGB units: no colour evidence, such as
    a cable over ground of its colour). image: [h x w x 3]; valid: [h x w] bool, the
    pixels that may be occluder at all.
    """
    if band <= 0 or not mask.any():
        return mask
    u8 = mask.astype(np.uint8)

    def disk(r: int) -> np.ndarray:
        return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))

    core_in = cv2.erode(u8, disk(1)) > 0
    core_out = (cv2.dilate(u8, disk(band + 1)) == 0) & valid
    ring = (cv2.dilate(u8, disk(band)) > 0) & ~core_in & valid
    colour = image.astype(np.float32)
    distance, share = [], []
    for core in (core_in, core_out):
        weight = cv2.blur(core.astype(np.float32), (window, window))
        mean = cv2.blur(colour * core[..., None], (window, window))
        mean /= np.maximum(weight, 1e-6)[..., None]
        distance.append(np.linalg.norm(colour - mean, axis=2))
        share.append(weight)
    decided = ring & (share[0] > 0.02) & (share[1] > 0.02)
    decided &= np.abs(distance[0] - distance[1]) > margin
    out = mask & valid
    out[decided] = (distance[0] < distance[1])[decided]
    return out


def _disk(r: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def complete_objects(
    mask: np.ndarray, image: np.ndarray, free: np.ndarray, min_area: float, min_fill: float,
    band: int, flat: np.ndarray | None = None, iterations: int = 2,
) -> np.ndarray:
    """Complete large, compact regions by colour: GrabCut within ``band`` px of each.

    The anomaly cues find an object where it has texture; a moving object's flat parts
    (a white flank, a plain car door) give no flow and no stillness evidence, so its mask
    is a scatter of its textured parts. For each connected region of at least
    ``min_area`` (a share of the image) that fills at least ``min_fill`` of its bounding
    box (not a cable's thin lines), GrabCut re-decides the pixels within ``band`` px of
    it: its pixels are probably object, the band probably not, the pixels beyond the
    band and the ``free`` = False ones (the border, pixels that moved with the scene)
    surely not. Only ``flat`` pixels (where the cues had no texture to judge by; None: any)
    may join: a textured pixel the cues left out had its evidence. image: [h x w x 3]
    uint8; free, flat: [h x w] bool.
    """
    if min_area <= 0 or not mask.any():
        return mask
    h, w = mask.shape
    # an object's textured parts, a few px apart, are one object
    grouped = cv2.dilate(mask.astype(np.uint8), _disk(max(1, band // 2)))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(grouped, connectivity=8)
    labels[~mask] = 0
    out = mask.copy()
    for i in range(1, n):
        x, y, bw, bh, _ = stats[i]
        x0, y0 = max(0, x - 2 * band), max(0, y - 2 * band)
        x1, y1 = min(w, x + bw + 2 * band), min(h, y + bh + 2 * band)
        region = labels[y0:y1, x0:x1] == i
        area = int(region.sum())
        if area < min_area * mask.size or area < min_fill * bw * bh:
            continue
        near = cv2.dilate(region.astype(np.uint8), _disk(band)) > 0
        others = (labels[y0:y1, x0:x1] > 0) & ~region
        gc = np.full(region.shape, cv2.GC_BGD, np.uint8)
        gc[near] = cv2.GC_PR_BGD
        gc[region] = cv2.GC_PR_FGD
        gc[cv2.erode(region.astype(np.uint8), _disk(1)) > 0] = cv2.GC_FGD  # it only grows
        gc[~free[y0:y1, x0:x1] | others] = cv2.GC_BGD
        if not (gc == cv2.GC_BGD).any():
            continue  # nothing is surely background: no colour model for it
        cv2.setRNGSeed(i)  # GrabCut's k-means: the same masks whatever ran before
        try:
            cv2.grabCut(np.ascontiguousarray(image[y0:y1, x0:x1]), gc, None,
                        np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64),
                        iterations, cv2.GC_INIT_WITH_MASK)
        except cv2.error:
            continue  # a degenerate colour model (too few pixels of a class)
        decided = near & ~others & (region | (True if flat is None else flat[y0:y1, x0:x1]))
        crop = out[y0:y1, x0:x1]
        crop[decided] = ((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD))[decided]
    return out
