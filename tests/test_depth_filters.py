"""colmask.dense.depth_filters and ``colmask filter-depth``: masked copies that fusion respects."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from fakes.scenes import build_plane_workspace, in_rect, pixels_on_plane

from colmask import plugins
from colmask.dense.depth_filters import filter_depth, mask_to_depth_size
from colmask.errors import ColmaskError
from colmask.io.depth_maps import depth_map_path, normal_map_path, read_array, write_array
from colmask.io.mask_files import colmap_mask_name, read_mask, write_mask


def read_ply_xyz(path: Path) -> np.ndarray:
    """[N x 3] vertices of a binary little-endian PLY whose first properties are float xyz."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    count = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
    sizes = {"float": 4, "double": 8, "uchar": 1, "uint8": 1, "float32": 4}
    props = [line.split() for line in header if line.startswith("property")]
    assert [p[2] for p in props[:3]] == ["x", "y", "z"] and props[0][1] in ("float", "float32")
    stride = sum(sizes[p[1]] for p in props)
    raw = np.frombuffer(data, np.uint8, count=count * stride, offset=end).reshape(count, stride)
    return raw[:, :12].copy().view("<f4").reshape(count, 3)


@pytest.fixture
def scene(tmp_path):
    return build_plane_workspace(tmp_path)


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


# --- resampling ------------------------------------------------------------------------------


def test_mask_to_depth_size_rules():
    valid = np.zeros((4, 6), bool)
    valid[:, 1::2] = True  # odd columns valid
    assert mask_to_depth_size(valid, (6, 4)).tolist() == valid.tolist()
    # 2x down: the centre rule samples image column 2c + 1 (all valid), OpenCV's 2c (none)
    assert mask_to_depth_size(valid, (3, 2), rule="centre").all()
    assert not mask_to_depth_size(valid, (3, 2), rule="opencv").any()


