"""Geometric anomaly prompts (paper section 3.2, Table A1).

For every temporal pair (i, j) the matches are filtered by confidence, the
dominant epipolar geometry F is fitted with USAC_MAGSAC, and each match gets
the symmetric epipolar distance e_k. Outliers (e_k > threshold) are weighted
w_k = (1 - alpha_k) + min(e_k / eta, 1), pooled per image over both of its
pairs, binned on a regular grid and turned into up to ``max_prompts``
weighted-centroid prompt points per image.

Second cue (``stationary_cue``): under pure camera translation a point that
stays still in the image satisfies x^T [t]_x x = 0 exactly, so an occluder
riding with the camera passes the epipolar test as a point at infinity. Such
a match is flagged when it moves less than ``stationary_fraction`` of the
motion that the dominant homography predicts at its location, and that
prediction is at least ``min_dominant_motion`` px. A homography rather than
the median flow, so that the focus of expansion of a forward-moving camera
(where the scene itself barely moves) is not flagged.

Definitions where the paper is terse are in ``docs/masks.md``.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from colmask.images import ImageSequence
from colmask.interfaces import Matcher, MatchResult


@dataclass(frozen=True, kw_only=True)
class PromptOptions:
    """Prompt generation. Lengths in px for an image ``reference_width`` px wide.

    Table A1's pixel values are for 1882 px frames; every length here scales with
    the image width (``scaled``), so that 8 px stays ~0.4 % of the width on any
    camera. ``reference_width = 0`` takes them as absolute px.
    """

    reference_width: int = 1882  # px, image width the px values below are for (Table A1)
    window: int = 2  # frames per temporal window: pairs (i, i+1..i+window-1) (Table A1)
    stride: int = 1  # frames between window anchors (Table A1)
    min_score: float = 0.30  # matches with confidence alpha below this are dropped (Table A1)
    confidence_threshold: float = 0.85  # alpha of the matches trusted for the robust fit (A1)
    min_confident: int = 30  # fewer confident matches than this: fit on all accepted ones
    min_matches: int = 15  # accepted matches a pair needs for a fundamental matrix
    ransac_threshold: float = 8.0  # px, USAC_MAGSAC threshold and inlier bound on e_k (A1)
    ransac_confidence: float = 0.999  # MAGSAC success probability
    ransac_iterations: int = 2000  # MAGSAC iteration cap
    min_inlier_ratio: float = 0.20  # pairs with fewer inliers / accepted are skipped (A1)
    eta: float = 8.0  # px, truncation of the deviation term min(e_k / eta, 1) (A1)
    grid: bool = True  # False = the no-grid ablation: every outlier is a prompt (Table 6)
    cell_size: int = 32  # px, grid cell side (Table A1)
    min_votes: int = 3  # outliers a cell needs (Table A1)
    min_vote_ratio: float = 0.08  # outliers / matches in the cell (docs/masks.md) (A1)
    max_cells: int = 5  # cells kept per image, highest score first (Table A1)
    max_prompts: int = 5  # prompts per image (Table A1)
    stationary_cue: bool = False  # second cue: stationary matches under large motion (ours)
    prefer_moving_scene: bool = True  # a still dominant set with a moving rest: rest = scene
    stationary_fraction: float = 0.25  # "stationary": moves < this share of predicted motion
    min_dominant_motion: float = 8.0  # px of predicted motion below which the cue is silent


def scaled(options: PromptOptions, width: int) -> PromptOptions:
    """``options`` with its px lengths converted for an image ``width`` px wide."""
    if options.reference_width <= 0 or width == options.reference_width:
        return options
    f = width / options.reference_width
    return replace(
        options, reference_width=width, ransac_threshold=options.ransac_threshold * f,
        eta=options.eta * f, min_dominant_motion=options.min_dominant_motion * f,
        cell_size=max(4, round(options.cell_size * f)),
    )


PRESETS: dict[str, PromptOptions] = {
    "paper": PromptOptions(),  # Table A1 as printed: no second cue
    "fast": PromptOptions(ransac_iterations=500, stationary_cue=True),
}


@dataclass
class PairGeometry:
    """One pair seen from one of its images ("this"), for segmenters that need more.

    F_this_to_other: [3 x 3] with x_other^T F x_this = 0 (None when the fit failed);
    H_this_to_other: [3 x 3] dominant homography (None when the fit failed);
    points_this / points_other: [M x 2] float32 accepted matches, px;
    inlier: [M] bool; ok: the pair passed the inlier-ratio test.
    """

    other: int
    F_this_to_other: np.ndarray | None
    H_this_to_other: np.ndarray | None
    points_this: np.ndarray
    points_other: np.ndarray
    inlier: np.ndarray
    ok: bool


@dataclass
class ImagePrompts:
    """Prompts of one image.

    points: [P x 2] float32 (x, y) px prompt points; scores: [P] float32 cell scores;
    outliers: [K x 2] float32 raw outlier locations in this image (both pairs);
    outlier_weights: [K] float32 w_k; info: per-pair statistics and warnings;
    pairs: the pair geometry behind it (not serialised);
    candidates: every cell that passed the vote tests, beyond the ``max_cells`` kept.
    """

    index: int
    points: np.ndarray
    scores: np.ndarray
    outliers: np.ndarray
    outlier_weights: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)
    pairs: list[PairGeometry] = field(default_factory=list, repr=False)
    #: [C x 2] float32 every candidate cell's centroid (no grid: every outlier), not serialised
    candidates: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))

    def to_json(self) -> dict[str, Any]:
        """A ``prompts.json`` entry: prompts, scores and statistics, rounded for size."""
        return {
            "index": self.index,
            "prompts": self.points.round(2).tolist(),
            "scores": self.scores.round(4).tolist(),
            "n_outliers": len(self.outliers),
            **self.info,
        }


def symmetric_epipolar_distance(F: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """e_k = sqrt(d(x1, F x0)^2 + d(x0, F^T x1)^2), px; x0, x1: [K x 2]; returns [K]."""
    h0 = np.column_stack([x0, np.ones(len(x0))]).astype(np.float64)
    h1 = np.column_stack([x1, np.ones(len(x1))]).astype(np.float64)
    l1 = h0 @ F.T  # epipolar lines in image 1
    l0 = h1 @ F  # epipolar lines in image 0
    algebraic = np.abs((h1 * l1).sum(1))
    d1 = algebraic / np.maximum(np.hypot(l1[:, 0], l1[:, 1]), 1e-12)
    d0 = algebraic / np.maximum(np.hypot(l0[:, 0], l0[:, 1]), 1e-12)
    return np.sqrt(d0**2 + d1**2)


def temporal_pairs(n: int, options: PromptOptions) -> list[tuple[int, int]]:
    """(i, j) pairs, i < j: anchors every ``stride`` frames, partners within ``window``."""
    return [
        (i, i + d)
        for i in range(0, n, max(options.stride, 1))
        for d in range(1, max(options.window, 2))
        if i + d < n
    ]


@dataclass
class PairAnalysis:
    """The anomaly analysis of one pair (i, j); arrays over accepted matches [M]."""

    pair: tuple[int, int]
    points0: np.ndarray
    points1: np.ndarray
    inlier: np.ndarray
    outlier_weight: np.ndarray  # 0 for matches that are not anomalies
    F: np.ndarray | None
    H: np.ndarray | None
    stats: dict[str, Any]

    def view(self, this: int) -> PairGeometry:
        first = this == self.pair[0]
        other = self.pair[1] if first else self.pair[0]
        F = self.F if first or self.F is None else self.F.T
        H = self.H if first or self.H is None else _safe_inverse(self.H)
        p_this, p_other = (self.points0, self.points1) if first else (self.points1, self.points0)
        ok = self.stats["status"] == "ok"
        return PairGeometry(other, F, H, p_this, p_other, self.inlier, ok)

    def anomalies(self, this: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Outlier locations [K x 2] and weights [K] in image ``this``; all points [M x 2]."""
        pts = self.points0 if this == self.pair[0] else self.points1
        if self.stats["status"] != "ok":
            return np.zeros((0, 2), np.float32), np.zeros(0, np.float32), pts
        keep = self.outlier_weight > 0
        return pts[keep], self.outlier_weight[keep], pts


