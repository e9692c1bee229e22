"""Ray casting with Open3D's RaycastingScene (CPU, headless) and Lambert shading.

The static site and the frame's occluders are two separate scenes: casting the
same rays into both gives the scene depth *without* occluders and, where the
occluder is nearer, the occluder mask, exactly as the renderer decided it
(one ray per pixel centre, no anti-aliasing, so image and mask agree).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from colmask.synth.mesh import Mesh
from colmask.synth.textures import MaterialBank

INVALID = o3d.t.geometry.RaycastingScene.INVALID_ID
#: direction toward the sun (azimuth 135 deg, elevation 50 deg); sky light is the ambient term
SUN = np.array([np.cos(np.radians(50)) * np.cos(np.radians(135)),
                np.cos(np.radians(50)) * np.sin(np.radians(135)), np.sin(np.radians(50))])
AMBIENT, DIRECT = 0.35, 0.75


@dataclass(frozen=True)
class Frame:
    """One rendered frame: radiance [H x W x 3] float32 linear; depth [H x W] float32 scene
    z-depth in m without occluders (0 = no hit); occluder [H x W] bool, True where the ray
    hit an occluder before the scene."""

    radiance: np.ndarray
    depth: np.ndarray
    occluder: np.ndarray


def _scene(mesh: Mesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    return scene


class Renderer:
    """Renders a fixed site from any pose; ``k``: [3 x 3] intrinsics, images ``width`` x
    ``height`` px; ``noise``: [N x N] albedo variation over the site, ``noise_cell_m`` per cell,
    anchored at ``noise_origin`` (x, y) m."""

    def __init__(self, site: Mesh, bank: MaterialBank, k: np.ndarray, width: int, height: int,
                 noise: np.ndarray, noise_origin, noise_cell_m: float, shadows: bool = True):
        self.site, self.bank, self.k = site, bank, k
        self.width, self.height = width, height
        self.noise, self.noise_cell_m = noise, noise_cell_m
        self.noise_origin = np.asarray(noise_origin, np.float32)
        self.shadows = shadows
        self.scene = _scene(site)
        self.site_normals = site.normals.astype(np.float32)
        # rays through pixel centres (col + 0.5, row + 0.5); z = 1, so t_hit is the z-depth
        cols, rows = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
        self.rays_in_cam = np.stack(
            [(cols - k[0, 2]) / k[0, 0], (rows - k[1, 2]) / k[1, 1], np.ones_like(cols)], axis=-1
        ).reshape(-1, 3).astype(np.float32)

    def render(self, rotation: np.ndarray, translation: np.ndarray,
               occluders: Mesh | None) -> Frame:
        """rotation [3 x 3], translation [3]: cam_from_world of this frame."""
        centre = -rotation.T @ translation
        dirs = self.rays_in_cam @ rotation.astype(np.float32)  # world directions, R^T d per row
        rays = np.concatenate([np.broadcast_to(centre.astype(np.float32), dirs.shape), dirs], 1)
        hits = self.scene.cast_rays(o3d.core.Tensor(rays))
        depth = hits["t_hit"].numpy()
        prim = hits["primitive_ids"].numpy()
        hit = prim != INVALID
        radiance = np.zeros((len(rays), 3), np.float32)
        radiance[hit] = self._shade(self.site, self.site_normals, prim[hit],
                                    hits["primitive_uvs"].numpy()[hit], centre, dirs[hit],
                                    depth[hit], world_noise=True)
        occluder = np.zeros(len(rays), bool)
        if occluders is not None and len(occluders):
            occ = _scene(occluders).cast_rays(o3d.core.Tensor(rays))
            occ_prim = occ["primitive_ids"].numpy()
            occ_depth = occ["t_hit"].numpy()
            occluder = (occ_prim != INVALID) & (~hit | (occ_depth < depth))
            radiance[occluder] = self._shade(
                occluders, occluders.normals.astype(np.float32), occ_prim[occluder],
                occ["primitive_uvs"].numpy()[occluder], centre, dirs[occluder],
                occ_depth[occluder], world_noise=False,
            )
        shape = (self.height, self.width)
        return Frame(radiance.reshape(*shape, 3), np.where(hit, depth, 0).reshape(shape)
                     .astype(np.float32), occluder.reshape(shape))

    def _shade(self, mesh: Mesh, normals, prim, bary, centre, dirs, depth, world_noise):
        """Albedo x (sky + sun Lambert) for N hits: prim [N], bary [N x 2] (Open3D's (u, v):
        point = (1 - u - v) a + u b + v c), dirs [N x 3] ray directions, depth [N] m."""
        uv_corners = mesh.uvs[prim]
        a = bary[:, :1]
        b = bary[:, 1:]
        uv = (1 - a - b) * uv_corners[:, 0] + a * uv_corners[:, 1] + b * uv_corners[:, 2]
        footprint = depth / self.k[0, 0]  # metres one pixel covers, head-on
        albedo = self.bank.sample(mesh.material[prim].astype(np.int64), uv, footprint)
        albedo *= mesh.tint[prim]
        points = centre.astype(np.float32) + dirs * depth[:, None]
        if world_noise:
            albedo *= self._noise_at(points)[:, None]
        n = normals[prim]
        facing = np.einsum("ij,ij->i", n, dirs)
        n = np.where(facing[:, None] > 0, -n, n)  # two-sided faces
        lambert = np.clip(n @ SUN.astype(np.float32), 0.0, None)
        if world_noise and self.shadows:
            lit = np.flatnonzero(lambert > 0)
            origins = points[lit] + n[lit] * 0.02
            shadow_rays = np.concatenate(
                [origins, np.broadcast_to(SUN.astype(np.float32), origins.shape)], 1)
            blocked = self.scene.test_occlusions(o3d.core.Tensor(shadow_rays)).numpy()
            lambert[lit[blocked]] = 0.0
        return albedo * (AMBIENT + DIRECT * lambert)[:, None]

    def _noise_at(self, points: np.ndarray) -> np.ndarray:
        """Bilinear lookup of the site noise at [N x 3] points; walls use a skewed (x, y)
        so their noise changes with height too."""
        xy = points[:, :2] + points[:, 2:3] * np.array([0.5, 0.3], np.float32)
        grid = (xy - self.noise_origin) / self.noise_cell_m
        n = self.noise.shape[0]
        grid = np.clip(grid, 0, n - 1.001)
        base = np.floor(grid).astype(np.int64)
        f = (grid - base).astype(np.float32)
        x0, y0 = base[:, 0], base[:, 1]
        v00, v01 = self.noise[y0, x0], self.noise[y0, x0 + 1]
        v10, v11 = self.noise[y0 + 1, x0], self.noise[y0 + 1, x0 + 1]
        top = v00 + (v01 - v00) * f[:, 0]
        return top + (v10 + (v11 - v10) * f[:, 0] - top) * f[:, 1]
