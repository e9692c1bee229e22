"""Mask post-processing from the paper (section 3.2.3, Tables A1 and A2).

- the common border mask: pixels with max(R, G, B) <= 10 in *every* frame,
  kept only where connected to the image boundary, and grown over the pixels
  that are that dark in most frames (JPEG ringing);
- degenerate-mask screening: empty, oversized and edge-dominated responses
  are rejected (definitions in ``docs/postprocessing.md``);
- morphological clean-up: closing, opening, small-component removal, hole filling;
- the merge into the final validity map.

Occluder masks and border masks are ``bool [H x W]``, True = occluder / border;
the validity map is True = valid.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

#: Table A1: border candidates are pixels with max(R, G, B) <= 10
BORDER_THRESHOLD = 10


@dataclass(frozen=True, kw_only=True)
class PostprocessOptions:
    """Clean-up of a segmenter's raw occluder mask. Sizes in px; 0 disables a step."""

    closing: int = 0  # elliptical kernel diameter of a morphological closing (Table A2)
    opening: int = 0  # elliptical kernel diameter of an opening, after the closing
    min_component_area: int = 0  # occluder components smaller than this are dropped
    max_hole_area: int = 0  # background holes up to this size inside an occluder are filled
    screen: bool = True  # reject degenerate responses (Table A1)
    max_foreground_ratio: float = 0.6  # a mask covering more of the image is "too_large"
    edge_band: float = 0.02  # boundary band width, fraction of min(H, W) (at least 2 px)
    max_edge_share: float = 0.5  # reject if more of the mask than this lies in the band ...
    max_perimeter_coverage: float = 0.2  # ... or it covers this much of the image perimeter


#: named clean-up settings; the segmenters pick theirs (Table A2)
PRESETS: dict[str, PostprocessOptions] = {
    "paper": PostprocessOptions(),  # the automatic method: screening and border only
    "manual-sam2": PostprocessOptions(
        closing=5, opening=3, min_component_area=500, max_hole_area=2000
    ),
    "text-prompt": PostprocessOptions(
        closing=3, opening=3, min_component_area=200, max_hole_area=1000
    ),
    "yolo-box": PostprocessOptions(),  # boxes are filled as they are
}


def _check_mask(mask: np.ndarray, what: str) -> None:
    if mask.ndim != 2 or mask.dtype != bool:
        raise ValueError(f"{what} must be [H x W] bool, got {mask.dtype} {mask.shape}")


def border_candidates(image: np.ndarray, threshold: int = BORDER_THRESHOLD) -> np.ndarray:
    """[H x W] bool: pixels of an [H x W x 3] uint8 image with max(R, G, B) <= ``threshold``."""
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be [H x W x 3], got {image.shape}")
    return image.max(axis=2) <= threshold


def boundary_connected(mask: np.ndarray) -> np.ndarray:
    """Keep only the 8-connected components of ``mask`` that touch the image boundary."""
    _check_mask(mask, "mask")
    edge = np.zeros_like(mask)
    edge[[0, -1]] = edge[:, [0, -1]] = True
    return _connected_to(mask, mask & edge)


def common_border_mask(
    images: Iterable[np.ndarray], threshold: int = BORDER_THRESHOLD
) -> np.ndarray:
    """The sequence-level border: [H x W] bool, True = border (invalid in every frame).

    The paper's rule gives the seed: the border candidates of *every* frame,
    restricted to components connected to the image boundary, so that a dark
    object inside the frame is never taken for border even when it is dark in
    every frame. The seed then grows over the pixels that are candidates in
    more than half of the frames: JPEG ringing lifts the pixels next to a
    black frame above the threshold in a few frames (docs/postprocessing.md).
    """
    common: np.ndarray | None = None
    count: np.ndarray | None = None
    frames = 0
    for image in images:
        dark = border_candidates(image, threshold)
        if common is None:
            common, count = dark.copy(), np.zeros(dark.shape, np.int32)
        elif dark.shape != common.shape:
            raise ValueError(f"frames differ in size: {dark.shape} vs {common.shape}")
        else:
            common &= dark
        count += dark
        frames += 1
    if common is None:
        raise ValueError("common_border_mask needs at least one image")
    seed = boundary_connected(common)
    return _connected_to(count * 2 > frames, seed)


