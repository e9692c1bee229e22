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

#: material name -> texel size in metres (so a 512 px tile covers 512 * texel m)
TEXEL_M: dict[str, float] = {
    "dirt": 0.02, "gravel": 0.008, "grass": 0.012, "concrete": 0.03, "asphalt": 0.01,
    "paint": 0.01, "brick": 0.006, "corrugated": 0.01, "wood": 0.004, "hazard": 0.004,
    "steel": 0.003, "label": 0.003, "rebar": 0.004,
}
MATERIALS = tuple(TEXEL_M)
#: materials of the static site, whose contrast ``ground_contrast`` scales
SITE_MATERIALS = ("dirt", "gravel", "grass", "concrete", "asphalt", "brick", "corrugated",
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
    if name == "dirt":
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
    """levels[l]: [M x S_l x S_l x 3] float32 linear albedo, S_l = TILE / 2^l;
    texel_m: [M] float32 texel size of level 0 (m)."""

    levels: tuple[np.ndarray, ...]
    texel_m: np.ndarray

    def sample(self, material: np.ndarray, uv_m: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
        """Trilinear lookup: material [N] int, uv_m [N x 2] m, footprint_m [N] m per pixel
        -> [N x 3] float32 albedo."""
        texel = self.texel_m[material]
        lod = np.log2(np.maximum(footprint_m / texel, 1e-6))
        lod = np.clip(lod, 0.0, len(self.levels) - 1.001).astype(np.float32)
        level0 = lod.astype(np.int32)
        weight = (lod - level0)[:, None]
        out = np.empty((len(material), 3), np.float32)
        for level in np.unique(level0):
            sel = np.flatnonzero(level0 == level)
            u = uv_m[sel] / texel[sel, None]
            fine = _bilinear(self.levels[level], material[sel], u / 2.0**level)
            coarse = _bilinear(self.levels[level + 1], material[sel], u / 2.0 ** (level + 1))
            out[sel] = fine + (coarse - fine) * weight[sel]
        return out


def _bilinear(level: np.ndarray, material: np.ndarray, texel_uv: np.ndarray) -> np.ndarray:
    """Wrap-around bilinear sampling of [M x S x S x 3] at texel coordinates [N x 2]."""
    size = level.shape[1]
    flat = level.reshape(-1, 3)
    xy = texel_uv - 0.5  # texel centres sit at half-integer coordinates
    base = np.floor(xy)
    frac = (xy - base).astype(np.float32)
    x0 = base[:, 0].astype(np.int64) % size
    y0 = base[:, 1].astype(np.int64) % size
    x1, y1 = (x0 + 1) % size, (y0 + 1) % size
    row0, row1 = (material * size + y0) * size, (material * size + y1) * size
    fx, fy = frac[:, :1], frac[:, 1:]
    top = flat[row0 + x0] * (1 - fx) + flat[row0 + x1] * fx
    bottom = flat[row1 + x0] * (1 - fx) + flat[row1 + x1] * fx
    return top * (1 - fy) + bottom * fy


@lru_cache(maxsize=4)
def material_bank(site_contrast: float = 1.0) -> MaterialBank:
    """All materials, the site's ones with their contrast scaled by ``site_contrast``."""
    tiles = []
    for name in MATERIALS:
        tile = _build(name).astype(np.float32)
        if name in SITE_MATERIALS and site_contrast != 1.0:
            mean = tile.mean(axis=(0, 1), keepdims=True)
            tile = np.clip(mean + (tile - mean) * site_contrast, 0.0, 1.0)
        tiles.append(tile)
    levels = [np.stack(tiles)]
    while levels[-1].shape[1] > 4:
        size = levels[-1].shape[1] // 2
        levels.append(np.stack(
            [cv2.resize(t, (size, size), interpolation=cv2.INTER_AREA) for t in levels[-1]]
        ))
    texel = np.array([TEXEL_M[n] for n in MATERIALS], np.float32)
    return MaterialBank(tuple(np.ascontiguousarray(lv) for lv in levels), texel)


def noise_field(rng: np.random.Generator, size_m: float, cell_m: float = 0.25) -> np.ndarray:
    """[N x N] float32 multiplicative albedo variation around 1 over a ``size_m`` square:
    three octaves of smoothed noise (stains, tyre tracks, wet patches) that make tiled
    textures non-repeating."""
    n = int(np.ceil(size_m / cell_m))
    field = np.zeros((n, n), np.float32)
    for sigma_m, amplitude in ((12.0, 0.18), (3.0, 0.1), (0.75, 0.05)):
        octave = cv2.GaussianBlur(rng.standard_normal((n, n)).astype(np.float32), (0, 0),
                                  sigma_m / cell_m, borderType=cv2.BORDER_REFLECT)
        field += amplitude * octave / max(float(octave.std()), 1e-6)
    return np.clip(1.0 + field, 0.4, 1.6)
