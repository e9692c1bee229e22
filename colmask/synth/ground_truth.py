"""Ground truth beside the rendered frames: which surface points each true camera sees,
the COLMAP model of the true cameras, and point clouds of scene and occluders."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap

from colmask.files import atomic_path, write_bytes

#: a point is seen when its z-depth is within this of the depth map at its pixel
DEPTH_TOLERANCE_REL = 0.005
DEPTH_TOLERANCE_M = 0.03


class SurfaceSamples:
    """Surface points [N x 3] m sorted by x, so one frame's candidates are a slice."""

    def __init__(self, points: np.ndarray):
        self.order = np.argsort(points[:, 0], kind="stable")
        self.points = points[self.order]

    def within(self, box: np.ndarray) -> np.ndarray:
        """Indices (into the original order) of points inside (xmin, ymin, xmax, ymax)."""
        lo, hi = np.searchsorted(self.points[:, 0], [box[0], box[2]])
        y = self.points[lo:hi, 1]
        return self.order[lo:hi][(y >= box[1]) & (y <= box[3])]


def view_box(rotation: np.ndarray, translation: np.ndarray, k: np.ndarray, width: int,
             height: int, top_m: float) -> np.ndarray:
    """(xmin, ymin, xmax, ymax) m of the frustum of a downward camera between z = 0 and
    z = ``top_m`` (the tallest structure)."""
    corners = np.array([[0, 0, 1], [width, 0, 1], [0, height, 1], [width, height, 1]],
                       np.float64) @ np.linalg.inv(k).T @ rotation
    centre = -rotation.T @ translation
    points = [centre[:2] + corners[:, :2] * ((z - centre[2]) / corners[:, 2:3])
              for z in (0.0, top_m)]
    points = np.concatenate(points)
    return np.concatenate([points.min(0) - 0.5, points.max(0) + 0.5])


def visible(points: np.ndarray, rotation: np.ndarray, translation: np.ndarray, k: np.ndarray,
            depth: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Which of [N x 3] world points one camera sees: not behind the frame, not hidden by
    the scene (z matches ``depth`` [H x W] m at the point's pixel) and not on an invalid
    pixel (``valid`` [H x W] bool: no border, occluder or overlay).
    Returns (indices [M], xy [M x 2] px in COLMAP image coordinates)."""
    in_cam = points @ rotation.T + translation
    z = in_cam[:, 2]
    front = np.flatnonzero(z > 0.1)
    xy = in_cam[front, :2] / z[front, None] * k[[0, 1], [0, 1]] + k[:2, 2]
    col, row = np.floor(xy[:, 0]).astype(np.int64), np.floor(xy[:, 1]).astype(np.int64)
    height, width = depth.shape
    inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
    front, xy, col, row = front[inside], xy[inside], col[inside], row[inside]
    surface = depth[row, col]
    seen = valid[row, col] & (surface > 0) & (
        np.abs(z[front] - surface) <= DEPTH_TOLERANCE_REL * surface + DEPTH_TOLERANCE_M)
    return front[seen], xy[seen]


def write_sparse(out: Path, k: np.ndarray, width: int, height: int, names: list[str],
                 rotations: np.ndarray, translations: np.ndarray, points: np.ndarray,
                 colors: np.ndarray, observations: list[tuple[np.ndarray, np.ndarray]],
                 min_track: int = 2) -> dict:
    """Write a binary COLMAP model of the true cameras (one PINHOLE camera), poses and the
    ``points`` [N x 3] seen in at least ``min_track`` frames. ``observations[i]`` = (point
    indices, xy px) of frame i, as :func:`visible` returns them."""
    counts = np.zeros(len(points), np.int64)
    for index, _ in observations:
        counts[index] += 1
    keep = counts >= min_track
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="PINHOLE", width=width, height=height,
                             params=[k[0, 0], k[1, 1], k[0, 2], k[1, 2]], camera_id=1)
    rec.add_camera_with_trivial_rig(camera)
    tracks: dict[int, list[tuple[int, int]]] = {}
    for i, (name, (index, xy)) in enumerate(zip(names, observations, strict=True)):
        kept = keep[index]
        image = pycolmap.Image(name=name, keypoints=xy[kept].astype(np.float64), camera_id=1,
                               image_id=i + 1)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(rotations[i]), translations[i])
        rec.add_image_with_trivial_frame(image, pose)
        for point2d, point in enumerate(index[kept]):
            tracks.setdefault(int(point), []).append((i + 1, point2d))
    for point in sorted(tracks):
        track = pycolmap.Track()
        for image_id, point2d in tracks[point]:
            track.add_element(image_id, point2d)
        rec.add_point3D(points[point], track, colors[point])
    out.mkdir(parents=True, exist_ok=True)
    for name in ("cameras.bin", "images.bin", "points3D.bin", "frames.bin", "rigs.bin"):
        (out / name).unlink(missing_ok=True)
    rec.write(out)
    return {"points3D": rec.num_points3D(), "mean_track_length": rec.compute_mean_track_length()}


def write_ply(path: Path, points: np.ndarray, colors: np.ndarray,
              normals: np.ndarray | None = None) -> Path:
    """Binary little-endian PLY: x, y, z float32 (m), optional nx, ny, nz, red, green, blue."""
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    if normals is not None:
        fields += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    data = np.empty(len(points), dtype=[(n, "<" + t) for n, t in fields])
    data["x"], data["y"], data["z"] = points.T
    if normals is not None:
        data["nx"], data["ny"], data["nz"] = normals.T
    data["red"], data["green"], data["blue"] = colors.T
    ply_type = {"f4": "float", "u1": "uchar"}
    header = "ply\nformat binary_little_endian 1.0\n" + f"element vertex {len(points)}\n" + "".join(
        f"property {ply_type[t]} {n}\n" for n, t in fields) + "end_header\n"
    return write_bytes(path, header.encode("ascii") + data.tobytes())


def write_npy(path: Path, array: np.ndarray) -> Path:
    with atomic_path(path) as tmp:
        np.save(tmp, array)
    return path
