"""COLMAP depth and normal map files (``stereo/depth_maps/*.bin``, ``normal_maps/*.bin``).

Layout: an ASCII header ``W&H&C&``, then float32 little-endian, **planar**:
value (row, col, c) at index ``c*W*H + row*W + col``. Depth is camera z (m,
0 = invalid); normals are unit vectors in the camera frame. pycolmap 4.2.1's
``NormalMap`` treats the buffer as interleaved, so colmask does this in numpy.
A header is checked against the file size before anything is allocated.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from colmask.errors import ColmaskError
from colmask.files import write_bytes

_MAX_HEADER = 64  # "W&H&C&" with three decimal integers never gets near this


def read_array(path: str | Path) -> np.ndarray:
    """Read a map: [H x W] float32 for C = 1, else [H x W x C] float32."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ColmaskError(f"cannot read map {path}: {exc.strerror or exc}") from exc
    fields, offset = [], 0
    for _ in range(3):
        end = data.find(b"&", offset, _MAX_HEADER)
        if end < 0:
            raise ColmaskError(f"corrupt COLMAP map {path}: no 'W&H&C&' header")
        token = data[offset:end]
        if not token.strip().isdigit():
            raise ColmaskError(f"corrupt COLMAP map {path}: bad header field {token[:16]!r}")
        fields.append(int(token))
        offset = end + 1
    width, height, channels = fields
    if width <= 0 or height <= 0 or channels not in (1, 3):
        raise ColmaskError(f"corrupt COLMAP map {path}: header {width}&{height}&{channels}&")
    expected = width * height * channels * 4
    if len(data) - offset != expected:
        raise ColmaskError(
            f"corrupt COLMAP map {path}: header says {width}x{height}x{channels} "
            f"({expected} bytes) but {len(data) - offset} bytes follow"
        )
    planes = np.frombuffer(data, "<f4", count=width * height * channels, offset=offset)
    planes = planes.reshape(channels, height, width)
    return planes[0].copy() if channels == 1 else np.ascontiguousarray(planes.transpose(1, 2, 0))


def write_array(path: str | Path, array: np.ndarray) -> Path:
    """Write [H x W] or [H x W x C] float data as a COLMAP map, atomically."""
    array = np.asarray(array, dtype="<f4")
    if array.ndim == 2:
        array = array[:, :, None]
    if array.ndim != 3:
        raise ValueError(f"a map is [H x W] or [H x W x C], got {array.shape}")
    height, width, channels = array.shape
    header = f"{width}&{height}&{channels}&".encode("ascii")
    return write_bytes(path, header + np.ascontiguousarray(array.transpose(2, 0, 1)).tobytes())


def depth_map_path(workspace: str | Path, image_name: str, kind: str = "geometric") -> Path:
    return Path(workspace) / "stereo" / "depth_maps" / f"{image_name}.{kind}.bin"


def normal_map_path(workspace: str | Path, image_name: str, kind: str = "geometric") -> Path:
    return Path(workspace) / "stereo" / "normal_maps" / f"{image_name}.{kind}.bin"
