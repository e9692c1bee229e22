"""What hangs from the trolley (cable falls, hook block, hook, an optional load) and what
moves on the ground on its own (site vehicles and walkers).

The sheave is fixed to the trolley (so to the camera), the hook block hangs a
rope length below it as a pendulum, so everything here stays nearly still in
the image while the ground moves: the failure mode the paper describes. The
rope length follows the hoisting profile; sway follows the pendulum's own
period at that length. Vehicles and walkers cross the ground in straight
lines at their own slow speed, each passing under the camera's view at its
own time: they move between frames, unlike the scene and unlike the hook.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colmask.synth.camera_path import GRAVITY_M_S2, CameraPath
from colmask.synth.mesh import Mesh, beam, box, concat
from colmask.synth.presets import SynthOptions
from colmask.synth.textures import material_id as mat

#: sheave centre in the camera frame (m): beside the lens, toward the tower, just below it
SHEAVE_IN_CAM = np.array([0.0, -0.9, 0.35])
#: second hoist line's sheave (m, camera frame), used with ``second_cables``
SECOND_SHEAVE_IN_CAM = np.array([1.6, 0.5, 0.35])


@dataclass(frozen=True)
class HookState:
    """Per frame: rope_m [N] sheave-to-block length, sway_rad [N x 2] pendulum angles about
    the jib's tangent and radial axes, twist_rad [N] block yaw relative to the jib."""

    rope_m: np.ndarray
    sway_rad: np.ndarray
    twist_rad: np.ndarray


@dataclass(frozen=True)
class Traffic:
    """Per mover: start [M x 2] m (x, y) at its time t0_s [M], heading_rad [M], speed_m_s
    [M], size_m [M x 3] (length, width, height) and material id [M]."""

    start: np.ndarray
    t0_s: np.ndarray
    heading_rad: np.ndarray
    speed_m_s: np.ndarray
    size_m: np.ndarray
    material: np.ndarray


#: (length, width, height) m of a dumper and of a walker, and their materials
_MOVERS = (((4.2, 2.0, 1.8), "hazard"), ((0.6, 0.5, 1.8), "label"))


def traffic(options: SynthOptions, path: CameraPath, rng: np.random.Generator) -> Traffic:
    """``options.vehicles`` movers, alternately dumpers and walkers, the j-th below the view
    centre (within 8 m) at frame (j + 0.5) / M of the sequence, each on its own heading."""
    m = options.vehicles
    frames = ((np.arange(m) + 0.5) / max(m, 1) * len(path)).astype(int).clip(0, len(path) - 1)
    ground = np.array([_view_centre(path, f) for f in frames]).reshape(m, 2)
    start = ground + rng.uniform(-8.0, 8.0, (m, 2))
    lo, hi = options.vehicle_speed_m_s
    kinds = [_MOVERS[j % 2] for j in range(m)]
    return Traffic(
        start=start, t0_s=path.time_s[frames], heading_rad=rng.uniform(0, 2 * np.pi, m),
        speed_m_s=rng.uniform(lo, hi, m), size_m=np.array([k[0] for k in kinds]).reshape(m, 3),
        material=np.array([mat(k[1]) for k in kinds], np.int64),
    )


def _view_centre(path: CameraPath, frame: int) -> np.ndarray:
    """(x, y) m where frame's optical axis meets the ground z = 0."""
    axis = path.rotation[frame].T @ np.array([0.0, 0.0, 1.0])  # world direction of +z_cam
    centre = path.centres[frame]
    s = -centre[2] / axis[2] if axis[2] < -1e-6 else 0.0
    return (centre + s * axis)[:2]


def movers(state: Traffic, time_s: float) -> list[Mesh]:
    """The movers at ``time_s``, standing on the ground."""
    parts = []
    for j in range(len(state.start)):
        c, s = np.cos(state.heading_rad[j]), np.sin(state.heading_rad[j])
        rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # x along the heading
        xy = state.start[j] + rotation[:2, 0] * state.speed_m_s[j] * (time_s - state.t0_s[j])
        size = state.size_m[j]
        parts.append(box((xy[0], xy[1], size[2] / 2), size, int(state.material[j]),
                         rotation=rotation))
    return parts


def hook_motion(options: SynthOptions, path: CameraPath, rng: np.random.Generator) -> HookState:
    s = np.linspace(0.0, 1.0, len(path))
    l0, l1 = options.rope_length_m
    rope = l0 + (l1 - l0) * s
    if options.hoist_cycles:
        # hoisting: the hook goes up by up to a quarter of its length and back, per cycle
        rope = rope - 0.25 * min(l0, l1) * np.sin(np.pi * options.hoist_cycles * s) ** 2
    # pendulum phase integrates 2 pi / period, which changes with the rope length
    omega = np.sqrt(GRAVITY_M_S2 / (rope + 1.0))
    phase = np.concatenate([[0.0], np.cumsum(omega[1:] * np.diff(path.time_s))])
    amp = np.radians(options.sway_deg)
    p1, p2 = rng.uniform(0, 2 * np.pi, 2)
    sway = np.stack([amp * np.sin(phase + p1), 0.6 * amp * np.sin(phase + p2)], axis=1)
    twist = np.radians(3.0) * np.sin(0.1 * path.time_s + rng.uniform(0, 2 * np.pi))
    return HookState(rope, sway, twist)


