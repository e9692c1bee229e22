"""Soft masks (``colmask masks --soft``): 8-bit validity probabilities beside the masks."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from colmask.masks.generate import SOFT, generate
from colmask.masks.segmenters.geometry.soft import SOFT_KNOTS, SOFT_TABLE, soft_probability


@pytest.fixture(scope="module")
def crane(tmp_path_factory):
    from colmask.synth import generate as synth

    return synth(tmp_path_factory.mktemp("soft") / "scene", preset="crane-small", seed=0,
                 frames=8, size=(256, 144))


def test_geometry_soft_masks_follow_the_binary_ones(crane, tmp_path):
    out = generate(crane / "images", tmp_path / "masks", soft=True)
    border = cv2.imread(str(out / "camera_mask.png"), cv2.IMREAD_GRAYSCALE) == 0
    inside, outside = [], []
    for path in sorted((crane / "images").iterdir()):
        valid = cv2.imread(str(out / f"{path.name}.png"), cv2.IMREAD_GRAYSCALE) > 0
        soft = cv2.imread(str(out / SOFT / f"{path.name}.png"), cv2.IMREAD_UNCHANGED)
        assert soft.dtype == np.uint8 and soft.shape == valid.shape
        assert not soft[border].any()  # the border is surely invalid
        inside.append(soft[~valid & ~border])
        outside.append(soft[valid])
    inside, outside = np.concatenate(inside), np.concatenate(outside)
    assert len(inside) > 100
    # a masked pixel is less likely valid than an unmasked one, on average by far
    assert inside.mean() < 128 < outside.mean()
    assert json.loads((out / "masks_report.json").read_text())["soft"] is True


def test_soft_masks_of_a_segmenter_without_probabilities_are_its_binary_masks(crane,
                                                                            tmp_path):
    out = generate(crane / "images", tmp_path / "masks", segmenter="folder",
                   segmenter_options={"masks_from": crane / "gt" / "masks"}, soft=True)
    for path in sorted((crane / "images").iterdir()):
        valid = cv2.imread(str(out / f"{path.name}.png"), cv2.IMREAD_GRAYSCALE) > 0
        soft = cv2.imread(str(out / SOFT / f"{path.name}.png"), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(soft, np.where(valid, 255, 0))


def test_no_soft_folder_without_the_flag(crane, tmp_path):
    out = generate(crane / "images", tmp_path / "masks", segmenter="none")
    assert not (out / SOFT).exists()


def test_probability_rises_with_the_score_and_inside_the_mask():
    score = np.linspace(0, 1, 101, dtype=np.float32)
    inside = soft_probability(score, np.ones_like(score, bool))
    outside = soft_probability(score, np.zeros_like(score, bool))
    assert (np.diff(inside) >= 0).all() and (np.diff(outside) >= 0).all()
    assert (inside >= outside).all() and ((outside >= 0) & (inside <= 1)).all()
    assert len(SOFT_TABLE[True]) == len(SOFT_TABLE[False]) == len(SOFT_KNOTS)
