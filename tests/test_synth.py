"""Ground truth of ``colmask synth`` checked against independent computations."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import FrozenInstanceError
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pycolmap
import pytest

from colmask.errors import ColmaskError
from colmask.images import list_images, read_image
from colmask.io.mask_files import read_mask
from colmask.masks.postprocess import common_border_mask
from colmask.synth import PRESETS, build_world, frame_name, generate
from colmask.synth.mesh import concat
from colmask.synth.presets import resolve


def _meta(seq: Path) -> dict:
    return json.loads((seq / "gt" / "meta.json").read_text())


def test_layout_follows_contract(crane_small):
    meta = _meta(crane_small)
    names = list_images(crane_small / "images").names
    assert len(names) == meta["frames"] == PRESETS["crane-small"].frames
    assert list(names) == [frame_name(i) for i in range(len(names))]
    gt = crane_small / "gt"
    for name in names:
        assert read_mask(gt / "masks" / f"{name}.png", (meta["width"], meta["height"])).any()
        depth = np.load(gt / "depth" / f"{Path(name).stem}.npy")
        assert depth.shape == (meta["height"], meta["width"]) and depth.dtype == np.float32
    for path in ("camera_mask.png", "scene.ply", "occluder.ply", "sparse/cameras.bin",
                 "sparse/images.bin", "sparse/points3D.bin"):
        assert (gt / path).is_file(), path
    assert meta["preset"] == "crane-small" and meta["seed"] == 0
    assert meta["units"]["length"] == "m"


def test_true_points_land_on_true_depth(crane_small):
    """Every observation in gt/sparse projects (by pycolmap) onto its keypoint, and its z
    in that camera equals gt/depth at the pixel."""
    rec = pycolmap.Reconstruction(crane_small / "gt" / "sparse")
    assert rec.num_reg_images() == _meta(crane_small)["frames"]
    assert rec.num_points3D() > 200
    depths = {img.image_id: np.load(crane_small / "gt" / "depth" / f"{Path(img.name).stem}.npy")
              for img in rec.images.values()}
    errors, rel = [], []
    for point in rec.points3D.values():
        assert point.track.length() >= 2
        for el in point.track.elements:
            image = rec.images[el.image_id]
            in_cam = image.cam_from_world() * point.xyz
            xy = image.camera.img_from_cam(in_cam)
            errors.append(np.linalg.norm(xy - image.points2D[el.point2D_idx].xy))
            col, row = np.floor(xy).astype(int)
            surface = depths[el.image_id][row, col]
            rel.append(abs(in_cam[2] - surface) / surface)
    assert max(errors) < 1e-6
    assert np.median(rel) < 1e-3 and max(rel) < 0.01


def test_depth_is_z_depth_on_the_ground_plane(crane_small):
    """Independent of the renderer: intersect each pixel ray with z = 0. Nothing lies below
    the ground, much of each frame *is* ground, and there the depths agree."""
    rec = pycolmap.Reconstruction(crane_small / "gt" / "sparse")
    for image in list(rec.images.values())[::6]:
        cam = image.camera
        depth = np.load(crane_small / "gt" / "depth" / f"{Path(image.name).stem}.npy")
        cols, rows = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
        rays = cam.cam_from_img(np.stack([cols.ravel(), rows.ravel()], 1))
        rays = np.concatenate([rays, np.ones((len(rays), 1))], 1)  # z = 1
        pose = image.cam_from_world()
        rotation = pose.rotation.matrix()
        centre = image.projection_center()
        world = rays @ rotation  # R^T d
        plane = (-centre[2] / world[:, 2]).reshape(depth.shape)  # ray parameter = z-depth
        assert (depth > 0).all()
        assert (depth <= plane * (1 + 1e-4) + 1e-3).all()
        on_ground = np.abs(depth - plane) < 0.05  # roads and paint sit 2-4 cm up
        assert on_ground.mean() > 0.3


def test_occluder_mask_is_first_hit(crane_small):
    """Cast one combined scene (site + that frame's rig): where the first hit is the rig,
    and only there, the GT mask is 0 (inside the frame, outside the timestamp)."""
    meta = _meta(crane_small)
    world = build_world(resolve("crane-small"), seed=0)
    border = ~read_mask(crane_small / "gt" / "camera_mask.png")
    for i in (0, 11, 23):
        rig = world.occluders(i)
        both = concat([world.site.mesh, rig])
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(both.vertices.astype(np.float32)),
                            o3d.core.Tensor(both.triangles.astype(np.uint32)))
        k = world.k
        cols, rows = np.meshgrid(np.arange(meta["width"]) + 0.5, np.arange(meta["height"]) + 0.5)
        d = np.stack([(cols - k[0, 2]) / k[0, 0], (rows - k[1, 2]) / k[1, 1],
                      np.ones_like(cols)], -1).reshape(-1, 3) @ world.path.rotation[i]
        c = np.broadcast_to(world.path.centres[i], d.shape)
        hit = scene.cast_rays(o3d.core.Tensor(np.concatenate([c, d], 1).astype(np.float32)))
        first_on_rig = (hit["primitive_ids"].numpy() >= len(world.site.mesh)).reshape(cols.shape)
        first_on_rig &= hit["primitive_ids"].numpy().reshape(cols.shape) != 2**32 - 1
        occluder = ~read_mask(crane_small / "gt" / "masks" / f"{frame_name(i)}.png")
        x0, y0, x1, y1 = meta["images"][i]["overlay_box"]
        inside = ~border
        inside[y0:y1, x0:x1] = False
        assert first_on_rig[inside].any()
        assert (first_on_rig[inside] == occluder[inside]).all()
        assert occluder[border].all() and occluder[y0:y1, x0:x1].all()


def test_occluder_is_nearly_static_in_image(crane_small):
    """The paper's failure mode: the ground moves through the frame, the hook barely."""
    rec = pycolmap.Reconstruction(crane_small / "gt" / "sparse")
    masks = [~read_mask(crane_small / "gt" / "masks" / f"{frame_name(i)}.png") for i in range(24)]
    border = ~read_mask(crane_small / "gt" / "camera_mask.png")
    centroids = [np.argwhere(m & ~border).mean(0) for m in masks]
    hook_shift = np.median(np.linalg.norm(np.diff(centroids, axis=0), axis=1))
    ground_shift = []
    for point in rec.points3D.values():
        ids = {el.image_id: el.point2D_idx for el in point.track.elements}
        for a in ids:
            if a + 1 in ids:
                pa = rec.images[a].points2D[ids[a]].xy
                pb = rec.images[a + 1].points2D[ids[a + 1]].xy
                ground_shift.append(np.linalg.norm(pa - pb))
    assert np.median(ground_shift) > 3 * hook_shift


def test_border_mask_matches_the_frame(crane_small):
    border = ~read_mask(crane_small / "gt" / "camera_mask.png")
    assert 0 < border.mean() < 0.2
    assert border[:, 0].all() and not border[90, 160]
    images = [read_image(p) for p in sorted((crane_small / "images").iterdir())]
    dark = np.mean([img.max(2)[border] <= 10 for img in images])
    assert dark > 0.99  # JPEG ringing may lift a few pixels next to the edge
    found = common_border_mask(images)
    iou = (found & border).sum() / (found | border).sum()
    assert iou > 0.95


def test_same_seed_is_byte_identical(tmp_path):
    kw = {"preset": "crane-small", "frames": 3, "size": (96, 64)}
    a = generate(tmp_path / "a", seed=5, **kw)
    b = generate(tmp_path / "b", seed=5, **kw)
    c = generate(tmp_path / "c", seed=6, **kw)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) > 10
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    first = Path("images") / frame_name(0)
    assert (a / first).read_bytes() != (c / first).read_bytes()


