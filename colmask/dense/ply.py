"""Point clouds as binary little-endian PLY (xyz float32, normals float32, rgb uint8)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from colmask.errors import ColmaskError
from colmask.files import write_bytes

_VERTEX = np.dtype(
    [
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("nx", "<f4"),
        ("ny", "<f4"),
        ("nz", "<f4"),
        ("red", "u1"),
        ("green", "u1"),
        ("blue", "u1"),
    ]
)


def write_ply(path: str | Path, xyz: np.ndarray, normals: np.ndarray, rgb: np.ndarray) -> Path:
    """xyz: [N x 3] m; normals: [N x 3] unit; rgb: [N x 3] uint8. Written atomically."""
    n = len(xyz)
    if xyz.shape != (n, 3) or normals.shape != (n, 3) or rgb.shape != (n, 3):
        raise ValueError(
            f"xyz, normals, rgb must be [N x 3], got {xyz.shape}, {normals.shape}, {rgb.shape}"
        )
    data = np.empty(n, _VERTEX)
    for i, c in enumerate("xyz"):
        data[c] = xyz[:, i]
        data[f"n{c}"] = normals[:, i]
    for i, c in enumerate(("red", "green", "blue")):
        data[c] = rgb[:, i]
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by colmask\n"
        f"element vertex {n}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property float nx\nproperty float ny\nproperty float nz\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    return write_bytes(path, header.encode("ascii") + data.tobytes())


def read_points(path: str | Path) -> np.ndarray:
    """[N x 3] float64 vertex positions of any PLY Open3D reads (colmask's, COLMAP's, synth's)."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise ColmaskError(f"point cloud not found: {path}")
    with open(path, "rb") as fh:
        head = fh.read(2048)
    if b"element vertex 0\n" in head or b"element vertex 0\r\n" in head:
        return np.zeros((0, 3))  # Open3D refuses an empty cloud
    cloud = o3d.io.read_point_cloud(str(path))
    xyz = np.asarray(cloud.points, np.float64)
    if len(xyz) == 0 and path.stat().st_size > 200:
        raise ColmaskError(f"cannot read points from {path} (corrupt or not a point cloud PLY)")
    return xyz
