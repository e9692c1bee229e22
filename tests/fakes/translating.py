"""A camera translating along x over a curved textured surface, with a pasted occluder.

Shared by the prompt and geometry-segmenter tests: disparity d(x, y) px/frame is smooth
but not affine (a curved surface), so the fundamental matrix is well defined, and the
occluder patch either stays still in the image (the pure-translation blind spot),
moves down by ``occluder_dy`` px/frame (an ordinary epipolar violation) or along x by
``occluder_dx`` (along the epipolar lines).
"""

from __future__ import annotations

import cv2
import numpy as np


def translating_frames(base, occluder, shape, patch, n: int, occluder_dy: float,
                       parallax: float, occluder_dx: float = 0.0, sway: float = 0.0):
    """n RGB frames [H x W x 3] cut from ``base`` and their occluder masks [H x W] bool.

    ``patch`` = (y0, y1, x0, x1) of the occluder in frame 0; ``parallax`` px/frame is
    the amplitude of the disparity's variation around its 10 px/frame mean; ``occluder_dx``
    px/frame moves the occluder along x, the epipolar lines of a camera translating
    along x: its flow fits F (no epipolar violation), and it is not still either;
    ``sway`` px swings it up and down (sin(1.3 t)), as a hook swings below the camera.
    """
    h, w = shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    disparity = 10.0 + parallax * np.sin(xs / 37.0) * np.cos(ys / 29.0)
    y0, y1, x0, x1 = patch
    frames, masks = [], []
    for t in range(n):
        img = cv2.remap(base, xs + t * disparity, ys, cv2.INTER_LINEAR)
        dy, dx = round(occluder_dy * t + sway * np.sin(1.3 * t)), round(occluder_dx * t)
        img[y0 + dy:y1 + dy, x0 + dx:x1 + dx] = occluder[: y1 - y0, : x1 - x0]
        mask = np.zeros((h, w), bool)
        mask[y0 + dy:y1 + dy, x0 + dx:x1 + dx] = True
        frames.append(img)
        masks.append(mask)
    return frames, masks
