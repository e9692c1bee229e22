"""Surface materials from textures that ship inside scikit-image, with mipmaps.

Albedos are linear RGB in [0, 1]. Every material is a [T x T x 3] tile with a
physical texel size (m); the renderer picks the mip level whose texel matches a
pixel's footprint on the surface, so distant or low-resolution views are
filtered rather than aliased (aliasing is view-dependent and would hurt matching
in a way no real camera does).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
import skimage.data

TILE = 512  # px, every material tile is TILE x TILE
REMAP_ROW = 1024  # samples per row of the maps handed to cv2.remap
_HALVINGS = np.float32(0.5) ** np.arange(16, dtype=np.float32)  # 2^-level
_SIZES = (TILE >> np.arange(16)).astype(np.float32)  # tile size of each level, px

#: material name -> texel size in metres (so a 512 px tile covers 512 * texel m)
TEXEL_M: dict[str, float] = {
    "ground": 0.02, "dirt": 0.02, "gravel": 0.008, "grass": 0.012, "concrete": 0.03,
    "asphalt": 0.01, "paint": 0.01, "brick": 0.006, "corrugated": 0.01, "wood": 0.004,
    "hazard": 0.004,
    "steel": 0.003, "label": 0.003, "rebar": 0.004,
}
MATERIALS = tuple(TEXEL_M)
#: materials of the static site, whose contrast ``ground_contrast`` scales
SITE_MATERIALS = ("ground", "dirt", "gravel", "grass", "concrete", "asphalt", "brick", "corrugated",
                  "wood", "rebar", "paint")


def material_id(name: str) -> int:
    return MATERIALS.index(name)


def _gray(image: np.ndarray) -> np.ndarray:
    """An skimage image as [TILE x TILE] float32 linear intensity in [0, 1]."""
    if image.ndim == 3:
        image = cv2.cvtColor(image[..., :3], cv2.COLOR_RGB2GRAY)
    image = cv2.resize(image.astype(np.float32) / 255.0, (TILE, TILE), interpolation=cv2.INTER_AREA)
    return image ** 2.2  # sRGB-ish -> linear


def _normalised(gray: np.ndarray, mean: float, spread: float) -> np.ndarray:
    """Rescale to a given mean and standard deviation (textures differ wildly in contrast)."""
    return np.clip(mean + (gray - gray.mean()) * (spread / max(gray.std(), 1e-6)), 0.0, 1.0)


def _stripes(period_px: int, angle: str = "u") -> np.ndarray:
    """[TILE x TILE] in [0, 1]; the period divides TILE so the tile still wraps seamlessly."""
    u, v = np.meshgrid(np.arange(TILE), np.arange(TILE))
    coord = {"u": u, "v": v, "diag": u + v}[angle]
    return 0.5 + 0.5 * np.sin(2 * np.pi * coord / period_px).astype(np.float32)


def _tint(gray: np.ndarray, rgb) -> np.ndarray:
    return gray[..., None] * np.asarray(rgb, np.float32)


def _build(name: str) -> np.ndarray:
    gravel = _gray(skimage.data.gravel())
    if name in ("dirt", "ground"):
        return _tint(_normalised(gravel, 0.45, 0.12), (1.0, 0.78, 0.58))
    if name == "gravel":
        return _tint(_normalised(_gray(skimage.data.gravel()).T, 0.5, 0.15), (0.95, 0.93, 0.9))
    if name == "grass":
        return _tint(_normalised(_gray(skimage.data.grass()), 0.35, 0.1), (0.6, 0.85, 0.35))
    if name == "concrete":
        return _tint(_normalised(_gray(skimage.data.moon()), 0.55, 0.06), (0.95, 0.94, 0.9))
    if name == "asphalt":
        return _tint(_normalised(cv2.GaussianBlur(gravel, (0, 0), 1.5), 0.12, 0.03),
                     (0.95, 0.95, 1.0))
    if name == "paint":
        return _tint(_normalised(gravel, 0.8, 0.05), (1.0, 1.0, 0.95))
    if name == "brick":
        return _tint(_normalised(_gray(skimage.data.brick()), 0.4, 0.12), (1.0, 0.62, 0.48))
    if name == "corrugated":
        ridges = 0.55 + 0.45 * _stripes(32, "u")
        return _tint(_normalised(ridges * (0.7 + 0.6 * gravel), 0.5, 0.12), (1.0, 1.0, 1.0))
    if name == "wood":
        planks = np.where((np.arange(TILE) % 32) < 3, 0.35, 1.0)[:, None]  # plank gaps every 13 cm
        grain = _normalised(_gray(skimage.data.grass()).T, 0.55, 0.08)
        return _tint(grain * planks, (0.85, 0.65, 0.42))
    if name == "hazard":
        stripes = _stripes(64, "diag") > 0.5
        grime = _normalised(gravel, 0.9, 0.08)
        yellow = np.asarray((0.85, 0.6, 0.02), np.float32)
        return np.where(stripes[..., None], yellow, 0.03) * grime[..., None]
    if name == "steel":
        strands = 0.6 + 0.4 * _stripes(16, "diag")
        return _tint(strands * 0.25, (0.95, 0.97, 1.0))
    if name == "label":
        # a crate with stencilled print and labels: text, page scans and logo blocks
        page = _gray(skimage.data.page())
        text = _gray(skimage.data.text())
        blocks = (cv2.resize((skimage.data.checkerboard() > 127).astype(np.float32),
                             (TILE // 4, TILE // 4), interpolation=cv2.INTER_NEAREST))
        mix = np.minimum(page, text) * 1.0
        mix[: TILE // 4, : TILE // 4] = 0.05 + 0.8 * blocks
        rgb = _tint(_normalised(mix, 0.5, 0.3), (1.0, 0.95, 0.85))
        rgb[TILE // 2:, TILE // 2: TILE // 2 + 40] = (0.6, 0.05, 0.03)  # a red stripe
        return np.clip(rgb, 0.0, 1.0)
    if name == "rebar":
        bars = 0.3 + 0.7 * _stripes(12, "v")
        return _tint(bars * _normalised(gravel, 0.45, 0.1), (0.75, 0.42, 0.25))
    raise KeyError(name)


@dataclass(frozen=True)
class MaterialBank:
    """All materials and their mip levels packed in one atlas for OpenCV's ``remap``.

    atlas: [A x B x 3] uint16 linear albedo (x 65535); level l of material m is the
    [S_l x S_l] block at origin[m, l] = (x, y) px, S_l = TILE / 2^l, followed by one
    wrapped row and column so bilinear taps never leave the block.
    texel_m: [M] float32 texel size of level 0 (m).
    """

    atlas: np.ndarray
    origin: np.ndarray
    texel_m: np.ndarray
    levels: int

    def sample(self, material: np.ndarray, uv_m: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
        """Trilinear lookup: material [N] int, uv_m [N x 2] m, footprint_m [N] m per pixel
        -> [N x 3] float32 albedo."""
        n = len(material)
        if n == 0:
            return np.zeros((0, 3), np.float32)
        levels = self.levels
        inv_texel = (1.0 / self.texel_m)[material]
        lod = np.log2(np.maximum(footprint_m * inv_texel, np.float32(1e-6)))
        np.clip(lod, 0.0, levels - 1.001, out=lod)
        fine = lod.astype(np.int32)
        weight = (lod - fine)[:, None]
        # texel coordinates of both mip levels, sampled by one remap call; all float32
        scale = inv_texel * _HALVINGS[fine]
        size = _SIZES[fine]
        where = material * levels + fine  # row of (material, level) in the flat origin table
        row0 = self.origin.reshape(-1, 2)[:, 1]  # blocks are stacked: x origin is always 0
        xy = np.empty((2, n, 2), np.float32)
        for k in (0, 1):
            level_xy = xy[k]
            np.multiply(uv_m, scale[:, None], out=level_xy)
            level_xy -= 0.5  # texel centres sit at half-integer coordinates
            # wrap into [0, S); np.remainder is several times slower than this
            level_xy -= np.floor(level_xy * (1 / size)[:, None]) * size[:, None]
            level_xy[:, 1] += row0[where + k]
            scale *= 0.5
            size *= 0.5
        taps = self._remap(xy.reshape(-1, 2)).astype(np.float32)
        fine_rgb, coarse_rgb = taps[:n], taps[n:]
        coarse_rgb -= fine_rgb
        coarse_rgb *= weight
        fine_rgb += coarse_rgb
        fine_rgb *= 1 / 65535
        return fine_rgb

    def _remap(self, xy: np.ndarray) -> np.ndarray:
        """Bilinear taps of the atlas at [N x 2] px -> [N x 3] uint16."""
        # remap wants maps narrower than SHRT_MAX: fold the N samples into rows of 1024
        n = len(xy)
        folded = np.zeros((-(-n // REMAP_ROW) * REMAP_ROW, 2), np.float32)
        folded[:n] = xy
        out = cv2.remap(self.atlas, folded.reshape(-1, REMAP_ROW, 2), None, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(-1, 3)[:n]


@lru_cache(maxsize=4)
def material_bank(site_contrast: float = 1.0) -> MaterialBank:
    """All materials, the site's ones with their contrast scaled by ``site_contrast``."""
    levels = []
    for name in MATERIALS:
        tile = _build(name).astype(np.float32)
        if name in SITE_MATERIALS and site_contrast != 1.0:
            mean = tile.mean(axis=(0, 1), keepdims=True)
            tile = np.clip(mean + (tile - mean) * site_contrast, 0.0, 1.0)
        pyramid = [tile]
        while pyramid[-1].shape[0] > 4:
            size = pyramid[-1].shape[0] // 2
            pyramid.append(cv2.resize(pyramid[-1], (size, size), interpolation=cv2.INTER_AREA))
        levels.append(pyramid)
    n_levels = len(levels[0])
    rows = sum(TILE // 2**lv + 1 for lv in range(n_levels))
    atlas = np.zeros((rows * len(MATERIALS), TILE + 1, 3), np.uint16)
    origin = np.zeros((len(MATERIALS), n_levels, 2), np.float32)
    y = 0
    for m, pyramid in enumerate(levels):
        for lv, tile in enumerate(pyramid):
            size = tile.shape[0]
            wrapped = np.pad(tile, ((0, 1), (0, 1), (0, 0)), mode="wrap")
            atlas[y:y + size + 1, : size + 1] = np.round(wrapped * 65535)
            origin[m, lv] = (0, y)
            y += size + 1
    texel = np.array([TEXEL_M[n] for n in MATERIALS], np.float32)
    return MaterialBank(atlas, origin, texel, n_levels)


def _octave(rng, n: int, sigma_px: float) -> np.ndarray:
    octave = cv2.GaussianBlur(rng.standard_normal((n, n)).astype(np.float32), (0, 0), sigma_px,
                              borderType=cv2.BORDER_REFLECT)
    return octave / max(float(octave.std()), 1e-6)


def noise_field(rng: np.random.Generator, size_m: float, cell_m: float = 0.25) -> np.ndarray:
    """[N x N x 2] float32 fields over a ``size_m`` square, ``cell_m`` per cell.

    Channel 0: multiplicative albedo variation around 1, three octaves of smoothed noise
    (stains, tyre tracks, wet patches) that make tiled textures non-repeating.
    Channel 1: the weight in [0, 1] of gravel over dirt on the bare ground, so the two
    blend in irregular patches instead of tile-shaped ones.
    """
    n = int(np.ceil(size_m / cell_m))
    albedo = np.zeros((n, n), np.float32)
    for sigma_m, amplitude in ((12.0, 0.18), (3.0, 0.1), (0.75, 0.06), (0.3, 0.04)):
        albedo += amplitude * _octave(rng, n, sigma_m / cell_m)
    blend = _octave(rng, n, 10.0 / cell_m) + 0.3 * _octave(rng, n, 2.0 / cell_m)
    blend = np.clip(0.5 + 0.8 * blend, 0.0, 1.0)
    return np.stack([np.clip(1.0 + albedo, 0.4, 1.6), blend], axis=-1)
