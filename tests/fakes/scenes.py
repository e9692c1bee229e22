"""A tiny undistorted COLMAP workspace of a textured ground plane, with exact depth maps.

Cameras look down at the world plane z = 0 from 6 m, so depth and normal maps
are known in closed form. Every mask marks the pixels that see one world
rectangle invalid; tests check that no fused point comes from inside it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from colmask.io.depth_maps import depth_map_path, normal_map_path, write_array
from colmask.io.mask_files import colmap_mask_name, write_mask


@dataclass
class PlaneScene:
    workspace: Path
    masks: Path
    names: list[str]
    size: tuple[int, int]  # (width, height) px
    K: np.ndarray
    cam_from_world: list[np.ndarray]  # [3 x 4] each
    #: world rectangle on z = 0 (x0, y0, x1, y1 m) that every mask marks invalid: an occluder
    #: footprint, so no fused point may come from inside it
    masked_rect: tuple[float, float, float, float]


def look_down(center: np.ndarray) -> np.ndarray:
    """[3 x 4] cam_from_world for a camera at ``center`` looking straight down (-z world)."""
    R = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # x right, y = -Y, z = -Z
    return np.hstack([R, (-R @ center)[:, None]])


def pixels_on_plane(K: np.ndarray, cam_from_world: np.ndarray, size: tuple[int, int]):
    """[H x W x 2] world (x, y) m where each pixel's ray meets z = 0."""
    depth, _ = plane_depth(K, cam_from_world, size)
    w, h = size
    xs, ys = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays_cam = np.linalg.inv(K) @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    points_cam = rays_cam * depth.ravel()
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    points_world = R.T @ (points_cam - t[:, None])
    return points_world[:2].T.reshape(h, w, 2)


def in_rect(points: np.ndarray, rect, margin: float = 0.0) -> np.ndarray:
    """[N] bool: world points [N x 3] inside ``rect`` shrunk by ``margin`` m."""
    x0, y0, x1, y1 = rect
    return ((points[:, 0] > x0 + margin) & (points[:, 0] < x1 - margin)
            & (points[:, 1] > y0 + margin) & (points[:, 1] < y1 - margin))


def plane_depth(K: np.ndarray, cam_from_world: np.ndarray, size: tuple[int, int]):
    """z-depth [H x W] and camera-frame normal [H x W x 3] of the plane z = 0."""
    w, h = size
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    center = -R.T @ t
    xs, ys = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays_cam = np.linalg.inv(K) @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    rays_world = R.T @ rays_cam
    s = -center[2] / rays_world[2]  # point = center + s * ray, on z = 0; z_cam = s (ray z = 1)
    depth = s.reshape(h, w).astype(np.float32)
    normal = np.broadcast_to((R @ np.array([0.0, 0.0, 1.0])).astype(np.float32), (h, w, 3))
    return depth, normal.copy()


def texture(size: tuple[int, int], seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    w, h = size
    img = cv2.resize(rng.integers(0, 255, (h // 4, w // 4, 3), dtype=np.uint8), (w, h))
    return img


def build_plane_workspace(
    root: Path, n_images: int = 3, size: tuple[int, int] = (64, 48), ext: str = ".png",
    depth_scale: int = 1, write_maps: bool = True,
) -> PlaneScene:
    """Workspace ``root/dense`` (images, sparse, stereo maps, fusion.cfg), masks ``root/masks``.

    ``depth_scale`` > 1 writes maps that many times smaller than the images
    (COLMAP's max_image_size), to exercise mask resampling.
    """
    w, h = size
    ws = root / "dense"
    (ws / "images").mkdir(parents=True)
    (ws / "sparse").mkdir(parents=True)
    K = np.array([[50.0, 0, w / 2 - 0.5], [0, 50.0, h / 2 - 0.5], [0, 0, 1]])
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(
        model="PINHOLE", width=w, height=h, params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
        camera_id=1,
    ))
    names, poses = [], []
    rng = np.random.default_rng(0)
    ground = np.column_stack([rng.uniform(-2, 2, 60), rng.uniform(-1.5, 1.5, 60), np.zeros(60)])
    for i in range(n_images):
        name = f"frame_{i:03d}{ext}"
        center = np.array([0.4 * (i - (n_images - 1) / 2), 0.1 * i, 6.0])
        cam_from_world = look_down(center)
        uv = (K @ (cam_from_world[:, :3] @ ground.T + cam_from_world[:, 3:])).T
        uv = uv[:, :2] / uv[:, 2:]
        image = pycolmap.Image(name=name, keypoints=uv, camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(cam_from_world))
        cv2.imwrite(str(ws / "images" / name), texture(size, i))
        names.append(name)
        poses.append(cam_from_world)
    for k, xyz in enumerate(ground):
        track = pycolmap.Track()
        for i in range(n_images):
            track.add_element(i + 1, k)
        rec.add_point3D(xyz, track, np.array([128, 128, 128], np.uint8))
    rec.write(str(ws / "sparse"))

    rect = (-1.2, -0.9, 0.6, 0.6)
    masks = root / "masks"
    for name, pose in zip(names, poses, strict=True):
        xy = pixels_on_plane(K, pose, size)
        inside = (xy[..., 0] > rect[0]) & (xy[..., 0] < rect[2])
        inside &= (xy[..., 1] > rect[1]) & (xy[..., 1] < rect[3])
        write_mask(masks / colmap_mask_name(name), ~inside)

    if write_maps:
        (ws / "stereo").mkdir()
        dsize = (w // depth_scale, h // depth_scale)
        Kd = K.copy()
        Kd[:2] /= depth_scale
        for name, pose in zip(names, poses, strict=True):
            depth, normal = plane_depth(Kd, pose, dsize)
            for kind in ("geometric", "photometric"):
                write_array(depth_map_path(ws, name, kind), depth)
                write_array(normal_map_path(ws, name, kind), normal)
        (ws / "stereo" / "fusion.cfg").write_text("".join(f"{n}\n" for n in names))
    return PlaneScene(ws, masks, names, size, K, poses, rect)


def project(points: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    """[N x 2] px of world points [N x 3]."""
    uvw = (K @ (cam_from_world[:, :3] @ points.T + cam_from_world[:, 3:])).T
    return uvw[:, :2] / uvw[:, 2:]
