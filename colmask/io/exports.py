"""colmask masks -> the mask files other photogrammetry and radiance-field tools read.

Each tool wants its own file names and polarity; :data:`FORMATS` is the one table
of them (docs/formats.md gives the source of every convention). The input is a
colmask mask folder (0 = invalid, in the naming its ``masks_report.json`` records,
COLMAP's by default); every output file is written atomically, and an existing
output is refused without ``overwrite``.

Polarities, with ``valid`` [H x W] bool (True = keep the pixel):

- ``valid_white``: single-channel PNG, 255 = keep, 0 = masked (COLMAP, OpenMVS, ODM,
  nerfstudio, Metashape, RealityCapture, Meshroom);
- ``masked_white``: single-channel PNG, 255 = masked, 0 = keep (instant-ngp);
- ``alpha``: an RGBA PNG copy of the image, alpha 0 = masked, RGB zeroed there.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import cv2
import numpy as np

from colmask.errors import ColmaskError
from colmask.files import (
    atomic_path,
    finish_output,
    is_incomplete,
    prepare_output,
    write_bytes,
    write_image,
    write_json,
)
from colmask.images import _image_size, list_images, read_image
from colmask.io.mask_files import (
    CAMERA_MASK,
    check_unique_names,
    colmap_mask_name,
    find_masks,
    openmvs_mask_name,
    read_mask,
)
from colmask.progress import progress

REPORT = "export_report.json"
#: nerfstudio's downscaled mask folders (``masks_2`` ...), as its dataparser looks them up
NERFSTUDIO_FACTORS = (2, 4, 8)
NERFSTUDIO_BACKUP = "transforms.json.bak"


def _stem(name: str) -> str:
    return PurePosixPath(name).stem


def _basename(name: str) -> str:
    return PurePosixPath(name).name


def _beside(name: str, file_name: str) -> str:
    """``file_name`` in ``name``'s own subfolder (tools that look beside each image)."""
    parent = PurePosixPath(name).parent
    return (parent / file_name).as_posix()


@dataclass(frozen=True, kw_only=True)
class ExportFormat:
    """One tool's mask convention."""

    name: str
    #: image name (COLMAP-relative) -> the mask's path relative to the output folder
    mask_name: Callable[[str], str]
    polarity: str  # valid_white, masked_white or alpha (module docstring)
    flat: bool  # the tool reads one flat folder: two images with one file name collide
    copy_images: bool = False  # the output holds the images too (ODM's images folder)
    help: str = ""  # one line for --help and docs/formats.md
    source: str = ""  # where the convention is documented


FORMATS: dict[str, ExportFormat] = {
    f.name: f
    for f in (
        ExportFormat(
            name="colmap", mask_name=colmap_mask_name, polarity="valid_white", flat=False,
            help="<image name>.png, subfolders kept; 0 = masked",
            source="https://colmap.github.io/faq.html#mask-image-regions",
        ),
        ExportFormat(
            name="openmvs", mask_name=openmvs_mask_name, polarity="valid_white", flat=True,
            help="<stem>.mask.png, flat; DensifyPointCloud --ignore-mask-label 0",
            source="https://github.com/cdcseacave/openMVS/blob/develop/apps/DensifyPointCloud/"
            "DensifyPointCloud.cpp",
        ),
        ExportFormat(
            name="odm", mask_name=lambda n: f"{_stem(n)}_mask.png", polarity="valid_white",
            flat=True, copy_images=True,
            help="the images and <stem>_mask.png in one folder; black = masked",
            source="https://docs.opendronemap.org/tutorials/#using-image-masks",
        ),
        ExportFormat(
            name="nerfstudio", mask_name=lambda n: f"masks/{_stem(n)}.png",
            polarity="valid_white", flat=True,
            help="masks/<stem>.png and masks_2/4/8 beside transforms.json, mask_path "
            "written into it; 0 = ignore",
            source="https://github.com/nerfstudio-project/nerfstudio/blob/main/nerfstudio/data/"
            "dataparsers/nerfstudio_dataparser.py",
        ),
        ExportFormat(
            name="instant-ngp", mask_name=lambda n: _beside(n, f"dynamic_mask_{_stem(n)}.png"),
            polarity="masked_white", flat=False,
            help="dynamic_mask_<stem>.png beside each image; non-zero = masked",
            source="https://github.com/NVlabs/instant-ngp/blob/master/src/nerf_loader.cu",
        ),
        ExportFormat(
            name="gsplat-alpha", mask_name=_basename, polarity="alpha", flat=True,
            help="RGBA PNG copies of the images under their own names; alpha 0 = masked",
            source="https://github.com/graphdeco-inria/gaussian-splatting/blob/main/scene/"
            "cameras.py",
        ),
        ExportFormat(
            name="metashape", mask_name=lambda n: f"{_stem(n)}_mask.png",
            polarity="valid_white", flat=True,
            help="{filename}_mask.png, flat; black = masked",
            source="https://www.agisoft.com/downloads/user-manuals/ (Import masks, From File)",
        ),
        ExportFormat(
            name="realitycapture", mask_name=lambda n: f"{n}.mask.png",
            polarity="valid_white", flat=False,
            help="<image name>.mask.png beside each image; black = masked",
            source="https://rchelp.capturingreality.com/en-US/tools/imglayers.htm",
        ),
        ExportFormat(
            name="meshroom", mask_name=lambda n: f"{_stem(n)}.png", polarity="valid_white",
            flat=True,
            help="<stem>.png in one masks folder (PrepareDenseScene masksFolders); 0 = masked",
            source="https://github.com/alicevision/AliceVision/blob/develop/src/software/"
            "pipeline/main_prepareDenseScene.cpp",
        ),
    )
}


