"""Image sequences: a folder of images in natural name order, which is temporal order.

Names are COLMAP-relative (``sub/a.jpg``, forward slashes), so they index
masks, databases and models alike. Images are normalised to RGB uint8 on
read: grayscale is replicated, alpha dropped, 16-bit scaled down.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

from colmask.errors import ColmaskError

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp", ".pgm", ".ppm"}


class SkippedFileWarning(UserWarning):
    """A file in an image folder that is not an image."""


def natural_key(name: str) -> list:
    """Sort key that orders ``frame2`` before ``frame10``, folder by folder."""
    return [
        [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", component)]
        for component in name.split("/")
    ]


@dataclass(frozen=True)
class ImageSequence:
    """An ordered image folder.

    root: the folder; names: COLMAP-relative names in temporal order;
    sizes: (width, height) px per image, in the same order.
    """

    root: Path
    names: tuple[str, ...]
    sizes: tuple[tuple[int, int], ...]

    def __len__(self) -> int:
        return len(self.names)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) px shared by every image; raises for a mixed-size sequence."""
        if len(set(self.sizes)) != 1:
            raise ColmaskError(f"images in {self.root} have mixed sizes: {sorted(set(self.sizes))}")
        return self.sizes[0]

    def path(self, index: int) -> Path:
        return self.root / self.names[index]

    def read(self, index: int) -> np.ndarray:
        """Image ``index`` as [H x W x 3] uint8 RGB."""
        return read_image(self.path(index))

    def __iter__(self) -> Iterator[np.ndarray]:
        for index in range(len(self)):
            yield self.read(index)


def read_image(path: str | Path) -> np.ndarray:
    """Read any supported image as [H x W x 3] uint8 RGB; a corrupt file names itself."""
    path = Path(path)
    data = np.fromfile(path, np.uint8) if path.is_file() else None
    if data is None:
        raise ColmaskError(f"image not found: {path}")
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise ColmaskError(f"cannot decode image {path} (corrupt or unsupported)")
    return to_rgb8(image, source=path)


def to_rgb8(image: np.ndarray, source: str | Path = "image") -> np.ndarray:
    """Normalise an OpenCV-decoded array (BGR/BGRA/gray, 8 or 16 bit) to RGB uint8."""
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype in (np.float32, np.float64):
        image = np.clip(image * 255.0, 0, 255).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise ColmaskError(f"{source}: unsupported pixel type {image.dtype}")
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    if image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    raise ColmaskError(f"{source}: unsupported channel count {image.shape[2]}")


def _image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from the header, None for a file that is not an image at all."""
    try:
        with Image.open(path) as im:
            return im.size
    except UnidentifiedImageError:
        return None
    except OSError as exc:
        raise ColmaskError(f"cannot read image {path}: {exc}") from exc


def list_images(root: str | Path, *, allow_mixed_sizes: bool = False) -> ImageSequence:
    """Scan ``root`` recursively for images, in natural name order.

    Non-image files are skipped with a :class:`SkippedFileWarning`; an image
    file whose header cannot be read is an error naming it, as is an empty
    folder or, unless ``allow_mixed_sizes`` (for readers that take each image on its own,
    such as ``export-yolo``), images of different sizes.
    """
    root = Path(root)
    if not root.is_dir():
        raise ColmaskError(f"image folder not found: {root}")
    names: list[str] = []
    sizes: list[tuple[int, int]] = []
    files = sorted(
        (p for p in root.rglob("*") if p.is_file() and not p.name.startswith(".")),
        key=lambda p: natural_key(p.relative_to(root).as_posix()),
    )
    for path in files:
        name = path.relative_to(root).as_posix()
        size = _image_size(path) if path.suffix.lower() in IMAGE_SUFFIXES else None
        if size is None:
            if path.suffix.lower() in IMAGE_SUFFIXES:
                raise ColmaskError(f"cannot read image {path} (corrupt or not an image)")
            warnings.warn(f"skipping non-image file {path}", SkippedFileWarning, stacklevel=2)
            continue
        names.append(name)
        sizes.append(size)
    if not names:
        raise ColmaskError(f"no images found in {root}")
    if not allow_mixed_sizes and len(set(sizes)) > 1:
        first = sizes[0]
        odd = next(n for n, s in zip(names, sizes, strict=True) if s != first)
        raise ColmaskError(
            f"images in {root} have mixed sizes: {names[0]} is {first[0]}x{first[1]}, "
            f"{odd} is {sizes[names.index(odd)][0]}x{sizes[names.index(odd)][1]} "
            "(one sequence, one camera size: resize the images or split the folder)"
        )
    return ImageSequence(root, tuple(names), tuple(sizes))
