"""Ray casting with Open3D's RaycastingScene (CPU, headless) and Lambert shading.

The static site and the frame's occluders are two separate scenes: casting the
same rays into both gives the scene depth *without* occluders and, where the
occluder is nearer, the occluder mask, exactly as the renderer decided it
(one ray per pixel centre, no anti-aliasing, so image and mask agree).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from colmask.synth.mesh import Mesh
from colmask.synth.textures import MaterialBank, material_id

INVALID = o3d.t.geometry.RaycastingScene.INVALID_ID
#: direction toward the sun (azimuth 135 deg, elevation 50 deg); sky light is the ambient term
SUN = np.float32([np.cos(np.radians(50)) * np.cos(np.radians(135)),
                np.cos(np.radians(50)) * np.sin(np.radians(135)), np.sin(np.radians(50))])
AMBIENT, DIRECT = 0.35, 0.75
GROUND, GRAVEL = material_id("ground"), material_id("gravel")
GRAVEL_UV_ROTATION = np.float32([[np.cos(1.1), np.sin(1.1)], [-np.sin(1.1), np.cos(1.1)]])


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


class _Surfaces:
    """Per-triangle shading terms, precomputed so each pixel needs one gather of each.

    Every visible face of the site and the rig faces the camera (closed boxes; ground,
    roads and paint face up), so one-sided Lambert with the stored normal is exact.
    uv: [T x 6] float32, corner-0 uv and the two edge vectors (m); lit / shaded: [T x 3]
    tint x (sky + sun) and tint x sky; sunny: [T] bool, faces the sun at all.
    """

    def __init__(self, mesh: Mesh):
        uvs = mesh.uvs.astype(np.float32)
        self.uv = np.concatenate([uvs[:, 0], uvs[:, 1] - uvs[:, 0], uvs[:, 2] - uvs[:, 0]], 1)
        self.material = mesh.material.astype(np.int32)
        self.normals = mesh.normals.astype(np.float32)
        lambert = np.clip(self.normals @ SUN, 0.0, None).astype(np.float32)
        self.lit = mesh.tint * (AMBIENT + DIRECT * lambert)[:, None]
        self.shaded = mesh.tint * AMBIENT
        self.sunny = lambert > 0


class Renderer:
    """Renders a fixed site from any pose; ``k``: [3 x 3] intrinsics, images ``width`` x
    ``height`` px; ``noise``: [N x N x 2] fields over the site (textures.noise_field),
    ``noise_cell_m`` per cell, anchored at ``noise_origin`` (x, y) m."""

    def __init__(self, site: Mesh, bank: MaterialBank, k: np.ndarray, width: int, height: int,
                 noise: np.ndarray, noise_origin, noise_cell_m: float, shadows: bool = True):
        self.site, self.bank, self.k = site, bank, k
        self.width, self.height = width, height
        self.noise, self.noise_cell_m = noise.astype(np.float32), noise_cell_m
        self.noise_origin = np.asarray(noise_origin, np.float32)
        self.shadows = shadows
        # numpy releases the GIL inside its loops, so shading two halves of the frame in two
        # threads uses both cores; pixels are independent, so the output does not change
        self.threads = max(1, min(4, len(os.sched_getaffinity(0))))
        self.pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        self.scene = _scene(site)
        self.surfaces = _Surfaces(site)
        # rays through pixel centres (col + 0.5, row + 0.5); z = 1, so t_hit is the z-depth
        cols, rows = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
        self.rays_in_cam = np.stack(
            [(cols - k[0, 2]) / k[0, 0], (rows - k[1, 2]) / k[1, 1], np.ones_like(cols)], axis=-1
        ).reshape(-1, 3).astype(np.float32)

    def rays(self, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
        """[H*W x 6] float32 Open3D rays (origin, direction) of cam_from_world
        (rotation [3 x 3], translation [3]), row-major pixel order."""
        # cv2.transform applies the 3 x 3 world_from_cam = R^T to every ray, SIMD and threaded
        dirs = cv2.transform(self.rays_in_cam[:, None], rotation.T.astype(np.float32))[:, 0]
        centre = np.broadcast_to((-rotation.T @ translation).astype(np.float32), dirs.shape)
        return np.hstack([centre, dirs])

    def render(self, rotation: np.ndarray, translation: np.ndarray,
               occluders: Mesh | None) -> Frame:
        """rotation [3 x 3], translation [3]: cam_from_world of this frame."""
        rays = self.rays(rotation, translation)
        hits = self.scene.cast_rays(o3d.core.Tensor(rays))
        depth = hits["t_hit"].numpy()
        prim = hits["primitive_ids"].numpy()
        hit = prim != INVALID
        every = bool(hit.all())  # the surroundings usually catch every ray: skip the masking
        radiance = np.zeros((len(rays), 3), np.float32)
        sel = slice(None) if every else hit
        radiance[sel] = self._shade_parallel(self.surfaces, prim[sel],
                                             hits["primitive_uvs"].numpy()[sel], rays[sel],
                                             depth[sel], site=True)
        occluder = np.zeros(len(rays), bool)
        if occluders is not None and len(occluders):
            occ = _scene(occluders).cast_rays(o3d.core.Tensor(rays))
            occ_prim = occ["primitive_ids"].numpy()
            occ_depth = occ["t_hit"].numpy()
            occluder = (occ_prim != INVALID) & (~hit | (occ_depth < depth))
            radiance[occluder] = self._shade(
                _Surfaces(occluders), occ_prim[occluder], occ["primitive_uvs"].numpy()[occluder],
                rays[occluder], occ_depth[occluder], site=False,
            )
        shape = (self.height, self.width)
        if not every:
            depth = np.where(hit, depth, 0)
        return Frame(radiance.reshape(*shape, 3), depth.reshape(shape).astype(np.float32),
                     occluder.reshape(shape))

    def _shade_parallel(self, surfaces: _Surfaces, prim, bary, rays, depth, site: bool):
        """:meth:`_shade` in ``self.threads`` contiguous chunks."""
        n = len(prim)
        if self.pool is None or n < 20000:
            return self._shade(surfaces, prim, bary, rays, depth, site)
        bounds = np.linspace(0, n, self.threads + 1).astype(int)
        jobs = [self.pool.submit(self._shade, surfaces, prim[a:b], bary[a:b], rays[a:b],
                                 depth[a:b], site)
                for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        return np.concatenate([job.result() for job in jobs])

    def _shade(self, surfaces: _Surfaces, prim, bary, rays, depth, site: bool):
        """Albedo x (sky + sun Lambert) for N hits: prim [N], bary [N x 2] (Open3D's (u, v):
        point = (1 - u - v) a + u b + v c), rays [N x 6], depth [N] m."""
        uv = surfaces.uv[prim]
        uv = uv[:, :2] + uv[:, 2:4] * bary[:, :1] + uv[:, 4:] * bary[:, 1:]
        footprint = depth * np.float32(1 / self.k[0, 0])  # metres one pixel covers, head-on
        albedo = self.bank.sample(surfaces.material[prim], uv, footprint)
        if not site:
            return albedo * surfaces.lit[prim]
        points = rays[:, :3] + rays[:, 3:] * depth[:, None]
        fields = self._noise_at(points)
        ground = np.flatnonzero(surfaces.material[prim] == GROUND)
        if len(ground):
            # bare ground: dirt blended with gravel, whose texture runs at another angle
            # and offset so the two repeat patterns never line up
            u, v = uv[ground, 0], uv[ground, 1]
            (c, s), (ms, c2) = GRAVEL_UV_ROTATION
            gravel_uv = np.stack([u * c + v * ms + 17.0, u * s + v * c2 + 17.0], axis=1)
            gravel = self.bank.sample(np.full(len(ground), GRAVEL, np.int32), gravel_uv,
                                      footprint[ground])
            weight = fields[ground, 1:]
            albedo[ground] += (gravel - albedo[ground]) * weight
        albedo *= fields[:, :1]
        light = surfaces.lit[prim]
        if self.shadows:
            lit = np.flatnonzero(surfaces.sunny[prim])
            shadow_rays = np.empty((len(lit), 6), np.float32)
            # start 2 cm off the surface so a ray does not hit its own triangle
            if len(lit) == len(prim):
                np.multiply(surfaces.normals[prim], np.float32(0.02), out=shadow_rays[:, :3])
                shadow_rays[:, :3] += points
            else:
                shadow_rays[:, :3] = points[lit] + surfaces.normals[prim[lit]] * 0.02
            shadow_rays[:, 3:] = SUN
            blocked = lit[self.scene.test_occlusions(o3d.core.Tensor(shadow_rays)).numpy()]
            light[blocked] = surfaces.shaded[prim[blocked]]
        return albedo * light

    def _noise_at(self, points: np.ndarray) -> np.ndarray:
        """[N x 2] bilinear lookup of the site fields (albedo noise, ground blend) at
        [N x 3] points; walls use a skewed (x, y) so their noise changes with height too."""
        xy = points[:, :2] + points[:, 2:3] * np.array([0.5, 0.3], np.float32)
        grid = (xy - self.noise_origin) * np.float32(1 / self.noise_cell_m)
        n = len(grid)
        folded = np.zeros((-(-n // 1024) * 1024, 2), np.float32)
        folded[:n] = grid
        values = cv2.remap(self.noise, folded.reshape(-1, 1024, 2), None, cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REFLECT)
        return values.reshape(-1, 2)[:n]
