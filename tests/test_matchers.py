"""The built-in sift matcher: registration, correct correspondences, confidence range."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from colmask import plugins
from colmask.masks.matchers import SiftMatcher


def _texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for sigma in (1.5, 4.0, 12.0):  # blobs at several scales give SIFT something to find
        noise = rng.standard_normal((h, w)).astype(np.float32)
        img += cv2.GaussianBlur(noise, (0, 0), sigma) * sigma
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return np.repeat(img.astype(np.uint8)[..., None], 3, axis=2)


def test_registered_as_sift():
    assert plugins.get("matcher", "sift") is SiftMatcher


def test_translation_is_recovered_with_confidence_in_range():
    big = _texture(300, 420)
    img0, img1 = big[20:260, 20:340], big[27:267, 32:352]  # content moves by (-12, -7) px
    result = SiftMatcher().match(img0, img1)
    assert len(result.matches) > 50
    shift = result.points1 - result.points0
    good = np.linalg.norm(shift - [-12, -7], axis=1) < 1.0
    assert good.mean() > 0.9
    assert result.confidence.dtype == np.float32
    assert np.all((result.confidence >= 0) & (result.confidence <= 1))


def test_downscaled_detection_reports_full_resolution_pixels():
    big = _texture(600, 840, seed=1)
    img0, img1 = big[40:520, 40:680], big[54:534, 64:704]
    result = SiftMatcher(max_size=320).match(img0, img1)  # detection at half size
    shift = np.median(result.points1 - result.points0, axis=0)
    assert shift == pytest.approx([-24, -14], abs=0.6)


def test_featureless_images_give_no_matches():
    flat = np.full((120, 160, 3), 128, np.uint8)
    result = SiftMatcher().match(flat, flat)
    assert result.matches.shape == (0, 2) and result.confidence.shape == (0,)


def test_bad_ratio_rejected():
    with pytest.raises(ValueError):
        SiftMatcher(ratio=1.5)
