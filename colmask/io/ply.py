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


#: PLY scalar type -> size in bytes (both the C names and the sized names)
_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2,
              "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4,
              "float32": 4, "double": 8, "float64": 8}
_MAX_PLY_HEADER = 1 << 16


def _check_header(path: Path, data: bytes, file_size: int) -> int:
    """The vertex count of the PLY header at the start of ``data``, checked against the
    ``file_size`` bytes of ``path``.

    Open3D trusts the header: a truncated body reads without an error and a count of 10^11
    is allocated before the body runs out, so the body must hold what the header claims.
    """
    def fail(message: str) -> ColmaskError:
        return ColmaskError(f"corrupt PLY {path}: {message}")

    end = data.find(b"end_header", 0, _MAX_PLY_HEADER)
    if not data.startswith(b"ply") or end < 0:
        raise fail("no 'ply' ... 'end_header' header")
    body = data.find(b"\n", end) + 1
    try:
        lines = data[:end].decode("ascii").splitlines()
    except UnicodeDecodeError as exc:
        raise fail("the header is not ASCII") from exc
    fmt, elements = None, []  # [name, count, fixed bytes per item, has list properties]
    for line in lines[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) >= 2:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3:
            if not words[2].isdigit():
                raise fail(f"element {words[1]} has count {words[2]!r}")
            elements.append([words[1], int(words[2]), 0, False])
        elif words[0] == "property" and elements and len(words) >= 3:
            if words[1] == "list":
                elements[-1][3] = True
            elif words[1] in _PLY_SIZES:
                elements[-1][2] += _PLY_SIZES[words[1]]
            else:
                raise fail(f"property of unknown type {words[1]!r}")
        else:
            raise fail(f"unexpected header line {line[:40]!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise fail(f"format {fmt!r}")
    vertices = next((e for e in elements if e[0] == "vertex"), None)
    if vertices is None:
        raise fail("no vertex element")
    # every item takes at least its fixed-size properties (binary) or 2 bytes (ascii: a
    # digit and a separator), and elements are stored in header order
    upto = elements[: elements.index(vertices) + 1]
    need = sum(count * (2 if fmt == "ascii" else size) for _, count, size, _ in upto)
    if body <= 0 or need > file_size - body:
        raise fail(f"the header claims {vertices[1]} vertices ({need} bytes at least) but "
                   f"{max(file_size - body, 0)} bytes follow it")
    return vertices[1]


def read_points(path: str | Path) -> np.ndarray:
    """[N x 3] float64 vertex positions of any PLY Open3D reads (colmask's, COLMAP's, synth's).

    A truncated or corrupt PLY, or one with non-finite positions, raises naming the file.
    """
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise ColmaskError(f"point cloud not found: {path}")
    try:
        with open(path, "rb") as fh:
            head = fh.read(_MAX_PLY_HEADER)
    except OSError as exc:
        raise ColmaskError(f"cannot read PLY {path}: {exc.strerror or exc}") from exc
    count = _check_header(path, head, path.stat().st_size)
    if count == 0:
        return np.zeros((0, 3))  # Open3D refuses an empty cloud
    cloud = o3d.io.read_point_cloud(str(path), format="ply")
    xyz = np.asarray(cloud.points, np.float64)
    if len(xyz) != count:
        raise ColmaskError(
            f"cannot read points from {path}: {len(xyz)} of the {count} vertices its header "
            "claims (corrupt or not a point cloud PLY)"
        )
    if not np.isfinite(xyz).all():
        raise ColmaskError(f"corrupt PLY {path}: non-finite vertex positions")
    return xyz
