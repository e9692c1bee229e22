"""Dense geometric anomaly maps for the ``geometry`` segmenter.

The sparse prompts say *where* the dominant geometry is violated; this module
says *which pixels* violate it. Dense optical flow (OpenCV DIS) from an image
to each neighbour is tested against the pair's dominant geometry:

- epipolar term: the symmetric epipolar distance of (x, x + flow(x)) under F,
  ramped from ``epipolar_low`` to ``epipolar_high`` times the RANSAC threshold;
- the flow counts only where the dominant motion does not explain the colours
  (``scene_fit_map``): on flat ground both fit, and a thin occluder's flow
  smeared over it would violate F;
- stationary term (the second cue): the pixel moves less than
  ``stationary_fraction`` of the motion the dominant homography predicts
  there, where that prediction is at least ``min_dominant_motion`` px.

All maps are [h x w] float32 in [0, 1] at the working resolution.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


def to_work(matrix: np.ndarray, scale: float, kind: str) -> np.ndarray:
    """A full-resolution F or H as the same map between working-resolution pixels.

    Pixel centres sit at integers, so full px x_f and work px x_w relate by
    x_w + 0.5 = scale * (x_f + 0.5).
    """
    s = np.array([[scale, 0, 0.5 * scale - 0.5], [0, scale, 0.5 * scale - 0.5], [0, 0, 1]])
    s_inv = np.linalg.inv(s)
    if kind == "F":  # x_f'^T F x_f = x_w'^T (S^-T F S^-1) x_w
        return s_inv.T @ matrix @ s_inv
    return s @ matrix @ s_inv


class FlowField:
    """DIS optical flow between working-resolution grayscale frames, [h x w x 2] float32 px."""

    def __init__(self, preset: int = cv2.DISOPTICAL_FLOW_PRESET_MEDIUM) -> None:
        self._dis = cv2.DISOpticalFlow_create(preset)

    def __call__(self, gray0: np.ndarray, gray1: np.ndarray) -> np.ndarray:
        return self._dis.calc(gray0, gray1, None)


def _grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    return xs, ys


def epipolar_map(flow: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Symmetric epipolar distance of every pixel's flow under F (work px): [h x w] float32."""
    h, w = flow.shape[:2]
    xs, ys = _grid(h, w)
    x1, y1 = xs + flow[..., 0], ys + flow[..., 1]
    # lines in image 1: F x0; lines in image 0: F^T x1
    a1 = F[0, 0] * xs + F[0, 1] * ys + F[0, 2]
    b1 = F[1, 0] * xs + F[1, 1] * ys + F[1, 2]
    c1 = F[2, 0] * xs + F[2, 1] * ys + F[2, 2]
    algebraic = np.abs(a1 * x1 + b1 * y1 + c1)
    a0 = F[0, 0] * x1 + F[1, 0] * y1 + F[2, 0]
    b0 = F[0, 1] * x1 + F[1, 1] * y1 + F[2, 1]
    d1 = algebraic / np.maximum(np.hypot(a1, b1), 1e-12)
    d0 = algebraic / np.maximum(np.hypot(a0, b0), 1e-12)
    return np.sqrt(d0 * d0 + d1 * d1).astype(np.float32)


def stationary_map(
    flow: np.ndarray, H: np.ndarray, fraction: float, min_motion: float
) -> np.ndarray:
    """Soft "stays still while the scene moves" score, [h x w] float32 in [0, 1]."""
    h, w = flow.shape[:2]
    xs, ys = _grid(h, w)
    den = H[2, 0] * xs + H[2, 1] * ys + H[2, 2]
    den = np.where(np.abs(den) < 1e-9, 1e-9, den)
    px = (H[0, 0] * xs + H[0, 1] * ys + H[0, 2]) / den - xs
    py = (H[1, 0] * xs + H[1, 1] * ys + H[1, 2]) / den - ys
    predicted = np.hypot(px, py)
    moved = np.hypot(flow[..., 0], flow[..., 1])
    score = 1.0 - moved / np.maximum(fraction * predicted, 1e-6)
    return np.where(predicted >= min_motion, np.clip(score, 0.0, 1.0), 0.0).astype(np.float32)


