"""The static construction site: ground tiles, roads, buildings under construction,
containers and material stacks. Everything the crane sees that does not move.

Heights are what makes it a parallax problem: slabs of 3.5 m storeys, columns and
stacked containers stand out of the ground plane while the camera flies 20-100 m
above it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colmask.synth.mesh import Mesh, beam, box, concat, quad
from colmask.synth.presets import SynthOptions
from colmask.synth.textures import material_id as mat

STOREY_M = 3.5
SLAB_M = 0.3
#: ISO container colours (linear RGB tints), a site always has a few of each
CONTAINER_TINTS = [(0.15, 0.25, 0.6), (0.6, 0.12, 0.08), (0.15, 0.4, 0.2), (0.8, 0.45, 0.1),
                   (0.5, 0.5, 0.5), (0.85, 0.85, 0.8)]


@dataclass(frozen=True)
class Site:
    """mesh: the whole static scene; on_site: [T] bool, False for the far surroundings
    (not sampled for ground truth); extent: (xmin, ymin, xmax, ymax) m of the site."""

    mesh: Mesh
    on_site: np.ndarray
    extent: tuple[float, float, float, float]


def _yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _tint(rng: np.random.Generator, spread: float = 0.08) -> np.ndarray:
    """A random brightness and colour variation around white."""
    return np.clip(rng.uniform(0.85, 1.15) * (1 + spread * rng.standard_normal(3)), 0.3, 1.6)


class _Placer:
    """Rejection sampling of object footprints (circles) that must not overlap."""

    def __init__(self, rng, extent, keep_out):
        self.rng, self.extent = rng, extent
        self.centres = np.array([c for c, _ in keep_out], np.float64).reshape(-1, 2)
        self.radii = np.array([r for _, r in keep_out], np.float64)

    def place(self, radius: float, tries: int = 200):
        xmin, ymin, xmax, ymax = self.extent
        for _ in range(tries):
            xy = self.rng.uniform((xmin + radius, ymin + radius), (xmax - radius, ymax - radius))
            if (np.hypot(*(self.centres - xy).T) > radius + self.radii).all():
                self.centres = np.vstack([self.centres, xy])
                self.radii = np.append(self.radii, radius)
                return xy
        return None


def _ground(rng, extent, tile_m, patches: int) -> list[Mesh]:
    """Bare ground (dirt blended with gravel by the renderer, one continuous texture frame),
    then rectangular laydown areas, concrete pads and grass strips lying on it."""
    xmin, ymin, xmax, ymax = extent
    tiles = []
    for x in np.arange(xmin, xmax, tile_m):
        for y in np.arange(ymin, ymax, tile_m):
            x1, y1 = x + tile_m, y + tile_m
            tiles.append(quad([(x, y, 0), (x1, y, 0), (x1, y1, 0), (x, y1, 0)], mat("ground"),
                              uv_offset=(x - xmin, y - ymin)))
    names = ["gravel", "concrete", "grass", "dirt"]
    for index in range(patches):
        w, d = rng.uniform(6.0, 24.0, 2)
        centre = rng.uniform((xmin, ymin), (xmax, ymax))
        rotation = _yaw(rng.uniform(0, np.pi))[:2, :2]
        local = np.array([[-w, -d], [w, -d], [w, d], [-w, d]]) / 2
        z = 0.008 + 0.0005 * (index % 8)  # overlapping patches must not z-fight
        corners = np.concatenate([centre + local @ rotation.T, np.full((4, 1), z)], axis=1)
        tiles.append(quad(corners, mat(names[index % len(names)]), _tint(rng, 0.05),
                          uv_offset=rng.uniform(0, 40, 2), uv_angle=rng.uniform(0, 2 * np.pi)))
    return tiles


def _surroundings(extent, reach_m: float = 400.0) -> list[Mesh]:
    """Four big fields around the site so every ray hits something."""
    xmin, ymin, xmax, ymax = extent
    big = [(xmin - reach_m, ymin - reach_m), (xmax + reach_m, ymax + reach_m)]
    (x0, y0), (x1, y1) = big
    rects = [(x0, y0, x1, ymin), (x0, ymax, x1, y1), (x0, ymin, xmin, ymax), (xmax, ymin, x1, ymax)]
    return [quad([(a, b, 0), (c, b, 0), (c, d, 0), (a, d, 0)], mat("grass"), (0.9, 0.95, 0.9))
            for a, b, c, d in rects]


def _roads(rng, extent, count) -> tuple[list[Mesh], list]:
    """Straight site roads across the site with dashed centre and solid edge lines."""
    xmin, ymin, xmax, ymax = extent
    meshes, keep_out = [], []
    width = 7.0
    for index in range(count):
        along_x = index % 2 == 0
        lo, hi = (ymin, ymax) if along_x else (xmin, xmax)
        centre = rng.uniform(lo + 0.25 * (hi - lo), lo + 0.75 * (hi - lo))
        a0, a1 = (xmin, xmax) if along_x else (ymin, ymax)
        z = 0.02 + 0.005 * index  # crossing roads must not z-fight

        def strip(c, w, s0, s1, z, material, along_x=along_x):
            if along_x:
                return quad([(s0, c - w / 2, z), (s1, c - w / 2, z), (s1, c + w / 2, z),
                             (s0, c + w / 2, z)], material, uv_offset=rng.uniform(0, 40, 2))
            return quad([(c - w / 2, s0, z), (c + w / 2, s0, z), (c + w / 2, s1, z),
                         (c - w / 2, s1, z)], material, uv_offset=rng.uniform(0, 40, 2))

        meshes.append(strip(centre, width, a0, a1, z, mat("asphalt")))
        for side in (-1, 1):
            meshes.append(strip(centre + side * (width / 2 - 0.3), 0.15, a0, a1, z + 0.004,
                                mat("paint")))
        for s0 in np.arange(a0 + rng.uniform(0, 6), a1 - 3, 9.0):
            meshes.append(strip(centre, 0.15, s0, s0 + 3.0, z + 0.004, mat("paint")))
        for s in np.arange(a0, a1, width):  # keep-out circles along the road
            xy = np.array([s, centre]) if along_x else np.array([centre, s])
            keep_out.append((xy, width * 0.75))
    return meshes, keep_out


def _building(rng, xy, size, floors) -> list[Mesh]:
    """Stacked slabs on columns; upper storeys step back, the top one is half built."""
    rotation = _yaw(rng.uniform(0, np.pi))
    tint = _tint(rng, 0.03)
    parts = [box((*xy, SLAB_M / 2), (size[0] + 1, size[1] + 1, SLAB_M), mat("concrete"), tint,
                 rotation, uv_offset=rng.uniform(0, 40, 2))]
    w, d = size
    for floor in range(floors):
        if floor > 0 and rng.random() < 0.5:  # stepped floors
            w, d = w * rng.uniform(0.6, 0.9), d * rng.uniform(0.6, 0.9)
        z0 = SLAB_M + floor * STOREY_M
        nx, ny = max(2, int(w / 5) + 1), max(2, int(d / 5) + 1)
        for cx in np.linspace(-w / 2 + 0.3, w / 2 - 0.3, nx):
            for cy in np.linspace(-d / 2 + 0.3, d / 2 - 0.3, ny):
                p = np.array([*xy, 0]) + rotation @ np.array([cx, cy, 0])
                parts.append(beam(p + [0, 0, z0], p + [0, 0, z0 + STOREY_M - SLAB_M], 0.45,
                                  mat("concrete"), tint * 0.92))
        if floor < floors - 1 or rng.random() < 0.6:  # the top storey may lack its slab yet
            top = z0 + STOREY_M - SLAB_M / 2
            materials = {k: mat("concrete") for k in range(1, 6)}
            parts.append(box((*xy, top), (w, d, SLAB_M), mat("concrete"), tint, rotation,
                             uv_offset=rng.uniform(0, 40, 2), materials=materials))
            if floor == floors - 1:  # formwork panels and rebar lying on the roof
                for _ in range(rng.integers(1, 4)):
                    local = rng.uniform((-w / 3, -d / 3), (w / 3, d / 3))
                    p = np.array([*xy, 0]) + rotation @ np.array([*local, 0])
                    parts.append(box(p + [0, 0, top + 0.3], (2.4, 1.2, 0.3),
                                     mat(rng.choice(["wood", "rebar"])), _tint(rng),
                                     rotation @ _yaw(rng.uniform(0, np.pi))))
        if floor < 2 and rng.random() < 0.7:  # brick infill on some lower facades
            for sign in (-1, 1):
                p = np.array([*xy, 0]) + rotation @ np.array([0, sign * (d / 2 - 0.15), 0])
                parts.append(box(p + [0, 0, z0 + 1.4], (w * 0.8, 0.3, 2.8), mat("brick"),
                                 _tint(rng, 0.05), rotation, uv_offset=rng.uniform(0, 40, 2)))
    return parts


def _containers(rng, placer, count) -> list[Mesh]:
    parts = []
    for _ in range(count):
        xy = placer.place(3.4)
        if xy is None:
            break
        rotation = _yaw(rng.uniform(0, np.pi))
        levels = 2 if rng.random() < 0.3 else 1
        for level in range(levels):
            tint = np.asarray(CONTAINER_TINTS[rng.integers(len(CONTAINER_TINTS))]) * _tint(rng)
            parts.append(box((*xy, 1.295 + 2.59 * level), (6.06, 2.44, 2.59), mat("corrugated"),
                             tint, rotation, uv_offset=rng.uniform(0, 40, 2)))
    return parts


def _stacks(rng, placer, count) -> list[Mesh]:
    """Pallets of bricks, rebar bundles and formwork stacks."""
    parts = []
    for _ in range(count):
        xy = placer.place(3.0)
        if xy is None:
            break
        rotation = _yaw(rng.uniform(0, np.pi))
        kind = rng.integers(3)
        if kind == 0:  # a block of brick pallets
            for i in range(rng.integers(2, 5)):
                for j in range(rng.integers(1, 3)):
                    p = np.array([*xy, 0]) + rotation @ np.array([i * 1.4 - 2, j * 1.2 - 0.6, 0])
                    parts.append(box(p + [0, 0, 0.075], (1.2, 1.0, 0.15), mat("wood"), _tint(rng),
                                     rotation))
                    parts.append(box(p + [0, 0, 0.15 + 0.4], (1.1, 0.9, 0.8), mat("brick"),
                                     _tint(rng), rotation, uv_offset=rng.uniform(0, 40, 2)))
        elif kind == 1:  # rebar bundles
            for i in range(rng.integers(2, 6)):
                p = np.array([*xy, 0]) + rotation @ np.array([0, i * 0.7 - 1.5, 0])
                parts.append(box(p + [0, 0, 0.2], (6.0, 0.5, 0.4), mat("rebar"), _tint(rng),
                                 rotation @ _yaw(rng.normal(0, 0.05))))
        else:  # formwork panels
            height = rng.uniform(0.4, 1.5)
            parts.append(box((*xy, height / 2), (2.5, 1.3, height), mat("wood"), _tint(rng),
                             rotation, uv_offset=rng.uniform(0, 40, 2)))
    return parts


def _debris(rng, placer, count) -> list[Mesh]:
    """Boards, sheets, pipes and crates scattered over the ground: small corners and edges
    at every scale, as on any real site."""
    kinds = [("wood", (0.2, 2.4), (0.1, 0.3), 0.05), ("concrete", (0.5, 2.0), (0.5, 2.0), 0.15),
             ("steel", (1.0, 4.0), (0.1, 0.2), 0.1), ("corrugated", (1.0, 2.5), (0.8, 1.2), 0.03),
             ("label", (0.6, 1.2), (0.6, 1.2), 0.6), ("paint", (0.3, 0.6), (0.3, 0.6), 0.7)]
    parts = []
    for _ in range(count):
        name, length, width, height = kinds[rng.integers(len(kinds))]
        size = (rng.uniform(*length), rng.uniform(*width), height * rng.uniform(0.7, 1.3))
        xy = placer.place(float(np.hypot(size[0], size[1])) / 2, tries=5)
        if xy is None:
            continue
        parts.append(box((*xy, size[2] / 2), size, mat(name), _tint(rng, 0.15),
                         _yaw(rng.uniform(0, np.pi)), uv_offset=rng.uniform(0, 40, 2)))
    return parts


def build_site(options: SynthOptions, rng: np.random.Generator, footprint: np.ndarray) -> Site:
    """The site around ``footprint`` (xmin, ymin, xmax, ymax) m, the ground the camera sees."""
    margin, tile = options.site_margin_m, options.tile_m
    lo = np.floor((footprint[:2] - margin) / tile) * tile
    hi = np.ceil((footprint[2:] + margin) / tile) * tile
    extent = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))

    area = (extent[2] - extent[0]) * (extent[3] - extent[1])
    on_site = _ground(rng, extent, tile, patches=int(area / 400))
    roads, keep_out = _roads(rng, extent, options.roads)
    on_site += roads
    # the tower crane's own foundation keeps the slewing axis clear
    placer = _Placer(rng, extent, keep_out + [(np.zeros(2), 6.0)])
    for _ in range(options.buildings):
        size = rng.uniform(10.0, 22.0, 2)
        xy = placer.place(float(np.hypot(*size)) / 2 + 1)
        if xy is not None:
            on_site += _building(rng, xy, size, int(rng.integers(1, options.max_floors + 1)))
    on_site += _containers(rng, placer, options.containers)
    on_site += _stacks(rng, placer, options.stacks)
    on_site += _debris(rng, placer, int(options.debris_per_100m2 * area / 100))
    site = concat(on_site)
    far = concat(_surroundings(extent))
    mesh = concat([site, far])
    flags = np.concatenate([np.ones(len(site), bool), np.zeros(len(far), bool)])
    return Site(mesh, flags, extent)