@pytest.mark.parametrize("size", [(3, 2), (5, 3), (7, 5), (4, 4), (1, 1)])
def test_opencv_rule_matches_cv2_resize(size):
    rng = np.random.default_rng(1)
    valid = rng.random((9, 13)) > 0.5
    expected = cv2.resize(valid.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
    assert (mask_to_depth_size(valid, size, rule="opencv") == expected).all()


def test_centre_rule_matches_pixel_centres():
    rng = np.random.default_rng(2)
    valid = rng.random((10, 15)) > 0.5
    out = mask_to_depth_size(valid, (6, 4), rule="centre")
    for r in range(4):
        for c in range(6):
            x, y = int((c + 0.5) * 15 / 6), int((r + 0.5) * 10 / 4)
            assert out[r, c] == valid[y, x]


# --- COLMAP filter ---------------------------------------------------------------------------


def test_registered():
    assert {"colmap", "openmvs"} <= set(plugins.names("depth_filter"))


def test_colmap_filter_zeroes_masked_pixels_and_keeps_originals(scene, tmp_path):
    before = snapshot(scene.workspace)
    out = filter_depth(scene.workspace, scene.masks, tmp_path / "out")
    assert snapshot(scene.workspace) == before  # originals untouched
    for name in scene.names:
        valid = read_mask(scene.masks / colmap_mask_name(name))
        assert (~valid).any() and valid.any()
        for kind in ("geometric", "photometric"):
            d0 = read_array(depth_map_path(scene.workspace, name, kind))
            d1 = read_array(depth_map_path(out, name, kind))
            n0 = read_array(normal_map_path(scene.workspace, name, kind))
            n1 = read_array(normal_map_path(out, name, kind))
            assert (d1[~valid] == 0).all() and (n1[~valid] == 0).all()
            assert np.array_equal(d1[valid], d0[valid]) and np.array_equal(n1[valid], n0[valid])
        fusion_mask = read_mask(out / "masks" / colmap_mask_name(name))
        assert np.array_equal(fusion_mask, valid)
    assert (out / "stereo" / "fusion.cfg").read_text().split() == scene.names
    assert (out / "images" / scene.names[0]).is_file()
    assert (out / "sparse" / "cameras.bin").is_file()
    report = (out / "filter_report.json").read_text()
    assert '"depths_zeroed"' in report and '"format": "colmap"' in report


def test_colmap_filter_resamples_masks_to_smaller_depth_maps(tmp_path):
    scene = build_plane_workspace(tmp_path, depth_scale=2)
    out = filter_depth(scene.workspace, scene.masks, tmp_path / "out")
    for name in scene.names:
        valid = read_mask(scene.masks / colmap_mask_name(name))
        small = valid[1::2, 1::2]  # pixel-centre nearest rule at exactly 2x: rows/cols 2k + 1
        depth = read_array(depth_map_path(out, name))
        assert depth.shape == small.shape
        assert ((depth > 0) == small).all()
        assert np.array_equal(read_mask(out / "masks" / colmap_mask_name(name)), small)


def test_in_place(scene, tmp_path):
    out = filter_depth(scene.workspace, scene.masks, tmp_path / "out", in_place=True)
    name = scene.names[0]
    valid = read_mask(scene.masks / colmap_mask_name(name))
    assert (read_array(depth_map_path(scene.workspace, name))[~valid] == 0).all()
    assert not (out / "stereo").exists() and (out / "masks" / colmap_mask_name(name)).is_file()


def test_refuses_existing_output(scene, tmp_path):
    filter_depth(scene.workspace, scene.masks, tmp_path / "out")
    with pytest.raises(ColmaskError, match="--overwrite"):
        filter_depth(scene.workspace, scene.masks, tmp_path / "out")
    filter_depth(scene.workspace, scene.masks, tmp_path / "out", overwrite=True)


# --- bad input -------------------------------------------------------------------------------


def test_mask_of_other_size_names_the_undistorted_frame(scene, tmp_path):
    write_mask(scene.masks / colmap_mask_name(scene.names[1]), np.ones((50, 70), bool))
    message = r"70x50 px but its undistorted image is 64x48.*undistort"
    with pytest.raises(ColmaskError, match=message):
        filter_depth(scene.workspace, scene.masks, tmp_path / "out")
    assert not (tmp_path / "out" / "stereo").exists()  # checked before writing maps


def test_depth_map_of_another_frame(scene, tmp_path):
    write_array(depth_map_path(scene.workspace, scene.names[0]), np.ones((48, 40), np.float32))
    write_array(normal_map_path(scene.workspace, scene.names[0]), np.ones((48, 40, 3), np.float32))
    with pytest.raises(ColmaskError, match="not the same frame"):
        filter_depth(scene.workspace, scene.masks, tmp_path / "out")


def test_normal_map_of_other_size(scene, tmp_path):
    write_array(normal_map_path(scene.workspace, scene.names[0]), np.ones((24, 32, 3), np.float32))
    with pytest.raises(ColmaskError, match="normal map .* but its depth map is 64x48"):
        filter_depth(scene.workspace, scene.masks, tmp_path / "out")


def test_missing_normal_map(scene, tmp_path):
    normal_map_path(scene.workspace, scene.names[2], "photometric").unlink()
    with pytest.raises(ColmaskError, match=r"no normal map.*frame_002.png.photometric.bin"):
        filter_depth(scene.workspace, scene.masks, tmp_path / "out")


def test_missing_mask(scene, tmp_path):
    (scene.masks / colmap_mask_name(scene.names[1])).unlink()
    with pytest.raises(ColmaskError, match=r"1 image\(s\) have no mask.*frame_001.png.png"):
        filter_depth(scene.workspace, scene.masks, tmp_path / "out")


def test_no_depth_maps(tmp_path):
    scene = build_plane_workspace(tmp_path, write_maps=False)
    with pytest.raises(ColmaskError, match="no COLMAP depth maps"):
        filter_depth(scene.workspace, scene.masks, tmp_path / "out")


@pytest.mark.parametrize("header", [b"", b"64&48", b"64&x&1&", b"99999&99999&1&" + b"\0" * 16,
                                    b"-4&4&1&", b"&&&&&&&&", b"9" * 200])
def test_corrupt_bin_header(scene, tmp_path, header):
    depth_map_path(scene.workspace, scene.names[0]).write_bytes(header)
    with pytest.raises(ColmaskError, match="frame_000.png.geometric.bin"):
        filter_depth(scene.workspace, scene.masks, tmp_path / "out")


def test_truncated_bin(scene, tmp_path):
    path = depth_map_path(scene.workspace, scene.names[0])
    path.write_bytes(path.read_bytes()[:-5])
    with pytest.raises(ColmaskError, match="bytes follow"):
        filter_depth(scene.workspace, scene.masks, tmp_path / "out")


def test_unknown_format(scene, tmp_path):
    with pytest.raises(ColmaskError, match="unknown depth filter 'pmvs'.*colmap"):
        filter_depth(scene.workspace, scene.masks, tmp_path / "out", fmt="pmvs")


# --- CLI -------------------------------------------------------------------------------------


def test_cli_help():
    result = subprocess.run([sys.executable, "-m", "colmask", "filter-depth", "--help"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and "--ignore-mask-label 0" in result.stdout


def test_cli_runs_and_reports_bad_input(scene, tmp_path):
    from colmask.cli import main

    assert main(["filter-depth", str(scene.workspace), "--masks", str(scene.masks),
                 "-o", str(tmp_path / "out")]) == 0
    assert main(["filter-depth", str(scene.workspace), "--masks", str(tmp_path / "nope"),
                 "-o", str(tmp_path / "out2")]) == 2


# --- fusion on the filtered workspace --------------------------------------------------------


def _points_in_rect(ply: Path, scene, margin: float = 0.25) -> tuple[int, int]:
    xyz = read_ply_xyz(ply)
    return len(xyz), int(in_rect(xyz, scene.masked_rect, margin).sum())


def test_scene_masks_cover_the_rectangle(scene):
    # the helper's promise that the tests below rely on
    for name, pose in zip(scene.names, scene.cam_from_world, strict=True):
        valid = read_mask(scene.masks / colmap_mask_name(name))
        xy = pixels_on_plane(scene.K, pose, scene.size)
        inside = in_rect(np.concatenate([xy, np.zeros((*xy.shape[:2], 1))], 2).reshape(-1, 3),
                         scene.masked_rect).reshape(valid.shape)
        assert inside.any() and not valid[inside].any()


@pytest.mark.slow
def test_pycolmap_stereo_fusion_respects_filter(scene, tmp_path):
    import pycolmap

    out = filter_depth(scene.workspace, scene.masks, tmp_path / "out")
    raw_ply, filtered_ply, masked_ply = (tmp_path / f"{k}.ply" for k in ("raw", "filt", "mask"))
    one = pycolmap.StereoFusionOptions(num_threads=1)  # threaded fusion is not deterministic
    pycolmap.stereo_fusion(raw_ply, scene.workspace, output_type="PLY", options=one)
    pycolmap.stereo_fusion(filtered_ply, out, output_type="PLY", options=one)
    # the fusion masks alone, on the unfiltered maps, exclude the same pixels
    options = pycolmap.StereoFusionOptions(mask_path=str(out / "masks"), num_threads=1)
    pycolmap.stereo_fusion(masked_ply, scene.workspace, output_type="PLY", options=options)
    n_raw, inside_raw = _points_in_rect(raw_ply, scene)
    n_filt, inside_filt = _points_in_rect(filtered_ply, scene)
    n_mask, inside_mask = _points_in_rect(masked_ply, scene)
    assert inside_raw > 20  # without masks the occluder footprint is reconstructed
    assert n_filt > 0.5 * (n_raw - inside_raw) and inside_filt == 0
    assert n_mask > 0.5 * (n_raw - inside_raw) and inside_mask == 0
    # zeroed maps and fusion masks exclude exactly the same pixels: the same cloud
    assert _same_cloud(filtered_ply, masked_ply)


def _same_cloud(a: Path, b: Path) -> bool:
    xa, xb = read_ply_xyz(a), read_ply_xyz(b)
    return len(xa) == len(xb) and np.allclose(np.sort(xa, 0), np.sort(xb, 0), atol=1e-6)


@pytest.mark.slow
def test_fusion_masks_match_zeroed_pixels_at_half_resolution(tmp_path):
    import pycolmap

    scene = build_plane_workspace(tmp_path, depth_scale=2)
    out = filter_depth(scene.workspace, scene.masks, tmp_path / "out")
    pycolmap.stereo_fusion(tmp_path / "f.ply", out, output_type="PLY",
                           options=pycolmap.StereoFusionOptions(num_threads=1))
    options = pycolmap.StereoFusionOptions(mask_path=str(out / "masks"), num_threads=1)
    pycolmap.stereo_fusion(tmp_path / "m.ply", scene.workspace, output_type="PLY",
                           options=options)
    assert len(read_ply_xyz(tmp_path / "f.ply")) > 100
    assert _same_cloud(tmp_path / "f.ply", tmp_path / "m.ply")


def _crane_workspace(crane_small: Path, root: Path) -> Path:
    """An undistorted workspace of the true cameras with the TRUE depth maps of crane-small."""
    import pycolmap

    ws = root / "dense"
    (ws / "stereo").mkdir(parents=True)
    (ws / "images").symlink_to(crane_small / "images")
    (ws / "sparse").symlink_to(crane_small / "gt" / "sparse")
    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    names = []
    for image in rec.images.values():
        K = rec.cameras[image.camera_id].calibration_matrix()
        depth = np.load(crane_small / "gt" / "depth" / f"{Path(image.name).stem}.npy")
        h, w = depth.shape
        xs, ys = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T
        points = rays * depth[..., None]
        normal = np.cross(np.gradient(points, axis=0), np.gradient(points, axis=1))
        normal /= np.linalg.norm(normal, axis=2, keepdims=True) + 1e-12
        normal *= -np.sign(np.sum(normal * rays, 2, keepdims=True))  # face the camera
        write_array(depth_map_path(ws, image.name), depth)
        write_array(normal_map_path(ws, image.name), normal.astype(np.float32))
        names.append(image.name)
    (ws / "stereo" / "fusion.cfg").write_text("".join(f"{n}\n" for n in sorted(names)))
    return ws


@pytest.mark.slow
def test_crane_small_true_depth_filter_and_fusion(crane_small, tmp_path):
    import pycolmap

    ws = _crane_workspace(crane_small, tmp_path)
    masks = crane_small / "gt" / "masks"
    out = filter_depth(ws, masks, tmp_path / "out")
    plys = {k: tmp_path / f"{k}.ply" for k in ("raw", "filt", "mask")}
    one = pycolmap.StereoFusionOptions(num_threads=1)  # threaded fusion is not deterministic
    pycolmap.stereo_fusion(plys["raw"], ws, output_type="PLY", options=one)
    pycolmap.stereo_fusion(plys["filt"], out, output_type="PLY", options=one)
    masked = pycolmap.StereoFusionOptions(mask_path=str(out / "masks"), num_threads=1)
    pycolmap.stereo_fusion(plys["mask"], ws, output_type="PLY", options=masked)
    n_raw, n_filt = len(read_ply_xyz(plys["raw"])), len(read_ply_xyz(plys["filt"]))
    assert 0.5 * n_raw < n_filt < n_raw  # the occluders' pixels are gone, the rest stays
    assert _same_cloud(plys["filt"], plys["mask"])


@pytest.mark.integration
@pytest.mark.skipif(shutil.which("colmap") is None, reason="needs the colmap CLI")
def test_debian_colmap_stereo_fusion_respects_filter(scene, tmp_path):
    out = filter_depth(scene.workspace, scene.masks, tmp_path / "out")
    runs = {
        "raw": ["--workspace_path", str(scene.workspace)],
        "filt": ["--workspace_path", str(out)],
        "mask": ["--workspace_path", str(scene.workspace),
                 "--StereoFusion.mask_path", str(out / "masks")],
    }
    counts = {}
    for key, args in runs.items():
        ply = tmp_path / f"{key}.ply"
        result = subprocess.run(
            ["colmap", "stereo_fusion", *args, "--output_path", str(ply),
             "--StereoFusion.num_threads", "1"],
            capture_output=True, text=True, timeout=120,
        )
        assert result.returncode == 0, result.stderr[-2000:]
        counts[key] = _points_in_rect(ply, scene)
    (n_raw, inside_raw), (n_filt, inside_filt), (n_mask, inside_mask) = counts.values()
    assert inside_raw > 20
    assert n_filt > 0.5 * (n_raw - inside_raw) and inside_filt == 0
    assert n_mask > 0.5 * (n_raw - inside_raw) and inside_mask == 0
    assert _same_cloud(tmp_path / "filt.ply", tmp_path / "mask.ply")
