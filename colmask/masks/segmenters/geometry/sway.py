"""The rig's own motion: a hook and its cables swing in the image (docs/masks.md).

The stillness test asks whether a pixel stayed where it was, give or take
``still_slack`` px. A hook hangs from a sheave beside the camera as a pendulum:
when the jib wobbles or the block swings, the cables pivot about the sheave and
sweep through the image by more than that slack, and a cable's interior, which
the scene's motion maps onto the same cable, then gives no evidence either way.
Between two compared frames the rig moves with a motion of its own, smooth over
the rig and different from the scene's. ``rig_motion`` measures it, tile by tile
over the region the first pass found still, by masked template matching within
``radius`` px; the stillness test then takes, there, the better of "did not
move" and "moved with the rig".
"""

from __future__ import annotations

import cv2
import numpy as np

#: px (working size), side of the tiles the rig's motion is measured in (half a tile apart)
TILE = 32
#: a tile is measured only where the still region covers this share of its pixels
TILE_MIN_SHARE = 0.07
#: a tile the scene's motion fits within this factor of its best shift's cost is the scene's
AMBIGUOUS = 2.0


def rig_motion(
    image: np.ndarray, other: np.ndarray, region: np.ndarray, radius: int, slack: int,
    scene: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray] | None:
    """How ``region``'s pixels of ``image`` moved into ``other`` if they moved with the rig.

    image, other: [h x w x 3] uint8 working-size frames (other at image's exposure);
    region: [h x w] bool, the still region of a first pass. Per tile (``TILE`` px, half a
    tile apart) that the region covers by ``TILE_MIN_SHARE``, the shift within ``radius``
    px that best maps its pixels into ``other`` (sum of squared grey differences over the
    region's pixels only, so the ground passing behind a cable has no say; measured at
    half size, for speed); where tiles overlap, their mean. Returns the shift ([h x w x 2]
    float32 px, x then y) and where it is defined ([h x w] bool: the measured tiles whose
    shift exceeds ``slack``, which the zero-motion hypothesis covers already), or None
    where no tile moved.

    ``scene``: the scene's motion this -> other (H [3 x 3] or a positions map, work px).
    A rig moves unlike the scene: a tile whose pixels the scene's motion at its centre
    maps about as well (a cost within ``AMBIGUOUS`` times the best) is the scene's, or
    cannot tell, and is left out. Without this, the best of all shifts in reach always
    fits a little better than the scene's one prediction.
    """
    h, w = region.shape
    half = (max(w // 2, 1), max(h // 2, 1))
    grey = [cv2.resize(cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), half, interpolation=cv2.INTER_AREA)
            for a in (image, other)]
    mask = cv2.resize(region.astype(np.uint8), half, interpolation=cv2.INTER_AREA)
    tile, reach = TILE // 2, max(1, -(-radius // 2))
    step = tile // 2
    padded = cv2.copyMakeBorder(grey[1], reach, reach, reach, reach, cv2.BORDER_REPLICATE)
    counts = cv2.integral(mask)
    ny, nx = max(half[1] - tile, 0) // step + 1, max(half[0] - tile, 0) // step + 1
    ys, xs = np.arange(ny) * step, np.arange(nx) * step
    inside = (counts[ys[:, None] + tile, xs[None] + tile] - counts[ys[:, None], xs[None] + tile]
              - counts[ys[:, None] + tile, xs[None]] + counts[ys[:, None], xs[None]])
    shifts = np.zeros((ny + 1, nx + 1, 3), np.float32)  # per tile: dx, dy, measured
    rows, columns = np.nonzero(inside >= TILE_MIN_SHARE * tile * tile)
    moves = _scene_shift(scene, 2 * xs[columns] + tile, 2 * ys[rows] + tile, (w, h))
    for i, j, y, x, (sx, sy) in zip(rows.tolist(), columns.tolist(), ys[rows].tolist(),
                                    xs[columns].tolist(), moves.tolist(), strict=True):
        cost = cv2.matchTemplate(padded[y:y + tile + 2 * reach, x:x + tile + 2 * reach],
                                 grey[0][y:y + tile, x:x + tile], cv2.TM_SQDIFF,
                                 mask=mask[y:y + tile, x:x + tile])
        lowest, _, best, _ = cv2.minMaxLoc(cost)
        if max(abs(sx), abs(sy)) <= 2 * reach:  # the scene's shift is in the cost map
            at = cost[round(sy / 2) + reach, round(sx / 2) + reach]
            if at <= AMBIGUOUS * lowest + 1e-6:
                continue
        shifts[i + 1, j + 1] = (2 * (best[0] - reach), 2 * (best[1] - reach), 1.0)
    # a cell (half a tile) lies in the tiles at its own and the previous row and column
    cells = shifts[1:, 1:] + shifts[:-1, 1:] + shifts[1:, :-1] + shifts[:-1, :-1]
    cells = np.concatenate([cells, shifts[-1:, 1:] + shifts[-1:, :-1]], axis=0)
    cells = np.concatenate([cells, cells[:, -1:]], axis=1)  # the last row / column of cells
    count = cells[..., 2:]
    cells = np.where(count > 0, cells[..., :2] / np.maximum(count, 1), 0.0)
    moved = (count[..., 0] > 0) & (np.abs(cells).max(axis=2) > slack)
    if not moved.any():
        return None
    return _cells_to_pixels(cells.astype(np.float32), 2 * step, h, w), \
        _cells_to_pixels(moved.astype(np.uint8), 2 * step, h, w) > 0


def _scene_shift(
    scene: np.ndarray | None, x: np.ndarray, y: np.ndarray, size: tuple[int, int],
) -> np.ndarray:
    """[N x 2] px: how far the scene's motion (H or a positions map) takes the points
    (x, y) (work px); out of every reach (inf) without a scene."""
    points = np.stack([x, y], axis=1).astype(np.float64)
    if scene is None or len(points) == 0:
        return np.full((len(points), 2), np.inf)
    if scene.shape == (3, 3):
        return cv2.perspectiveTransform(points[None], scene)[0] - points
    xi = np.clip(x, 0, size[0] - 1).astype(int)
    yi = np.clip(y, 0, size[1] - 1).astype(int)
    return scene[yi, xi].astype(np.float64) - points


def _cells_to_pixels(cells: np.ndarray, cell: int, h: int, w: int) -> np.ndarray:
    """[rows x columns (x channels)] per-cell values as [h x w (x channels)] pixels."""
    rows, columns = cells.shape[:2]
    pixels = cv2.resize(cells, (columns * cell, rows * cell), interpolation=cv2.INTER_NEAREST)
    bottom, right = max(h - pixels.shape[0], 0), max(w - pixels.shape[1], 0)
    if bottom or right:
        pixels = cv2.copyMakeBorder(pixels, 0, bottom, 0, right, cv2.BORDER_REPLICATE)
    return pixels[:h, :w]