def get_format(name: str) -> ExportFormat:
    """The format ``name``; an unknown one names the known ones."""
    if name not in FORMATS:
        raise ColmaskError(f"unknown mask format {name!r}; known: {', '.join(FORMATS)}")
    return FORMATS[name]


def encode_mask(valid: np.ndarray, polarity: str) -> np.ndarray:
    """[H x W] bool validity -> [H x W] uint8 in ``polarity`` (not ``alpha``)."""
    if valid.ndim != 2 or valid.dtype != bool:
        raise ValueError(f"valid must be [H x W] bool, got {valid.dtype} {valid.shape}")
    if polarity == "valid_white":
        return np.where(valid, 255, 0).astype(np.uint8)
    if polarity == "masked_white":
        return np.where(valid, 0, 255).astype(np.uint8)
    raise ValueError(f"no single-channel encoding for polarity {polarity!r}")


def rgba_with_mask(rgb: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """[H x W x 4] uint8 BGRA (OpenCV order) with alpha = ``valid`` and RGB zeroed where masked.

    3DGS multiplies only its render by the alpha, never the ground truth
    (``train.py``: ``image *= alpha_mask``): black under alpha 0 makes both agree there.
    """
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    bgr[~valid] = 0
    return np.dstack([bgr, np.where(valid, 255, 0).astype(np.uint8)])


def downscale_valid(valid: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Validity at ``size`` = (width, height) px where a masked source pixel always wins.

    An output pixel is valid only if every source pixel it covers is: area averaging
    of the masked share, then anything above zero is masked, so a thin occluder never
    vanishes at a coarser level (nearest-neighbour sampling could drop it).
    """
    masked = (~valid).astype(np.float32)
    share = cv2.resize(masked, size, interpolation=cv2.INTER_AREA)
    return share <= 1e-6


def _input_format(masks: Path) -> str:
    """The naming of a colmask mask folder: its ``masks_report.json`` says; COLMAP's else."""
    report = masks / "masks_report.json"
    if report.is_file():
        try:
            fmt = json.loads(report.read_text()).get("format", "colmap")
        except (OSError, ValueError, AttributeError):
            fmt = "colmap"
        if fmt in ("colmap", "openmvs"):
            return fmt
    return "colmap"


def _check_no_orphans(masks: Path, expected: set[Path]) -> None:
    """A mask file in ``masks`` whose image is not in the image folder is an error."""
    orphans = sorted(
        p for p in masks.rglob("*.png")
        if p not in expected and p.name != CAMERA_MASK and not p.name.startswith(".")
    )
    if orphans:
        shown = ", ".join(str(p.relative_to(masks)) for p in orphans[:3])
        more = f" and {len(orphans) - 3} more" if len(orphans) > 3 else ""
        raise ColmaskError(
            f"{len(orphans)} mask(s) in {masks} have no image in the image folder: {shown}{more}"
        )


def _link_or_copy(src: Path, dst: Path) -> None:
    """A hard link where the file system allows (no space used), else a copy; atomic."""
    with atomic_path(dst) as tmp:
        tmp.unlink()
        try:
            os.link(src, tmp)
        except OSError:
            shutil.copyfile(src, tmp)


def _check_names(fmt: ExportFormat, names: list[str]) -> None:
    if fmt.flat:
        check_unique_names(names, fmt.mask_name, f"{fmt.name} mask")
    if fmt.copy_images:
        check_unique_names(names, _basename, f"{fmt.name} image")
    if fmt.name == "odm":
        for name in names:
            # ODM's dataset stage reads no mask whose name has a space, and takes any
            # image whose stem ends in _mask for a mask (stages/dataset.py)
            if " " in _basename(name) or _stem(name).endswith("_mask"):
                raise ColmaskError(
                    f"ODM cannot use image {name}: names with spaces or ending in _mask are "
                    "not read as image/mask pairs; rename it"
                )


def preflight(out: str | Path, fmt: str, *, overwrite: bool = False) -> None:
    """Refuse, before any work, an export that :func:`export` would refuse for its output:
    an unknown format, a finished output without ``overwrite``, nerfstudio without
    ``transforms.json``."""
    spec, out = get_format(fmt), Path(out)
    if spec.name == "nerfstudio":
        if not (out / "transforms.json").is_file():
            raise ColmaskError(
                f"nerfstudio export needs {out / 'transforms.json'} (written by "
                "ns-process-data); give the nerfstudio data folder as output"
            )
        targets = [out / "masks", *(out / f"masks_{k}" for k in NERFSTUDIO_FACTORS)]
    else:
        targets = [out]
    for target in targets:
        used = target.is_dir() and any(target.iterdir()) and not is_incomplete(target)
        if used and not overwrite:
            raise ColmaskError(f"{target} already exists; pass --overwrite to replace it")


def export(
    masks: str | Path,
    images: str | Path,
    out: str | Path,
    *,
    fmt: str,
    overwrite: bool = False,
) -> Path:
    """Write the masks of ``masks`` for ``images`` into ``out`` in format ``fmt``; returns ``out``.

    ``masks``: a colmask mask folder. For ``nerfstudio``, ``out`` is the nerfstudio data
    folder that holds ``transforms.json``: the masks go to ``out/masks*`` and every frame
    gets its ``mask_path`` (the old file kept as ``transforms.json.bak``).
    """
    spec = get_format(fmt)
    masks, images, out = Path(masks), Path(images), Path(out)
    preflight(out, fmt, overwrite=overwrite)
    if not masks.is_dir():
        raise ColmaskError(f"mask folder not found: {masks}")
    sequence = list_images(images, allow_mixed_sizes=True)
    names = list(sequence.names)
    sizes = dict(zip(names, sequence.sizes, strict=True))
    in_fmt = _input_format(masks)
    sources = dict(zip(names, find_masks(masks, names, in_fmt), strict=True))
    _check_no_orphans(masks, set(sources.values()))
    _check_names(spec, names)
    if spec.name == "nerfstudio":
        return _export_nerfstudio(sources, sizes, masks, images, out, overwrite=overwrite)

    out = prepare_output(out, overwrite=overwrite, inputs=[masks, images])
    for name in progress(names, desc=f"export-masks ({spec.name})"):
        valid = read_mask(sources[name], sizes[name])
        target = out / spec.mask_name(name)
        if spec.polarity == "alpha":
            ok, buffer = cv2.imencode(".png", rgba_with_mask(read_image(images / name), valid))
            if not ok:
                raise ColmaskError(f"could not encode {target}")
            write_bytes(target, buffer.tobytes())  # PNG under the image's own name
        else:
            write_image(target, encode_mask(valid, spec.polarity))
        if spec.copy_images:
            _link_or_copy(images / name, out / _basename(name))
    _write_report(out, spec, len(names), masks, images)
    finish_output(out)
    return out


def _write_report(out: Path, spec: ExportFormat, n: int, masks: Path, images: Path) -> None:
    write_json(out / REPORT, {
        "format": spec.name,
        "images": n,
        "polarity": spec.polarity,
        "source": spec.source,
        "masks": str(masks.resolve()),
        "source_images": str(images.resolve()),
    })


def _export_nerfstudio(
    sources: dict[str, Path],
    sizes: dict[str, tuple[int, int]],
    masks: Path,
    images: Path,
    data: Path,
    *,
    overwrite: bool,
) -> Path:
    transforms_path = data / "transforms.json"
    try:
        transforms = json.loads(transforms_path.read_text())
        frames = transforms["frames"]
        file_paths = [str(frame["file_path"]) for frame in frames]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ColmaskError(f"cannot read the frames of {transforms_path}: {exc}") from exc
    by_basename = {_basename(name): name for name in sources}
    missing = [p for p in file_paths if _basename(p) not in by_basename]
    if missing:
        raise ColmaskError(
            f"{len(missing)} frame(s) of {transforms_path} have no image with a mask in "
            f"{images} (nerfstudio needs a mask for every frame or none): "
            + ", ".join(missing[:3])
        )
    check_unique_names(file_paths, _stem, "nerfstudio mask")
    folders = ["masks", *(f"masks_{k}" for k in NERFSTUDIO_FACTORS)]
    outs = [
        prepare_output(data / f, overwrite=overwrite, inputs=[masks, images]) for f in folders
    ]

    for file_path, frame in progress(
        list(zip(file_paths, frames, strict=True)), desc="export-masks (nerfstudio)"
    ):
        name = by_basename[_basename(file_path)]
        valid = read_mask(sources[name], sizes[name])
        mask_file = f"{_stem(file_path)}.png"
        write_image(outs[0] / mask_file, encode_mask(valid, "valid_white"))
        width, height = sizes[name]
        for factor, folder in zip(NERFSTUDIO_FACTORS, outs[1:], strict=True):
            # the size of nerfstudio's own downscaled image where it exists, else its
            # process_data rule (integer division, as save_mask does)
            small_image = data / f"images_{factor}" / _basename(file_path)
            size = _image_size(small_image) if small_image.is_file() else None
            size = size or (width // factor, height // factor)
            small = downscale_valid(valid, (max(size[0], 1), max(size[1], 1)))
            write_image(folder / mask_file, encode_mask(small, "valid_white"))
        frame["mask_path"] = f"masks/{mask_file}"

    backup = data / NERFSTUDIO_BACKUP
    if not backup.exists():  # keep the first original across reruns
        write_bytes(backup, transforms_path.read_bytes())
    write_json(transforms_path, transforms)
    _write_report(outs[0], FORMATS["nerfstudio"], len(frames), masks, images)
    for folder in outs:
        finish_output(folder)
    return data
