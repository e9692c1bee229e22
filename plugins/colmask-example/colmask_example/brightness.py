"""``example-brightness``: saturated pixels are occluders (a lamp, the sun on a cable)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from colmask.errors import ColmaskError
from colmask.images import ImageSequence
from colmask.interfaces import Segmentation, Segmenter, option


class BrightnessSegmenter(Segmenter):
    """Occluder = every pixel whose brightest channel reaches ``threshold``."""

    name = "example-brightness"
    halo = 0  # each image on its own: --scheduler may cut the sequence anywhere
    description = "saturated pixels as occluders (the plugin tutorial's segmenter)"

    @dataclass(frozen=True, kw_only=True)
    class Options:
        threshold: int = option(250, "max(R, G, B) at or above which a pixel is an occluder",
                                unit="grey level, 0-255")

    def __init__(self, options: Options | None = None, /, **overrides: Any) -> None:
        super().__init__(options, **overrides)
        if not 0 <= self.options.threshold <= 255:
            raise ColmaskError(f"threshold must be in 0-255, got {self.options.threshold}")
        self._pixels = 0

    def segment(self, sequence: ImageSequence) -> Iterator[Segmentation]:
        for index, image in enumerate(sequence):  # [H x W x 3] uint8 RGB, in sequence order
            occluder = image.max(axis=2) >= self.options.threshold
            self._pixels += int(occluder.sum())
            yield Segmentation(index, occluder, info={"saturated": int(occluder.sum())})

    def report(self) -> dict[str, Any]:
        return {"saturated_pixels": self._pixels}
