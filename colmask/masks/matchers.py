"""The built-in ``sift`` matcher: OpenCV SIFT, mutual nearest neighbours, Lowe's ratio test.

Per-match confidence (``MatchResult.confidence``, [0, 1]):

    alpha = 1 - (d1 / d2) ** 2

with d1, d2 the descriptor distances to the nearest and second-nearest
neighbour in the other image. A unique match (d1 << d2) scores near 1, an
ambiguous one near 0. The square spreads the usable range of ratios over
[0, 1] the way LightGlue scores spread: Lowe's classic ratio 0.8 gives 0.36,
and the paper's two thresholds (``colmask.masks.segmenters.geometry.prompts.PromptOptions``) read as
ratio tests: ``min_score`` 0.30 keeps ratios below 0.84, and the
``confidence_threshold`` 0.85 (matches trusted for the robust fit) means
ratios below 0.39. See ``docs/masks.md``.

Images are matched at a working resolution (longest side ``max_size`` px)
for speed; keypoints come back in full-resolution pixels.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np

from colmask.hookspecs import hookimpl
from colmask.interfaces import Matcher, MatchResult, option


def _gray(image: np.ndarray, max_size: int) -> tuple[np.ndarray, float]:
    """[H x W x 3] uint8 RGB -> grayscale at most ``max_size`` px long, and the scale used."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be [H x W x 3] uint8, got {image.dtype} {image.shape}")
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    scale = min(1.0, max_size / max(gray.shape)) if max_size > 0 else 1.0
    if scale < 1.0:
        size = (round(gray.shape[1] * scale), round(gray.shape[0] * scale))
        gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
    return gray, scale


class SiftMatcher(Matcher):
    """OpenCV SIFT + FLANN L2 matching, mutual NN and ratio test."""

    name = "sift"
    description = "OpenCV SIFT, mutual nearest neighbours + ratio test (no weights)"

    @dataclass(frozen=True, kw_only=True)
    class Options:
        max_size: int = option(1024, "longest image side used for detection (0 = full size)",
                               unit="px")
        max_features: int = option(4096, "SIFT keypoints kept per image (COLMAP's: 8192)")
        ratio: float = option(0.85, "Lowe's ratio d1/d2 above which a match is dropped")
        mutual: bool = option(True, "keep only mutual nearest neighbours")
        contrast_threshold: float = option(
            0.01, "SIFT DoG contrast (OpenCV's 0.04): finds low-contrast ground")
        cache: int = option(4, "images whose features are kept (a sequence reuses each twice)")

    def __init__(self, options: Options | None = None, /, **overrides) -> None:
        super().__init__(options, **overrides)
        o = self.options
        if not 0.0 < o.ratio <= 1.0:
            raise ValueError(f"ratio must be in (0, 1], got {o.ratio}")
        self.max_size, self.ratio, self.mutual = o.max_size, o.ratio, o.mutual
        self._sift = cv2.SIFT_create(nfeatures=o.max_features,
                                     contrastThreshold=o.contrast_threshold)
        self._cache: OrderedDict[tuple, tuple[np.ndarray, np.ndarray | None]] = OrderedDict()
        self._cache_size = o.cache

    def features(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Keypoints [N x 2] float32 (x, y) full-res px and descriptors [N x 128] float32."""
        # a sequence matches every image twice (two pairs): key by content, not identity
        key = (image.shape, hashlib.blake2b(image.tobytes(), digest_size=16).digest())
        if key in self._cache:
            return self._cache[key]
        gray, scale = _gray(image, self.max_size)
        keypoints, descriptors = self._sift.detectAndCompute(gray, None)
        xy = np.array([k.pt for k in keypoints], np.float32).reshape(-1, 2)
        # OpenCV puts pixel centres at integers at both scales: rescale about the centre
        xy = (xy + 0.5) / scale - 0.5
        result = (xy, None if descriptors is None else descriptors.astype(np.float32))
        self._cache[key] = result
        while len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return result

    def match(self, image0: np.ndarray, image1: np.ndarray) -> MatchResult:
        kp0, d0 = self.features(image0)
        kp1, d1 = self.features(image1)
        if d0 is None or d1 is None or len(kp0) < 2 or len(kp1) < 2:
            return MatchResult(kp0, kp1, np.zeros((0, 2), np.int64), np.zeros(0, np.float32))
        # FLANN (randomised kd-trees) is ~3x faster than brute force at 4k features
        # on 2 cores; its rare approximate neighbours only lower a match's ratio margin
        flann = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})
        knn = flann.knnMatch(d0, d1, k=2)
        rows = np.array([m[0].queryIdx for m in knn if len(m) == 2], np.int64)
        nearest = np.array([m[0].trainIdx for m in knn if len(m) == 2], np.int64)
        dist = np.array([(m[0].distance, m[1].distance) for m in knn if len(m) == 2], np.float32)
        ratio = dist[:, 0] / np.maximum(dist[:, 1], 1e-6) if len(dist) else np.zeros(0, np.float32)
        keep = ratio < self.ratio
        if self.mutual and keep.any():
            back = flann.knnMatch(d1, d0, k=1)
            best0 = np.full(len(kp1), -1, np.int64)
            for m in back:
                if m:
                    best0[m[0].queryIdx] = m[0].trainIdx
            keep &= best0[nearest] == rows
        pairs = np.stack([rows[keep], nearest[keep]], axis=1).astype(np.int64)
        confidence = np.clip(1.0 - ratio[keep] ** 2, 0.0, 1.0).astype(np.float32)
        return MatchResult(kp0, kp1, pairs, confidence)


@hookimpl
def register_matchers(register):
    register(SiftMatcher)
