"""The default ``geometry`` segmenter: geometric anomalies -> occluder masks, no learned weights.

Per image (sequence order, as a stream with a lag of ``still_offsets`` frames):

1. sparse prompts (``prompts``): matches of both temporal pairs, the
   dominant epipolar geometry F and homography H, weighted outliers, grid
   cells and prompt points (recorded in ``prompts.json``);
2. flow cue (``cues.epipolar_term``, ``cues.scene_motion_term``): DIS optical
   flow to each neighbour, tested against that pair's F and against the scene's
   motion (an object moving along its epipolar lines, a camera that only turns);
   the minimum over the two pairs, since an occluder violates both and flow
   failures at the frame edge hit one;
3. stillness cue, the second cue (``cues.stillness_map``): for frames up
   to ``still_offsets`` away, does "this pixel did not move" explain the
   colours better than the scene's motion H (or, ``still_sway``, the rig's own
   motion: ``sway.rig_motion``)? Robustly combined over the
   comparisons, after a first pass has removed the pixels whose scene point
   is hidden behind the occluder in the other frame; with it the converse,
   tight (1 px) scene score: pixels that demonstrably moved with the scene are
   vetoed from every later step;
4. regions (``regions``): hysteresis on max(flow, stillness), a small closing,
   the frame border removed, and only regions that hold at least
   ``min_votes`` sparse outliers kept (the grid's vote test on whole regions;
   no-grid: one outlier is enough; matches that leave the scene's motion vote
   too); enclosed flat holes are filled; the boundary band is re-decided by
   local colour, twice; large compact regions are completed by GrabCut in a band
   (``regions.complete_objects``: a moving object's flat parts);
5. frames whose pairs all failed take the nearest earlier (else later) mask:
   occluders that hang from the camera rig stay put in the image.

Output is the raw occluder mask at full resolution; border, clean-up and
screening are the caller's (``colmask.masks.generate``). Every fallback is counted in
``info["warnings"]`` and in :meth:`GeometrySegmenter.report`.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from itertools import chain
from typing import Any

import cv2
import numpy as np

from colmask import plugins
from colmask.errors import ColmaskError
from colmask.images import ImageSequence
from colmask.interfaces import Segmentation, Segmenter, option
from colmask.masks.segmenters.geometry import cues, parallax, regions, soft, sway
from colmask.masks.segmenters.geometry.prompts import PRESETS as PROMPT_PRESETS
from colmask.masks.segmenters.geometry.prompts import (
    ImagePrompts,
    PairGeometry,
    PromptOptions,
    pair_status,
    scaled,
    sequence_prompts,
)
from colmask.masks.segmenters.geometry.sequence import GeometryWarning, SequenceReport  # noqa: F401


@dataclass(frozen=True, kw_only=True)
class GeometryOptions:
    """The dense stage. Lengths in working-resolution px unless said otherwise."""

    prompts: PromptOptions = field(default_factory=PromptOptions)  # sparse stage (Table A1)
    work_size: int = 640  # px, longest side at which flow and segmentation run
    #: per matcher, the options this preset gives it (the user's ``matcher_options`` go on
    #: top): sift detects at 800 px and keeps 2048 keypoints, for speed (SIFT dominates)
    matchers: dict[str, dict[str, Any]] = field(
        default_factory=lambda: {"sift": {"max_size": 800, "max_features": 2048}})
    flow_preset: str = "medium"  # DIS preset: ultrafast, fast or medium
    flow_cue: bool = True  # dense epipolar test of the optical flow (moving occluders)
    epipolar_low: float = 1.0  # x RANSAC threshold: epipolar term starts rising here ...
    epipolar_high: float = 3.0  # ... and saturates here
    flow_contrast: float = 45.0  # RGB-sum residual above which a pixel's flow is not trusted
    flow_scene_test: bool = True  # ... nor where the scene's motion fits the colours as well
    flow_scene_px: float = 2.0  # flow this far from the scene's motion starts to count (0: off)
    stationary_cue: bool = True  # second cue: photometric stillness test (docs/masks.md)
    still_offsets: int = 4  # frames either side compared with the zero-motion hypothesis
    still_box: int = 3  # px, residual window of the stillness test
    still_slack: int = 3  # px, occluder sway between compared frames that still counts as still
    still_contrast: float = 25.0  # RGB-sum residual gap that makes a pixel fully "still"
    still_top: float = 0.5  # share of the comparisons (after the largest) a still score averages
    still_sway: int = 0  # px, reach of the rig's own motion between compared frames (0: off)
    scene_fit: float = 10.0  # RGB-sum residual under which the scene's motion fits a pixel
    scene_slack: int = 1  # px, tolerance of that scene test (tight: a pixel beside a cable)
    scene_veto: float = 0.1  # scene score above which a pixel is never occluder (1 = off)
    parallax_sigma: float = 16.0  # px, plane + parallax: scene matches' reach (0 = H alone)
    parallax_min_motion: float = 0.75  # share of H's motion a match must move to shape the field
    #: the field is fitted only where H explains fewer of the epipolar inliers than this: a
    #: near-planar scene (a crane camera over the ground) keeps H alone
    parallax_planar: float = 0.6
    still_self_test: bool = False  # no stillness where the patch looks alike moved (not taken)
    flow_inside: bool = True  # no flow evidence where the scene's motion leaves the other frame
    flow_texture: float = 1.0  # grey levels / px, 9 px mean gradient under which flow is blind
    #: an image abstains (border-only mask) when the scene's motion explains less than this
    #: share of its textured pixels in a neighbour (do no harm: docs/masks.md, "Abstention")
    min_scene_explained: float = 0.65
    anomaly_threshold: float = 0.35  # combined anomaly above which a pixel seeds a region ...
    grow_threshold: float = 0.12  # ... which grows over connected pixels above this
    blur_sigma: float = 1.0  # px, smoothing of the anomaly map before thresholding
    closing: int = 5  # px, closing diameter that bridges small gaps
    max_hole: float = 0.01  # fraction of the image: enclosed holes up to this are filled
    snap_band: int = 2  # px, the boundary band re-decided by local colour (0 = off)
    snap_window: int = 61  # px, window of the local class colours
    snap_passes: int = 2  # the second pass follows the boundary the first one moved
    complete_area: float = 0.005  # image share of a region completed by GrabCut (0: off) ...
    complete_fill: float = 0.2  # ... that fills this much of its box (not a cable) ...
    complete_band: int = 12  # px, ... within this band
    edge_margin: float = 0.02  # fraction of the width: no flow evidence this close to the edge
    support: bool = True  # keep only regions holding enough sparse outliers (the grid's test)
    support_radius: float = 1.0  # x grid cell: an outlier this close counts for a region
    propagate: bool = True  # frames without geometry take the nearest mask
    #: --soft: the anomaly score mapped to the chance of an occluder (soft.SOFT_TABLE); False =
    #: the raw score, which benchmarks/bench_soft.py --fit calibrates
    soft_calibrated: bool = True


_FLOW_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}

PRESETS: dict[str, GeometryOptions] = {
    "paper": GeometryOptions(prompts=replace(PROMPT_PRESETS["paper"], stationary_cue=True)),
    "fast": GeometryOptions(
        prompts=PROMPT_PRESETS["fast"], work_size=480, flow_preset="fast", still_offsets=3,
        matchers={"sift": {"max_size": 640, "max_features": 1024}}, snap_window=45),
}
#: a camera on a rig with hanging cables (a crane's trolley): the stillness test also
#: searches the hook's own swing (docs/masks.md, step 3b)
PRESETS["rig"] = replace(PRESETS["paper"], still_sway=10)


class GeometrySegmenter(SequenceReport, Segmenter):
    """Weight-free occluder masks from multi-view geometric anomalies (the default)."""

    name = "geometry"
    description = "geometric anomaly prompts, dense flow and stillness tests (no weights)"

    @dataclass(frozen=True, kw_only=True)
    class Options:
        preset: str = option("paper", "GeometryOptions preset: paper (Table A1), fast, or rig "
                             "(paper with still_sway 10: a crane hook's swinging cables)")
        matcher: str = option("sift", "the prompts' matcher (colmask plugins: sift, ...)")
        matcher_options: dict = option(
            default_factory=dict, help="the matcher's options, a JSON object, on top of the "
            "preset's for that matcher (sift: max_size 800, max_features 2048)")
        grid: bool | None = option(None, "grid-cell vote test of the prompts (None: preset's)")
        stationary_cue: bool | None = option(
            None, "the photometric stillness cue (None: the preset's, on)")
        work_size: int | None = option(
            None, "longest side at which flow and segmentation run (None: the preset's, 640)",
            unit="px")
        soft_calibrated: bool | None = option(
            None, "--soft: the calibrated probability, not the raw anomaly score (None: on)")
        still_sway: int | None = option(None, "how far the stillness test looks for a swinging "
                                        "hook's own motion (None: preset's, 0: off)", unit="px")

    def __init__(self, options: Options | None = None, /, **overrides: Any) -> None:
        super().__init__(options, **overrides)
        given = self.options
        if given.preset not in PRESETS:
            raise ColmaskError(
                f"unknown geometry preset {given.preset!r}; valid: {', '.join(PRESETS)}")
        config = PRESETS[given.preset]
        if given.grid is not None:
            config = replace(config, prompts=replace(config.prompts, grid=given.grid))
        if given.stationary_cue is not None:
            cue = given.stationary_cue
            config = replace(
                config, stationary_cue=cue, prompts=replace(config.prompts, stationary_cue=cue),
            )
        for name in ("work_size", "soft_calibrated", "still_sway"):
            if getattr(given, name) is not None:
                config = replace(config, **{name: getattr(given, name)})
        if config.still_sway < 0:
            raise ColmaskError(f"still_sway must be 0 (off) or more px, not {config.still_sway}")
        if config.flow_preset not in _FLOW_PRESETS:
            raise ColmaskError(f"unknown flow preset {config.flow_preset!r}")
        #: the resolved algorithm settings (``options`` are what the user gave)
        self.config = config
        matcher_options = {**config.matchers.get(given.matcher, {}), **given.matcher_options}
        self.matcher = plugins.create("matcher", given.matcher, **matcher_options)
        self.warnings: Counter[str] = Counter()
        self.pairs: Counter[str] = Counter()
        self.comparisons: Counter[str] = Counter()  # stillness comparisons used / rejected
        self._drift: list[np.ndarray] = []  # the scene's motion at the centre, step by step
        self._likeness, self._thumbs = Counter(), {}  # how alike frames look (order test)
        self._windowed = False

    # --- the stream ------------------------------------------------------------------------

    def segment(self, sequence: ImageSequence) -> Iterator[Segmentation]:
        o = self.config
        self._sizes(sequence)
        self._flow = cues.FlowField(_FLOW_PRESETS[o.flow_preset])
        self._sequence = sequence
        # a window of a longer sequence (colmask.masks.windows): frames are indexed in the
        # whole sequence; only the core's are segmented and counted, the halo is read only
        self._start = getattr(sequence, "start", 0)
        self._core = getattr(sequence, "core", range(self._start, self._start + len(sequence)))
        self._windowed = hasattr(sequence, "core")
        self._images: dict[int, np.ndarray] = {}  # working-size RGB frames
        self._borders: dict[int, np.ndarray] = {}
        self._steps: dict[tuple[int, int], parallax.Step] = {}  # scene motion a -> b = a +- 1
        self._identity = parallax.identity(self._work)
        self._drift, self._likeness, self._thumbs = [], Counter(), {}
        lag = max(o.still_offsets, 1) if o.stationary_cue else 1
        pending: list[ImagePrompts] = []
        waiting: list[Segmentation] = []  # frames before the first usable mask
        last: np.ndarray | None = None
        self._leading = None  # in a window: did its first core frame lack geometry?
        stream = sequence_prompts(sequence, self.matcher, o.prompts)
        for prompts in chain(stream, [None]):  # None marks the stream's end
            if prompts is not None:
                self._record(prompts)
                pending.append(prompts)
            # frame c is ready once every step H up to c + lag is known (or the stream ended)
            while pending and (prompts is None or prompts.index >= pending[0].index + lag - 1):
                current = pending.pop(0)
                if current.index not in self._core:
                    self._forget(current.index - lag)
                    continue  # a halo frame: its geometry serves the core's, no mask
                result = self._segment_one(current)
                if self._leading is None:
                    self._leading = result.info.get("geometry") is False and o.propagate
                if result.info.get("geometry") is False and o.propagate:
                    if last is None:
                        waiting.append(result)
                        continue
                    result.occluder = last.copy()
                    self._warn(result, "mask_propagated")
                else:
                    last = result.occluder
                for early in waiting:  # the first usable mask, given to the frames before it
                    early.occluder = last.copy()
                    self._warn(early, "mask_propagated")
                    yield early
                waiting = []
                yield result
                self._forget(current.index - lag)
        for early in waiting:  # no frame had geometry: empty occluders (border-only)
            self._warn(early, "no_mask_found")
            yield early
        self._anchored = last is not None
        if not self._windowed:  # a window's caller warns from the merged reports
            self._warn_sequence(len(sequence))

    def _sizes(self, sequence: ImageSequence) -> None:
        width, height = sequence.size
        self._full = (height, width)
        self._scale = min(1.0, self.config.work_size / max(width, height))
        self._work = (max(1, round(width * self._scale)), max(1, round(height * self._scale)))
        self._prompt_options = scaled(self.config.prompts, width)

    def _forget(self, before: int) -> None:
        """Drop the cached frames and steps that no frame from ``before + lag`` on needs."""
        for k in [k for k in self._images if k < before]:
            del self._images[k]
            self._borders.pop(k, None)
        for key in [key for key in self._steps if max(key) < before]:
            del self._steps[key]

    def _record(self, prompts: ImagePrompts) -> None:
        # a window counts its core frames only: each pair and frame once over the windows
        counted = prompts.index in self._core
        self._note_likeness(prompts.index, self._image(prompts.index), counted)
        for pair in prompts.pairs:
            if counted:
                self.pairs[pair_status(prompts, pair.other)] += pair.other > prompts.index
            if pair.ok and pair.H_this_to_other is not None:
                step = self._scene_step(pair)
                self._steps[(prompts.index, pair.other)] = step
                if counted and pair.other == prompts.index + 1:
                    self._drift.append(parallax.centre_motion(step.H, self._work))
        for key in prompts.info.get("warnings", []) if counted else []:
            self.warnings[key.split(": ")[-1]] += 1

    def _scene_step(self, pair: PairGeometry) -> parallax.Step:
        """The scene's motion to ``pair.other`` in work px (``parallax.scene_step``)."""
        o, s = self.config, self._scale
        return parallax.scene_step(
            cues.to_work(pair.H_this_to_other, s, "H"), *self._work_points(pair), pair.inlier,
            self._work, self._prompt_options.ransac_threshold * s, o.parallax_planar,
            o.parallax_min_motion, o.parallax_sigma)

    def _work_points(self, pair: PairGeometry) -> tuple[np.ndarray, np.ndarray]:
        s = self._scale
        return (pair.points_this + 0.5) * s - 0.5, (pair.points_other + 0.5) * s - 0.5

    def _image(self, k: int) -> np.ndarray:
        if k not in self._images:
            image = self._sequence.read(k - self._start)
            if (image.shape[1], image.shape[0]) != self._work:
                image = cv2.resize(image, self._work, interpolation=cv2.INTER_AREA)
            self._images[k] = image
        return self._images[k]

    def _border(self, k: int) -> np.ndarray:
        """Frame k's black frame border at working size, grown a little (cached)."""
        if k not in self._borders:
            self._borders[k] = regions.dark_border(self._image(k))
        return self._borders[k]

    def _scene(self, c: int, k: int) -> np.ndarray | None:
        """Where frame c's pixels go in frame k under the scene's motion, composed from the
        adjacent steps (work px): H [3 x 3] while every step is a homography, else a
        positions map [h x w x 2] float32; None where a step failed."""
        step = 1 if k > c else -1
        motions = [self._steps.get((j, j + step)) for j in range(c, k, step)]
        if any(m is None for m in motions):
            return None
        if all(m.field is None for m in motions):  # a chain of homographies is one
            H = np.eye(3)
            for m in motions:
                H = m.H @ H
            return H
        positions = self._identity
        for m in motions:
            positions = m.apply(positions)
        return positions

    def _stillness(self, c: int, image: np.ndarray) -> list[np.ndarray]:
        """Frame c's combined stillness and scene scores ([h x w] float32 each), or [] without
        motion.

        A comparison whose composed H explains the colours worse than no motion
        at all (summed scene scores below summed stillness scores) is dropped: H
        is wrong there, across a cut or a fast slew, and would mark the whole
        scene still. Two passes: a first estimate of the still region, then every
        comparison again with the pixels whose scene point is hidden behind that
        region in the other frame left out: they mismatch under the dominant
        motion because of the occlusion, and would draw a ghost of the occluder
        beside it. With ``still_sway``, "it moved with the rig" (sway.py) counts as still.
        """
        o, po = self.config, self._prompt_options
        first, end = self._start, self._start + len(self._sequence)
        scores, scenes, defined, motions, tests = [], [], [], [], []
        for k in range(max(first, c - o.still_offsets), min(end, c + o.still_offsets + 1)):
            where = None if k == c else self._scene(c, k)
            if where is None:
                continue
            if parallax.median_motion(where, self._work) < po.min_dominant_motion * self._scale:
                self.comparisons["static"] += 1
                continue  # a camera that did not move cannot tell still from scene
            test = cues.still_test(image, self._image(k), where, o.still_box, o.still_slack,
                                   ~self._border(k), o.scene_slack, o.still_self_test)
            score, scene = cues.still_scores(test, o.still_contrast, o.scene_fit)
            if float(scene.sum()) < float(score.sum()):
                self.comparisons["rejected"] += 1
                continue
            self.comparisons["used"] += 1
            scores.append(score)
            scenes.append(scene)
            defined.append(test.inside)
            motions.append(where)
            tests.append(test)
        if not scores:
            return []
        # the first pass only marks the still region: a plain mean over defined maps will do
        count = np.maximum(np.sum(defined, axis=0), 1)
        first = np.sum([np.where(d, m, 0) for m, d in zip(scores, defined, strict=True)], 0) / count
        hidden = (first > o.anomaly_threshold).astype(np.uint8)
        for j, test in enumerate(tests if o.still_sway > 0 and hidden.any() else []):
            # the still region may have swung with the rig between the frames (sway.py)
            rig = sway.rig_motion(image, test.other, hidden > 0, o.still_sway, o.still_slack,
                                  motions[j])
            if rig is not None:
                self.comparisons["swung"] += 1
                cues.swing(image, test, rig, o.still_box, o.still_slack, o.scene_slack)
                scores[j], scenes[j] = cues.still_scores(test, o.still_contrast, o.scene_fit)
        if hidden.any():
            for j, where in enumerate(motions):
                behind = cues.warp_to(hidden, where, self._work, nearest=True) > 0
                defined[j] = defined[j] & ~behind
        return [cues.robust_top(scores, defined, o.still_top), cues.robust_top(scenes, defined)]

    def _warn(self, result: Segmentation, key: str) -> None:
        result.info.setdefault("warnings", []).append(key)
        self.warnings[key] += 1

    def _segment_one(self, prompts: ImagePrompts) -> Segmentation:
        o, po, c = self.config, self._prompt_options, prompts.index
        image = self._image(c)
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        epi, explained = [], []
        votes = [prompts.outliers * self._scale]  # sparse evidence for the region test
        blind = cues.texture(gray) < o.flow_texture if o.flow_texture > 0 else None
        for pair in prompts.pairs if o.flow_cue else []:
            if not pair.ok or pair.F_this_to_other is None:
                continue
            other = self._image(pair.other)
            flow = self._flow(gray, cv2.cvtColor(other, cv2.COLOR_RGB2GRAY))
            F = cues.to_work(pair.F_this_to_other, self._scale, "F")
            trusted = cues.flow_trusted(image, other, flow, o.flow_contrast)
            term = cues.epipolar_term(flow, F, po.ransac_threshold * self._scale,
                                      o.epipolar_low, o.epipolar_high, trusted)
            where, share, off = self._scene(c, pair.other), None, None
            if where is not None and where.shape == (3, 3) and o.flow_scene_px > 0:
                moved, off = cues.off_scene_motion(flow, where, self._work_points(pair),
                                                   pair.inlier, o.flow_scene_px, trusted)
                term = np.maximum(term, moved)
            if where is not None:
                fits = cues.scene_fit_map(
                    image, other, where, o.still_box, o.scene_slack, o.scene_fit
                )
                valid = (~self._border(pair.other)).astype(np.uint8)
                inside = cues.warp_to(valid, where, self._work, nearest=True) > 0
                judged = inside & (~blind if blind is not None else True)
                share = float(fits[judged].mean()) if judged.any() else 0.0
                explained.append(share)
                if o.flow_scene_test:  # both fit: the flow proves nothing
                    term[fits] = 0.0
                if o.flow_inside:  # no counterpart: DIS extrapolates
                    term[~inside] = 0.0
            if blind is not None:  # flat (sky, a white wall): the flow is interpolated there
                term[blind] = 0.0
            if share is not None and share < o.min_scene_explained:
                continue  # this pair's motion model does not fit: its flow proves nothing
            epi.append(term)
            if off is not None:  # ... nor its matches off the scene's motion
                votes.append(off)
        # abstain where no neighbour's motion model fits (one may fail across a fast slew)
        unfit = bool(explained) and max(explained) < o.min_scene_explained
        still = self._stillness(c, image) if o.stationary_cue and not unfit else []
        geometry = any(p.ok for p in prompts.pairs)
        info: dict[str, Any] = {"geometry": geometry, "maps": len(epi) + len(still)}
        if explained:
            info["scene_explained"] = round(max(explained), 4)
        info["warnings"] = list(prompts.info.get("warnings", []))
        result = Segmentation(c - self._start, np.zeros(self._full, bool), prompts.points,
                              {**prompts.to_json(), **info})
        if unfit:
            # the motion model does not describe this image: no evidence it gives is sound
            result.info["abstained"] = (
                f"motion_model_unfit: scene explains {max(explained):.2f} of textured pixels"
            )
            self._warn(result, "abstained")
            return result
        if not geometry or (not epi and not still):
            return result
        # an occluder violates both pairs; flow failures (pixels leaving the view,
        # occlusions) mostly hit one: the minimum keeps the first and drops the second
        anomaly = np.min(epi, axis=0) if epi else np.zeros(gray.shape, np.float32)
        if epi and o.edge_margin > 0:  # flow at the frame edge has no support on one side
            anomaly[regions.near_edge(self._border(c), o.edge_margin * self._work[0])] = 0.0
        # pixels that demonstrably moved with the scene never join an occluder: flow errors
        # beside a still occluder, the ground between cable falls, closing and hole filling
        scene = np.zeros(gray.shape, bool)
        if still:
            if o.scene_veto < 1:
                scene = still[1] > o.scene_veto
                anomaly = np.where(scene, 0.0, anomaly)
            anomaly = np.maximum(anomaly, still[0])
        self._last_maps = (epi, still)  # for inspection (benchmarks, figures)
        self._last_outliers = prompts.outliers
        if o.blur_sigma > 0:
            anomaly = cv2.GaussianBlur(anomaly, (0, 0), o.blur_sigma)
        candidate = regions.hysteresis(anomaly, o.anomaly_threshold, o.grow_threshold)
        candidate = regions.close(candidate, o.closing)
        candidate &= ~self._border(c) & ~scene
        min_votes = po.min_votes if po.grid else 1
        radius = max(2.0, o.support_radius * po.cell_size * self._scale)
        if o.support:
            candidate = regions.supported_regions(
                candidate, np.concatenate(votes), radius, min_votes
            )
        mask = regions.fill_holes(candidate, o.max_hole * candidate.size) & ~scene
        free = ~self._border(c) & ~scene
        for _ in range(o.snap_passes):
            mask = regions.snap_to_colour(mask, image, free, o.snap_band, o.snap_window)
        mask = regions.complete_objects(mask, image, free, o.complete_area, o.complete_fill,
                                        o.complete_band, blind)
        result.occluder = cv2.resize(
            mask.astype(np.uint8), self._full[::-1], interpolation=cv2.INTER_NEAREST
        ).astype(bool)
        score = np.clip(anomaly, 0.0, 1.0)
        score[self._border(c) | scene] = 0.0
        if o.soft_calibrated:
            score = soft.soft_probability(score, mask)
        result.probability = cv2.resize(score.astype(np.float32), self._full[::-1],
                                        interpolation=cv2.INTER_LINEAR)
        result.info["raw_candidate_ratio"] = round(float(candidate.mean()), 5)
        return result

    @property
    def halo(self) -> int:
        """Frames either side whose images and pairs a frame's mask depends on: the flow
        cue's pairs (``prompts.window``) and, with the stillness cue, ``still_offsets``
        (the scene's motion is composed from the adjacent pairs in between)."""
        o = self.config
        return max(o.prompts.window - 1, o.still_offsets if o.stationary_cue else 0, 1)

    def report(self) -> dict[str, Any]:
        report = {"warnings": dict(self.warnings), "pairs": dict(self.pairs),
                  "still_comparisons": dict(self.comparisons)}
        if self._windowed:  # what the caller merges windows with (colmask.masks.windows)
            report["_window"] = {
                "drift": [d.tolist() for d in self._drift],  # for the reversal test
                "likeness": dict(self._likeness),  # and the order test
                # the core's first masks are propagated from before it / it has a mask that
                # its frames without geometry may take: mask propagation's reach
                "leading": bool(self._leading), "anchored": self._anchored,
            }
        return report