def _safe_inverse(H: np.ndarray) -> np.ndarray | None:
    try:
        return np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return None


def seed_pair(pair: tuple[int, int]) -> None:
    """Seed OpenCV's global random generator from ``pair`` (MAGSAC and FLANN draw from it)."""
    cv2.setRNGSeed(int(pair[0]) * 1_000_003 + int(pair[1]))


def analyse_pair(
    pair: tuple[int, int], result: MatchResult, options: PromptOptions
) -> PairAnalysis:
    """Confidence filtering, MAGSAC fundamental matrix, e_k and the outlier weights.

    OpenCV's MAGSAC draws from its global random generator: seeded here from the pair
    (:func:`seed_pair`), so that a pair's fit does not depend on what ran before it in the
    process (a second sequence, another pair order, a Dask worker's earlier task).
    """
    seed_pair(pair)
    alpha = np.clip(result.confidence, 0.0, 1.0)  # clipped before weighting (Table A1)
    keep = alpha >= options.min_score
    p0 = result.points0[keep].astype(np.float32)
    p1 = result.points1[keep].astype(np.float32)
    alpha = alpha[keep]
    m = len(p0)
    stats: dict[str, Any] = {"pair": list(pair), "matches": len(result.matches), "accepted": m}
    empty = np.zeros(m, bool), np.zeros(m, np.float32)

    def failed(status: str) -> PairAnalysis:
        stats.update(status=status, inliers=0, inlier_ratio=0.0, outliers=0, stationary=0)
        return PairAnalysis(pair, p0, p1, *empty, None, None, stats)

    if m < options.min_matches:
        return failed("few_matches")
    confident = alpha >= options.confidence_threshold
    fit = confident if confident.sum() >= options.min_confident else np.ones(m, bool)
    F = _fundamental(p0[fit], p1[fit], options)
    if F is None:
        return failed("geometry_failed")
    e = symmetric_epipolar_distance(F, p0, p1)
    inlier = e <= options.ransac_threshold
    ratio = float(inlier.mean())
    motion = np.linalg.norm(p1 - p0, axis=1)
    swapped = False
    if options.prefer_moving_scene and np.median(motion[inlier]) < options.min_dominant_motion:
        # the best-supported motion is no motion: a large, well-textured occluder riding
        # with the camera can outvote a low-contrast scene. If the rest moves coherently,
        # that is the scene (a camera for SfM moves), and the still set is the anomaly.
        rest = ~inlier
        if rest.sum() >= options.min_matches:
            F2 = _fundamental(p0[rest], p1[rest], options)
            if F2 is not None:
                e2 = symmetric_epipolar_distance(F2, p0, p1)
                inlier2 = (e2 <= options.ransac_threshold) & rest
                if (inlier2.sum() >= options.min_matches
                        and np.median(motion[inlier2]) >= options.min_dominant_motion):
                    swapped = True
                    # the pair is explained by the scene motion plus the still occluder
                    ratio = float((inlier2 | inlier).mean())
                    F, e, inlier = F2, np.where(inlier2, e2, np.maximum(e2, e)), inlier2
    weight = np.where(inlier, 0.0, (1.0 - alpha) + np.minimum(e / options.eta, 1.0))
    H = None
    stationary = np.zeros(m, bool)
    # the scene's homography comes from the inliers that move: a still occluder is
    # epipolar-consistent under pure translation and would otherwise win the fit (H = I)
    moving = inlier & (motion >= options.min_dominant_motion)
    fit_h = moving if moving.sum() >= max(8, 0.2 * inlier.sum()) else inlier
    if fit_h.sum() >= 8:
        try:
            H, _ = cv2.findHomography(
                p0[fit_h], p1[fit_h], cv2.USAC_MAGSAC, options.ransac_threshold
            )
        except cv2.error:  # degenerate (collinear) matches: no homography, as for F
            H = None
    if options.stationary_cue and H is not None:
        predicted = cv2.perspectiveTransform(p0[None].astype(np.float64), H)[0]
        predicted_motion = np.linalg.norm(predicted - p0, axis=1)
        stationary = (predicted_motion >= options.min_dominant_motion) & (
            motion < options.stationary_fraction * predicted_motion
        )
        # a stationary match deviates maximally from the scene's motion: deviation term 1
        weight = np.where(stationary, np.maximum(weight, (1.0 - alpha) + 1.0), weight)
    stats.update(
        status="ok" if ratio >= options.min_inlier_ratio else "low_inlier_ratio",
        inliers=int(inlier.sum()), inlier_ratio=round(ratio, 4),
        outliers=int((weight > 0).sum()), stationary=int((stationary & inlier).sum()),
        median_motion_px=round(float(np.median(motion)), 2), scene_swapped=swapped,
    )
    return PairAnalysis(pair, p0, p1, inlier, weight.astype(np.float32), F, H, stats)


