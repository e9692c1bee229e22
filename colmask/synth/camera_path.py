"""Where the trolley camera is in every frame: slewing, trolley travel and vibration.

The camera is a downward-looking pinhole fixed to the trolley, so its image x
axis follows the jib's tangent and its image y axis points outward along the jib:
slewing turns and shifts the view, trolley travel shifts it, and the jib's
wobble adds small tilts. Poses are COLMAP's ``cam_from_world`` (x right, y down,
z forward).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colmask.synth.presets import SynthOptions

GRAVITY_M_S2 = 9.81
#: tower cranes slew at about 0.6-0.8 rpm; a fast slew between frames takes at least this long
MAX_SLEW_DEG_S = 4.5


@dataclass(frozen=True)
class CameraPath:
    """Per frame i: rotation [N x 3 x 3] and translation [N x 3] of cam_from_world,
    slew_deg [N] jib azimuth, trolley_m [N] radius, time_s [N] capture time."""

    rotation: np.ndarray
    translation: np.ndarray
    slew_deg: np.ndarray
    trolley_m: np.ndarray
    time_s: np.ndarray

    def __len__(self) -> int:
        return len(self.time_s)

    @property
    def centres(self) -> np.ndarray:
        """[N x 3] camera centres in the world, m."""
        return -np.einsum("nji,nj->ni", self.rotation, self.translation)


def intrinsics(options: SynthOptions) -> np.ndarray:
    """[3 x 3] K of the pinhole; square pixels, principal point at the image centre
    (COLMAP convention: the top-left image corner is (0, 0))."""
    focal = options.width / 2 / np.tan(np.radians(options.hfov_deg) / 2)
    return np.array([[focal, 0, options.width / 2], [0, focal, options.height / 2], [0, 0, 1]])


def _rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula for one [3] rotation vector (radians)."""
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.eye(3)
    k = rotvec / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def _smooth_noise(rng: np.random.Generator, frames: int, dims: int, std: float) -> np.ndarray:
    """[frames x dims] temporally correlated noise: the jib's sway lasts a few frames."""
    raw = rng.standard_normal((frames + 6, dims))
    kernel = np.array([1, 2, 3, 4, 3, 2, 1], np.float64)
    smooth = np.stack([np.convolve(raw[:, d], kernel / kernel.sum(), "valid")
                       for d in range(dims)], axis=1)[:frames]
    return smooth * std / max(float(smooth.std()), 1e-12)


def boundary_frames(options: SynthOptions) -> list[int]:
    """Index i of each weak temporal boundary, which lies between frames i and i + 1."""
    return [int(np.floor(b * (options.frames - 1))) for b in options.boundaries]


def camera_path(options: SynthOptions, rng: np.random.Generator) -> CameraPath:
    n = options.frames
    s = np.linspace(0.0, 1.0, n)
    slew = options.slew_deg[0] + (options.slew_deg[1] - options.slew_deg[0]) * s
    # frame gaps: normal, or long enough for the extra slew at a boundary (dropped frames)
    gaps = np.full(n - 1, options.frame_interval_s)
    for index in boundary_frames(options):
        slew[index + 1:] += options.boundary_slew_deg
        gaps[index] = max(gaps[index], options.boundary_slew_deg / MAX_SLEW_DEG_S)
    time_s = np.concatenate([[0.0], np.cumsum(gaps)])
    r0, r1 = options.trolley_m
    trolley = r0 + (r1 - r0) * (1 - np.cos(2 * np.pi * options.trolley_cycles * s)) / 2
    if options.trolley_cycles == 0:
        trolley = np.full(n, r0)

    wobble = _smooth_noise(rng, n, 3, np.radians(options.vibration_deg))
    shake = _smooth_noise(rng, n, 3, options.vibration_m)
    rotations, translations = [], []
    for i in range(n):
        theta = np.radians(slew[i])
        radial = np.array([np.cos(theta), np.sin(theta), 0.0])
        tangent = np.array([-np.sin(theta), np.cos(theta), 0.0])
        world_from_cam = np.stack([tangent, radial, [0.0, 0.0, -1.0]], axis=1)
        world_from_cam = _rotvec_to_matrix(wobble[i]) @ world_from_cam
        centre = trolley[i] * radial + np.array([0.0, 0.0, options.camera_height_m]) + shake[i]
        cam_from_world = world_from_cam.T
        rotations.append(cam_from_world)
        translations.append(-cam_from_world @ centre)
    return CameraPath(np.array(rotations), np.array(translations), slew, trolley, time_s)


def ground_footprint(path: CameraPath, options: SynthOptions) -> np.ndarray:
    """(xmin, ymin, xmax, ymax) m of everything the camera sees on the ground plane z = 0."""
    k_inv = np.linalg.inv(intrinsics(options))
    corners = np.array([[0, 0, 1], [options.width, 0, 1], [0, options.height, 1],
                        [options.width, options.height, 1]], np.float64) @ k_inv.T
    points = []
    for rotation, centre in zip(path.rotation, path.centres, strict=True):
        rays = corners @ rotation  # world directions (rows): R^T d
        points.append(centre[:2] + rays[:, :2] * (-centre[2] / rays[:, 2:3]))
    points = np.concatenate(points)
    return np.concatenate([points.min(axis=0), points.max(axis=0)])