def test_overrides_and_refusal(tmp_path):
    out = generate(tmp_path / "s", frames=4, size=(160, 90))
    meta = _meta(out)
    assert meta["frames"] == 4 and (meta["width"], meta["height"]) == (160, 90)
    assert list_images(out / "images").size == (160, 90)
    fx = meta["camera"]["params"][0]
    assert fx == pytest.approx(80 / np.tan(np.radians(30)))
    with pytest.raises(ColmaskError, match="--overwrite"):
        generate(out, frames=4, size=(160, 90))
    generate(out, frames=2, size=(160, 90), overwrite=True)
    assert len(list((out / "images").iterdir())) == 2


def test_movers_cross_the_view_on_their_own():
    """Traffic: each mover is in view at its own time, moves at its speed on the ground, and
    adding traffic changes neither the camera path nor the hook (its own random stream)."""
    from dataclasses import replace

    from colmask.synth.occluders import movers

    plain = build_world(PRESETS["crane-small"], seed=3)
    options = replace(PRESETS["crane-small"], vehicles=2)
    world = build_world(options, seed=3)
    assert np.array_equal(world.path.rotation, plain.path.rotation)
    assert np.array_equal(world.hook.sway_rad, plain.hook.sway_rad)
    assert len(world.occluders(5).triangles) > len(plain.occluders(5).triangles)
    t = world.traffic
    for j in range(2):
        frame = int(np.argmin(np.abs(world.path.time_s - t.t0_s[j])))
        box = movers(t, float(t.t0_s[j]))[j]
        centre = box.vertices.mean(0)
        cam = world.path.rotation[frame] @ centre + world.path.translation[frame]
        u, v = (world.k @ cam)[:2] / cam[2]
        assert cam[2] > 0 and 0 <= u < options.width and 0 <= v < options.height
        later = movers(t, float(t.t0_s[j]) + 10.0)[j].vertices.mean(0)
        assert np.linalg.norm(later - centre) == pytest.approx(10.0 * t.speed_m_s[j])
        assert later[2] == pytest.approx(centre[2])  # on the ground, not flying
    assert options.vehicle_speed_m_s[0] <= t.speed_m_s.min() <= t.speed_m_s.max() <= 1.0


