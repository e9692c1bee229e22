"""Drop-in depth-map filters: colmask's masks applied to depth maps another MVS made.

``colmask filter-depth DENSE --masks DIR -o OUT [--format colmap|openmvs]``
zeroes every depth, normal (and, for OpenMVS, confidence) value whose pixel is
0 in the image's validity mask or whose depth is not finite (NaN, inf), writes
the copies under OUT, and writes the masks the fusion tool needs to exclude the
same masked pixels:

- ``colmap``: DENSE is an undistorted workspace (``images/``, ``sparse/``,
  ``stereo/``). OUT becomes a workspace ``colmap stereo_fusion`` can read:
  ``stereo/depth_maps``, ``stereo/normal_maps``, ``stereo/fusion.cfg``,
  ``images`` and ``sparse`` linked to DENSE's, and ``masks/<name>.png`` at
  *depth-map* size, so that ``--StereoFusion.mask_path OUT/masks`` (which box-
  resamples a mask to depth size and masks where the result is exactly 0) sees
  exactly the zeroed pixels.
- ``openmvs``: DENSE holds ``depth*.dmap``. OUT gets the masked dmaps (every
  other field as it was) and ``masks/<basename>.mask.png`` at image size for
  ``DensifyPointCloud --mask-path OUT/masks --ignore-mask-label 0``.

Masks must be in the undistorted frame, at the undistorted image's size (COLMAP
naming ``<image name>.png``; ``<basename>.mask.png`` is accepted for OpenMVS).
They are resampled to depth-map size by nearest neighbour; the rounding is
explicit (:func:`mask_to_depth_size`).
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from colmask.errors import ColmaskError
from colmask.files import finish_output, prepare_output, write_json, write_text
from colmask.hookspecs import hookimpl
from colmask.interfaces import DepthFilter
from colmask.io.depth_maps import read_array, write_array
from colmask.io.mask_files import colmap_mask_name, openmvs_mask_name, read_mask, write_mask
from colmask.io.openmvs import list_dmaps, read_dmap, write_dmap

MAP_KINDS = ("geometric", "photometric")
UNDISTORT_HINT = (
    "masks must be in the undistorted frame at the undistorted image size "
    "(colmask undistort-masks, or the masks colmask sfm writes to WORK/dense/masks)"
)


def _non_finite(depth: np.ndarray) -> np.ndarray:
    """NaN and +-inf depths [H x W] bool: no depth, zeroed like a masked one. A map is data
    (read bit for bit), but +inf would pass the fusion tools' ``depth > 0`` as a valid depth."""
    return ~np.isfinite(depth)


# --- masks at depth-map resolution -----------------------------------------------------------


def mask_to_depth_size(
    valid: np.ndarray, size: tuple[int, int], rule: str = "centre"
) -> np.ndarray:
    """Resample a validity map [Hi x Wi] bool to ``size`` = (Wd, Hd) px by nearest neighbour.

    ``rule="centre"``: depth pixel (c, r) takes the image pixel that contains its
    centre, ``x = floor((c + 0.5) * Wi / Wd)`` (likewise y), so a 2x-down depth map
    samples image pixel 2c+1. ``rule="opencv"``: ``x = floor(c * Wi / Wd)``, what
    ``cv2.resize(..., INTER_NEAREST)`` does and therefore what OpenMVS's
    DensifyPointCloud does to its masks. Equal sizes are the identity either way.
    """
    valid = np.asarray(valid, bool)
    if valid.ndim != 2:
        raise ValueError(f"a validity map is [H x W], got {valid.shape}")
    height, width = valid.shape
    wd, hd = size
    if (wd, hd) == (width, height):
        return valid.copy()
    offset = {"centre": 0.5, "opencv": 0.0}[rule]
    # exact rational arithmetic in int64: floor((c + offset) * Wi / Wd)
    cols = ((2 * np.arange(wd) + 2 * offset) * width) // (2 * wd)
    rows = ((2 * np.arange(hd) + 2 * offset) * height) // (2 * hd)
    return valid[np.minimum(rows, height - 1).astype(np.int64)[:, None],
                 np.minimum(cols, width - 1).astype(np.int64)[None, :]]


