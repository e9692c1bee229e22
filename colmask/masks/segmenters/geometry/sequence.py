"""What the ``geometry`` segmenter says about a whole sequence, and how a windowed run's
parts add up to it.

A sequence's warnings (most pairs failed, frames out of order, a camera that barely
moves, many abstentions) come from counters over all its frames. Run in windows
(``colmask masks --scheduler``, colmask.masks.windows) each window counts its core frames
only and the caller merges the windows' reports (:meth:`SequenceReport.merge_reports`):
the counters, the camera drift and so the warnings are those of one run over the whole
sequence.
"""

from __future__ import annotations

import warnings
from collections import Counter
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from colmask.masks.segmenters.geometry import parallax

if TYPE_CHECKING:
    from colmask.images import ImageSequence


#: the order test's thumbnails (w, h px) and how many frames back each frame is compared
THUMBNAIL = (64, 36)
LIKENESS_LAGS = 4
#: adjacent frames' mean grey difference over that of frames 2-4 apart, above which a
#: sequence whose motion reverses looks shuffled (benchmarks/bench_order.py): on the tuning
#: split 0.43-0.70 in temporal order (12-frame windows up to 0.745; goat's frames 24-35,
#: which jitter, 0.57), 0.90 and more shuffled; held out, libby's fast pan is 0.77
UNORDERED_LIKENESS = 0.75


class GeometryWarning(UserWarning):
    """The sequence defeated the segmenter in a way the user should hear about."""


class SequenceReport:
    """The sequence-level part of :class:`~.segmenter.GeometrySegmenter` (a mixin: it reads
    the segmenter's counters ``pairs``, ``warnings``, ``comparisons``, ``_drift``,
    ``_likeness`` and its ``config``)."""

    def _note_likeness(self, index: int, image: np.ndarray, counted: bool) -> None:
        """Frame ``index`` (working-size RGB ``image``, in sequence order) against the
        :data:`LIKENESS_LAGS` before it: the sums of the mean grey differences of their
        thumbnails, adjacent and further apart, in ``_likeness`` (a window counts its core
        frames only; ``_thumbs`` holds the frames before)."""
        thumb = cv2.resize(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), THUMBNAIL,
                           interpolation=cv2.INTER_AREA).astype(np.float32)
        self._thumbs[index] = thumb
        for lag in range(1, LIKENESS_LAGS + 1) if counted else ():
            other = self._thumbs.get(index - lag)
            if other is not None:
                key = "adjacent" if lag == 1 else "further"
                self._likeness[key] += float(np.abs(thumb - other).mean())
                self._likeness[f"{key}_pairs"] += 1
        self._thumbs.pop(index - LIKENESS_LAGS, None)

    def _likeness_ratio(self) -> float | None:
        """Adjacent frames' mean thumbnail difference over that of frames 2 to
        :data:`LIKENESS_LAGS` apart (about 0.5 for video, 1 for shuffled frames); None
        without both."""
        like = self._likeness
        if not like.get("adjacent_pairs") or not like.get("further_pairs"):
            return None
        further = like["further"] / like["further_pairs"]
        return like["adjacent"] / like["adjacent_pairs"] / max(further, 1e-6)

    def _warn_sequence(self, n: int) -> None:
        for message in self._sequence_warnings(n):
            warnings.warn(f"geometry segmenter: {message}", GeometryWarning, stacklevel=3)

    def _sequence_warnings(self, n: int) -> list[str]:
        """One line for each way the whole sequence defeated the segmenter (bad input)."""
        said = []
        total = sum(self.pairs.values())
        failed = total - self.pairs.get("ok", 0)
        if n < 2:
            said.append("one image: no neighbour to compare, the mask is border-only")
        elif total and failed > total / 2:
            said.append(
                f"{failed} of {total} neighbouring frame pairs do not match (featureless, "
                "no overlap, or frames out of temporal order): masks there are propagated "
                "or border-only"
            )
        if 2 <= n <= self.config.still_offsets:
            said.append(
                f"only {n} images: the stillness test wants {self.config.still_offsets} "
                "neighbours on each side of a frame, and its masks are weaker with fewer"
            )
        floor = self._prompt_options.min_dominant_motion * self._scale
        reversals = parallax.reversals(self._drift, floor)
        likeness = self._likeness_ratio()
        # a hand-held camera that jitters reverses too, but its adjacent frames look alike
        if reversals is not None and reversals > 1 / 3 and (
                likeness is None or likeness > UNORDERED_LIKENESS):
            said.append(
                f"the camera's motion reverses at {reversals:.0%} of the frames and "
                "adjacent frames look no more alike than frames further apart: are the "
                "images in temporal order? (names are sorted; a shuffled sequence defeats "
                "the temporal tests)"
            )
        if self.comparisons.get("static") and not self.comparisons.get("used"):
            said.append(
                "the camera barely moves between frames: an occluder that rides with it "
                "cannot be told from the scene, and none was masked for stillness"
            )
        if self.warnings.get("abstained"):
            said.append(
                f"{self.warnings['abstained']} of {n} images abstained (border-only masks): "
                f"the scene's motion explains under {self.config.min_scene_explained:.0%} "
                "of their textured pixels (strong parallax, a moving or non-rigid scene, a "
                "wide baseline); per-image reasons in prompts.json"
            )
        return said

    def merge_reports(self, reports: list[dict[str, Any]],
                      sequence: ImageSequence) -> dict[str, Any]:
        """The report of the whole ``sequence`` from its windows' reports (in sequence
        order), as one run over it gives; the sequence's warnings are said here."""
        self._sizes(sequence)
        self.warnings, self.pairs, self.comparisons = Counter(), Counter(), Counter()
        self._drift, self._likeness = [], Counter()
        for part in reports:
            self.warnings.update(part["warnings"])
            self.pairs.update(part["pairs"])
            self.comparisons.update(part["still_comparisons"])
            self._drift += [np.asarray(d) for d in part["_window"]["drift"]]
            self._likeness.update(part["_window"]["likeness"])
        self._windowed = False
        self._warn_sequence(len(sequence))
        return self.report()