def test_presets():
    assert {"crane-small", "crane-easy", "crane-hard", "crane-paper", "crane-traffic"} <= set(
        PRESETS
    )
    with pytest.raises(FrozenInstanceError):
        PRESETS["crane-small"].frames = 3
    paper = PRESETS["crane-paper"]
    assert (paper.frames, paper.width, paper.height) == (308, 1882, 1056)
    assert PRESETS["crane-hard"].boundaries
    with pytest.raises(ColmaskError, match="crane-small"):
        resolve("crane-tiny")


def test_cli(tmp_path):
    help_text = subprocess.run([sys.executable, "-m", "colmask", "synth", "--help"],
                               capture_output=True, text=True, check=True).stdout
    assert "--preset" in help_text and "--seed" in help_text
    run = [sys.executable, "-m", "colmask", "synth", "-o", str(tmp_path / "o"), "--frames", "2",
           "--size", "64x48", "--seed", "1"]
    assert subprocess.run(run, capture_output=True).returncode == 0
    assert cv2.imread(str(tmp_path / "o" / "images" / frame_name(1))).shape == (48, 64, 3)
    again = subprocess.run(run, capture_output=True, text=True)
    assert again.returncode == 2 and "--overwrite" in again.stderr
    bad = subprocess.run(run[:-4] + ["--size", "64by48"], capture_output=True, text=True)
    assert bad.returncode == 2 and "WIDTHxHEIGHT" in bad.stderr


