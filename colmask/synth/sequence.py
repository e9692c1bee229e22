"""Rendering a whole sequence and writing it in the CONTRACTS.md layout (``generate``)."""

from __future__ import annotations

import os
import shutil
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from colmask import __version__
from colmask.errors import ColmaskError
from colmask.files import finish_output, prepare_output, write_bytes, write_json
from colmask.io.mask_files import CAMERA_MASK, colmap_mask_name, write_mask
from colmask.progress import progress
from colmask.synth import imaging
from colmask.synth.camera_path import (
    CameraPath,
    boundary_frames,
    camera_path,
    ground_footprint,
    intrinsics,
)
from colmask.synth.ground_truth import (
    SurfaceSamples,
    view_box,
    visible,
    write_npy,
    write_ply,
    write_sparse,
)
from colmask.synth.mesh import Mesh, concat
from colmask.synth.occluders import HookState, Traffic, hook_motion, hook_rig, movers, traffic
from colmask.synth.presets import SynthOptions, resolve
from colmask.synth.render import Renderer
from colmask.synth.scene import Site, build_site
from colmask.synth.textures import MaterialBank, material_bank, noise_field

NOISE_CELL_M = 0.25


def frame_name(index: int) -> str:
    """Image name of frame ``index``: zero-padded, so name order = natural order = time."""
    return f"frame_{index:04d}.jpg"


@dataclass
class World:
    """Everything fixed by (options, seed) before the first frame is rendered."""

    options: SynthOptions
    k: np.ndarray  # [3 x 3] intrinsics
    path: CameraPath
    site: Site
    hook: HookState
    traffic: Traffic
    bank: MaterialBank
    renderer: Renderer
    sample_rng: np.random.Generator  # ground-truth point sampling
    camera_rng: np.random.Generator  # exposure drift

    def occluders(self, frame: int) -> Mesh:
        """The hook rig and the movers of ``frame`` in world coordinates."""
        rig = hook_rig(self.options, self.path, self.hook, frame)
        if not self.options.vehicles:
            return rig
        return concat([rig, *movers(self.traffic, float(self.path.time_s[frame]))])


def build_world(options: SynthOptions, seed: int) -> World:
    """Poses, site, hook motion and renderer; independent random streams, so e.g. more
    frames change neither the site nor the texture noise."""
    # a new stream goes last: the earlier ones, so every earlier preset, stay as they were
    streams = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(7)]
    path_rng, site_rng, hook_rng, noise_rng, sample_rng, camera_rng, traffic_rng = streams
    k = intrinsics(options)
    path = camera_path(options, path_rng)
    site = build_site(options, site_rng, ground_footprint(path, options))
    hook = hook_motion(options, path, hook_rng)
    moving = traffic(options, path, traffic_rng)
    bank = material_bank(options.ground_contrast)
    xmin, ymin, xmax, ymax = site.extent
    noise = noise_field(noise_rng, max(xmax - xmin, ymax - ymin), NOISE_CELL_M)
    renderer = Renderer(site.mesh, bank, k, options.width, options.height, noise, (xmin, ymin),
                        NOISE_CELL_M, shadows=options.shadows)
    return World(options, k, path, site, hook, moving, bank, renderer, sample_rng, camera_rng)


def _albedo_srgb(bank, mesh, tri, bary, footprint_m: float) -> np.ndarray:
    """[N x 3] uint8 colours of surface samples (texture x tint, no lighting)."""
    uvc = mesh.uvs[tri]
    a, b = bary[:, :1], bary[:, 1:]
    uv = (1 - a - b) * uvc[:, 0] + a * uvc[:, 1] + b * uvc[:, 2]
    albedo = bank.sample(mesh.material[tri].astype(np.int64), uv.astype(np.float32),
                         np.full(len(tri), footprint_m, np.float32)) * mesh.tint[tri]
    return np.round(255 * np.clip(albedo, 0, 1) ** (1 / 2.2)).astype(np.uint8)


