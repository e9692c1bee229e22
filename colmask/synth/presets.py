"""Named synthetic-sequence settings (``colmask synth --preset NAME``).

One frozen :class:`SynthOptions` per preset. Lengths are metres, angles
degrees, image sizes pixels; the world frame has z up and the ground at z = 0,
the crane's slewing axis through the origin.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from colmask.errors import ColmaskError


@dataclass(frozen=True, kw_only=True)
class SynthOptions:
    """Everything that decides a synthetic crane sequence, apart from the seed."""

    # --- sequence and camera
    frames: int = 24  # rendered frames, in temporal order
    width: int = 320  # px
    height: int = 180  # px
    hfov_deg: float = 60.0  # horizontal field of view of the pinhole (no distortion)
    frame_interval_s: float = 2.0  # seconds between frames; drives pendulum phase and timestamps
    # --- crane motion: the camera rides the trolley, looking straight down
    camera_height_m: float = 30.0  # above ground; the paper's sites are 20, 50 and 100 m
    slew_deg: tuple[float, float] = (0.0, 70.0)  # jib azimuth at the first and last frame
    trolley_m: tuple[float, float] = (16.0, 34.0)  # trolley radius range along the jib
    trolley_cycles: float = 0.5  # in/out trips of the trolley over the sequence
    vibration_deg: float = 0.3  # std of the jib's tilt/twist wobble
    vibration_m: float = 0.05  # std of the trolley's position wobble
    #: positions in (0, 1) of the sequence where the crane slews fast between two frames
    boundaries: tuple[float, ...] = ()
    boundary_slew_deg: float = 0.0  # extra slew across each boundary (weak temporal link)
    # --- construction site
    site_margin_m: float = 20.0  # textured site beyond the area the camera ever sees
    tile_m: float = 8.0  # ground tiles, each with its own material, tint and texture offset
    buildings: int = 4  # buildings under construction (stacked slabs, columns, stepped floors)
    containers: int = 6  # site containers
    stacks: int = 8  # material stacks (pallets, rebar bundles)
    roads: int = 2  # site roads with lane paint
    debris_per_100m2: float = 2.0  # boards, sheets, pipes and crates lying around
    max_floors: int = 3  # storeys of the tallest building (3.5 m each)
    ground_contrast: float = 1.0  # texture contrast of ground and structures (1 = as shipped)
    shadows: bool = True  # static scene shadows (occluders cast none, so GT stays clean)
    # --- occluders hanging from the trolley sheave
    rope_length_m: tuple[float, float] = (9.0, 12.0)  # sheave to hook block, first/last frame
    hoist_cycles: float = 1.0  # up/down hoisting cycles on top of the start-to-end change
    sway_deg: float = 1.0  # pendulum amplitude of the hook block
    falls: int = 4  # cable falls between sheave and hook block
    cable_width_m: float = 0.06  # square rope cross-section (thicker than real: visible at 320 px)
    hook_block_m: tuple[float, float, float] = (0.9, 0.5, 1.1)  # width, depth, height
    hook_material: str = "hazard"  # texture of hook block and hook
    load: str | None = None  # "pallet", "beam", "spreader" or None
    load_material: str = "wood"  # texture of the load
    second_cables: bool = False  # a second hoist line with its own small block
    timestamp: bool = False  # on-screen date/time overlay (part of the GT mask)
    vehicles: int = 0  # site vehicles and walkers crossing the view on the ground (occluders)
    vehicle_speed_m_s: tuple[float, float] = (0.2, 1.0)  # slow: nearly still between frames
    # --- image formation
    border_px: tuple[int, int] = (0, 0)  # black frame border, left/right and top/bottom
    border_corner_px: int = 0  # radius of the rounded corners of the valid area
    noise_sigma: float = 0.01  # sensor noise std at mid grey, fraction of full scale
    vignetting: float = 0.25  # relative brightness loss in the image corners
    exposure_drift: float = 0.05  # std of the slow frame-to-frame gain drift
    jpeg_quality: int = 92
    # --- ground-truth sampling
    track_points: int = 20000  # surface samples tested for the GT sparse model's points3D
    scene_points: int = 100000  # surface samples tested for gt/scene.ply
    occluder_points_per_frame: int = 300  # samples on the occluders per frame for occluder.ply


PRESETS: dict[str, SynthOptions] = {
    # tests: seconds to render, everything present but small
    "crane-small": SynthOptions(
        border_px=(6, 0), border_corner_px=12, timestamp=True, track_points=8000,
        scene_points=30000, occluder_points_per_frame=150,
    ),
    # masks help, plain COLMAP still works
    "crane-easy": SynthOptions(
        frames=60, width=640, height=360, camera_height_m=40.0, slew_deg=(-10.0, 110.0),
        trolley_m=(18.0, 42.0), trolley_cycles=1.0, buildings=6, containers=10, stacks=14,
        roads=3, max_floors=4, rope_length_m=(10.0, 16.0), load="pallet",
        border_px=(10, 0), border_corner_px=24, timestamp=True, scene_points=200000,
    ),
    # a weak temporal boundary (paper Scene C, Table 4): two fast slews with low ground
    # overlap while the steady, strongly textured hook and load stay put in the image
    "crane-hard": SynthOptions(
        frames=72, width=640, height=360, camera_height_m=50.0, slew_deg=(0.0, 80.0),
        trolley_m=(24.0, 34.0), trolley_cycles=0.5, vibration_deg=0.15, buildings=5,
        containers=6, stacks=8, roads=2, max_floors=5, ground_contrast=0.35,
        boundaries=(1 / 3, 2 / 3), boundary_slew_deg=22.0, rope_length_m=(9.0, 9.0),
        hoist_cycles=0.0, sway_deg=0.2, hook_block_m=(1.4, 0.7, 1.6), hook_material="label",
        load="spreader", load_material="label", second_cables=True, timestamp=True,
        border_px=(10, 0), border_corner_px=24, scene_points=200000,
    ),
    # crane-easy with traffic: vehicles and walkers moving on the ground on their own, slowly
    # enough to match between neighbouring frames at a wrong depth (floaters without masks)
    "crane-traffic": SynthOptions(
        frames=60, width=640, height=360, camera_height_m=40.0, slew_deg=(-10.0, 110.0),
        trolley_m=(18.0, 42.0), trolley_cycles=1.0, buildings=6, containers=10, stacks=14,
        roads=3, max_floors=4, rope_length_m=(10.0, 16.0), load="pallet",
        border_px=(10, 0), border_corner_px=24, timestamp=True, scene_points=200000,
        vehicles=12,
    ),
    # sized like the paper's Scene B (308 frames at 1882 x 1056): benchmarks only
    "crane-paper": SynthOptions(
        frames=308, width=1882, height=1056, camera_height_m=50.0, slew_deg=(-20.0, 160.0),
        trolley_m=(18.0, 48.0), trolley_cycles=2.0, buildings=8, containers=14, stacks=20,
        roads=3, max_floors=5, rope_length_m=(12.0, 20.0), hoist_cycles=2.0, load="beam",
        second_cables=True, cable_width_m=0.04, border_px=(28, 0), border_corner_px=60,
        timestamp=True, track_points=60000, scene_points=1000000,
        occluder_points_per_frame=500,
    ),
}


def resolve(preset: str, *, frames: int | None = None,
            size: tuple[int, int] | None = None) -> SynthOptions:
    """The preset's options with ``frames`` and ``size`` = (width, height) px overridden.

    The crane path is parametrised over the whole sequence, so more frames sample the
    same motion more densely, and a different size keeps the field of view; the
    border scales with the width.
    """
    if preset not in PRESETS:
        raise ColmaskError(f"unknown synth preset {preset!r}; valid: {', '.join(PRESETS)}")
    options = PRESETS[preset]
    if frames is not None:
        if frames < 2:
            raise ColmaskError(f"--frames must be at least 2, got {frames}")
        options = replace(options, frames=frames)
    if size is not None:
        width, height = size
        if width < 16 or height < 16:
            raise ColmaskError(f"--size must be at least 16x16, got {width}x{height}")
        scale = width / options.width
        options = replace(
            options, width=width, height=height,
            border_px=tuple(round(b * scale) for b in options.border_px),
            border_corner_px=round(options.border_corner_px * scale),
        )
    return options


__all__ = ["PRESETS", "SynthOptions", "resolve"]
