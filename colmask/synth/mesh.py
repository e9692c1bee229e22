"""Triangle soups with per-corner texture coordinates, and the primitives the site is built of.

Every triangle carries its own material index, RGB tint and the texture
coordinates of its three corners in metres on the surface, so the renderer can
interpolate them with the barycentric ``primitive_uvs`` Open3D returns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Mesh:
    """vertices: [V x 3] float64 m; triangles: [T x 3] int32; uvs: [T x 3 x 2] float32 m
    (texture coordinates of each corner); material: [T] int16; tint: [T x 3] float32."""

    vertices: np.ndarray
    triangles: np.ndarray
    uvs: np.ndarray
    material: np.ndarray
    tint: np.ndarray

    def __len__(self) -> int:
        return len(self.triangles)

    @property
    def normals(self) -> np.ndarray:
        """[T x 3] unit face normals (right-handed winding)."""
        v = self.vertices[self.triangles]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    @property
    def areas(self) -> np.ndarray:
        """[T] triangle areas, m^2."""
        v = self.vertices[self.triangles]
        return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)

    def sample(self, count: int, rng: np.random.Generator, triangles: np.ndarray | None = None):
        """``count`` points uniform by area over all or the selected ``triangles`` [T] bool.

        Returns points [N x 3] float64 m, triangle index [N], barycentric (u, v) [N x 2] in
        Open3D's convention (point = (1 - u - v) a + u b + v c).
        """
        areas = self.areas if triangles is None else np.where(triangles, self.areas, 0.0)
        tri = rng.choice(len(areas), size=count, p=areas / areas.sum())
        r1, r2 = rng.random(count), rng.random(count)
        s = np.sqrt(r1)
        a, b, c = (self.vertices[self.triangles[tri, k]] for k in range(3))
        points = (1 - s)[:, None] * a + (s * (1 - r2))[:, None] * b + (s * r2)[:, None] * c
        return points, tri, np.stack([s * (1 - r2), s * r2], axis=1)


def concat(meshes: list[Mesh]) -> Mesh:
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(
        vertices=np.concatenate([m.vertices for m in meshes]),
        triangles=np.concatenate(
            [m.triangles + o for m, o in zip(meshes, offsets, strict=True)]
        ).astype(np.int32),
        uvs=np.concatenate([m.uvs for m in meshes]),
        material=np.concatenate([m.material for m in meshes]),
        tint=np.concatenate([m.tint for m in meshes]),
    )


def _rot2(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def quad(corners: np.ndarray, material: int, tint=(1.0, 1.0, 1.0),
         uv_offset=(0.0, 0.0), uv_angle: float = 0.0) -> Mesh:
    """A planar quad from its 4 corners [4 x 3] (counter-clockwise seen from the front).

    Texture coordinates are metres along the first two edges, rotated by ``uv_angle``
    and shifted by ``uv_offset``, so neighbouring tiles do not repeat the texture.
    """
    corners = np.asarray(corners, np.float64)
    e0, e1 = corners[1] - corners[0], corners[3] - corners[0]
    l0, l1 = np.linalg.norm(e0), np.linalg.norm(e1)
    local = np.array([[0.0, 0.0], [l0, 0.0], [l0, l1], [0.0, l1]]) @ _rot2(uv_angle).T
    local += np.asarray(uv_offset)
    triangles = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    return Mesh(
        vertices=corners,
        triangles=triangles,
        uvs=local[triangles].astype(np.float32),
        material=np.full(2, material, np.int16),
        tint=np.tile(np.asarray(tint, np.float32), (2, 1)),
    )


# the 6 faces of a unit cube as corner indices of [-1, 1]^3 signs, counter-clockwise from outside
_FACES = [
    [(-1, -1, 1), (1, -1, 1), (1, 1, 1), (-1, 1, 1)],  # +z (top)
    [(-1, 1, -1), (1, 1, -1), (1, -1, -1), (-1, -1, -1)],  # -z
    [(1, -1, -1), (1, 1, -1), (1, 1, 1), (1, -1, 1)],  # +x
    [(-1, 1, -1), (-1, -1, -1), (-1, -1, 1), (-1, 1, 1)],  # -x
    [(1, 1, -1), (-1, 1, -1), (-1, 1, 1), (1, 1, 1)],  # +y
    [(-1, -1, -1), (1, -1, -1), (1, -1, 1), (-1, -1, 1)],  # -y
]


def box(center, size, material: int, tint=(1.0, 1.0, 1.0), rotation: np.ndarray | None = None,
        uv_offset=(0.0, 0.0), uv_angle: float = 0.0, bottom: bool = False,
        materials: dict[int, int] | None = None) -> Mesh:
    """An oriented box: ``center`` [3] m, ``size`` [3] m along its axes, ``rotation``
    [3 x 3] world-from-box. ``bottom`` = False leaves out the face nobody sees from above.
    ``materials`` maps a face index (0 = top, 1 = bottom, 2-5 = sides) to another material.
    """
    center = np.asarray(center, np.float64)
    half = np.asarray(size, np.float64) / 2
    rotation = np.eye(3) if rotation is None else np.asarray(rotation, np.float64)
    faces = []
    for index, signs in enumerate(_FACES):
        if index == 1 and not bottom:
            continue
        corners = center + (np.array(signs) * half) @ rotation.T
        mat = (materials or {}).get(index, material)
        faces.append(quad(corners, mat, tint, uv_offset, uv_angle))
    return concat(faces)


def beam(p0, p1, width: float, material: int, tint=(1.0, 1.0, 1.0), twist: float = 0.0) -> Mesh:
    """A square-section bar of ``width`` m from point ``p0`` to ``p1`` (ropes, columns, hooks)."""
    p0, p1 = np.asarray(p0, np.float64), np.asarray(p1, np.float64)
    axis = p1 - p0
    length = np.linalg.norm(axis)
    z = axis / length
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(twist), np.sin(twist)
    x, y = c * x + s * y, -s * x + c * y
    rotation = np.stack([x, y, z], axis=1)
    return box((p0 + p1) / 2, (width, width, length), material, tint, rotation, bottom=True)
