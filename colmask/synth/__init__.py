"""A synthetic tower-crane benchmark with ground truth (``colmask synth``).

A construction site seen from a camera on the crane trolley, 20-100 m up,
looking down; hook block, hook, cable falls and an optional load hang below the
trolley and stay nearly still in the image. Rendered by ray casting
(``render.py``) with ground truth for everything: occluder masks, the frame
border, true poses as a COLMAP model with true points and tracks, scene depth
without occluders, and point clouds of scene and occluders. The layout on disk
is CONTRACTS.md "Synthetic sequence layout".

Pipeline: ``presets`` -> ``camera_path`` (poses) -> ``scene`` (static site) ->
``occluders`` (per-frame hook rig) -> ``render`` -> ``imaging`` (camera body) ->
``ground_truth`` (model and clouds).
"""

from __future__ import annotations

import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from colmask import __version__
from colmask.files import finish_output, prepare_output, write_bytes, write_json
from colmask.mask_files import CAMERA_MASK, colmap_mask_name, write_mask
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
from colmask.synth.mesh import Mesh
from colmask.synth.occluders import HookState, hook_motion, hook_rig
from colmask.synth.presets import PRESETS, SynthOptions, resolve
from colmask.synth.render import Renderer
from colmask.synth.scene import Site, build_site
from colmask.synth.textures import MaterialBank, material_bank, noise_field

__all__ = ["PRESETS", "SynthOptions", "World", "build_world", "frame_name", "generate"]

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
    bank: MaterialBank
    renderer: Renderer
    sample_rng: np.random.Generator  # ground-truth point sampling
    camera_rng: np.random.Generator  # exposure drift

    def occluders(self, frame: int) -> Mesh:
        """The hook rig of ``frame`` in world coordinates."""
        return hook_rig(self.options, self.path, self.hook, frame)


