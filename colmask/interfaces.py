"""The small interfaces each kind of plugin implements.

Polarity, everywhere in memory: a *validity map* is ``bool [H x W]`` with
True = valid (COLMAP's 255); an *occluder mask* is ``bool [H x W]`` with
True = occluder. Pixel coordinates are ``(x, y)`` = (column, row), in pixels,
with the centre of the top-left pixel at (0, 0) (OpenCV's convention).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from colmask.masks.postprocess import PostprocessOptions

if TYPE_CHECKING:
    from colmask.images import ImageSequence


class Component(ABC):
    """Common to every registered component: a name users type and a one-line description."""

    name: ClassVar[str]
    description: ClassVar[str] = ""


# --- segmenters -----------------------------------------------------------------------------


@dataclass
class Segmentation:
    """One image's segmenter output, before the common post-processing.

    occluder: [H x W] bool, True = occluder pixel.
    prompts: [P x 2] float32 (x, y) px prompt points that produced it (may be empty).
    info: per-image statistics and warnings, copied into ``prompts.json``.
    probability: [H x W] float32 in [0, 1], the chance that each pixel is occluder, for
    ``colmask masks --soft``; None = the segmenter gives none (the binary mask is used).
    """

    index: int
    occluder: np.ndarray
    prompts: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    info: dict[str, Any] = field(default_factory=dict)
    probability: np.ndarray | None = None


class Segmenter(Component):
    """Turns an ordered image sequence into per-image occluder masks.

    ``segment`` yields one :class:`Segmentation` per image, in sequence order,
    so that the caller can write each mask as soon as it exists. The caller
    (``colmask.masks.generate.generate``) then applies :attr:`postprocess`, degenerate
    screening and the common border mask; a segmenter must not do that itself.
    Options arrive as keyword arguments from the CLI or Python
    (``masks_from``, ``device``, ``checkpoint``, ...); unknown ones raise.
    """

    #: clean-up applied to this segmenter's raw masks (Table A2 has per-baseline values)
    postprocess: ClassVar[PostprocessOptions] = PostprocessOptions()

    def __init__(self, **options: Any) -> None:
        if options:
            raise TypeError(f"segmenter {self.name!r} takes no options, got {sorted(options)}")

    @abstractmethod
    def segment(self, sequence: ImageSequence) -> Iterator[Segmentation]: ...

    def report(self) -> dict[str, Any]:
        """Sequence-level statistics after ``segment`` finished (pairs, warnings, ...)."""
        return {}


# --- matchers -------------------------------------------------------------------------------


@dataclass
class MatchResult:
    """Putative correspondences between two images.

    keypoints0: [N0 x 2] float32 (x, y) px in image 0; keypoints1: [N1 x 2] likewise.
    matches: [K x 2] int64 indices into keypoints0 / keypoints1.
    confidence: [K] float32 in [0, 1]; 1 = the matcher is certain.
    """

    keypoints0: np.ndarray
    keypoints1: np.ndarray
    matches: np.ndarray
    confidence: np.ndarray

    def __post_init__(self) -> None:
        k = len(self.matches)
        if self.matches.shape != (k, 2) or self.confidence.shape != (k,):
            raise ValueError(
                f"matches must be [K x 2] and confidence [K], got {self.matches.shape} "
                f"and {self.confidence.shape}"
            )

    @property
    def points0(self) -> np.ndarray:
        """[K x 2] float32 matched locations in image 0."""
        return self.keypoints0[self.matches[:, 0]]

    @property
    def points1(self) -> np.ndarray:
        """[K x 2] float32 matched locations in image 1."""
        return self.keypoints1[self.matches[:, 1]]


class Matcher(Component):
    """Matches two RGB images, [H x W x 3] uint8 each."""

    def __init__(self, **options: Any) -> None:
        if options:
            raise TypeError(f"matcher {self.name!r} takes no options, got {sorted(options)}")

    @abstractmethod
    def match(self, image0: np.ndarray, image1: np.ndarray) -> MatchResult: ...


# --- dense ----------------------------------------------------------------------------------


class MVSBackend(Component):
    """Turns a COLMAP undistorted workspace into depth and normal maps.

    Reads ``workspace/images`` and ``workspace/sparse``; writes
    ``workspace/stereo/depth_maps/<name>.geometric.bin`` (z-depth, m, 0 = invalid)
    and ``normal_maps/<name>.geometric.bin`` (camera frame, unit length) in
    COLMAP's binary format (``colmask.io.depth_maps``). ``masks_dir`` holds
    validity masks in the undistorted frame, COLMAP naming; None = no mask.
    Returns the ``stereo`` folder.
    """

    def __init__(self, **options: Any) -> None:
        if options:
            raise TypeError(f"MVS backend {self.name!r} takes no options, got {sorted(options)}")

    @abstractmethod
    def run(self, workspace: Path, masks_dir: Path | None = None) -> Path: ...


class DepthFilter(Component):
    """Masks existing depth maps of one on-disk format (``colmap``, ``openmvs``).

    Reads depth (and normal, confidence) maps under ``workspace``, zeroes every
    pixel whose validity mask is 0, and writes copies under ``out`` (the
    originals are untouched unless ``in_place``). Returns ``out``.
    """

    def __init__(self, **options: Any) -> None:
        if options:
            raise TypeError(f"depth filter {self.name!r} takes no options, got {sorted(options)}")

    @abstractmethod
    def filter(
        self, workspace: Path, masks_dir: Path, out: Path, *, in_place: bool = False
    ) -> Path: ...


KINDS: dict[str, type[Component]] = {
    "segmenter": Segmenter,
    "matcher": Matcher,
    "mvs_backend": MVSBackend,
    "depth_filter": DepthFilter,
}