def generate(out: str | os.PathLike, preset: str = "crane-small", seed: int = 0,
             frames: int | None = None, size: tuple[int, int] | None = None,
             overwrite: bool = False, changes: dict | None = None) -> Path:
    """Render preset ``preset`` into ``out`` and return ``out`` (holding ``images/``, ``gt/``).

    ``frames`` / ``size`` = (width, height) px override the preset's, and ``changes``
    any other :class:`SynthOptions` field (a variant, e.g. ``{"falls": 6}``). The same
    arguments give byte-identical files. Refuses a finished ``out`` unless ``overwrite``.
    """
    options = resolve(preset, frames=frames, size=size)
    if changes:
        unknown = set(changes) - set(SynthOptions.__dataclass_fields__)
        if unknown:
            raise ColmaskError(f"unknown synth option(s): {', '.join(sorted(unknown))}")
        options = replace(options, **changes)
    out = prepare_output(out, overwrite=overwrite)
    for stale in (out / "images", out / "gt"):
        # an interrupted run is rendered again from scratch (frames are cheap); clearing
        # first keeps frames of an earlier, longer attempt from lingering
        shutil.rmtree(stale, ignore_errors=True)
    world = build_world(options, seed)
    truth = _Truth(world)
    _render_frames(world, seed, out, truth, desc=f"synth {preset}")
    meta = {"preset": preset, "seed": seed, **({"changes": changes} if changes else {})}
    truth.write(out / "gt", meta)
    finish_output(out)
    return out