def build_world(options: SynthOptions, seed: int) -> World:
    """Poses, site, hook motion and renderer; independent random streams, so e.g. more
    frames change neither the site nor the texture noise."""
    streams = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(6)]
    path_rng, site_rng, hook_rng, noise_rng, sample_rng, camera_rng = streams
    k = intrinsics(options)
    path = camera_path(options, path_rng)
    site = build_site(options, site_rng, ground_footprint(path, options))
    hook = hook_motion(options, path, hook_rng)
    bank = material_bank(options.ground_contrast)
    xmin, ymin, xmax, ymax = site.extent
    noise = noise_field(noise_rng, max(xmax - xmin, ymax - ymin), NOISE_CELL_M)
    renderer = Renderer(site.mesh, bank, k, options.width, options.height, noise, (xmin, ymin),
                        NOISE_CELL_M, shadows=options.shadows)
    return World(options, k, path, site, hook, bank, renderer, sample_rng, camera_rng)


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
             overwrite: bool = False) -> Path:
    """Render preset ``preset`` into ``out`` and return ``out`` (holding ``images/``, ``gt/``).

    ``frames`` / ``size`` = (width, height) px override the preset's. The same arguments
    give byte-identical files. Refuses a finished ``out`` unless ``overwrite``.
    """
    options = resolve(preset, frames=frames, size=size)
    out = prepare_output(out, overwrite=overwrite)
    for stale in (out / "images", out / "gt"):
        # an interrupted run is rendered again from scratch (frames are cheap); clearing
        # first keeps frames of an earlier, longer attempt from lingering
        shutil.rmtree(stale, ignore_errors=True)
    world = build_world(options, seed)
    k, path, site, hook, bank, renderer = (world.k, world.path, world.site, world.hook,
                                           world.bank, world.renderer)
    sample_rng, camera_rng = world.sample_rng, world.camera_rng
    width, height = options.width, options.height

    border = imaging.camera_mask(width, height, options.border_px, options.border_corner_px)
    vignetting = imaging.vignette(width, height, options.vignetting)
    gains = imaging.exposure_gains(camera_rng, options.frames, options.exposure_drift)
    sensor = imaging.SensorNoise(np.random.default_rng([seed, 7]), width * height * 3)
    track_points, track_tri, track_bary = site.mesh.sample(options.track_points, sample_rng,
                                                           site.on_site)
    scene_points, scene_tri, scene_bary = site.mesh.sample(options.scene_points, sample_rng,
                                                           site.on_site)
    scene_views = np.zeros(len(scene_points), np.int32)
    track_index, scene_index = SurfaceSamples(track_points), SurfaceSamples(scene_points)
    top_m = float(site.mesh.vertices[:, 2].max())
    observations, occluder_points, occluder_colors, records = [], [], [], []
    names = [frame_name(i) for i in range(options.frames)]

    gt = out / "gt"
    for i in progress(range(options.frames), desc=f"synth {preset}", total=options.frames):
        rig = world.occluders(i)
        frame = renderer.render(path.rotation[i], path.translation[i], rig)
        rgb = imaging.develop(frame.radiance, float(gains[i]), vignetting, options.noise_sigma,
                              sensor.frame())
        rgb[border] = 0
        invalid = border | frame.occluder
        overlay = None
        if options.timestamp:
            origin = (options.border_px[0] + options.border_corner_px // 2 + 4,
                      height - options.border_px[1] - options.border_corner_px // 2 - 4)
            overlay = imaging.timestamp(rgb, float(path.time_s[i]), origin)
            x0, y0, x1, y1 = overlay
            invalid[y0:y1, x0:x1] = True
        write_bytes(out / "images" / names[i], imaging.encode_jpeg(rgb, options.jpeg_quality))
        write_mask(gt / "masks" / colmap_mask_name(names[i]), ~invalid)
        write_npy(gt / "depth" / f"{Path(names[i]).stem}.npy", frame.depth)

        rotation, translation = path.rotation[i], path.translation[i]
        box = view_box(rotation, translation, k, width, height, top_m)
        near = track_index.within(box)
        seen, xy = visible(track_points[near], rotation, translation, k, frame.depth, ~invalid)
        order = np.argsort(near[seen], kind="stable")  # keypoints in point order, as before
        observations.append((near[seen][order], xy[order]))
        near = scene_index.within(box)
        seen, _ = visible(scene_points[near], rotation, translation, k, frame.depth, ~invalid)
        scene_views[near[seen]] += 1
        occ_points, occ_tri, occ_bary = rig.sample(options.occluder_points_per_frame, sample_rng)
        occluder_points.append(occ_points)
        occluder_colors.append(_albedo_srgb(bank, rig, occ_tri, occ_bary, 0.01))
        records.append({
            "name": names[i], "time_s": float(path.time_s[i]),
            "slew_deg": float(path.slew_deg[i]), "trolley_m": float(path.trolley_m[i]),
            "rope_m": float(hook.rope_m[i]), "exposure_gain": float(gains[i]),
            "occluder_fraction": float(frame.occluder[~border].mean()),
            "overlay_box": list(overlay) if overlay else None,
        })

    footprint = options.camera_height_m / k[0, 0]
    sparse = write_sparse(
        gt / "sparse", k, width, height, names, path.rotation, path.translation, track_points,
        _albedo_srgb(bank, site.mesh, track_tri, track_bary, footprint), observations)
    keep = scene_views >= 2
    write_ply(gt / "scene.ply", scene_points[keep],
              _albedo_srgb(bank, site.mesh, scene_tri[keep], scene_bary[keep], footprint),
              site.mesh.normals[scene_tri[keep]])
    write_ply(gt / "occluder.ply", np.concatenate(occluder_points),
              np.concatenate(occluder_colors))
    write_mask(gt / CAMERA_MASK, ~border)
    write_json(gt / "meta.json", {
        "preset": preset, "seed": seed, "colmask_version": __version__,
        "frames": options.frames, "width": width, "height": height,
        "camera": {"model": "PINHOLE", "params": [k[0, 0], k[1, 1], k[0, 2], k[1, 2]],
                   "K": k, "hfov_deg": options.hfov_deg},
        "units": {"length": "m", "angle": "deg", "time": "s",
                  "depth": "z-depth along the optical axis in m, scene only (no occluders), "
                           "0 = no surface"},
        "world": "z up, ground plane z = 0, crane slewing axis through the origin",
        "poses": "gt/sparse holds cam_from_world (COLMAP convention) of every frame",
        "masks": "gt/masks/<name>.jpg.png: 0 = occluder, frame border or timestamp overlay, "
                 "255 = valid; gt/camera_mask.png: 0 = frame border only",
        "scene_ply": {"points": int(keep.sum()), "min_views": 2,
                      "note": "area-uniform surface samples seen unoccluded in >= 2 frames"},
        "occluder_ply": {"points_per_frame": options.occluder_points_per_frame,
                         "note": "frame i's samples are rows i*n .. (i+1)*n - 1, world coords"},
        "sparse": sparse,
        "weak_boundaries": [[b, b + 1] for b in boundary_frames(options)],
        "scene_extent_m": list(site.extent),
        "images": records,
        "options": asdict(options),
    })
    finish_output(out)
    return out
