"""Contact sheets of a synthetic sequence with its ground truth overlaid (docs figures)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from colmask.files import write_image
from colmask.images import read_image
from colmask.io.binary import read_json
from colmask.io.mask_files import CAMERA_MASK, colmap_mask_name, read_mask


def overlay(seq: Path, name: str) -> np.ndarray:
    """[H x W x 3] uint8 RGB frame ``name`` with the GT occluder mask tinted red and the
    frame border tinted blue."""
    image = read_image(seq / "images" / name).astype(np.float32)
    border = ~read_mask(seq / "gt" / CAMERA_MASK)
    invalid = ~read_mask(seq / "gt" / "masks" / colmap_mask_name(name))
    occluder = invalid & ~border
    image[occluder] = 0.45 * image[occluder] + 0.55 * np.array([255, 40, 40])
    image[border] = 0.5 * image[border] + 0.5 * np.array([40, 90, 255])
    edges = cv2.morphologyEx(occluder.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3)))
    image[edges > 0] = (255, 255, 0)
    return np.clip(image, 0, 255).astype(np.uint8)


def contact_sheet(seq: str | Path, out: str | Path, frames: list[int], columns: int = 2,
                  width: int = 640) -> Path:
    """Write a grid of ``frames`` (indices) of sequence ``seq``: each as image | overlay."""
    seq = Path(seq)
    meta = read_json(seq / "gt" / "meta.json", "synthetic sequence metadata")
    tiles = []
    for index in frames:
        name = meta["images"][index]["name"]
        raw, over = read_image(seq / "images" / name), overlay(seq, name)
        pair = np.hstack([raw, np.full((raw.shape[0], 4, 3), 255, np.uint8), over])
        scale = width * 2 / pair.shape[1]
        pair = cv2.resize(pair, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        cv2.putText(pair, f"{meta['preset']} {name}", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55,
                    (255, 255, 255), 2, cv2.LINE_AA)
        tiles.append(np.pad(pair, ((4, 4), (4, 4), (0, 0)), constant_values=255))
    while len(tiles) % columns:
        tiles.append(np.full_like(tiles[0], 255))
    rows = [np.hstack(tiles[i:i + columns]) for i in range(0, len(tiles), columns)]
    return write_image(out, cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR))