def _connected_to(mask: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """The 8-connected components of ``mask`` | ``seed`` that hold a ``seed`` pixel."""
    n, labels = cv2.connectedComponents((mask | seed).astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    keep[labels[seed]] = True
    keep[0] = False
    return keep[labels]


def _disk(diameter: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (diameter, diameter))


def remove_small_components(mask: np.ndarray, min_area: int) -> np.ndarray:
    """Drop 8-connected True components smaller than ``min_area`` px."""
    if min_area <= 0 or not mask.any():
        return mask
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = stats[:, cv2.CC_STAT_AREA] >= min_area
    keep[0] = False
    return keep[labels]


def fill_holes(mask: np.ndarray, max_area: int) -> np.ndarray:
    """Fill False regions up to ``max_area`` px that do not touch the image boundary."""
    if max_area <= 0 or not mask.any():
        return mask
    background = ~mask
    n, labels, stats, _ = cv2.connectedComponentsWithStats(
        background.astype(np.uint8), connectivity=4
    )
    holes = stats[:, cv2.CC_STAT_AREA] <= max_area
    holes[0] = False
    touching = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    holes[touching] = False
    return mask | holes[labels]


def clean(occluder: np.ndarray, options: PostprocessOptions) -> np.ndarray:
    """Closing, opening, small-component removal and hole filling, in Table A2's order."""
    _check_mask(occluder, "occluder")
    out = occluder.astype(np.uint8)
    if options.closing > 0:
        out = cv2.morphologyEx(out, cv2.MORPH_CLOSE, _disk(options.closing))
    if options.opening > 0:
        out = cv2.morphologyEx(out, cv2.MORPH_OPEN, _disk(options.opening))
    mask = out.astype(bool)
    mask = remove_small_components(mask, options.min_component_area)
    return fill_holes(mask, options.max_hole_area)


@dataclass(frozen=True)
class Screening:
    """The verdict on one raw mask: ``reason`` is None when accepted."""

    reason: str | None  # None, "empty", "too_large" or "edge_dominated"
    foreground_ratio: float
    edge_share: float
    perimeter_coverage: float

    @property
    def accepted(self) -> bool:
        return self.reason is None


def screen(
    occluder: np.ndarray,
    border: np.ndarray | None = None,
    options: PostprocessOptions | None = None,
) -> Screening:
    """Degenerate-mask screening (Table A1: reject all-black and edge-dominated responses).

    Measured on the occluder pixels outside the common border:
    - ``empty``: no occluder pixel at all (the all-black response);
    - ``too_large``: the mask covers more than ``max_foreground_ratio`` of the valid image;
    - ``edge_dominated``: more than ``max_edge_share`` of the mask lies in the boundary
      band, or the mask covers more than ``max_perimeter_coverage`` of the band's
      length along the image perimeter (a response that highlights the frame edge or
      fills a corner). A cable that merely crosses the edge passes both tests.
    """
    options = options or PostprocessOptions()
    _check_mask(occluder, "occluder")
    h, w = occluder.shape
    inside = ~border if border is not None else np.ones_like(occluder)
    fg = occluder & inside
    n_fg = int(fg.sum())
    n_valid = max(int(inside.sum()), 1)
    if n_fg == 0:
        return Screening("empty", 0.0, 0.0, 0.0)
    band_px = max(2, round(options.edge_band * min(h, w)))
    # the band follows the border mask's inner edge, so a black frame does not hide it
    dist = cv2.distanceTransform(
        np.pad(inside.astype(np.uint8), 1, constant_values=0), cv2.DIST_L2, 3
    )[1:-1, 1:-1]
    band = inside & (dist <= band_px)
    edge_share = float((fg & band).sum()) / n_fg
    perimeter_coverage = float((fg & band).sum()) / max(int(band.sum()), 1)
    ratio = n_fg / n_valid
    reason = None
    if not options.screen:
        pass
    elif ratio > options.max_foreground_ratio:
        reason = "too_large"
    elif edge_share > options.max_edge_share or perimeter_coverage > options.max_perimeter_coverage:
        reason = "edge_dominated"
    return Screening(reason, ratio, edge_share, perimeter_coverage)


def validity_map(occluder: np.ndarray | None, border: np.ndarray) -> np.ndarray:
    """Merge an accepted occluder mask with the border: [H x W] bool, True = valid."""
    _check_mask(border, "border")
    if occluder is None:
        return ~border
    _check_mask(occluder, "occluder")
    if occluder.shape != border.shape:
        raise ValueError(f"occluder {occluder.shape} and border {border.shape} differ in size")
    return ~(occluder | border)
