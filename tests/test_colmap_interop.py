"""Masks written by colmask are honoured by real COLMAP feature extraction.

Runs Debian's ``colmap feature_extractor`` (3.8, CPU) and ``pycolmap.extract_features``
on generated images with a masked rectangle and a black frame, then reads the
keypoints back from the database: none may lie in a masked pixel.
"""

from __future__ import annotations

import shutil
import sqlite3
import subprocess

import cv2
import numpy as np
import pytest

from colmask.io.mask_files import read_mask, write_mask
from colmask.masks.generate import generate

H, W, FRAME = 240, 320, 12
HOLE = (slice(60, 180), slice(100, 220))  # rows, cols of the occluder rectangle


def _texture(seed):
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (H // 8, W // 8), dtype=np.uint8)
    img = cv2.resize(small, (W, H), interpolation=cv2.INTER_CUBIC)
    img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    img[:FRAME] = img[-FRAME:] = 0
    img[:, :FRAME] = img[:, -FRAME:] = 0
    return img


@pytest.fixture(scope="module")
def masked_set(tmp_path_factory):
    root = tmp_path_factory.mktemp("interop")
    images, given = root / "images", root / "given"
    images.mkdir()
    for i in range(3):
        name = f"{'sub/' if i == 2 else ''}img{i}.jpg"
        (images / name).parent.mkdir(exist_ok=True)
        cv2.imwrite(str(images / name), _texture(i))
        valid = np.ones((H, W), bool)
        valid[HOLE] = False
        write_mask(given / f"{name}.png", valid)
    masks = generate(
        images, root / "masks", segmenter="folder", segmenter_options={"masks_from": given}
    )
    return images, masks


def _keypoints_by_name(db_path):
    with sqlite3.connect(db_path) as db:
        names = dict(db.execute("SELECT image_id, name FROM images"))
        out = {}
        for image_id, rows, cols, data in db.execute(
            "SELECT image_id, rows, cols, data FROM keypoints"
        ):
            kp = np.frombuffer(data, np.float32).reshape(rows, cols) if rows else np.zeros((0, 2))
            out[names[image_id]] = kp[:, :2]
    return out


def _assert_honoured(keypoints, masks):
    assert len(keypoints) == 3
    for name, xy in keypoints.items():
        valid = read_mask(masks / f"{name}.png")
        assert len(xy) > 50, f"{name}: too few keypoints outside the mask"
        # COLMAP tests the mask at (int(x), int(y)) of each keypoint
        cols, rows = xy[:, 0].astype(int), xy[:, 1].astype(int)
        assert valid[rows, cols].all(), f"{name}: keypoints inside masked pixels"


def _unmasked_count_in_hole(keypoints):
    return sum(
        int(((xy[:, 1] >= 60) & (xy[:, 1] < 180) & (xy[:, 0] >= 100) & (xy[:, 0] < 220)).sum())
        for xy in keypoints.values()
    )


@pytest.mark.integration
@pytest.mark.skipif(shutil.which("colmap") is None, reason="Debian colmap not installed")
def test_colmap_cli_feature_extractor_honours_masks(masked_set, tmp_path):
    images, masks = masked_set

    def extract(db, *extra):
        subprocess.run(
            [
                "colmap",
                "feature_extractor",
                "--database_path",
                db,
                "--image_path",
                images,
                "--SiftExtraction.use_gpu",
                "0",
                "--SiftExtraction.num_threads",
                "2",
                *extra,
            ],
            check=True,
            capture_output=True,
        )
        return _keypoints_by_name(db)

    masked = extract(tmp_path / "masked.db", "--ImageReader.mask_path", masks)
    _assert_honoured(masked, masks)
    # the control run proves the test can fail: without masks, the hole has keypoints
    assert _unmasked_count_in_hole(extract(tmp_path / "plain.db")) > 20


def test_pycolmap_extract_features_honours_masks(masked_set, tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    images, masks = masked_set

    def extract(db, mask_path=None):
        reader = pycolmap.ImageReaderOptions()
        if mask_path is not None:
            reader.mask_path = str(mask_path)
        pycolmap.extract_features(
            db,
            images,
            camera_mode=pycolmap.CameraMode.SINGLE,
            reader_options=reader,
            device=pycolmap.Device.cpu,
        )
        return _keypoints_by_name(db)

    _assert_honoured(extract(tmp_path / "masked.db", masks), masks)
    assert _unmasked_count_in_hole(extract(tmp_path / "plain.db")) > 20
