"""Reading a COLMAP undistorted workspace (``images/``, ``sparse/``, ``stereo/``).

pycolmap.Reconstruction reads binary and text models from COLMAP 3.x and
pycolmap 4.x (rigs and frames) alike; ``image.cam_from_world()`` composes the
rig and frame poses, so a multi-camera rig needs no special case here. Only
pinhole cameras are accepted: the workspace must already be undistorted.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from colmask.errors import ColmaskError
from colmask.images import read_image
from colmask.io.mask_files import colmap_mask_name, read_mask

PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")


@dataclass
class View:
    """One registered image of the workspace.

    K: [3 x 3] float64 intrinsics (px); R: [3 x 3], t: [3] cam_from_world (m);
    width, height: px; point_ids: [P] int64 ids of the sparse points it observes.
    """

    index: int
    name: str
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    point_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    @property
    def center(self) -> np.ndarray:
        """[3] camera centre in world coordinates (m)."""
        return -self.R.T @ self.t

    def points_in_cam(self, points_in_world: np.ndarray) -> np.ndarray:
        """[N x 3] world points -> [N x 3] camera-frame points."""
        return points_in_world @ self.R.T + self.t


@dataclass
class Workspace:
    """The cameras, poses and sparse points of an undistorted workspace.

    point_xyz: [P x 3] float64 world points; point_index maps a point id to its row.
    """

    root: Path
    views: list[View]
    point_xyz: np.ndarray
    point_ids: np.ndarray

    @property
    def images_dir(self) -> Path:
        return self.root / "images"

    @property
    def stereo_dir(self) -> Path:
        return self.root / "stereo"

    def view(self, name: str) -> View:
        for v in self.views:
            if v.name == name:
                return v
        raise ColmaskError(f"image {name} is not in the model of {self.root}")

    def points_of(self, view: View) -> np.ndarray:
        """[P x 3] world points observed by ``view``."""
        rows = np.searchsorted(self.point_ids, view.point_ids)
        return self.point_xyz[rows]

    def read_rgb(self, view: View) -> np.ndarray:
        """[H x W x 3] uint8 RGB, checked against the camera size."""
        rgb = read_image(self.images_dir / view.name)
        if rgb.shape[:2] != (view.height, view.width):
            raise ColmaskError(
                f"image {self.images_dir / view.name} is {rgb.shape[1]}x{rgb.shape[0]} but its "
                f"camera is {view.width}x{view.height}; is this the undistorted workspace?"
            )
        return rgb

    def read_valid(self, view: View, masks_dir: Path | None) -> np.ndarray | None:
        """[H x W] bool validity map (True = valid) of ``view``, None without masks.

        A size mismatch is an error: masks must be in the undistorted frame
        (``colmask undistort-masks``), which has the undistorted image's size.
        """
        if masks_dir is None:
            return None
        path = Path(masks_dir) / colmap_mask_name(view.name)
        if not path.is_file():
            raise ColmaskError(f"mask not found: {path} (every image needs one, COLMAP naming)")
        try:
            return read_mask(path, size=(view.width, view.height))
        except ColmaskError as exc:
            if "but its image is" in str(exc):
                raise ColmaskError(
                    f"{exc}; masks must be in the undistorted frame (colmask undistort-masks)"
                ) from exc
            raise


def find_model(root: Path) -> Path:
    """``root/sparse`` (image_undistorter layout) or ``root/sparse/0``."""
    for candidate in (root / "sparse", root / "sparse" / "0"):
        if any((candidate / f"cameras{ext}").is_file() for ext in (".bin", ".txt")):
            return candidate
    raise ColmaskError(
        f"no COLMAP model in {root / 'sparse'} (expected cameras.bin or cameras.txt); "
        "is this an undistorted workspace?"
    )


def read_workspace(root: str | Path) -> Workspace:
    """Read ``root/sparse`` and check ``root/images``; raises naming what is missing."""
    from colmask.io.colmap_model import read_model

    root = Path(root)
    if not root.is_dir():
        raise ColmaskError(f"workspace not found: {root}")
    if not (root / "images").is_dir():
        raise ColmaskError(f"workspace {root} has no images/ folder")
    model_dir = find_model(root)
    rec = read_model(model_dir)

    ids = (
        np.array(sorted(rec.point3D_ids()), np.int64)
        if rec.num_points3D()
        else np.zeros(0, np.int64)
    )
    xyz = np.array([rec.point3D(int(i)).xyz for i in ids], np.float64).reshape(-1, 3)
    views: list[View] = []
    for image_id in sorted(rec.reg_image_ids(), key=lambda i: rec.image(i).name):
        image = rec.image(image_id)
        camera = image.camera
        if camera.model_name not in PINHOLE_MODELS:
            raise ColmaskError(
                f"camera {camera.camera_id} of {image.name} is {camera.model_name}; the dense "
                "stage needs an undistorted workspace (PINHOLE cameras): run image_undistorter"
            )
        pose = image.cam_from_world()
        observed = [p.point3D_id for p in image.points2D if p.has_point3D()]
        views.append(
            View(
                index=len(views),
                name=image.name,
                K=np.asarray(camera.calibration_matrix(), np.float64),
                R=np.asarray(pose.rotation.matrix(), np.float64),
                t=np.asarray(pose.translation, np.float64),
                width=int(camera.width),
                height=int(camera.height),
                point_ids=np.unique(np.array(observed, np.int64)),
            )
        )
    if not views:
        raise ColmaskError(f"model {model_dir} has no registered images")
    missing = [v.name for v in views if not (root / "images" / v.name).is_file()]
    if missing:
        raise ColmaskError(
            f"{len(missing)} image(s) of the model are missing from {root / 'images'}: "
            f"{', '.join(missing[:5])}"
        )
    return Workspace(root=root, views=views, point_xyz=xyz, point_ids=ids)
