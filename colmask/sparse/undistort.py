"""Masks in the undistorted frame of a COLMAP dense workspace.

COLMAP's ``image_undistorter`` warps images but never masks (colmap#1674,
#2361), while ``StereoFusion.mask_path`` needs them in the undistorted frame.
This warps each mask with the same camera pair, the same way COLMAP warps the
image (``WarpImageBetweenCameras``: pixel centre at +0.5, undistorted pixel ->
ray -> distorted pixel, bilinear sample), so masks and images line up.

The undistorted pixel is valid only where every distorted pixel that the
bilinear sample touches is valid (value 255 after interpolation): occluders
grow by under a pixel rather than leak. Pixels that map outside the distorted
image are invalid, as the undistorter leaves them blank.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pycolmap

from colmask.errors import ColmaskError
from colmask.files import finish_output, prepare_output, write_json
from colmask.io.mask_files import colmap_mask_name, find_masks, read_mask, write_mask
from colmask.progress import progress


def undistortion_map(distorted: pycolmap.Camera, undistorted: pycolmap.Camera) -> np.ndarray:
    """Distorted-image coordinates (OpenCV convention, pixel centre = integer) of every
    undistorted pixel: [H' x W' x 2] float32, x then y; NaN where the ray does not project.
    """
    cols, rows = np.meshgrid(np.arange(undistorted.width), np.arange(undistorted.height))
    points = np.stack([cols.ravel(), rows.ravel()], axis=1).astype(np.float64) + 0.5
    rays = undistorted.cam_from_img(points)
    rays = np.concatenate([rays, np.ones((len(rays), 1))], axis=1)
    source = distorted.img_from_cam(rays) - 0.5
    return source.reshape(undistorted.height, undistorted.width, 2).astype(np.float32)


def _camera_key(camera: pycolmap.Camera) -> tuple:
    return (camera.model.name, camera.width, camera.height, tuple(camera.params))


def undistort_mask(valid: np.ndarray, distorted: pycolmap.Camera,
                   undistorted: pycolmap.Camera, maps: dict | None = None) -> np.ndarray:
    """[H x W] bool validity map in the distorted frame -> [H' x W'] bool in the undistorted one.

    ``maps``: a dict kept across calls, holding each camera pair's undistortion map: the map
    costs about twice the warp, and a sequence's images share one or a few cameras.
    """
    if valid.shape != (distorted.height, distorted.width):
        raise ColmaskError(
            f"mask is {valid.shape[1]}x{valid.shape[0]} but its camera is "
            f"{distorted.width}x{distorted.height}"
        )
    key = (_camera_key(distorted), _camera_key(undistorted))
    coords = None if maps is None else maps.get(key)
    if coords is None:
        coords = undistortion_map(distorted, undistorted)
        coords = np.nan_to_num(coords, nan=-10.0)  # unprojectable -> outside -> invalid
        if maps is not None:
            maps[key] = coords
    warped = cv2.remap(np.where(valid, 255, 0).astype(np.uint8), coords[..., 0], coords[..., 1],
                       cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return warped == 255


def undistort_masks(
    dense: str | Path,
    masks: str | Path,
    distorted_model: str | Path,
    *,
    out: str | Path | None = None,
    overwrite: bool = False,
) -> Path:
    """Undistort ``masks`` (distorted frame, COLMAP naming) for the workspace ``dense``.

    ``distorted_model`` is the model the workspace was undistorted from (e.g.
    ``WORK/sparse/0``); ``dense/sparse`` holds the undistorted cameras. Writes
    ``out`` (default ``dense/masks``) in COLMAP naming, ready for
    ``StereoFusion.mask_path``, and ``undistort_masks_report.json`` beside it.
    """
    dense, masks, distorted_model = Path(dense), Path(masks), Path(distorted_model)
    out = Path(out) if out is not None else dense / "masks"
    for path, what in ((dense / "sparse", "undistorted model"), (distorted_model, "model")):
        if not (path / "cameras.bin").is_file() and not (path / "cameras.txt").is_file():
            raise ColmaskError(f"{what} not found: {path} (no cameras.bin / cameras.txt)")
    from colmask.io.colmap_model import read_model

    target = read_model(dense / "sparse")
    source = read_model(distorted_model)
    names = sorted(image.name for image in target.images.values())
    paths = find_masks(masks, names)
    out = prepare_output(out, overwrite=overwrite, inputs=[masks])
    invalid_fraction = []
    maps: dict = {}  # one undistortion map per camera pair
    for name, path in progress(list(zip(names, paths, strict=True)), desc="undistorting masks"):
        src_image = source.find_image_with_name(name)
        if src_image is None:
            raise ColmaskError(f"image {name} of {dense / 'sparse'} is not in {distorted_model}")
        distorted = source.cameras[src_image.camera_id]
        undistorted = target.cameras[target.find_image_with_name(name).camera_id]
        valid = undistort_mask(read_mask(path, (distorted.width, distorted.height)),
                               distorted, undistorted, maps)
        write_mask(out / colmap_mask_name(name), valid)
        invalid_fraction.append(1.0 - float(valid.mean()))
    write_json(out.parent / "undistort_masks_report.json", {
        "images": len(names), "masks": masks, "out": out, "distorted_model": distorted_model,
        "mean_invalid_fraction": round(float(np.mean(invalid_fraction)), 6),
    })
    finish_output(out)
    return out