def _frame_axes(rotation: np.ndarray, sway: np.ndarray, twist: float):
    """World axes of the hanging block: x across, y along the jib, z up the rope."""
    world_from_cam = rotation.T
    tangent, radial = world_from_cam[:, 0], world_from_cam[:, 1]
    tangent = tangent - tangent[2] * np.array([0, 0, 1.0])  # the pendulum hangs along gravity
    radial = radial - radial[2] * np.array([0, 0, 1.0])
    tangent, radial = tangent / np.linalg.norm(tangent), radial / np.linalg.norm(radial)
    down = np.sin(sway[0]) * tangent + np.sin(sway[1]) * radial - np.array([0, 0, 1.0])
    down /= np.linalg.norm(down)
    c, s = np.cos(twist), np.sin(twist)
    x = c * tangent + s * radial
    x = x - (x @ down) * down
    x /= np.linalg.norm(x)
    y = np.cross(-down, x)
    return x, y, -down


def _hanging_block(sheave, rope, x, y, up, size, falls, cable_w, world_from_cam, block_mat,
                   spread):
    """Falls from the sheave to the block, the block and its hook. Returns (parts, hook tip)."""
    w, d, h = size
    top = sheave - rope * up
    rotation = np.stack([x, y, up], axis=1)
    parts = [box(top - up * h / 2, size, block_mat, rotation=rotation, bottom=True)]
    for k in range(falls):
        offset = (k - (falls - 1) / 2) * spread / max(falls - 1, 1)
        start = sheave + world_from_cam @ np.array([offset, 0.0, 0.0])
        end = top + x * offset * 0.8
        parts.append(beam(start, end, cable_w, mat("steel"), twist=0.3 * k))
    # the hook: a shank and a J of four bars under the block
    shank_top = top - up * h
    shank_bottom = shank_top - up * 0.5 * h
    parts.append(beam(shank_top, shank_bottom, 0.18 * w, mat("steel"), (1.4, 1.4, 1.4)))
    radius = 0.3 * w
    centre = shank_bottom - up * radius
    angles = np.radians([90, 20, -50, -120, -170])
    points = [centre + radius * (np.cos(a) * x + np.sin(a) * up) for a in angles]
    for p, q in zip(points[:-1], points[1:], strict=True):
        parts.append(beam(p, q, 0.16 * w, block_mat))
    return parts, centre - up * radius


def _load(kind: str, hook_tip, x, y, up, material) -> list[Mesh]:
    """Slings from the hook tip down to a load hanging level below it."""
    rotation = np.stack([x, y, up], axis=1)
    if kind == "pallet":
        size, drop = (1.4, 1.2, 1.0), 2.0
    elif kind == "beam":
        size, drop = (6.0, 0.4, 0.5), 2.5
    elif kind == "spreader":
        size, drop = (3.0, 1.8, 1.2), 3.5
    else:
        raise ValueError(f"unknown load {kind!r}; valid: pallet, beam, spreader")
    top = hook_tip - up * drop
    parts = [box(top - up * size[2] / 2, size, mat(material), rotation=rotation, bottom=True)]
    if kind == "spreader":  # a spreader bar between two sling pairs
        bar = hook_tip - up * drop * 0.4
        parts.append(beam(bar - x * size[0] / 2, bar + x * size[0] / 2, 0.25, mat("hazard")))
        anchors = [bar + sx * x * size[0] / 2 for sx in (-1, 1)]
        for a in anchors:
            parts.append(beam(hook_tip, a, 0.05, mat("steel")))
        for sx in (-1, 1):
            for sy in (-1, 1):
                corner = top + (sx * x * size[0] + sy * y * size[1]) * 0.45
                parts.append(beam(anchors[(sx + 1) // 2], corner, 0.05, mat("steel")))
        return parts
    for sx in (-1, 1):
        for sy in (-1, 1):
            corner = top + (sx * x * size[0] + sy * y * size[1]) * 0.45
            parts.append(beam(hook_tip, corner, 0.05, mat("steel")))
    return parts


def hook_rig(options: SynthOptions, path: CameraPath, state: HookState, frame: int) -> Mesh:
    """All occluders of ``frame`` in world coordinates (m)."""
    rotation = path.rotation[frame]
    world_from_cam = rotation.T
    centre = path.centres[frame]
    x, y, up = _frame_axes(rotation, state.sway_rad[frame], state.twist_rad[frame])
    sheave = centre + world_from_cam @ SHEAVE_IN_CAM
    block = options.hook_block_m
    parts, tip = _hanging_block(
        sheave, state.rope_m[frame], x, y, up, block, options.falls, options.cable_width_m,
        world_from_cam, mat(options.hook_material), spread=0.7 * block[0],
    )
    if options.load:
        parts += _load(options.load, tip, x, y, up, options.load_material)
    if options.second_cables:
        second = centre + world_from_cam @ SECOND_SHEAVE_IN_CAM
        more, _ = _hanging_block(
            second, 0.55 * state.rope_m[frame], x, y, up, (0.5, 0.35, 0.6), 2,
            options.cable_width_m, world_from_cam, mat("hazard"), spread=0.25,
        )
        parts += more
    return concat(parts)
