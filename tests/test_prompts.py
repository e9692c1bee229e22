"""Anomaly prompts on layered synthetic sequences with a known occluder.

The scene is a textured curved surface under a camera translating along x
(parallax, so the fundamental matrix is well defined) and a textured
occluder patch that either stays still in the image (the pure-translation
blind spot) or moves vertically (an ordinary epipolar violation).
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from fakes.translating import translating_frames

from colmask.images import list_images
from colmask.masks.matchers import SiftMatcher
from colmask.masks.segmenters.geometry.prompts import (
    PRESETS,
    PromptOptions,
    aggregate,
    sequence_prompts,
    symmetric_epipolar_distance,
    temporal_pairs,
)

H, W = 240, 320
PATCH = (90, 150, 130, 200)  # y0, y1, x0, x1 of the occluder in frame 0


def texture(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for sigma in (1.5, 4.0, 10.0):
        img += cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), sigma)
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return np.repeat(img.astype(np.uint8)[..., None], 3, axis=2)


def layered_frames(n: int, occluder_dy: float = 0.0):
    """n RGB frames of a camera translating along x over a non-planar scene, and masks.

    Disparity d(x, y) px/frame is smooth but not affine (a curved surface), so the
    fundamental matrix (horizontal epipolar lines) is well defined.
    """
    base = texture(H, W + 400, 1)
    occ_tex = texture(max(80, PATCH[1] - PATCH[0]), max(90, PATCH[3] - PATCH[2]), 3)
    return translating_frames(base, occ_tex, (H, W), PATCH, n, occluder_dy, parallax=6.0)


def write_sequence(folder, frames):
    folder.mkdir(parents=True, exist_ok=True)
    for t, img in enumerate(frames):
        cv2.imwrite(str(folder / f"frame{t:03d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return list_images(folder)


def inside(points, mask, margin=6):
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((2 * margin + 1,) * 2, np.uint8)) > 0
    return np.array([grown[int(round(y)), int(round(x))] for x, y in points], bool)


def test_epipolar_distance_of_a_horizontal_translation():
    F = np.array([[0, 0, 0], [0, 0, -1], [0, 1, 0]], float)  # x' = x + t, epipole at infinity
    x0 = np.array([[10.0, 20.0], [5.0, 5.0]])
    x1 = np.array([[30.0, 20.0], [5.0, 8.0]])  # on its line; 3 px off its line
    assert symmetric_epipolar_distance(F, x0, x1) == pytest.approx([0.0, 3 * np.sqrt(2)])


def test_temporal_pairs_window_and_stride():
    assert temporal_pairs(4, PromptOptions()) == [(0, 1), (1, 2), (2, 3)]
    assert temporal_pairs(5, PromptOptions(window=3, stride=2)) == [(0, 1), (0, 2), (2, 3), (2, 4)]
    assert temporal_pairs(1, PromptOptions()) == []


def test_grid_aggregation_keeps_concentrated_cells_and_weighted_centroids():
    cluster = np.array([[40, 40], [44, 42], [50, 50], [45, 45]], np.float32)  # one 32 px cell
    lonely = np.array([[200, 200], [300, 20]], np.float32)
    outliers = np.concatenate([cluster, lonely])
    weights = np.array([1, 1, 1, 3, 2, 2], np.float32)
    points, scores, stats = aggregate(outliers, weights, outliers, PromptOptions())
    assert len(points) == 1  # lonely outliers fail the minimum of 3 votes
    assert points[0] == pytest.approx([(40 + 44 + 50 + 45 * 3) / 6, (40 + 42 + 50 + 45 * 3) / 6])
    assert scores[0] == pytest.approx(6.0)
    # the vote ratio is outliers / matches in the cell: 4 outliers among 100 matches fail 0.08
    crowded = np.concatenate([outliers, np.repeat(cluster[:1], 96, axis=0)])
    assert len(aggregate(outliers, weights, crowded, PromptOptions())[0]) == 0
    no_grid = aggregate(outliers, weights, outliers, PromptOptions(grid=False))[0]
    assert len(no_grid) == len(outliers)


def test_moving_occluder_is_prompted(tmp_path):
    frames, masks = layered_frames(4, occluder_dy=12.0)
    sequence = write_sequence(tmp_path / "images", frames)
    results = list(sequence_prompts(sequence, SiftMatcher(), PRESETS["paper"]))
    assert [r.index for r in results] == [0, 1, 2, 3]
    assert [len(r.info["pairs"]) for r in results] == [1, 2, 2, 1]  # both pairs of an image
    for r in results:
        assert 1 <= len(r.points) <= 5
        assert inside(r.points, masks[r.index]).mean() >= 0.8
        json.dumps(r.to_json())


def test_stationary_occluder_needs_the_second_cue(tmp_path):
    frames, masks = layered_frames(3)
    sequence = write_sequence(tmp_path / "images", frames)
    plain = list(sequence_prompts(sequence, SiftMatcher(), PRESETS["paper"]))
    cued = list(sequence_prompts(
        sequence, SiftMatcher(), PromptOptions(stationary_cue=True)))
    # the blind spot: a still patch under pure translation passes the epipolar test
    assert sum(inside(r.points, masks[r.index]).sum() for r in plain) <= 1
    for r in cued:
        assert len(r.points) >= 1 and inside(r.points, masks[r.index]).all()
        assert sum(p["stationary"] for p in r.info["pairs"]) > 10


def test_one_image_and_featureless_sequences_warn(tmp_path):
    one = write_sequence(tmp_path / "one", [texture(H, W, 5)])
    (r,) = sequence_prompts(one, SiftMatcher(), PRESETS["paper"])
    assert len(r.points) == 0 and "no_pairs" in r.info["warnings"]
    flat = write_sequence(tmp_path / "flat", [np.full((H, W, 3), 90, np.uint8)] * 2)
    results = list(sequence_prompts(flat, SiftMatcher(), PRESETS["paper"]))
    assert all(r.info["pairs"][0]["status"] == "few_matches" for r in results)
    assert all("no_valid_pair" in r.info["warnings"] for r in results)


def test_a_dominant_still_occluder_does_not_become_the_scene(tmp_path):
    """Most matches on a large still patch: H must still describe the moving scene."""
    global PATCH
    saved, PATCH = PATCH, (20, 200, 40, 240)  # 56 % of the frame
    try:
        frames, masks = layered_frames(3)
    finally:
        PATCH = saved
    sequence = write_sequence(tmp_path / "images", frames)
    results = list(sequence_prompts(sequence, SiftMatcher(), PromptOptions(stationary_cue=True)))
    for r in results:
        for pair in r.pairs:
            shift = pair.H_this_to_other[:2, 2] / pair.H_this_to_other[2, 2]
            assert abs(shift[0]) > 5  # the scene's ~10 px/frame, not the patch's 0
        assert inside(r.points, masks[r.index]).mean() >= 0.8
