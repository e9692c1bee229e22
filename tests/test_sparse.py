"""``colmask sfm`` / ``sparse.reconstruct``: bad input, failure report, crane-small end to end."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pycolmap
import pytest

from colmask import synth
from colmask.errors import ColmaskError
from colmask.io.mask_files import read_mask, write_mask
from colmask.sparse import reconstruct as sparse
from colmask.sparse.reconstruct import PRESETS, parse_camera_params, reconstruct

REPORT_KEYS = {"input_images", "registered_images", "points3D", "mean_track_length",
               "mean_reprojection_error_px", "seconds", "two_view_graph"}
GRAPH_KEYS = {"images", "components", "largest_component", "verified_edges",
              "weighted_inlier_ratio"}


@pytest.fixture()
def noise_images(tmp_path):
    """Five unrelated noise images: features, but nothing that registers (and fewer images
    than COLMAP's minimum model size anyway)."""
    folder = tmp_path / "noise"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for k in range(5):
        image = cv2.GaussianBlur(rng.integers(0, 255, (120, 160, 3), np.uint8), (3, 3), 0)
        cv2.imwrite(str(folder / f"n{k:02d}.png"), image)
    return folder


def _full_masks(folder, names, size=(160, 120)):
    for name in names:
        write_mask(folder / f"{name}.png", np.ones(size[::-1], bool))
    return folder


def test_paper_preset_is_table_a1():
    p = PRESETS["paper"]
    assert (p.camera_model, p.single_camera, p.max_image_size, p.max_num_features) == (
        "PINHOLE", True, 3200, 8192)
    assert (p.overlap, p.quadratic_overlap, p.loop_detection) == (10, True, False)
    assert (p.refine_focal_length, p.refine_principal_point, p.refine_extra_params) == (
        True, False, True)
    assert p.init_min_tri_angle == 16.0
    mapper = sparse._mapper_options(p)
    assert mapper.mapper.init_min_tri_angle == 16.0 and not mapper.ba_refine_principal_point


def test_reader_options_keep_mask_path_unset_without_masks(tmp_path):
    # pycolmap pitfall: a rebuilt ImageReaderOptions gets mask_path "." and fails every image
    reader = sparse._reader_options(PRESETS["paper"], None)
    assert str(reader.mask_path) in ("", ".") and reader.camera_model == "PINHOLE"
    (tmp_path / "camera_mask.png").touch()
    reader = sparse._reader_options(PRESETS["paper"], tmp_path)
    assert reader.mask_path == tmp_path and reader.camera_mask_path == tmp_path / "camera_mask.png"


@pytest.mark.parametrize("model, params, message", [
    ("PINHOLE", "500,500,320", "3 values; PINHOLE takes 4"),
    ("PINHOLE", "500,abc,320,240", "not numbers"),
    ("PINHOLE", "-5,500,320,240", "focal length > 0"),
    ("PINHOLE", "nan,500,320,240", "finite"),
    ("PINHOEL", "500,500,320,240", "unknown camera model 'PINHOEL'"),
])
def test_malformed_intrinsics(model, params, message):
    with pytest.raises(ColmaskError, match=message):
        parse_camera_params(model, params)


def test_good_intrinsics():
    assert parse_camera_params("PINHOLE", "500, 501,320,240") == [500, 501, 320, 240]
    assert parse_camera_params("SIMPLE_RADIAL", "500,320,240,0.01")[3] == 0.01


def test_malformed_intrinsics_stop_before_writing(tmp_path, noise_images):
    with pytest.raises(ColmaskError, match="PINHOLE takes 4"):
        reconstruct(noise_images, tmp_path / "w", camera_params="1,2")
    assert not (tmp_path / "w").exists()


def test_missing_masks_are_listed(tmp_path, noise_images):
    names = sorted(p.name for p in noise_images.iterdir())
    masks = _full_masks(tmp_path / "m", names[3:])
    with pytest.raises(ColmaskError, match="3 image") as info:
        reconstruct(noise_images, tmp_path / "w", masks=masks)
    assert all(n in str(info.value) for n in names[:3])
    assert not (tmp_path / "w").exists()


def test_mask_size_mismatch_names_both_sizes(tmp_path, noise_images):
    names = sorted(p.name for p in noise_images.iterdir())
    masks = _full_masks(tmp_path / "m", names)
    write_mask(masks / f"{names[4]}.png", np.ones((60, 80), bool))
    with pytest.raises(ColmaskError, match=rf"{names[4]}.png is 80x60 but its image is 160x120"):
        reconstruct(noise_images, tmp_path / "w", masks=masks)


def test_existing_output_is_refused(tmp_path, noise_images):
    work = tmp_path / "w"
    work.mkdir()
    (work / "database.db").write_bytes(b"someone's database")
    with pytest.raises(ColmaskError, match="already exists; pass --overwrite"):
        reconstruct(noise_images, work)
    assert (work / "database.db").read_bytes() == b"someone's database"


def test_nothing_registered_writes_a_report_and_fails(tmp_path, noise_images):
    work = tmp_path / "w"
    with pytest.raises(ColmaskError, match="registered no images"):
        reconstruct(noise_images, work, preset="fast")
    report = json.loads((work / "sfm_report.json").read_text())
    assert report["status"] == "failed" and report["registered_images"] == 0
    assert set(report) >= REPORT_KEYS and set(report["two_view_graph"]) >= GRAPH_KEYS
    assert "registered no images" in report["message"]


def test_cli_nothing_registered_exits_non_zero(tmp_path, noise_images):
    run = subprocess.run(
        [sys.executable, "-m", "colmask", "sfm", str(noise_images), "-o", str(tmp_path / "w"),
         "--preset", "fast"], capture_output=True, text=True)
    assert run.returncode != 0
    assert "colmask: error: SfM registered no images" in run.stderr
    assert "Traceback" not in run.stderr


@pytest.mark.parametrize("command", [["sfm"], ["apply-masks"], ["undistort-masks"],
                                     ["eval", "sparse"]])
def test_help(command):
    run = subprocess.run([sys.executable, "-m", "colmask", *command, "--help"],
                         capture_output=True, text=True)
    assert run.returncode == 0 and "usage" in run.stdout


# ------------------------------------------------------------------ crane-small end to end


@pytest.fixture(scope="module")
def crane_runs(crane_small, tmp_path_factory):
    """crane-small reconstructed with ground-truth masks, and without."""
    root = tmp_path_factory.mktemp("sfm")
    # known intrinsics: an estimated focal length on this short, flat sequence registers
    # anything from 11 to 24 images depending on the thread count (docs/sparse.md)
    camera = synth.calibration(crane_small / "gt")[1]
    masked = reconstruct(crane_small / "images", root / "masked",
                         masks=crane_small / "gt" / "masks", preset="calibrated",
                         camera_params=camera)
    plain = reconstruct(crane_small / "images", root / "plain", preset="calibrated",
                        camera_params=camera)
    return crane_small, masked, plain


@pytest.mark.slow
def test_crane_small_registers_with_masks(crane_runs):
    crane, masked, plain = crane_runs
    report = json.loads((masked / "sfm_report.json").read_text())
    assert set(report) >= REPORT_KEYS and set(report["two_view_graph"]) >= GRAPH_KEYS
    assert report["status"] == "ok"
    assert report["registered_images"] >= 0.9 * report["input_images"]
    assert report["two_view_graph"]["components"] >= 1
    from colmask.evaluate.sparse import evaluate

    result = evaluate(masked / "sparse" / "0", crane / "gt" / "sparse")
    assert result["fraction_registered"] >= 0.9
    assert result["center_error_rel"]["median"] < 0.05


@pytest.mark.slow
def test_crane_small_masks_remove_occluder_features(crane_runs):
    crane, masked, plain = crane_runs
    m = json.loads((masked / "sfm_report.json").read_text())
    assert m["mask_filter"]["keypoints_after"] == m["mask_filter"]["keypoints_before"]
    # no 3D point of the masked model is observed on a masked pixel
    model = pycolmap.Reconstruction(str(masked / "sparse" / "0"))
    hits = 0
    for image in model.images.values():
        valid = read_mask(crane / "gt" / "masks" / f"{image.name}.png")
        for p in image.points2D:
            if p.has_point3D():
                hits += not valid[int(p.xy[1]), int(p.xy[0])]
    assert hits == 0
    assert json.loads((plain / "sfm_report.json").read_text())["mask_filter"] is None


@pytest.mark.slow
def test_crane_small_dense_workspace_has_undistorted_masks(crane_runs):
    _, masked, plain = crane_runs
    dense = masked / "dense"
    assert (dense / "sparse").is_dir() and (dense / "stereo").is_dir()
    images = sorted((dense / "images").iterdir())
    assert images
    for image in images:
        h, w = cv2.imread(str(image)).shape[:2]
        read_mask(dense / "masks" / f"{image.name}.png", (w, h))
    assert not (plain / "dense" / "masks").exists()
    assert (masked / "two_view_graph.png").is_file()


@pytest.mark.slow
def test_interrupted_run_resumes_after_finished_stages(crane_small, tmp_path, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(sparse, "_map", interrupted)
    with pytest.raises(KeyboardInterrupt):
        reconstruct(crane_small / "images", tmp_path / "w", preset="fast")
    extracted = (tmp_path / "w" / "database.db").stat().st_mtime_ns
    monkeypatch.undo()
    first = json.loads((tmp_path / "w" / sparse.STATE).read_text())["done"]
    reconstruct(crane_small / "images", tmp_path / "w", preset="fast")
    report = json.loads((tmp_path / "w" / "sfm_report.json").read_text())
    assert report["seconds"]["features"] == pytest.approx(first["features"], abs=1e-3)
    assert report["registered_images"] > 0
    assert (tmp_path / "w" / "database.db").stat().st_mtime_ns >= extracted
    with pytest.raises(ColmaskError, match="already exists"):
        reconstruct(crane_small / "images", tmp_path / "w", preset="fast")
    shutil.rmtree(tmp_path / "w")


def test_overwrite_on_an_interrupted_run_starts_again(tmp_path, noise_images):
    work = tmp_path / "w"
    with pytest.raises(ColmaskError):
        reconstruct(noise_images, work, preset="fast")  # fails: stays incomplete, resumable
    with pytest.raises(ColmaskError, match="interrupted run with other images, masks or options"):
        reconstruct(noise_images, work, preset="paper")
    with pytest.raises(ColmaskError, match="registered no images"):
        reconstruct(noise_images, work, preset="paper", overwrite=True)
    assert json.loads((work / "sfm_report.json").read_text())["preset"] == "paper"
