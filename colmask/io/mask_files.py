"""Mask files exactly as COLMAP and OpenMVS read them.

On disk: single-channel 8-bit PNG, the image's size, 0 = invalid, 255 = valid.
COLMAP naming mirrors subfolders and appends ``.png`` to the full image name
(``sub/a.jpg`` -> ``sub/a.jpg.png``); OpenMVS wants ``<basename>.mask.png``
in one flat folder, read with ``--ignore-mask-label 0``.
"""

from __future__ import annotations

import io
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path, PurePosixPath

import cv2
import numpy as np

from colmask.errors import ColmaskError
from colmask.files import write_image
from colmask.io.binary import read_file

CAMERA_MASK = "camera_mask.png"
#: OpenMVS ``DensifyPointCloud --ignore-mask-label``: our invalid pixels are 0
OPENMVS_IGNORE_LABEL = 0
FORMATS = ("colmap", "openmvs")


def colmap_mask_name(image_name: str) -> str:
    """``sub/a.jpg`` -> ``sub/a.jpg.png`` (the only form COLMAP 3.8-3.11 accept)."""
    return f"{image_name}.png"


def openmvs_mask_name(image_name: str) -> str:
    """``sub/a.jpg`` -> ``a.mask.png`` (OpenMVS looks up the basename without extension)."""
    return f"{PurePosixPath(image_name).stem}.mask.png"


def mask_name(image_name: str, fmt: str = "colmap") -> str:
    if fmt == "colmap":
        return colmap_mask_name(image_name)
    if fmt == "openmvs":
        return openmvs_mask_name(image_name)
    raise ColmaskError(f"unknown mask format {fmt!r}; valid: {', '.join(FORMATS)}")


def check_openmvs_names(image_names: Iterable[str]) -> None:
    """OpenMVS masks live in one flat folder: two images with one basename would collide."""
    check_unique_names(image_names, openmvs_mask_name, "OpenMVS mask")


def check_unique_names(
    image_names: Iterable[str], rule: Callable[[str], str], what: str
) -> None:
    """Refuse two images that ``rule`` maps to one output name (a flat folder's basenames)."""
    seen: dict[str, str] = {}
    for name in image_names:
        key = rule(name)
        if key in seen:
            raise ColmaskError(
                f"images {seen[key]} and {name} both map to {what} {key}; rename one"
            )
        seen[key] = name


def write_mask(path: str | Path, valid: np.ndarray) -> Path:
    """Write a validity map, [H x W] bool (True = valid), as a 0/255 PNG, atomically."""
    valid = np.asarray(valid)
    if valid.ndim != 2:
        raise ValueError(f"a validity map is [H x W], got shape {valid.shape}")
    return write_image(path, np.where(valid, 255, 0).astype(np.uint8))


#: deflate's best ratio is 1032:1, and PNG adds a filter byte per row: a mask file cannot hold
#: more pixels than this per byte, so a header claiming more is corrupt (no decoding attempted)
_MAX_PIXELS_PER_BYTE = 1100


def _image_size(path: Path, data: bytes) -> tuple[int, int]:
    """(width, height) px from the image header alone; nothing is decoded."""
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data)) as im:
                return im.size
    except Image.DecompressionBombError as exc:
        raise ColmaskError(f"corrupt mask {path}: {exc}") from exc
    except Exception as exc:  # Pillow's header parsers raise many types on garbage
        raise ColmaskError(f"cannot decode mask {path} (corrupt or not an image)") from exc


def read_mask(path: str | Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """Read a mask file as [H x W] bool, True = valid (any non-zero value, as COLMAP reads it).

    ``size`` = expected (width, height) px; a mismatch names the file and both sizes.
    """
    path = Path(path)
    if not path.is_file():
        raise ColmaskError(f"mask not found: {path}")
    data = read_file(path, "mask")
    width, height = _image_size(path, data)
    if size is not None and (width, height) != tuple(size):
        raise ColmaskError(
            f"mask {path} is {width}x{height} but its image is {size[0]}x{size[1]}"
        )
    if width * height > _MAX_PIXELS_PER_BYTE * len(data):
        raise ColmaskError(
            f"corrupt mask {path}: header says {width}x{height} px, more than "
            f"{len(data)} bytes can hold"
        )
    try:
        mask = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    except cv2.error:
        mask = None
    if mask is None or mask.shape != (height, width):
        raise ColmaskError(f"cannot decode mask {path} (corrupt or not an image)")
    if size is not None and (mask.shape[1], mask.shape[0]) != tuple(size):
        raise ColmaskError(
            f"mask {path} is {mask.shape[1]}x{mask.shape[0]} but its image is {size[0]}x{size[1]}"
        )
    return mask > 0


def find_masks(
    masks_dir: str | Path, image_names: Iterable[str], fmt: str = "colmap"
) -> list[Path]:
    """The mask path of every image; raises listing every image whose mask is missing.

    COLMAP 3.8 would silently process such images unmasked.
    """
    masks_dir = Path(masks_dir)
    if not masks_dir.is_dir():
        raise ColmaskError(f"mask folder not found: {masks_dir}")
    paths, missing = [], []
    for name in image_names:
        path = masks_dir / mask_name(name, fmt)
        paths.append(path)
        if not path.is_file():
            missing.append(name)
    if missing:
        shown = ", ".join(missing[:5]) + (
            f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        )
        raise ColmaskError(
            f"{len(missing)} image(s) have no mask in {masks_dir} "
            f"(expected e.g. {mask_name(missing[0], fmt)}): {shown}"
        )
    return paths


def read_masks(
    masks_dir: str | Path,
    image_names: Iterable[str],
    sizes: Iterable[tuple[int, int]] | None = None,
) -> list[np.ndarray]:
    """Validity maps of every image (COLMAP naming), checked for presence and size."""
    image_names = list(image_names)
    paths = find_masks(masks_dir, image_names)
    sizes = list(sizes) if sizes is not None else [None] * len(paths)
    return [read_mask(p, s) for p, s in zip(paths, sizes, strict=True)]
