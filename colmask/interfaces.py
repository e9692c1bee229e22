"""The small interfaces each kind of plugin implements.

Polarity, everywhere in memory: a *validity map* is ``bool [H x W]`` with
True = valid (COLMAP's 255); an *occluder mask* is ``bool [H x W]`` with
True = occluder. Pixel coordinates are ``(x, y)`` = (column, row), in pixels,
with the centre of the top-left pixel at (0, 0) (OpenCV's convention).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import MISSING, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from colmask.masks.postprocess import PostprocessOptions

if TYPE_CHECKING:
    from colmask.images import ImageSequence


def option(default: Any = MISSING, help: str = "", *, unit: str = "",
           default_factory: Any = MISSING) -> Any:
    """A field of a component's ``Options``: its default, a one-line help and its unit
    (``colmask plugins NAME`` prints all three)."""
    return field(default=default, default_factory=default_factory,
                 metadata={"help": help, "unit": unit})


@dataclass(frozen=True, kw_only=True)
class NoOptions:
    """The options of a component that takes none."""


class Component(ABC):
    """Common to every registered component: a name users type, a one-line description,
    the options it takes, and a report of what it did.

    The one constructor rule: ``Options`` is a frozen dataclass whose fields each have a
    default and ``metadata={"help": ..., "unit": ...}`` (:func:`option`).
    ``Component(options=None, /, **overrides)`` stores ``self.options`` (the defaults, or
    ``options``, with ``overrides`` replaced); a subclass that needs to set itself up
    overrides ``__init__`` with the same signature and calls ``super().__init__`` first.
    Build components through :func:`colmask.plugins.create`, which converts the command
    line's ``--option KEY=VALUE`` strings and names the component and any bad option.
    """

    name: ClassVar[str]
    description: ClassVar[str] = ""
    Options: ClassVar[type] = NoOptions

    def __init__(self, options: Any = None, /, **overrides: Any) -> None:
        cls = type(self)
        if options is None:
            options = cls.Options()
        elif not isinstance(options, cls.Options):
            raise TypeError(f"{cls.__name__} takes a {cls.Options.__name__}, got "
                            f"{type(options).__name__}")
        try:
            self.options = replace(options, **overrides) if overrides else options
        except TypeError as exc:  # an undeclared option
            raise TypeError(f"{getattr(cls, 'name', cls.__name__)!r}: {exc}") from exc

    def report(self) -> dict[str, Any]:
        """What the last run did (counts, warnings, ...), a JSON-ready dict the stage copies
        into its report; empty by default."""
        return {}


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
    Its options (``masks_from``, ``device``, ``checkpoint``, ...) are declared in
    ``Options`` (:class:`Component`); :meth:`report` returns sequence-level statistics
    after ``segment`` finished (pairs, warnings, ...).
    """

    #: clean-up applied to this segmenter's raw masks (Table A2 has per-baseline values)
    postprocess: ClassVar[PostprocessOptions] = PostprocessOptions()
    #: frames on each side whose images a frame's mask depends on (0: each image alone);
    #: None = the whole sequence, which ``colmask masks --scheduler`` then runs as one task.
    #: With an int, ``segment`` may get a window of a longer sequence: core frames plus
    #: ``halo`` read-only neighbours each side (colmask.masks.windows; docs/writing-plugins.md)
    halo: int | None = None

    @abstractmethod
    def segment(self, sequence: ImageSequence) -> Iterator[Segmentation]: ...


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

    @abstractmethod
    def match(self, image0: np.ndarray, image1: np.ndarray) -> MatchResult: ...


# --- dense ----------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class MVSOptions:
    """What ``colmask mvs`` gives every MVS backend (``colmask.dense.make_backend``); a
    backend's ``Options`` extends this (changing defaults where its own differ)."""

    preset: str = option("default", "named parameter set ('paper' = Table A1)")
    device: str = option("cpu", "cpu, cuda or cuda:N")
    overwrite: bool = option(False, "recompute the maps of images that are complete")


class MVSBackend(Component):
    """Turns a COLMAP undistorted workspace into depth and normal maps.

    Reads ``workspace/images`` and ``workspace/sparse``; writes
    ``workspace/stereo/depth_maps/<name>.geometric.bin`` (z-depth, m, 0 = invalid)
    and ``normal_maps/<name>.geometric.bin`` (camera frame, unit length) in
    COLMAP's binary format (``colmask.io.depth_maps``). ``masks_dir`` holds
    validity masks in the undistorted frame, COLMAP naming; None = no mask.
    Returns the ``stereo`` folder. Options: ``MVSOptions`` and the backend's own;
    :meth:`report`, when not empty, becomes ``workspace/mvs_report.json`` (a backend
    that writes its own report there returns an empty one).
    """

    Options: ClassVar[type] = MVSOptions

    @abstractmethod
    def run(self, workspace: Path, masks_dir: Path | None = None) -> Path: ...


class DepthFilter(Component):
    """Masks existing depth maps of one on-disk format (``colmap``, ``openmvs``).

    Reads depth (and normal, confidence) maps under ``workspace``, zeroes every
    pixel whose validity mask is 0, and writes copies under ``out`` (the
    originals are untouched unless ``in_place``). Returns ``out``; :meth:`report` then
    gives the counts ``filter_report.json`` records (images, depths zeroed, ...).
    """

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
