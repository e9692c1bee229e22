"""Straight thin structures (a crane's cables) completed along their lines.

A cable over ground of its own colour gives the cues evidence in pieces: here all of it,
there one edge, further on nothing. Its image is a straight strip that narrows towards
the hook, so the pieces lie on one line. ``complete_lines`` finds such lines in the still,
thin parts of a mask and fills the strip between the pieces' outer edges (docs/masks.md,
step 6c).

Working-resolution masks: [h x w] bool; lengths in work px.
"""

from __future__ import annotations

import cv2
import numpy as np

THIN = 3  # px, opening radius: the parts of a mask a disc of 2 THIN + 1 px does not fit
REACH = 16  # px, the cross-section sampled on each side of a line
CENTRE = 2  # px, the mask within this of the line touches it
COVER = 0.5  # share of a line's samples the mask must touch
VOTES = 0.8  # Hough votes per px of the shortest line
BIN = 20  # px along the line, the pieces whose outer edges bound the strip
BESIDE = (3, 9)  # px beyond each edge of the strip: the ground a cable has on both sides
CROWDED = 0.15  # share of either ground band masked above which the strip is a scatter's


def complete_lines(mask: np.ndarray, still: np.ndarray, allowed: np.ndarray, width: int,
                   length: int, gap: int) -> np.ndarray:
    """``mask`` with the straight strips that its still thin parts lie on filled in
    ``allowed``.

    A line is a probabilistic Hough segment of the thin parts that are also ``still``
    (the stillness cue found them: a cable stays put in the image, whatever its colour),
    at least ``length`` px with gaps of at most ``gap`` px. Along it, the mask's run across
    the line at each sample gives the strip's two edges there; per ``BIN`` px the outermost
    edges, and a straight fit through them, bound the strip from its first piece to its
    last. A strip wider than ``width`` px at either end is not a cable, nor one with more
    than ``CROWDED`` of the ground beside either edge masked (a line through a scatter of
    false positives): both are left alone. ``width`` or ``length`` 0: off.
    """
    if width <= 0 or length <= 0 or not mask.any():
        return mask
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * THIN + 1,) * 2)
    thin = mask & ~cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, disc).astype(bool)
    thin &= still
    segments = cv2.HoughLinesP(thin.astype(np.uint8) * 255, 1, np.pi / 360,
                               max(1, int(VOTES * length)), minLineLength=length, maxLineGap=gap)
    if segments is None or not len(segments):
        return mask
    strips = np.zeros(mask.shape, np.uint8)
    for segment in segments.reshape(-1, 4).astype(float):
        corners = _strip(mask, segment[:2], segment[2:], width)
        if corners is not None:
            cv2.fillConvexPoly(strips, corners, 1)
    return mask | (strips.astype(bool) & allowed)


def _strip(mask: np.ndarray, start: np.ndarray, end: np.ndarray,
           width: int) -> np.ndarray | None:
    """The strip's four corners [4 x 2] int32 (x, y), or None where the line is not one."""
    span = float(np.hypot(*(end - start)))
    along = (end - start) / span
    across = np.array([-along[1], along[0]])
    t = np.arange(int(span) + 1, dtype=float)
    offsets = np.arange(-REACH, REACH + 1)
    xy = np.rint(start + t[:, None, None] * along + offsets[None, :, None] * across).astype(int)
    h, w = mask.shape
    inside = (xy[..., 0] >= 0) & (xy[..., 0] < w) & (xy[..., 1] >= 0) & (xy[..., 1] < h)
    profile = np.zeros(inside.shape, bool)
    profile[inside] = mask[xy[..., 1][inside], xy[..., 0][inside]]
    centre = profile[:, REACH - CENTRE:REACH + CENTRE + 1]
    touched = centre.any(1)
    if touched.mean() < COVER:
        return None
    every_profile, every_t = profile, t
    profile, t = profile[touched], t[touched]
    # per sample, the run across the line through the first masked pixel near it
    j = REACH - CENTRE + np.argmax(centre[touched], axis=1)
    column = np.arange(profile.shape[1])
    last_gap = np.maximum.accumulate(np.where(profile, -1, column), axis=1)
    next_gap = np.minimum.accumulate(np.where(profile, len(column), column)[:, ::-1],
                                     axis=1)[:, ::-1]
    rows = np.arange(len(j))
    low, high = last_gap[rows, j] + 1 - REACH, next_gap[rows, j] - 1 - REACH
    # the outermost edges per BIN px, and a straight fit through them along the line
    pieces = (t // BIN).astype(int)
    used = np.unique(pieces)
    if len(used) < 2:
        return None
    outer_low = np.full(pieces.max() + 1, np.inf)
    outer_high = np.full(pieces.max() + 1, -np.inf)
    np.minimum.at(outer_low, pieces, low)
    np.maximum.at(outer_high, pieces, high)
    centres = np.bincount(pieces, weights=t)[used] / np.bincount(pieces)[used]
    ends = [t.min(), t.max()]
    low_fit = np.polyval(np.polyfit(centres, outer_low[used], 1), ends)
    high_fit = np.polyval(np.polyfit(centres, outer_high[used], 1), ends)
    widths = high_fit - low_fit
    if widths.max() > width or widths.min() < 1:
        return None
    # a cable has ground on both sides; a line through a scatter has mask beside it
    low_edge, high_edge = np.interp(every_t, ends, low_fit), np.interp(every_t, ends, high_fit)
    near, far = BESIDE
    for band in ((offsets <= low_edge[:, None] - near) & (offsets > low_edge[:, None] - far),
                 (offsets >= high_edge[:, None] + near) & (offsets < high_edge[:, None] + far)):
        if band.any() and every_profile[band].mean() > CROWDED:
            return None
    first, last = start + ends[0] * along, start + ends[1] * along
    corners = [first + low_fit[0] * across, last + low_fit[1] * across,
               last + high_fit[1] * across, first + high_fit[0] * across]
    return np.rint(corners).astype(np.int32)
