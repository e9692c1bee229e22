"""Straight thin strips completed along their lines (``geometry.lines``, docs/masks.md step 7)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from colmask.errors import ColmaskError
from colmask.masks.segmenters.geometry.lines import complete_lines
from colmask.masks.segmenters.geometry.segmenter import GeometrySegmenter

SIZE = (360, 640)


def _strip(top: tuple[float, float], bottom: tuple[float, float], top_width: float,
           bottom_width: float) -> np.ndarray:
    """A straight strip that narrows from ``top`` to ``bottom`` (x, y px), as a cable does
    towards its hook."""
    (x0, y0), (x1, y1) = top, bottom
    corners = np.float32([(x0 - top_width / 2, y0), (x0 + top_width / 2, y0),
                          (x1 + bottom_width / 2, y1), (x1 - bottom_width / 2, y1)])
    mask = np.zeros(SIZE, np.uint8)
    cv2.fillConvexPoly(mask, np.rint(corners).astype(np.int32), 1)
    return mask.astype(bool)


def _in_pieces(truth: np.ndarray, centre_x: np.ndarray) -> np.ndarray:
    """What the cues give of a cable over ground of its colour: all of it for 20 rows, its
    left half for 12, then nothing for 12 (a gap the line bridges), in turn."""
    found = np.zeros_like(truth)
    left = np.arange(SIZE[1])[None, :] < centre_x[:, None]
    for y in range(0, SIZE[0], 44):
        found[y:y + 20] = truth[y:y + 20]
        found[y + 20:y + 32] = truth[y + 20:y + 32] & left[y + 20:y + 32]
    return found


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def _centre(top_x: float, bottom_x: float, y0: float, y1: float) -> np.ndarray:
    y = np.arange(SIZE[0])
    return top_x + (bottom_x - top_x) * (y - y0) / (y1 - y0)


def test_a_cable_found_in_pieces_is_filled_along_its_line_and_no_wider():
    truth = _strip((300, 0), (340, 300), 6, 3)
    found = _in_pieces(truth, _centre(300, 340, 0, 300))
    assert _iou(found, truth) < 0.65
    completed = complete_lines(found, found, np.ones(SIZE, bool), 14, 50, 15)
    assert _iou(completed, truth) > 0.8
    near = cv2.dilate(truth.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert not (completed & ~near).any()  # nothing beyond 2 px of the cable
    assert (completed >= found).all()  # it only adds


def test_the_ground_between_two_parallel_cables_stays_unmasked():
    left, right = _strip((200, 0), (200, 359), 4, 4), _strip((215, 0), (215, 359), 4, 4)
    found = (_in_pieces(left, np.full(SIZE[0], 200.0))
             | _in_pieces(right, np.full(SIZE[0], 215.0)))
    completed = complete_lines(found, found, np.ones(SIZE, bool), 14, 50, 15)
    between = np.zeros(SIZE, bool)
    between[:, 204:212] = True
    assert _iou(completed, left | right) > 0.85
    assert (completed & between).sum() < 0.02 * between.sum()


def test_pieces_the_stillness_cue_did_not_find_or_a_scatter_beside_them_draw_no_line():
    truth = _strip((300, 0), (340, 300), 6, 3)
    found = _in_pieces(truth, _centre(300, 340, 0, 300))
    allowed = np.ones(SIZE, bool)
    nothing_still = np.zeros(SIZE, bool)  # the flow cue's pieces (a streak on a panned road)
    assert (complete_lines(found, nothing_still, allowed, 14, 50, 15) == found).all()
    # a scatter of false positives 3-9 px right of the cable, a third of its pixels masked
    scatter = np.random.default_rng(0).random(SIZE) < 0.35
    beside = (cv2.dilate(truth.astype(np.uint8), np.ones((1, 19), np.uint8)) > 0) & ~(
        cv2.dilate(truth.astype(np.uint8), np.ones((1, 7), np.uint8)) > 0)
    beside[:, :300] = False  # right of the cable only
    crowded = found | (beside & scatter)
    assert (complete_lines(crowded, crowded, allowed, 14, 50, 15) == crowded).all()
    assert complete_lines(found, found, allowed, 14, 50, 15).sum() > found.sum()


def test_wide_regions_short_lines_and_forbidden_pixels_are_left_alone():
    allowed = np.ones(SIZE, bool)
    block = np.zeros(SIZE, bool)
    block[100:200, 100:200] = True  # a hook or a load: nothing thin in it
    assert (complete_lines(block, block, allowed, 14, 50, 15) == block).all()
    truth = _strip((300, 0), (340, 300), 6, 3)
    found = _in_pieces(truth, _centre(300, 340, 0, 300))
    assert (complete_lines(found, found, allowed, 3, 50, 15) == found).all()  # wider than 3 px
    short = _in_pieces(_strip((500, 100), (500, 140), 6, 6), np.full(SIZE[0], 500.0))
    assert (complete_lines(short, short, allowed, 14, 50, 15) == short).all()
    allowed[:150] = False  # the frame border, say
    completed = complete_lines(found, found, allowed, 14, 50, 15)
    assert (completed[:150] == found[:150]).all()
    assert completed[150:].sum() > found[150:].sum()
    assert (complete_lines(found, found, np.ones(SIZE, bool), 0, 50, 15) == found).all()  # off


def test_the_line_width_option_reaches_the_config_and_refuses_a_negative_width():
    assert GeometrySegmenter().config.line_width == 14
    assert GeometrySegmenter(line_width=0).config.line_width == 0
    with pytest.raises(ColmaskError, match="line_width must be 0"):
        GeometrySegmenter(line_width=-2)