def _fundamental(p0: np.ndarray, p1: np.ndarray, options: PromptOptions) -> np.ndarray | None:
    """MAGSAC's fundamental matrix [3 x 3] of matches [M x 2] px, or None where it fails.

    OpenCV 5 raises instead of returning None on degenerate input (all matches on a
    line or a point, as on a parked camera's repeated frame): that is a failed fit too.
    """
    try:
        F, _ = cv2.findFundamentalMat(
            p0, p1, cv2.USAC_MAGSAC, options.ransac_threshold,
            options.ransac_confidence, options.ransac_iterations,
        )
    except cv2.error:
        return None
    return F if F is not None and F.shape == (3, 3) else None


def candidate_cells(
    outliers: np.ndarray, weights: np.ndarray, matched: np.ndarray, options: PromptOptions
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Every grid cell that passes the vote tests: centroids [C x 2], scores [C], statistics.

    outliers: [K x 2] px; weights: [K]; matched: [M x 2] every accepted match in
    the image (the denominator of the vote ratio). Sorted by score, highest first.
    """
    if len(outliers) == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.float32), {"candidate_cells": 0}
    s = options.cell_size
    cells = np.floor(outliers / s).astype(np.int64)
    keys, inverse, votes = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    score = np.bincount(inverse, weights=weights, minlength=len(keys))
    all_cells = np.floor(matched / s).astype(np.int64)
    matched_keys, matched_counts = np.unique(all_cells, axis=0, return_counts=True)
    lookup = {tuple(k): c for k, c in zip(matched_keys.tolist(), matched_counts, strict=True)}
    in_cell = np.array([lookup.get(tuple(k), 0) for k in keys.tolist()], np.float64)
    vote_ratio = votes / np.maximum(in_cell, votes)
    candidate = (votes >= options.min_votes) & (vote_ratio >= options.min_vote_ratio)
    ranked = [g for g in np.argsort(-score, kind="stable") if candidate[g]]
    wsum = np.bincount(inverse, weights=weights, minlength=len(keys))
    cx = np.bincount(inverse, weights=weights * outliers[:, 0], minlength=len(keys))
    cy = np.bincount(inverse, weights=weights * outliers[:, 1], minlength=len(keys))
    centroids = np.column_stack([cx, cy]) / np.maximum(wsum, 1e-12)[:, None]
    stats = {"candidate_cells": len(ranked), "nonempty_cells": len(keys)}
    return (
        centroids[ranked].astype(np.float32).reshape(-1, 2),
        score[ranked].astype(np.float32), stats,
    )


def aggregate(
    outliers: np.ndarray, weights: np.ndarray, matched: np.ndarray, options: PromptOptions
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Prompt points [P x 2] px, scores [P] and cell statistics of one image.

    With ``grid``: the weighted centroids of the ``max_cells`` best candidate
    cells, at most ``max_prompts``. Without: every outlier (scores = weights).
    """
    if not options.grid:
        order = np.argsort(-weights, kind="stable")
        return outliers[order].astype(np.float32), weights[order].astype(np.float32), {}
    points, scores, stats = candidate_cells(outliers, weights, matched, options)
    keep = min(options.max_cells, options.max_prompts)
    return points[:keep], scores[:keep], stats


def sequence_prompts(
    sequence: ImageSequence, matcher: Matcher, options: PromptOptions
) -> Iterator[ImagePrompts]:
    """Prompts of every image of ``sequence``, yielded in sequence order, indexed in the
    whole sequence when ``sequence`` is a window of it (``start``, ``total``).

    Each pair is matched once and serves both its images; images are read once
    and kept only while a pending pair needs them.
    """
    # a window of a longer sequence (colmask.masks.windows) is indexed as the whole one: the
    # pairs, their random seeds and prompts.json's indices are the sequence's, not the window's
    start = getattr(sequence, "start", 0)
    end = start + len(sequence)
    options = scaled(options, sequence.sizes[0][0])
    pairs = [p for p in temporal_pairs(getattr(sequence, "total", end), options)
             if start <= p[0] and p[1] < end]
    images: dict[int, np.ndarray] = {}
    done: dict[tuple[int, int], PairAnalysis] = {}
    for i in range(start, end):
        for pair in pairs:
            if i in pair and pair not in done:
                for k in pair:
                    if k not in images:
                        images[k] = sequence.read(k - start)
                seed_pair(pair)  # FLANN's randomised trees: the matches, too, per pair
                done[pair] = analyse_pair(pair, matcher.match(images[pair[0]], images[pair[1]]),
                                          options)
        mine = [done[p] for p in pairs if i in p]
        yield _image_prompts(i, mine, options)
        for p in [p for p in done if max(p) <= i]:
            del done[p]
        for k in [k for k in images if k <= i]:
            del images[k]


def _image_prompts(i: int, analyses: list[PairAnalysis], options: PromptOptions) -> ImagePrompts:
    warnings: list[str] = []
    locs, weights, matched = [], [], []
    for a in analyses:
        pts, w, all_pts = a.anomalies(i)
        locs.append(pts)
        weights.append(w)
        matched.append(all_pts)
        if a.stats["status"] != "ok":
            warnings.append(f"pair {a.pair[0]}-{a.pair[1]}: {a.stats['status']}")
    if not analyses:
        warnings.append("no_pairs")  # a 1-image sequence
    elif all(a.stats["status"] != "ok" for a in analyses):
        warnings.append("no_valid_pair")
    outliers = np.concatenate(locs) if locs else np.zeros((0, 2), np.float32)
    outlier_weights = np.concatenate(weights) if weights else np.zeros(0, np.float32)
    all_matched = np.concatenate(matched) if matched else np.zeros((0, 2), np.float32)
    points, scores, cell_stats = aggregate(outliers, outlier_weights, all_matched, options)
    if options.grid:
        candidates = candidate_cells(outliers, outlier_weights, all_matched, options)[0]
    else:
        candidates = points
    info = {"pairs": [a.stats for a in analyses], **cell_stats, "warnings": warnings}
    return ImagePrompts(
        i, points, scores, outliers.astype(np.float32), outlier_weights.astype(np.float32),
        info, [a.view(i) for a in analyses], candidates,
    )


def options_dict(options: PromptOptions) -> dict[str, Any]:
    """The options as a JSON-ready dict (for reports)."""
    return asdict(options)


def pair_status(prompts: ImagePrompts, other: int) -> str:
    """The status recorded for ``prompts``' pair with image ``other`` ("unknown": none)."""
    for stats in prompts.info.get("pairs", []):
        if other in stats["pair"]:
            return stats["status"]
    return "unknown"