def test_crane_hard_has_weak_boundaries(tmp_path):
    """Across a weak boundary the ground jumps while the hook stays put (paper Table 4)."""
    seq = generate(tmp_path / "hard", preset="crane-hard", frames=16, size=(192, 108))
    meta = _meta(seq)
    assert len(meta["weak_boundaries"]) == 2
    rec = pycolmap.Reconstruction(seq / "gt" / "sparse")
    border = ~read_mask(seq / "gt" / "camera_mask.png")

    def occluder(i):
        return ~read_mask(seq / "gt" / "masks" / f"{frame_name(i)}.png") & ~border

    def shared_points(i):
        a, b = rec.images[i + 1], rec.images[i + 2]  # frames i and i + 1
        return len({p.point3D_id for p in a.points2D if p.has_point3D()}
                   & {p.point3D_id for p in b.points2D if p.has_point3D()})

    for lo, hi in meta["weak_boundaries"]:
        a, b = occluder(lo), occluder(hi)
        assert (a & b).sum() / (a | b).sum() > 0.8  # the hook looks the same
        normal = shared_points(lo - 1 if lo > 0 else hi)
        assert shared_points(lo) < 0.85 * normal  # the ground overlaps less than usual
    slew = [r["slew_deg"] for r in meta["images"]]
    steps = np.diff(slew)
    lo = meta["weak_boundaries"][0][0]
    assert steps[lo] > 4 * np.median(steps)


def test_interrupted_output_is_rendered_again(tmp_path):
    from colmask.files import INCOMPLETE

    out = generate(tmp_path / "s", frames=3, size=(64, 48))
    (out / INCOMPLETE).touch()  # as if the run had died
    generate(out, frames=2, size=(64, 48))
    assert sorted(p.name for p in (out / "images").iterdir()) == [frame_name(0), frame_name(1)]
    assert not (out / INCOMPLETE).exists()


def test_texture_lookup_matches_a_direct_bilinear():
    """The atlas + remap sampler against plain numpy bilinear on the level-0 tile, including
    coordinates that wrap around the tile edge and negative ones."""
    from colmask.synth.textures import TILE, _build, material_bank, material_id

    bank = material_bank(1.0)
    name = "brick"
    tile = _build(name).astype(np.float32)
    texel = bank.texel_m[material_id(name)]
    rng = np.random.default_rng(1)
    uv_px = np.concatenate([rng.uniform(-2 * TILE, 2 * TILE, (500, 2)),
                            rng.uniform(TILE - 1, TILE, (100, 2))]).astype(np.float32)
    got = bank.sample(np.full(len(uv_px), material_id(name), np.int32), uv_px * texel,
                      np.full(len(uv_px), texel * 0.5, np.float32))  # footprint < texel: level 0
    xy = uv_px - 0.5
    x0, y0 = np.floor(xy).astype(int).T
    fx, fy = (xy - np.floor(xy)).T[..., None]
    t = lambda x, y: tile[y % TILE, x % TILE]  # noqa: E731
    want = ((t(x0, y0) * (1 - fx) + t(x0 + 1, y0) * fx) * (1 - fy)
            + (t(x0, y0 + 1) * (1 - fx) + t(x0 + 1, y0 + 1) * fx) * fy)
    # remap interpolates with 1/32 px weights and the atlas is 16-bit
    assert np.abs(got - want).max() < 0.02
    assert np.abs(got - want).mean() < 0.002


@pytest.mark.integration
def test_gt_model_works_with_debian_colmap(crane_small, tmp_path):
    """COLMAP 3.8 reads gt/sparse (written by pycolmap 4) and undistorts the sequence with it."""
    import shutil

    if shutil.which("colmap") is None:
        pytest.skip("colmap not on PATH")
    out = tmp_path / "dense"
    subprocess.run(["colmap", "image_undistorter", "--image_path", str(crane_small / "images"),
                    "--input_path", str(crane_small / "gt" / "sparse"), "--output_path",
                    str(out)], check=True, capture_output=True, timeout=300)
    rec = pycolmap.Reconstruction(out / "sparse")
    assert rec.num_reg_images() == _meta(crane_small)["frames"]
    assert len(list((out / "images").iterdir())) == rec.num_reg_images()
