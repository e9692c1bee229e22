"""colmask masks in a plain COLMAP 3.8 workflow (Debian's ``colmap`` CLI, no CUDA).

feature_extractor with ``--ImageReader.mask_path`` -> sequential_matcher ->
mapper, exactly as a user would run them, on crane-small with colmask's masks;
then ``colmask apply-masks`` on a database that COLMAP 3.8 made without masks,
and COLMAP 3.8's mapper on the result.
"""

from __future__ import annotations

import shutil
import sqlite3
import subprocess
import sys
from contextlib import closing
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from colmask.io.mask_files import read_mask

pytestmark = [
    pytest.mark.integration,
    pytest.mark.slow,
    pytest.mark.skipif(shutil.which("colmap") is None, reason="needs the colmap CLI"),
]

# headless Debian colmap aborts in Qt unless the GPU paths are off
EXTRACT = ["--SiftExtraction.use_gpu", "0", "--ImageReader.camera_model", "PINHOLE",
           "--ImageReader.single_camera", "1"]
MATCH = ["--SiftMatching.use_gpu", "0", "--SequentialMatching.overlap", "10",
         "--SequentialMatching.quadratic_overlap", "1", "--SequentialMatching.loop_detection", "0"]
MIN_MODEL_SIZE = 10  # COLMAP's Mapper.min_model_size
# one mapper thread: multi-threaded bundle adjustment made COLMAP 3.8 differ run to run
MAP = ["--Mapper.ba_refine_principal_point", "0", "--Mapper.init_min_tri_angle", "16",
       "--Mapper.num_threads", "1"]


def colmap(*args: str, cwd: Path) -> None:
    run = subprocess.run(["colmap", *args], cwd=cwd, capture_output=True, text=True,
                         timeout=900)
    log = run.stdout[-2000:] + run.stderr[-2000:]
    assert run.returncode == 0, f"colmap {args[0]} failed:\n{log}"


def colmask_masks(images: Path, gt_masks: Path, out: Path) -> Path:
    """Mask files written by ``colmask masks`` (naming, polarity, border, camera_mask.png),
    from the ground truth through the folder segmenter.

    Not the geometry segmenter: on crane-small (320 x 180) COLMAP 3.8's mapper registers
    only 10 of 24 frames with its masks, while colmask sfm (pycolmap 4.2.1) registers all
    24 with the same masks; this test is about the file interface, not mask quality.
    """
    from colmask.masks import generate as masks

    return masks.generate(images, out, segmenter="folder",
                          segmenter_options={"masks_from": gt_masks})


def keypoints_on_invalid_pixels(database: Path, masks: Path) -> int:
    with closing(sqlite3.connect(database)) as conn:
        names = dict(conn.execute("SELECT image_id, name FROM images"))
        bad = 0
        rows = conn.execute("SELECT image_id, rows, cols, data FROM keypoints").fetchall()
        for image_id, n, cols, data in rows:
            xy = np.frombuffer(data, np.float32).reshape(n, cols)[:, :2].astype(int)
            valid = read_mask(masks / f"{names[image_id]}.png")
            bad += int((~valid[xy[:, 1], xy[:, 0]]).sum())
    return bad


def largest_model(sparse: Path) -> pycolmap.Reconstruction:
    models = [pycolmap.Reconstruction(str(p)) for p in sorted(sparse.iterdir()) if p.is_dir()]
    assert models, "COLMAP wrote no model"
    return max(models, key=lambda m: m.num_reg_images())


@pytest.fixture(scope="module")
def masked_workflow(crane_small, tmp_path_factory):
    root = tmp_path_factory.mktemp("colmap38")
    images = crane_small / "images"
    masks = colmask_masks(images, crane_small / "gt" / "masks", root / "masks")
    db = root / "database.db"
    colmap("feature_extractor", "--database_path", str(db), "--image_path", str(images),
           "--ImageReader.mask_path", str(masks), *EXTRACT, cwd=root)
    colmap("sequential_matcher", "--database_path", str(db), *MATCH, cwd=root)
    (root / "sparse").mkdir()
    colmap("mapper", "--database_path", str(db), "--image_path", str(images),
           "--output_path", str(root / "sparse"), *MAP, cwd=root)
    return crane_small, root, masks


def test_colmap_38_honours_colmask_masks(masked_workflow):
    _, root, masks = masked_workflow
    assert keypoints_on_invalid_pixels(root / "database.db", masks) == 0


def test_colmap_38_registers_the_masked_sequence(masked_workflow):
    crane, root, _ = masked_workflow
    model = largest_model(root / "sparse")
    # COLMAP 3.8's mapper keeps only part of this tiny 320 x 180 sequence (14-24 of 24 frames
    # between runs; pycolmap 4.2.1 registers all 24): require a real model (its minimum model
    # size) with correct poses rather than completeness
    assert model.num_reg_images() >= MIN_MODEL_SIZE
    model_dir = root / "largest"
    model_dir.mkdir(exist_ok=True)
    model.write(str(model_dir))
    from colmask.evaluate.sparse import evaluate

    result = evaluate(model_dir, crane / "gt" / "sparse")
    # COLMAP 3.8 is not repeatable here: with the same database its mapper is, but its CPU
    # matcher's raw matches differed for 117 of 179 pairs between two identical runs, and
    # the extractor's image ids follow its threads. Over 8 runs the median centre error
    # was 0.006-0.079 of the path length (under 0.05 in 4), and 0.105 once in CI
    assert result["center_error_rel"]["median"] < 0.15


def test_apply_masks_on_a_colmap_38_database(masked_workflow, tmp_path):
    crane, _, masks = masked_workflow
    images = crane / "images"
    plain = tmp_path / "plain.db"
    colmap("feature_extractor", "--database_path", str(plain), "--image_path", str(images),
           *EXTRACT, cwd=tmp_path)
    colmap("sequential_matcher", "--database_path", str(plain), *MATCH, cwd=tmp_path)
    assert keypoints_on_invalid_pixels(plain, masks) > 0
    before = plain.read_bytes()
    run = subprocess.run(
        [sys.executable, "-m", "colmask", "apply-masks", str(plain), "--masks", str(masks),
         "-o", str(tmp_path / "masked.db")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert plain.read_bytes() == before
    assert keypoints_on_invalid_pixels(tmp_path / "masked.db", masks) == 0
    # COLMAP 3.8 still reads the re-verified copy
    (tmp_path / "sparse").mkdir()
    colmap("mapper", "--database_path", str(tmp_path / "masked.db"), "--image_path",
           str(images), "--output_path", str(tmp_path / "sparse"), *MAP, cwd=tmp_path)
    assert largest_model(tmp_path / "sparse").num_reg_images() >= MIN_MODEL_SIZE
