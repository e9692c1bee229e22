"""The dense stage's validity maps: a folder of masks, with the occluders grown by a margin.

A mask's occluder edge is a few pixels off where the segmenter missed a thin
stretch or a soft edge, and a pixel on the occluder that keeps its depth ends
up as a floater. The dense stage therefore grows every occluder by
``margin`` px (default :data:`MASK_MARGIN`) before matching and fusion,
and both read the same grown maps (docs/dense.md, "Mask margin"). The margin
is given at :data:`MARGIN_SIDE` px of the image's longest side, the geometry
segmenter's working size, and scales with the image: a segmenter's edge error
is a working pixel or two, whatever the image size.

The frame border does not grow: a band along a black frame is good ground in
every image, and removing it loses completeness where the trajectory ends.
The border is what every mask of the folder marks invalid and what is
connected to the image boundary (per image size), which is what
``colmask masks`` writes as ``camera_mask.png`` and what a ground-truth
folder has in common, without needing either file.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from colmask.dense.workspace import View, Workspace
from colmask.errors import ColmaskError
from colmask.io.mask_files import find_masks
from colmask.masks import postprocess

#: px at MARGIN_SIDE: how far the dense stage grows each occluder (docs/dense.md, "Mask margin")
MASK_MARGIN = 3
#: px, the longest image side at which a margin is given (GeometryOptions.work_size)
MARGIN_SIDE = 640


def margin_px(margin: float, size: tuple[int, int]) -> int:
    """The margin in px of an image of ``size`` (w, h): ``margin`` scaled to its longest side."""
    return max(0, round(margin * max(size) / MARGIN_SIDE))


def grow_occluders(valid: np.ndarray, border: np.ndarray, margin: int) -> np.ndarray:
    """``valid`` [H x W] bool with its occluders (invalid pixels outside ``border``) grown
    by ``margin`` px (a disk); the border itself stays as it is."""
    if margin <= 0:
        return valid
    occluder = (~valid & ~border).astype(np.uint8)
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin + 1, 2 * margin + 1))
    return valid & (cv2.dilate(occluder, disk) == 0)


class DenseMasks:
    """Validity maps (True = valid) of a workspace's views from ``folder`` (undistorted
    frame, COLMAP naming), occluders grown by ``margin`` px at a ``MARGIN_SIDE`` px longest
    side (:func:`margin_px`). Reads every mask once on construction (the common border),
    so a missing mask or a wrong size fails before any long work."""

    def __init__(self, ws: Workspace, folder: str | Path, margin: float = MASK_MARGIN) -> None:
        if margin < 0:
            raise ColmaskError(f"--mask-margin needs 0 or more px, got {margin}")
        self.ws, self.folder, self.margin = ws, Path(folder), margin
        find_masks(self.folder, [v.name for v in ws.views])
        common: dict[tuple[int, int], np.ndarray] = {}
        for view in ws.views:
            valid = self.read(view)
            size = (view.width, view.height)
            common[size] = common[size] & ~valid if size in common else ~valid
        self._borders = {s: postprocess.boundary_connected(c) for s, c in common.items()}

    def read(self, view: View) -> np.ndarray:
        """[H x W] bool: ``view``'s mask as its file has it (True = valid)."""
        return self.ws.read_valid(view, self.folder)

    def valid(self, view: View, read: np.ndarray | None = None) -> np.ndarray:
        """[H x W] bool validity map of ``view``, occluders grown; ``read``: its mask as
        :meth:`read` returned it, when the caller has it already."""
        valid = self.read(view) if read is None else read
        size = (view.width, view.height)
        return grow_occluders(valid, self._borders[size], margin_px(self.margin, size))

    def occluder_image(self) -> str | None:
        """The name of the first view whose mask marks an occluder (an invalid pixel off
        the frame border), or None when no mask does (every mask read once more)."""
        for view in self.ws.views:
            if (~self.read(view) & ~self._borders[(view.width, view.height)]).any():
                return view.name
        return None

    def near_occluder(
        self, view: View, distance: float, read: np.ndarray | None = None
    ) -> np.ndarray:
        """[H x W] bool: the pixels within ``distance`` (px at MARGIN_SIDE, scaled) of an
        occluder of ``view``'s mask as read, the occluder and the border excluded."""
        valid = self.read(view) if read is None else read
        size = (view.width, view.height)
        occluder = ~valid & ~self._borders[size]
        if not occluder.any():
            return np.zeros_like(valid)
        dist = cv2.distanceTransform((~occluder).astype(np.uint8), cv2.DIST_L2, 5)
        return valid & (dist <= margin_px(distance, size))

    def report(self) -> dict:
        """``mask_margin`` as given and ``mask_margin_px`` per image size ("WxH": px)."""
        sizes = sorted({(v.width, v.height) for v in self.ws.views})
        return {
            "masks": str(self.folder),
            "mask_margin": self.margin,
            "mask_margin_px": {f"{w}x{h}": margin_px(self.margin, (w, h)) for w, h in sizes},
        }