def check_same_frame(depth_size: tuple[int, int], image_size: tuple[int, int], what: str) -> None:
    """A depth map may be smaller than its image (max_image_size) but not of another shape."""
    (wd, hd), (wi, hi) = depth_size, image_size
    if wd > wi or hd > hi or abs(wd * hi - hd * wi) > max(wi, hi):  # > 1 px off the aspect
        raise ColmaskError(
            f"{what} is {wd}x{hd} px but its image is {wi}x{hi} px: not the same frame "
            "(a depth map may only be a uniformly scaled-down copy of its image)"
        )


def read_validity(path: Path, image_size: tuple[int, int]) -> np.ndarray:
    valid = read_mask(path)
    if (valid.shape[1], valid.shape[0]) != tuple(image_size):
        raise ColmaskError(
            f"mask {path} is {valid.shape[1]}x{valid.shape[0]} px but its undistorted image is "
            f"{image_size[0]}x{image_size[1]} px; {UNDISTORT_HINT}"
        )
    return valid


# --- COLMAP ---------------------------------------------------------------------------------


def list_colmap_maps(stereo: Path) -> list[tuple[str, str]]:
    """(image name, kind) of every ``depth_maps/<name>.<kind>.bin``, sorted."""
    root = stereo / "depth_maps"
    found = []
    for path in sorted(root.rglob("*.bin")):
        rel = path.relative_to(root).as_posix()
        for kind in MAP_KINDS:
            suffix = f".{kind}.bin"
            if rel.endswith(suffix):
                found.append((rel[: -len(suffix)], kind))
    return found


def image_sizes(workspace: Path) -> dict[str, tuple[int, int]]:
    """{image name: (width, height) px} from the workspace's sparse model (undistorted)."""
    from colmask.io.colmap_model import read_model

    sparse = workspace / "sparse"
    if not (sparse / "cameras.bin").is_file() and not (sparse / "cameras.txt").is_file():
        raise ColmaskError(f"no COLMAP model in {sparse} (expected an undistorted workspace)")
    rec = read_model(sparse)
    return {
        img.name: (rec.cameras[img.camera_id].width, rec.cameras[img.camera_id].height)
        for img in rec.images.values()
    }


def mask_colmap_maps(
    workspace: Path, masks_dir: Path, stereo_out: Path, fusion_masks: Path | None = None
) -> dict:
    """Zero masked pixels of every depth and normal map of ``workspace/stereo``.

    Writes the maps under ``stereo_out`` (may be ``workspace/stereo`` itself) and,
    if ``fusion_masks``, ``<name>.png`` at depth-map size there. Returns statistics.
    Everything is checked before the first file is written.
    """
    workspace, masks_dir = Path(workspace), Path(masks_dir)
    stereo = workspace / "stereo"
    maps = list_colmap_maps(stereo)
    if not maps:
        raise ColmaskError(
            f"no COLMAP depth maps in {stereo / 'depth_maps'} (expected <name>.geometric.bin)"
        )
    if not masks_dir.is_dir():
        raise ColmaskError(f"mask folder not found: {masks_dir}")
    sizes = image_sizes(workspace)
    unknown = [name for name, _ in maps if name not in sizes]
    if unknown:
        raise ColmaskError(f"depth map of {unknown[0]} but no such image in {workspace / 'sparse'}")
    missing_normals = [
        f"{name}.{kind}.bin" for name, kind in maps
        if not (stereo / "normal_maps" / f"{name}.{kind}.bin").is_file()
    ]
    if missing_normals:
        raise ColmaskError(
            f"{len(missing_normals)} depth map(s) have no normal map in {stereo / 'normal_maps'} "
            f"(stereo_fusion needs both), e.g. {missing_normals[0]}"
        )
    missing_masks = sorted({n for n, _ in maps if not (masks_dir / colmap_mask_name(n)).is_file()})
    if missing_masks:
        raise ColmaskError(
            f"{len(missing_masks)} image(s) have no mask in {masks_dir} "
            f"(expected e.g. {colmap_mask_name(missing_masks[0])})"
        )

    # pass 1 checks every file, pass 2 writes: a bad input never leaves a half-filtered workspace
    for write in (False, True):
        fusion_sizes: dict[str, tuple[int, int]] = {}
        total = zeroed = non_finite = 0
        for name, kind in maps:
            depth, normal = _read_pair(stereo, name, kind, sizes[name])
            depth_size = (depth.shape[1], depth.shape[0])
            if fusion_sizes.setdefault(name, depth_size) != depth_size:
                raise ColmaskError(
                    f"photometric and geometric maps of {name} differ in size; "
                    "one fusion mask cannot match both"
                )
            image_valid = read_validity(masks_dir / colmap_mask_name(name), sizes[name])
            if not write:
                continue
            valid = mask_to_depth_size(image_valid, depth_size, rule="centre")
            invalid, bad = ~valid, _non_finite(depth)
            zeroed += int(np.count_nonzero(invalid & (depth > 0) & ~bad))
            total += int(np.count_nonzero((depth > 0) & ~bad))
            non_finite += int(np.count_nonzero(bad))
            depth[invalid | bad] = 0.0
            normal[invalid | bad] = 0.0
            write_array(stereo_out / "depth_maps" / f"{name}.{kind}.bin", depth)
            write_array(stereo_out / "normal_maps" / f"{name}.{kind}.bin", normal)
            if fusion_masks is not None:
                write_mask(fusion_masks / colmap_mask_name(name), valid)
    return {
        "images": len(fusion_sizes),
        "maps": len(maps),
        "valid_depths_before": total,
        "depths_zeroed": zeroed,
        "non_finite_depths_zeroed": non_finite,
    }


