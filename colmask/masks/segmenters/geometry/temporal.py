"""The temporal vote: an object that moves on its own persists in the neighbouring images.

Per image, the occluder masks of up to ``radius`` images on each side are carried into
it along the optical flow (DIS, at the segmenter's working size: the mask of image u
sampled where this image's pixels go in u) and averaged with its own; a pixel is
occluder where at least ``share`` of the votes say so. A frame where the cues abstained
or a box went undetected takes its neighbours' object; a false positive of one frame,
which its neighbours do not repeat, goes. An image the cues abstained on does not vote
(its empty mask means "not judged", not "nothing here").

The flow follows the scene's texture and a mover's, not a thin cable over the ground or a
hook that rides with the camera: voting everywhere cost a crane render a sixth of its
occluder mIoU (crane-traffic seed 0: 0.695 -> 0.576 at radius 4). So the vote decides only
inside a **zone**, the detector's boxes accepted in the images of the window, each grown
by :data:`ZONE_MARGIN` of its size on every side; elsewhere an image keeps its own mask
(0.692 with the zone). Only ``geometry-objects`` votes (docs/masks.md, "The temporal
vote").

:func:`staying` and :func:`rig_regions` tell the other kind of occluder, the one that
rides with the camera (a hook, its cables, an overlay): its mask stays where it is in the
image, within its sway, image after image, where a false positive on the moving scene
does not. ``geometry-objects`` with ``exclusive`` keeps such regions outside its boxes.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Iterator
from functools import lru_cache
from typing import Any

import cv2
import numpy as np

from colmask.interfaces import Segmentation
from colmask.masks.segmenters.geometry import cues

#: the zone around an accepted box, on each side, as a share of the box's width / height
#: (not tuned: a mover's box shifts and grows about this much over a window of 9 images)
ZONE_MARGIN = 0.25

Flow = Callable[[np.ndarray, np.ndarray], np.ndarray]
_END = object()  # the end of a stream (an item may be anything)


@lru_cache(maxsize=4)
def _pixels(h: int, w: int) -> np.ndarray:
    """[h x w x 2] float32: each pixel's (x, y), made once per working size."""
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return np.dstack([xs, ys])


