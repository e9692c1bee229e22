"""COLMAP models (``cameras``, ``images``, ``points3D``; binary or text), read safely.

Every reader of a COLMAP model in colmask (the SfM stage, undistortion, the dense
workspace, depth filters, external backends, evaluation, reports) goes through
:func:`read_model`: a truncated, oversized or NaN-holding model is one
:class:`~colmask.errors.ColmaskError` naming the file, never garbage or a crash.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap

from colmask.errors import ColmaskError
from colmask.io.binary import Cursor, read_file, read_text

#
# pycolmap trusts every count in a binary model: a truncated file reads as garbage without an
# error, and a record count of 10^15 or a name without its NUL ends in std::bad_alloc after
# allocating what the header claims. So the record layout is walked here first, every count
# checked against the bytes left, before pycolmap sees the files.

_MODEL_FILES = ("cameras", "images", "points3D")
_MODEL = "COLMAP model file"


def _camera_param_counts() -> dict[int, int]:
    counts = {}
    for name, model_id in pycolmap.CameraModelId.__members__.items():
        if name != "INVALID":
            camera = pycolmap.Camera.create_from_model_name(1, name, 1.0, 2, 2)
            counts[int(model_id)] = len(camera.params)
    return counts


def _walk_cameras(cur: Cursor, n: int) -> None:
    counts = _camera_param_counts()
    for _ in range(n):
        camera_id, model_id, _, _ = cur.unpack("<iiQQ", "camera")
        if model_id not in counts:
            raise cur.fail(f"camera {camera_id} has unknown model id {model_id}")
        cur.skip(counts[model_id], 8, f"camera {camera_id} parameters")


def _walk_images(cur: Cursor, n: int) -> None:
    for _ in range(n):
        image_id = cur.unpack("<I7dI", "image")[0]
        cur.cstring(f"name of image {image_id}")
        (num_points2D,) = cur.unpack("<Q", f"point count of image {image_id}")
        cur.skip(num_points2D, 24, f"points of image {image_id}")


def _walk_points3D(cur: Cursor, n: int) -> None:
    for _ in range(n):
        point_id, *_, track_length = cur.unpack("<Q3d3BdQ", "3D point")
        cur.skip(track_length, 8, f"track of point {point_id}")


def _walk_rigs(cur: Cursor, n: int) -> None:
    for _ in range(n):
        rig_id, num_sensors = cur.unpack("<II", "rig")
        if num_sensors:
            cur.unpack("<iI", f"reference sensor of rig {rig_id}")
        for _ in range(max(num_sensors - 1, 0)):
            (has_pose,) = cur.unpack("<iIB", f"sensor of rig {rig_id}")[2:]
            if has_pose:
                cur.skip(7, 8, f"sensor pose of rig {rig_id}")


def _walk_frames(cur: Cursor, n: int) -> None:
    for _ in range(n):
        frame_id, *_, num_data = cur.unpack("<II7dI", "frame")
        cur.skip(num_data, 16, f"data of frame {frame_id}")


#: file -> (record walker, smallest record in bytes)
_WALKERS = {"cameras": (_walk_cameras, 24), "images": (_walk_images, 73),
            "points3D": (_walk_points3D, 51), "rigs": (_walk_rigs, 8), "frames": (_walk_frames, 68)}


def _check_binary_model(model_dir: Path) -> None:
    for name, (walk, smallest) in _WALKERS.items():
        path = model_dir / f"{name}.bin"
        if not path.is_file():
            continue  # rigs.bin and frames.bin are new in COLMAP 3.12
        cur = Cursor(read_file(path, _MODEL), path, _MODEL)
        (n,) = cur.unpack("<Q", "record count")
        if n * smallest > cur.remaining:
            raise cur.fail(f"{n} records need at least {n * smallest} bytes, "
                           f"{cur.remaining} follow")
        walk(cur, n)
        if cur.remaining:
            raise cur.fail(f"{cur.remaining} bytes after the last of {n} records")


def _check_finite(model: pycolmap.Reconstruction, model_dir: Path) -> None:
    """NaN or inf in intrinsics, poses or points: refused, every later step would spread it."""
    for camera in model.cameras.values():
        if not np.isfinite(camera.params).all():
            raise ColmaskError(f"COLMAP model {model_dir}: camera {camera.camera_id} has "
                               f"non-finite parameters {[float(v) for v in camera.params]}")
    for image in model.images.values():
        if image.has_pose and not np.isfinite(image.cam_from_world().matrix()).all():
            raise ColmaskError(f"COLMAP model {model_dir}: image {image.name} has a "
                               "non-finite pose")
    for point_id, point in model.points3D.items():
        if not np.isfinite(point.xyz).all():
            raise ColmaskError(f"COLMAP model {model_dir}: 3D point {point_id} is not finite")


def read_model(model_dir: str | Path) -> pycolmap.Reconstruction:
    """A COLMAP model (binary as pycolmap prefers, else text), checked before and after reading.

    A truncated, oversized or corrupt file raises :class:`ColmaskError` naming it.
    """
    model_dir = Path(model_dir)
    if all((model_dir / f"{name}.bin").is_file() for name in _MODEL_FILES):
        _check_binary_model(model_dir)
    elif all((model_dir / f"{name}.txt").is_file() for name in _MODEL_FILES):
        for path in sorted(model_dir.glob("*.txt")):
            read_text(path, _MODEL)
    else:
        raise ColmaskError(f"no COLMAP model in {model_dir} (expected cameras, images and "
                           "points3D as .bin or .txt)")
    try:
        model = pycolmap.Reconstruction(str(model_dir))
    except Exception as exc:  # pycolmap raises ValueError, IndexError, MemoryError, ...
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ColmaskError(f"cannot read COLMAP model {model_dir}: {first_line}") from exc
    _check_finite(model, model_dir)
    return model


def model_stats(model_dir: Path) -> dict:
    """Table 3 columns of one COLMAP model."""
    model = read_model(model_dir)
    return {
        "registered_images": model.num_reg_images(),
        "points3D": model.num_points3D(),
        "mean_track_length": round(model.compute_mean_track_length(), 4),
        "mean_reprojection_error_px": round(model.compute_mean_reprojection_error(), 4),
    }