def _render_frames(world: World, seed: int, out: Path, truth: _Truth, desc: str) -> None:
    """Write every frame's image, GT mask and depth; let ``truth`` see each frame."""
    options, path = world.options, world.path
    width, height = options.width, options.height
    vignetting = imaging.vignette(width, height, options.vignetting)
    sensor = imaging.SensorNoise(np.random.default_rng([seed, 7]), width * height * 3)
    for i in progress(range(options.frames), desc=desc, total=options.frames):
        name = frame_name(i)
        rig = world.occluders(i)
        frame = world.renderer.render(path.rotation[i], path.translation[i], rig)
        rgb = imaging.develop(frame.radiance, float(truth.gains[i]), vignetting,
                              options.noise_sigma, sensor.frame())
        rgb[truth.border] = 0
        invalid = truth.border | frame.occluder
        overlay = None
        if options.timestamp:
            origin = (options.border_px[0] + options.border_corner_px // 2 + 4,
                      height - options.border_px[1] - options.border_corner_px // 2 - 4)
            overlay = imaging.timestamp(rgb, float(path.time_s[i]), origin)
            x0, y0, x1, y1 = overlay
            invalid[y0:y1, x0:x1] = True  # the plate hides the scene like any occluder
        write_bytes(out / "images" / name, imaging.encode_jpeg(rgb, options.jpeg_quality))
        write_mask(out / "gt" / "masks" / colmap_mask_name(name), ~invalid)
        write_npy(out / "gt" / "depth" / f"{Path(name).stem}.npy", frame.depth)
        truth.observe(i, frame, rig, ~invalid, overlay)


class _Truth:
    """Collects, frame by frame, what the ground-truth files need beyond images and masks:
    which surface samples each camera sees (for gt/sparse and gt/scene.ply) and samples
    on the occluders (gt/occluder.ply)."""

    def __init__(self, world: World):
        self.world = world
        options, site = world.options, world.site
        self.border = imaging.camera_mask(options.width, options.height, options.border_px,
                                          options.border_corner_px)
        self.gains = imaging.exposure_gains(world.camera_rng, options.frames,
                                            options.exposure_drift)
        rng = world.sample_rng
        self.track = site.mesh.sample(options.track_points, rng, site.on_site)
        self.scene = site.mesh.sample(options.scene_points, rng, site.on_site)
        self.track_index = SurfaceSamples(self.track[0])
        self.scene_index = SurfaceSamples(self.scene[0])
        self.scene_views = np.zeros(options.scene_points, np.int32)
        self.top_m = float(site.mesh.vertices[:, 2].max())
        self.observations, self.occluder_points, self.occluder_colors = [], [], []
        self.records = []

    def observe(self, i: int, frame, rig: Mesh, valid: np.ndarray, overlay) -> None:
        world, options = self.world, self.world.options
        rotation, translation = world.path.rotation[i], world.path.translation[i]
        box = view_box(rotation, translation, world.k, options.width, options.height,
                       self.top_m)
        near = self.track_index.within(box)
        seen, xy = visible(self.track[0][near], rotation, translation, world.k, frame.depth,
                           valid)
        order = np.argsort(near[seen], kind="stable")  # keypoints in point order
        self.observations.append((near[seen][order], xy[order]))
        near = self.scene_index.within(box)
        seen, _ = visible(self.scene[0][near], rotation, translation, world.k, frame.depth,
                          valid)
        self.scene_views[near[seen]] += 1
        points, tri, bary = rig.sample(options.occluder_points_per_frame, world.sample_rng)
        self.occluder_points.append(points)
        self.occluder_colors.append(_albedo_srgb(world.bank, rig, tri, bary, 0.01))
        path = world.path
        self.records.append({
            "name": frame_name(i), "time_s": float(path.time_s[i]),
            "slew_deg": float(path.slew_deg[i]), "trolley_m": float(path.trolley_m[i]),
            "rope_m": float(world.hook.rope_m[i]), "exposure_gain": float(self.gains[i]),
            "occluder_fraction": float(frame.occluder[~self.border].mean()),
            "overlay_box": list(overlay) if overlay else None,
        })

    def write(self, gt: Path, header: dict) -> None:
        world, options, k = self.world, self.world.options, self.world.k
        mesh, bank = world.site.mesh, world.bank
        footprint = options.camera_height_m / k[0, 0]
        names = [frame_name(i) for i in range(options.frames)]
        points, tri, bary = self.track
        sparse = write_sparse(
            gt / "sparse", k, options.width, options.height, names, world.path.rotation,
            world.path.translation, points, _albedo_srgb(bank, mesh, tri, bary, footprint),
            self.observations)
        points, tri, bary = self.scene
        keep = self.scene_views >= 2
        write_ply(gt / "scene.ply", points[keep],
                  _albedo_srgb(bank, mesh, tri[keep], bary[keep], footprint),
                  mesh.normals[tri[keep]])
        write_ply(gt / "occluder.ply", np.concatenate(self.occluder_points),
                  np.concatenate(self.occluder_colors))
        write_mask(gt / CAMERA_MASK, ~self.border)
        write_json(gt / "meta.json", {
            **header, "colmask_version": __version__,
            "frames": options.frames, "width": options.width, "height": options.height,
            "camera": {"model": "PINHOLE", "params": [k[0, 0], k[1, 1], k[0, 2], k[1, 2]],
                       "K": k, "hfov_deg": options.hfov_deg},
            "units": {"length": "m", "angle": "deg", "time": "s",
                      "depth": "z-depth along the optical axis in m, scene only (no "
                               "occluders), 0 = no surface"},
            "world": "z up, ground plane z = 0, crane slewing axis through the origin",
            "poses": "gt/sparse holds cam_from_world (COLMAP convention) of every frame",
            "masks": "gt/masks/<name>.jpg.png: 0 = occluder, frame border or timestamp "
                     "overlay, 255 = valid; gt/camera_mask.png: 0 = frame border only",
            "scene_ply": {"points": int(keep.sum()), "min_views": 2,
                          "note": "area-uniform surface samples seen unoccluded in >= 2 frames"},
            "occluder_ply": {"points_per_frame": options.occluder_points_per_frame,
                             "note": "frame i's samples are rows i*n .. (i+1)*n - 1, world "
                                     "coordinates"},
            "sparse": sparse,
            "weak_boundaries": [[b, b + 1] for b in boundary_frames(options)],
            "scene_extent_m": list(world.site.extent),
            "images": self.records,
            "options": asdict(options),
        })
