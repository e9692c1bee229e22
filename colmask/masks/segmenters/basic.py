"""The two segmenters that need no analysis: ``none`` and ``folder``."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colmask.errors import ColmaskError
from colmask.images import ImageSequence
from colmask.interfaces import Segmentation, Segmenter, option
from colmask.io.mask_files import find_masks, read_mask


class NoneSegmenter(Segmenter):
    """No occluders: the final masks hold only the common border."""

    name = "none"
    halo = 0  # each image on its own
    description = "no occluder masks; border-only validity maps"

    def segment(self, sequence: ImageSequence) -> Iterator[Segmentation]:
        for index, (width, height) in enumerate(sequence.sizes):
            yield Segmentation(index, np.zeros((height, width), bool))


class FolderSegmenter(Segmenter):
    """Masks from an existing folder in COLMAP naming and polarity (0 = occluder/invalid).

    For users who already have masks, and for benchmarks with ground truth;
    they pass through the same post-processing as any segmenter's output.
    """

    name = "folder"
    halo = 0  # each image on its own
    description = "masks from an existing folder (--masks-from DIR, COLMAP naming, 0 = invalid)"

    @dataclass(frozen=True, kw_only=True)
    class Options:
        masks_from: Path | None = option(None, "the mask folder (--masks-from DIR; required)")

    def __init__(self, options: Options | None = None, /, **overrides) -> None:
        super().__init__(options, **overrides)
        if self.options.masks_from is None:
            raise ColmaskError("the folder segmenter needs --masks-from DIR")
        self.masks_from = Path(self.options.masks_from)

    def segment(self, sequence: ImageSequence) -> Iterator[Segmentation]:
        paths = find_masks(self.masks_from, sequence.names)  # all missing ones named up front
        for index, (path, size) in enumerate(zip(paths, sequence.sizes, strict=True)):
            yield Segmentation(index, ~read_mask(path, size), info={"source": str(path)})