def carried(mask: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """``mask`` [h x w] float32 of another image sampled where this image's pixels go
    (``flow`` this -> other, [h x w x 2] px); 0 outside the other image."""
    h, w = mask.shape
    return cues.warp_to(mask, _pixels(h, w) + flow, (w, h))


def zone(boxes: Iterable[np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    """[H x W] bool: ``boxes`` (x0, y0, x1, y1 px) each grown by ZONE_MARGIN of its size."""
    out = np.zeros(shape, bool)
    h, w = shape
    for x0, y0, x1, y1 in boxes:
        gx, gy = ZONE_MARGIN * (x1 - x0), ZONE_MARGIN * (y1 - y0)
        out[int(max(0, y0 - gy)):int(min(h, np.ceil(y1 + gy))),
            int(max(0, x0 - gx)):int(min(w, np.ceil(x1 + gx)))] = True
    return out


def _centred(items: Iterable[Any], radius: int, enter: Callable[[Any], Any],
             leave: Callable[[Any], None] | None = None) -> Iterator[tuple[deque, int]]:
    """Slides a window of up to 2 ``radius`` + 1 entries (``enter(item)`` each, as it comes
    in) over ``items``; yields (the window, its centre's index) for each item in order and
    calls ``leave(entry)`` as an entry falls out."""
    window: deque = deque()
    ahead = iter(items)
    done = False
    centre = 0  # index into window of the next item
    while True:
        while not done and len(window) - centre <= radius:
            item = next(ahead, _END)
            if item is _END:
                done = True
                break
            window.append(enter(item))
        if centre >= len(window):
            return
        yield window, centre
        if centre >= radius:
            gone = window.popleft()
            if leave is not None:
                leave(gone)
        else:
            centre += 1


def staying(results: Iterable[Segmentation], radius: int, slack: int, size: tuple[int, int]
            ) -> Iterator[tuple[Segmentation, np.ndarray]]:
    """Each of ``results`` (in sequence order) with its **stay map**, [h x w] float32 at the
    working ``size`` (w, h): the share of the images within ``radius`` on each side, itself
    included, whose occluder, grown by ``slack`` px, covers the pixel, in place (no flow).
    An image the cues abstained on is not counted (its empty mask is "not judged"); a
    window with none judged gives zeros. Holds radius + 1 segmentations and 2 radius + 1
    working-size masks at a time."""
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * slack + 1, 2 * slack + 1))
    total = np.zeros(size[::-1], np.float32)
    judged = 0

    def enter(result: Segmentation) -> list:
        nonlocal judged
        grown = None
        if not result.info.get("abstained"):
            small = cv2.resize(result.occluder.astype(np.uint8), size,
                               interpolation=cv2.INTER_NEAREST)
            grown = cv2.dilate(small, kernel) if slack > 0 else small
            total[...] += grown
            judged += 1
        return [result, grown]

    def leave(entry: list) -> None:
        nonlocal judged
        if entry[1] is not None:
            total[...] -= entry[1]
            judged -= 1

    for window, centre in _centred(results, radius, enter, leave):
        yield window[centre][0], total / judged if judged else np.zeros_like(total)
        window[centre][0] = None  # its grown mask is all the window still needs of it


def rig_regions(mask: np.ndarray, stay: np.ndarray, share: float) -> np.ndarray:
    """[H x W] bool: the connected regions (8-connected) of ``mask`` [H x W] bool whose
    mean stay (``stay``, :func:`staying`'s map at any size) is ``share`` or more, whole."""
    n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros(mask.shape, bool)
    full = cv2.resize(stay, mask.shape[::-1], interpolation=cv2.INTER_NEAREST)
    sums = np.bincount(labels.ravel(), full.ravel(), n)
    counts = np.maximum(np.bincount(labels.ravel(), None, n), 1)
    keep = sums / counts >= share
    keep[0] = False
    return keep[labels]


def vote(results: Iterable[tuple[Segmentation, np.ndarray, np.ndarray | None]], radius: int,
         share: float, flow: Flow) -> Iterator[Segmentation]:
    """Each of ``results`` ((segmentation, its image as working-size grey uint8, the boxes
    [B x 4] px that make its zone or None: the whole image), in sequence order) with its
    occluder replaced, inside the zone of the images in its window, by the vote of itself
    and ``radius`` images on each side; ``info["temporal"]`` says what changed.
    ``flow(grey, other)`` is the optical flow between two of the images, [h x w x 2] px.
    Holds 2 radius + 1 images at a time."""
    def enter(item: tuple[Segmentation, np.ndarray, np.ndarray | None]) -> tuple:
        result, grey, boxes = item
        small = cv2.resize(result.occluder.astype(np.float32), grey.shape[::-1],
                           interpolation=cv2.INTER_AREA)
        return result, grey, small, boxes

    for window, centre in _centred(results, radius, enter):
        yield _decide(window, centre, share, flow)


def _decide(window: deque, centre: int, share: float, flow: Flow) -> Segmentation:
    result, grey, small, _ = window[centre]
    h, w = result.occluder.shape
    if any(boxes is None for *_, boxes in window):
        where = np.ones((h, w), bool)
    else:
        where = zone([b for *_, boxes in window for b in boxes], (h, w))
    # an image the cues abstained on has no say: its empty mask is "unknown", not "none"
    voters = [k for k, (other, *_) in enumerate(window) if not other.info.get("abstained")]
    if not where.any() or not voters:  # no box in the window, or no one to vote
        result.info["temporal"] = {"votes": 0, "added_px": 0, "removed_px": 0}
        return result
    total = np.zeros_like(small)
    for k in voters:
        _, other_grey, other_small, _ = window[k]
        total += other_small if k == centre else carried(other_small, flow(grey, other_grey))
    votes = len(voters)
    p = cv2.resize(total / votes, (w, h), interpolation=cv2.INTER_LINEAR)
    decided = np.where(where, p >= share, result.occluder)
    added, removed = decided & ~result.occluder, result.occluder & ~decided
    if result.probability is not None:  # where the vote decided, its share is the chance
        changed = added | removed
        result.probability = np.where(changed, p, result.probability).astype(np.float32)
    result.occluder = decided
    result.info["temporal"] = {"votes": votes, "added_px": int(added.sum()),
                               "removed_px": int(removed.sum())}
    return result