def texture(gray: np.ndarray, box: int = 9) -> np.ndarray:
    """Mean gradient magnitude, grey levels / px, over ``box`` px: [h x w] float32.

    DIS flow is measured where the image has structure and interpolated elsewhere;
    in a flat sky or on a white wall its epipolar error is an artefact of that.
    """
    g = gray.astype(np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    return cv2.blur(cv2.magnitude(gx, gy), (box, box)) * (1.0 / 8.0)  # Sobel's 3x3 gain: 8


def epipolar_term(flow: np.ndarray, F: np.ndarray, threshold: float, low: float, high: float,
                  trusted: np.ndarray) -> np.ndarray:
    """Epipolar violation of the dense flow, [h x w] float32 in [0, 1] (work px).

    Ramped from ``low`` to ``high`` x ``threshold``, and counted only where the flow
    is ``trusted`` (:func:`flow_trusted`): flow that does not match, at occlusions or
    outside the other frame, proves nothing.
    """
    e = epipolar_map(flow, F)
    score = np.clip((e - low * threshold) / max((high - low) * threshold, 1e-6), 0.0, 1.0)
    return np.where(trusted, score, 0.0).astype(np.float32)


def flow_trusted(image: np.ndarray, other: np.ndarray, flow: np.ndarray,
                 contrast: float) -> np.ndarray:
    """[h x w] bool: the flow stays inside ``other`` and is photometrically right there
    (its 5 px colour residual is under ``contrast``)."""
    h, w = flow.shape[:2]
    xs, ys = _grid(h, w)
    mx, my = xs + flow[..., 0], ys + flow[..., 1]
    warped = cv2.remap(other, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    residual = cv2.blur(
        np.abs(image.astype(np.float32) - warped.astype(np.float32)).sum(2), (5, 5)
    )
    inside = (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
    return inside & (residual < contrast)


def scene_motion_term(flow: np.ndarray, H: np.ndarray, low: float, high: float,
                      trusted: np.ndarray) -> np.ndarray:
    """How far the flow leaves the scene's motion H (this -> other), [h x w] float32 in
    [0, 1] (work px): the distance between the flow's end and H's prediction, ramped from
    ``low`` to ``high`` px, where the flow is ``trusted``. Unlike the epipolar distance
    it sees motion along the epipolar lines, and under a camera that only turns (no
    baseline: F is undefined) it is the whole test.
    """
    h, w = flow.shape[:2]
    xs, ys = _grid(h, w)
    H = H.astype(np.float32)
    den = H[2, 0] * xs + H[2, 1] * ys + H[2, 2]
    den = np.where(np.abs(den) < 1e-9, 1e-9, den)
    px = (H[0, 0] * xs + H[0, 1] * ys + H[0, 2]) / den
    py = (H[1, 0] * xs + H[1, 1] * ys + H[1, 2]) / den
    dev = np.hypot(xs + flow[..., 0] - px, ys + flow[..., 1] - py)
    score = np.clip((dev - low) / max(high - low, 1e-6), 0.0, 1.0)
    return np.where(trusted, score, 0.0).astype(np.float32)


_SUM = np.ones((1, 3), np.float32)  # cv2.transform kernel: sum of the three channels


def _residual(a: np.ndarray, b: np.ndarray, box: int) -> np.ndarray:
    """Box-filtered RGB-sum absolute difference, [h x w] float32 (OpenCV: multi-threaded)."""
    blurred = cv2.blur(cv2.absdiff(a, b), (box, box))
    return cv2.transform(blurred.astype(np.float32), _SUM)


def _envelope_residual(a: np.ndarray, b: np.ndarray, box: int, slack: int) -> np.ndarray:
    """Box-filtered RGB-sum distance of ``a`` to the local range of ``b`` (``slack`` px).

    Per channel, a value inside [min, max] of b over the (2 slack + 1)^2
    neighbourhood costs nothing, and outside it the distance to that range: the
    residual of "a is b, give or take a ``slack`` px shift", at the cost of two
    morphology passes instead of one residual per shift.
    """
    if slack <= 0:
        return _residual(a, b, box)
    kernel = np.ones((2 * slack + 1, 2 * slack + 1), np.uint8)
    high = cv2.dilate(b, kernel)
    low = cv2.erode(b, kernel)
    over = cv2.subtract(a, high)  # saturating: 0 where a <= high
    under = cv2.subtract(low, a)
    blurred = cv2.blur(cv2.add(over, under), (box, box))
    return cv2.transform(blurred.astype(np.float32), _SUM)


def warp_to(
    other: np.ndarray, where: np.ndarray, size: tuple[int, int], *, nearest: bool = False,
) -> np.ndarray:
    """``other`` sampled where this frame's pixels go: ``where`` is H (this -> other,
    [3 x 3]) or a positions map ([h x w x 2] float32 px, ``_parallax``); size = (w, h)."""
    interpolation = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    if where.shape == (3, 3):
        return cv2.warpPerspective(
            other, where, size, flags=interpolation | cv2.WARP_INVERSE_MAP, borderValue=0
        )
    return cv2.remap(other, where[..., 0], where[..., 1], interpolation,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _exposed_and_warped(
    image: np.ndarray, other: np.ndarray, where: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``other`` at ``image``'s exposure, as it is and sampled at the scene's motion."""
    h, w = image.shape[:2]
    gain = float(image.mean()) / max(float(other.mean()), 1e-3)  # exposure drift
    b = cv2.convertScaleAbs(other, alpha=gain) if abs(gain - 1.0) > 0.01 else other
    return b, warp_to(b, where, (w, h))


def scene_fit_map(
    image: np.ndarray, other: np.ndarray, where: np.ndarray, box: int, slack: int, fit: float
) -> np.ndarray:
    """[h x w] bool: the scene's motion (``where``: H or a positions map, this -> other,
    work px) explains the colours, their ``box`` px residual, ``slack`` px tolerant, is
    under ``fit``."""
    _, warped = _exposed_and_warped(image, other, where)
    return _envelope_residual(image, warped, box, slack) < fit


@dataclass
class StillTest:
    """One stillness comparison's residuals ([h x w] float32 each; ``still_test``)."""

    other: np.ndarray  # the other frame at this one's exposure, as it is
    inside: np.ndarray  # bool: the scene's motion lands inside the other frame's valid pixels
    r0: np.ndarray  # zero motion, ``slack`` px tolerant
    rh: np.ndarray  # the scene's motion, ``slack`` px tolerant
    r0_tight: np.ndarray  # the same two, ``scene_slack`` px tolerant
    rh_tight: np.ndarray


def stillness_map(
    image: np.ndarray, other: np.ndarray, where: np.ndarray, box: int, contrast: float, slack: int,
    other_valid: np.ndarray | None = None, scene_fit: float = 10.0, scene_slack: int = 1,
    self_test: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Photometric two-hypothesis test of "this pixel did not move", and where it is defined.

    image, other: [h x w x 3] uint8 working-size frames; where: the scene's motion this ->
    other, H [3 x 3] or a positions map [h x w x 2] (plane + parallax, ``_parallax``), work
    px. Compares the local (``box`` px) colour residual of the zero-motion hypothesis,
    r0 = |I(x) - I'(x)|, with that of the scene's motion, rH = |I(x) - I'(H x)|,
    both with a tolerance of ``slack`` px (a swaying hook; parallax, periodic texture).
    A pixel that rides with the camera fits the first far better; flat areas fit
    both and score 0, so texture-free ground never looks still. Returns the score
    clip((rH - r0) / contrast, 0, 1), 0 where H x falls outside ``other`` or its
    invalid pixels (``other_valid`` False: its black frame border), the [h x w] bool
    map where it falls inside, and the converse scene score clip((r0 - rH) / contrast,
    0, 1) with ``scene_slack`` px tolerance, where the dominant motion fits (rH <
    ``scene_fit``), else 0: the pixel demonstrably moved with the scene.

    ``self_test``: rH is capped by the residual of the patch against *itself* moved by
    the scene's motion, |I(x) - I(x + m(x))|. Where that is small (sky, a smooth
    gradient, a wall of one colour, a stripe along the motion) the patch would look
    the same whether it moved or not, and a small r0 is no evidence of stillness.
    """
    test = still_test(image, other, where, box, slack, other_valid, scene_slack, self_test)
    score, scene = still_scores(test, contrast, scene_fit)
    return score, test.inside, scene


def still_test(
    image: np.ndarray, other: np.ndarray, where: np.ndarray, box: int, slack: int,
    other_valid: np.ndarray | None = None, scene_slack: int = 1, self_test: bool = False,
) -> StillTest:
    """The residuals behind ``stillness_map`` (same arguments), for ``still_scores``."""
    h, w = image.shape[:2]
    b, warped = _exposed_and_warped(image, other, where)
    valid = np.ones((h, w), np.uint8) if other_valid is None else other_valid.astype(np.uint8)
    inside = warp_to(valid, where, (w, h), nearest=True) > 0
    r0 = _envelope_residual(image, b, box, slack)
    rh = _envelope_residual(image, warped, box, slack)
    if self_test:  # a patch that looks the same moved by the scene's motion proves nothing
        moved = warp_to(image, where, (w, h))
        rh = np.minimum(rh, _envelope_residual(image, moved, box, slack))
    # the converse uses a tight tolerance (the ``slack`` envelope would take a ground pixel
    # beside a still cable for still)
    if scene_slack != slack:
        tight = (_envelope_residual(image, b, box, scene_slack),
                 _envelope_residual(image, warped, box, scene_slack))
    else:
        tight = (r0, rh)
    return StillTest(b, inside, r0, rh, *tight)


def still_scores(
    test: StillTest, contrast: float, scene_fit: float = 10.0
) -> tuple[np.ndarray, np.ndarray]:
    """(stillness score, scene score) of ``stillness_map`` from a comparison's residuals."""
    score = np.clip((test.rh - test.r0) * (1.0 / contrast), 0.0, 1.0)
    score[~test.inside] = 0.0
    # the scene's motion explains the colours, stillness not: demonstrably moved with it
    scene = np.where(test.rh_tight < scene_fit,
                     np.clip((test.r0_tight - test.rh_tight) * (1.0 / contrast), 0.0, 1.0), 0.0)
    scene[~test.inside] = 0.0
    return score.astype(np.float32), scene.astype(np.float32)


def swing(
    image: np.ndarray, test: StillTest, rig: tuple[np.ndarray, np.ndarray], box: int,
    slack: int, scene_slack: int,
) -> None:
    """Where the rig moved (``sway.rig_motion``: its shift, where defined), make ``test``'s
    zero-motion residuals the better of "did not move" and "moved with the rig" (in place;
    only the defined pixels' bounding box is computed)."""
    shift, defined = rig
    ys, xs = np.nonzero(defined)
    h, w = defined.shape
    m = slack + box  # the envelope and the box filter reach this far
    y0, y1 = max(ys.min() - m, 0), min(ys.max() + 1 + m, h)
    x0, x1 = max(xs.min() - m, 0), min(xs.max() + 1 + m, w)
    gy, gx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
    swung = cv2.remap(test.other, gx + shift[y0:y1, x0:x1, 0], gy + shift[y0:y1, x0:x1, 1],
                      cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    here = image[y0:y1, x0:x1]
    where = defined[y0:y1, x0:x1]
    for name, tolerance in (("r0", slack), ("r0_tight", scene_slack)):
        residual = getattr(test, name)
        if name == "r0_tight" and test.r0_tight is test.r0:
            continue  # one map for both tolerances
        window = residual[y0:y1, x0:x1]
        rig_r = _envelope_residual(here, swung, box, tolerance)
        window[where] = np.minimum(window[where], rig_r[where])


def robust_top(
    maps: list[np.ndarray], defined: list[np.ndarray], share: float = 0.5
) -> np.ndarray:
    """Per pixel, over the maps defined there: the mean of the upper ``share`` after the largest.

    A still occluder scores in most comparisons, whatever lies behind it; a single
    high score is more often an artefact of one frame (its overlay, its edge).
    Pixels defined in no map score 0.
    """
    stack = np.where(np.stack(defined), np.stack(maps), -1.0)
    stack = -np.sort(-stack, axis=0)  # descending; undefined (-1) last
    count = (stack >= 0).sum(0)
    start = (count >= 3).astype(np.int64)  # drop the largest when there are three or more
    take = np.maximum(1, np.ceil((count - start) * share - 1e-9).astype(np.int64))
    csum = np.concatenate([np.zeros((1, *stack.shape[1:])), np.cumsum(np.maximum(stack, 0), 0)])
    rows = np.indices(count.shape)
    total = csum[start + take, rows[0], rows[1]] - csum[start, rows[0], rows[1]]
    return np.where(count > 0, total / take, 0.0).astype(np.float32)


def scene_deviation(points: tuple[np.ndarray, np.ndarray], H: np.ndarray) -> np.ndarray:
    """[M] px: how far each match (this frame's, the other's positions, [M x 2] each, work
    px) ends from where the scene's motion H takes it."""
    this, other = points
    if len(this) == 0:
        return np.zeros(0, np.float32)
    predicted = cv2.perspectiveTransform(this[None].astype(np.float64), H)[0]
    return np.linalg.norm(other - predicted, axis=1).astype(np.float32)


def off_scene_motion(flow: np.ndarray, H: np.ndarray, points: tuple[np.ndarray, np.ndarray],
                     inlier: np.ndarray, px: float, trusted: np.ndarray):
    """The flow's distance from the scene's motion H as a term (:func:`scene_motion_term`)
    and its sparse evidence: ([h x w] float32, [K x 2] float32 work px of the matches that
    end more than twice the threshold from H).

    Only where one homography is the scene's motion (a parallax field is smooth across
    depth edges, and its errors there would count). The scene's own matches (``inlier``)
    leave H by the parallax it misses, so the term starts at ``px`` or 1.5 x their 90th
    percentile, whichever is larger, and saturates at twice that.
    """
    deviation = scene_deviation(points, H)
    low = px
    if inlier.any():
        low = max(px, 1.5 * float(np.percentile(deviation[inlier], 90)))
    off = points[0][deviation > 2 * low].astype(np.float32)
    return scene_motion_term(flow, H, low, 2 * low, trusted), off
