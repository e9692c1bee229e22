"""The camera body: exposure drift, vignetting, sensor noise, the black frame border,
the on-screen timestamp and JPEG compression."""

from __future__ import annotations

import datetime as dt

import cv2
import numpy as np

#: linear radiance that maps to mid grey before the exposure drift
EXPOSURE = 0.9
#: capture start shown by the timestamp overlay
START = dt.datetime(2024, 5, 14, 9, 30, 0)


def camera_mask(width: int, height: int, border_px: tuple[int, int], corner_px: int) -> np.ndarray:
    """[H x W] bool, True = the frame border (black): a rounded rectangle is kept clear,
    inset by ``border_px`` = (left/right, top/bottom) px."""
    bx, by = border_px
    valid = np.zeros((height, width), np.uint8)
    x0, y0, x1, y1 = bx, by, width - 1 - bx, height - 1 - by
    r = max(0, min(corner_px, (x1 - x0) // 2, (y1 - y0) // 2))
    cv2.rectangle(valid, (x0 + r, y0), (x1 - r, y1), 1, -1)
    cv2.rectangle(valid, (x0, y0 + r), (x1, y1 - r), 1, -1)
    for cx, cy in ((x0 + r, y0 + r), (x1 - r, y0 + r), (x0 + r, y1 - r), (x1 - r, y1 - r)):
        cv2.circle(valid, (cx, cy), r, 1, -1)
    return valid == 0


def vignette(width: int, height: int, strength: float) -> np.ndarray:
    """[H x W] float32 gain, 1 at the centre, 1 - ``strength`` in the corners (cos^4-like)."""
    cols, rows = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    r2 = ((cols - width / 2) ** 2 + (rows - height / 2) ** 2) / (width**2 / 4 + height**2 / 4)
    return (1.0 - strength * r2 ** 1.5).astype(np.float32)


def exposure_gains(rng: np.random.Generator, frames: int, drift: float) -> np.ndarray:
    """[frames] slowly drifting auto-exposure gain around 1 (a random walk, re-centred)."""
    walk = np.cumsum(rng.standard_normal(frames)) * drift / np.sqrt(max(frames, 1) / 4)
    return np.exp(walk - walk.mean()).astype(np.float32)


class SensorNoise:
    """Unit Gaussian noise for a sequence of frames of ``size`` samples each.

    Drawing fresh normals per frame costs more than shading it, so one pool of twice
    the frame size is drawn once and every frame reads it from its own random offset:
    still independent-looking, still deterministic per seed.
    """

    def __init__(self, rng: np.random.Generator, size: int):
        self.rng, self.size = rng, size
        self.pool = rng.standard_normal(2 * size, dtype=np.float32)

    def frame(self) -> np.ndarray:
        start = int(self.rng.integers(0, self.size))
        return self.pool[start:start + self.size]


def develop(radiance: np.ndarray, gain: float, vignetting: np.ndarray, noise_sigma: float,
            noise: np.ndarray) -> np.ndarray:
    """[H x W x 3] linear radiance -> [H x W x 3] uint8 sRGB-like RGB with shot/read noise;
    ``noise``: H*W*3 unit normals (:class:`SensorNoise`)."""
    signal = radiance * (gain * EXPOSURE) * vignetting[..., None]
    # noise std = noise_sigma at mid grey (0.2 linear), growing with the signal (shot noise)
    sigma = noise_sigma * np.sqrt((np.clip(signal, 0, None) + 0.02) / 0.22)
    signal += sigma * noise.reshape(signal.shape)
    # gamma through a 16-bit lookup table: a power per sample costs more than the render
    index = (np.clip(signal, 0.0, 1.0) * 65535 + 0.5).astype(np.uint16)
    return _GAMMA[index]


_GAMMA = np.round(255.0 * np.linspace(0.0, 1.0, 65536) ** (1 / 2.2)).astype(np.uint8)


def timestamp(image: np.ndarray, time_s: float, origin: tuple[int, int]) -> tuple[int, ...]:
    """Burn a date/time plate into [H x W x 3] uint8 ``image`` (in place) at ``origin`` = the
    plate's bottom-left (x, y) px. Returns the plate box (x0, y0, x1, y1), end-exclusive."""
    height, width = image.shape[:2]
    text = (START + dt.timedelta(seconds=float(time_s))).strftime("%Y-%m-%d %H:%M:%S")
    scale = max(width / 1400, 0.25)
    thickness = max(1, round(width / 900))
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    pad = max(2, round(width / 300))
    x0, y1 = origin
    x1, y0 = min(width, x0 + tw + 2 * pad), max(0, y1 - th - base - 2 * pad)
    image[y0:y1, x0:x1] = 40  # dark, but brighter than the border threshold
    cv2.putText(image, text, (x0 + pad, y1 - pad - base), cv2.FONT_HERSHEY_SIMPLEX, scale,
                (235, 235, 235), thickness, cv2.LINE_AA)
    return x0, y0, x1, y1


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    ok, buffer = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                              [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buffer.tobytes()