def _read_pair(
    stereo: Path, name: str, kind: str, image_size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Depth [H x W] and normal [H x W x 3] map of one image, checked against each other."""
    depth_path = stereo / "depth_maps" / f"{name}.{kind}.bin"
    normal_path = stereo / "normal_maps" / f"{name}.{kind}.bin"
    depth = read_array(depth_path)
    normal = read_array(normal_path)
    if depth.ndim != 2:
        raise ColmaskError(f"{depth_path} has {depth.shape[2]} channels; a depth map has 1")
    if normal.shape != (*depth.shape, 3):
        raise ColmaskError(
            f"normal map {normal_path} is {normal.shape[1]}x{normal.shape[0]} px "
            f"({normal.shape[2] if normal.ndim == 3 else 1} channel(s)) but its depth map is "
            f"{depth.shape[1]}x{depth.shape[0]} px (expected 3 channels, same size)"
        )
    check_same_frame((depth.shape[1], depth.shape[0]), image_size, f"depth map {depth_path}")
    return depth, normal


def _link_or_copy(src: Path, dst: Path) -> None:
    if dst.is_symlink() or dst.exists():
        return
    try:
        os.symlink(src.resolve(), dst, target_is_directory=True)
    except OSError:  # filesystems without symlinks
        shutil.copytree(src, dst)


class _Counting(DepthFilter):
    """A built-in filter: :meth:`report` gives the last :meth:`filter`'s counts."""

    def __init__(self, options=None, /, **overrides) -> None:
        super().__init__(options, **overrides)
        self._counts: dict[str, int] = {}

    def report(self) -> dict[str, int]:
        return dict(self._counts)


class ColmapDepthFilter(_Counting):
    """COLMAP maps; after :meth:`filter`, :meth:`report` gives the counts."""

    name = "colmap"
    description = "COLMAP stereo/depth_maps + normal_maps (.bin) and StereoFusion.mask_path masks"

    def filter(
        self, workspace: Path, masks_dir: Path, out: Path, *, in_place: bool = False
    ) -> Path:
        workspace, out = Path(workspace), Path(out)
        stereo_out = workspace / "stereo" if in_place else out / "stereo"
        self._counts = mask_colmap_maps(
            workspace, masks_dir, stereo_out, fusion_masks=out / "masks"
        )
        if not in_place:
            for folder in ("images", "sparse"):
                _link_or_copy(workspace / folder, out / folder)
            names = sorted({n for n, _ in list_colmap_maps(workspace / "stereo")})
            for cfg in ("fusion.cfg", "patch-match.cfg"):
                src = workspace / "stereo" / cfg
                if src.is_file():
                    shutil.copyfile(src, stereo_out / cfg)
            if not (stereo_out / "fusion.cfg").is_file():
                write_text(stereo_out / "fusion.cfg", "".join(f"{n}\n" for n in names))
        return out


# --- OpenMVS --------------------------------------------------------------------------------


def _openmvs_mask_path(masks_dir: Path, image_path: str) -> Path:
    """``<basename>.mask.png`` first, then COLMAP naming of the image's file name."""
    image_name = PurePosixPath(image_path.replace("\\", "/")).name
    for candidate in (openmvs_mask_name(image_name), colmap_mask_name(image_name)):
        if (masks_dir / candidate).is_file():
            return masks_dir / candidate
    raise ColmaskError(
        f"no mask for {image_path} in {masks_dir} (expected {openmvs_mask_name(image_name)} "
        f"or {colmap_mask_name(image_name)})"
    )


class OpenMVSDepthFilter(_Counting):
    name = "openmvs"
    description = "OpenMVS depth*.dmap (depth, normal, confidence) and DensifyPointCloud masks"

    def filter(
        self, workspace: Path, masks_dir: Path, out: Path, *, in_place: bool = False
    ) -> Path:
        workspace, masks_dir, out = Path(workspace), Path(masks_dir), Path(out)
        dmaps = list_dmaps(workspace)
        if not dmaps:
            raise ColmaskError(f"no OpenMVS depth maps (depth*.dmap) in {workspace}")
        if not masks_dir.is_dir():
            raise ColmaskError(f"mask folder not found: {masks_dir}")
        # pass 1 checks every file, pass 2 writes (maps are re-read: memory stays one map)
        basenames: dict[str, str] = {}
        for path in dmaps:
            data = read_dmap(path)
            read_validity(_openmvs_mask_path(masks_dir, data.image_path), data.image_size)
            check_same_frame(data.depth_size, data.image_size, f"depth map {path}")
            mask_name = openmvs_mask_name(PurePosixPath(data.image_path.replace("\\", "/")).name)
            if basenames.setdefault(mask_name, data.image_path) != data.image_path:
                raise ColmaskError(
                    f"images {basenames[mask_name]} and {data.image_path} both map to OpenMVS "
                    f"mask {mask_name}; rename one"
                )
        total = zeroed = non_finite = 0
        for path in dmaps:
            data = read_dmap(path)
            valid_image = read_validity(
                _openmvs_mask_path(masks_dir, data.image_path), data.image_size
            )
            valid = mask_to_depth_size(valid_image, data.depth_size, rule="opencv")
            bad = _non_finite(data.depth)
            invalid = ~valid | bad
            zeroed += int(np.count_nonzero(~valid & (data.depth > 0) & ~bad))
            total += int(np.count_nonzero((data.depth > 0) & ~bad))
            non_finite += int(np.count_nonzero(bad))
            data.depth[invalid] = 0.0
            if data.normal is not None:
                data.normal[invalid] = 0.0
            if data.confidence is not None:
                data.confidence[invalid] = 0.0
            write_dmap(path if in_place else out / path.name, data)
            mask_name = openmvs_mask_name(PurePosixPath(data.image_path.replace("\\", "/")).name)
            write_mask(out / "masks" / mask_name, valid_image)
        self._counts = {"images": len(dmaps), "maps": len(dmaps), "valid_depths_before": total,
                        "depths_zeroed": zeroed, "non_finite_depths_zeroed": non_finite}
        return out


# --- entry point ----------------------------------------------------------------------------


def filter_depth(
    workspace: str | Path, masks_dir: str | Path, out: str | Path, fmt: str = "colmap",
    in_place: bool = False, overwrite: bool = False, options: dict[str, Any] | None = None,
) -> Path:
    """Mask the depth maps of ``workspace`` (format ``fmt``: the registered depth filter of
    that name, built with ``options``) and write them under ``out``.

    With ``in_place`` the maps in ``workspace`` are overwritten and ``out`` receives
    only the fusion masks and ``filter_report.json``, which records the filter's
    :meth:`~colmask.interfaces.Component.report`. Returns ``out``.
    """
    from colmask import plugins

    workspace, masks_dir = Path(workspace), Path(masks_dir)
    if not workspace.is_dir():
        raise ColmaskError(f"workspace not found: {workspace}")
    depth_filter = plugins.create("depth_filter", fmt, **(options or {}))
    start = time.perf_counter()
    out = prepare_output(out, overwrite=overwrite, inputs=[workspace, masks_dir])
    depth_filter.filter(workspace, masks_dir, out, in_place=in_place)
    stats = depth_filter.report()
    write_json(out / "filter_report.json", {
        "format": fmt,
        "workspace": workspace.resolve(),
        "masks": masks_dir.resolve(),
        "in_place": in_place,
        **stats,
        "seconds": {"filter": round(time.perf_counter() - start, 4)},
    })
    finish_output(out)
    return out


@hookimpl
def register_depth_filters(register) -> None:
    register(ColmapDepthFilter)
    register(OpenMVSDepthFilter)

