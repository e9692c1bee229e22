"""Masks undistorted exactly as COLMAP undistorts the images."""

from __future__ import annotations

import cv2
import numpy as np
import pycolmap
import pytest

from colmask.errors import ColmaskError
from colmask.io.mask_files import read_mask, write_mask
from colmask.sparse.undistort import undistort_mask, undistort_masks


def _camera(model: str, params: list[float], size=(320, 240)) -> pycolmap.Camera:
    camera = pycolmap.Camera.create_from_model_name(1, model, 300.0, *size)
    camera.params = params
    return camera


def _occluder_mask(size=(320, 240)) -> np.ndarray:
    valid = np.ones(size[::-1], bool)
    valid[100:150, 50:120] = False
    valid[:, :6] = False  # a border
    cv2.circle(valid.view(np.uint8), (250, 60), 25, 0, -1)
    return valid


@pytest.mark.parametrize("model, params", [
    ("OPENCV", [300, 310, 158, 122, -0.2, 0.05, 0.001, -0.001]),
    ("SIMPLE_RADIAL", [280, 161, 119, 0.08]),
])
def test_matches_colmaps_own_image_warp(model, params):
    camera = _camera(model, params)
    valid = _occluder_mask()
    # COLMAP's undistortion of the mask as an image; a pixel is valid where all it samples is
    warped, undistorted = pycolmap.undistort_image(
        pycolmap.UndistortCameraOptions(),
        pycolmap.Bitmap.from_array(np.where(valid, 255, 0).astype(np.uint8)), camera)
    expected = warped.to_array().squeeze() == 255
    ours = undistort_mask(valid, camera, undistorted)
    assert ours.shape == (undistorted.height, undistorted.width)
    assert (ours != expected).sum() == 0
    assert (~ours).sum() > (~valid).sum() * 0.5  # the occluders are still there


def test_pinhole_is_the_identity():
    camera = _camera("PINHOLE", [300, 300, 160, 120])
    valid = _occluder_mask()
    np.testing.assert_array_equal(undistort_mask(valid, camera, camera), valid)


def test_size_mismatch_names_both_sizes():
    camera = _camera("PINHOLE", [300, 300, 160, 120])
    with pytest.raises(ColmaskError, match="100x50.*320x240"):
        undistort_mask(np.ones((50, 100), bool), camera, camera)


@pytest.fixture()
def workspace(tmp_path):
    """A distorted model with images, undistorted by pycolmap into ``dense/``."""
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_frames_per_rig, options.num_points3D = 1, 3, 50
    options.camera_width, options.camera_height = 320, 240
    options.camera_params = [280.0, 161.0, 119.0, 0.08]  # SIMPLE_RADIAL
    pycolmap.set_random_seed(0)
    model = pycolmap.synthesize_dataset(options)
    sparse, images = tmp_path / "sparse", tmp_path / "images"
    sparse.mkdir()
    images.mkdir()
    model.write(str(sparse))
    rng = np.random.default_rng(0)
    for image in model.images.values():
        cv2.imwrite(str(images / image.name), rng.integers(0, 255, (240, 320, 3), np.uint8))
    pycolmap.undistort_images(str(tmp_path / "dense"), str(sparse), str(images))
    masks = tmp_path / "masks"
    for image in model.images.values():
        write_mask(masks / f"{image.name}.png", _occluder_mask())
    return tmp_path


def test_workspace_masks_line_up_with_undistorted_images(workspace):
    out = undistort_masks(workspace / "dense", workspace / "masks", workspace / "sparse")
    assert out == workspace / "dense" / "masks"
    for image in (workspace / "dense" / "images").iterdir():
        h, w = cv2.imread(str(image)).shape[:2]
        mask = read_mask(out / f"{image.name}.png", (w, h))  # raises on a size mismatch
        assert 0 < (~mask).mean() < 0.5
    assert (workspace / "dense" / "undistort_masks_report.json").is_file()


def test_workspace_refusals(workspace):
    dense, masks = workspace / "dense", workspace / "masks"
    undistort_masks(dense, masks, workspace / "sparse")
    with pytest.raises(ColmaskError, match="already exists"):
        undistort_masks(dense, masks, workspace / "sparse")
    victim = sorted(masks.iterdir())[0]
    victim.unlink()
    with pytest.raises(ColmaskError, match="1 image"):
        undistort_masks(dense, masks, workspace / "sparse", overwrite=True)
    with pytest.raises(ColmaskError, match="model not found"):
        undistort_masks(dense, masks, workspace / "nope", overwrite=True)


def test_cli(workspace):
    import subprocess
    import sys

    out = workspace / "undistorted-masks"
    run = subprocess.run(
        [sys.executable, "-m", "colmask", "undistort-masks", str(workspace / "dense"),
         "--masks", str(workspace / "masks"), "--model", str(workspace / "sparse"),
         "-o", str(out)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert len(list(out.glob("*.png"))) == 3
    run = subprocess.run(
        [sys.executable, "-m", "colmask", "undistort-masks", str(workspace / "dense"),
         "--masks", str(workspace / "masks"), "--model", str(workspace / "nope")],
        capture_output=True, text=True)
    assert run.returncode == 2 and "colmask: error: model not found" in run.stderr


def test_the_map_kept_across_images_is_each_camera_pairs_own():
    """With ``maps`` kept across calls, every mask comes out as without it, also when two
    cameras alternate (a cached map of one camera must never serve the other)."""
    rng = np.random.default_rng(1)
    cameras = []
    for k in (-0.08, 0.05):
        distorted = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 300.0, 160, 120)
        distorted.params = [300.0, 80.0, 60.0, k]
        undistorted = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 300.0, 150, 112)
        cameras.append((distorted, undistorted))
    maps: dict = {}
    for i in range(6):
        valid = rng.random((120, 160)) > 0.3
        distorted, undistorted = cameras[i % 2]
        assert np.array_equal(undistort_mask(valid, distorted, undistorted, maps),
                              undistort_mask(valid, distorted, undistorted))
    assert len(maps) == 2
