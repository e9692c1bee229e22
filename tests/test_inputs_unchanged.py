"""Inputs never change: every command that reads a user's database, workspace or masks leaves
them byte-identical (same files, same bytes, same modification times), also when it fails.
"""

from __future__ import annotations

import hashlib
import os
import sqlite3
from contextlib import closing
from pathlib import Path

import numpy as np
import pytest
from fakes.scenes import build_plane_workspace

from colmask.cli import main
from colmask.io.mask_files import write_mask


def tree_state(*roots: Path) -> dict[str, tuple[str, int]]:
    """path -> (sha256, mtime ns) of every file under ``roots`` (a root may be one file)."""
    state = {}
    for root in roots:
        paths = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
        for p in paths:
            state[str(p)] = (hashlib.sha256(p.read_bytes()).hexdigest(), os.stat(p).st_mtime_ns)
    assert state, f"nothing to hash under {roots}"
    return state


def run_unchanged(args: list[str], *inputs: Path, code: int = 0) -> None:
    before = tree_state(*inputs)
    assert main(args) == code
    assert tree_state(*inputs) == before


@pytest.fixture(scope="module")
def plane(tmp_path_factory):
    """A dense workspace with depth/normal maps and fusion.cfg, and its masks (fakes.scenes)."""
    return build_plane_workspace(tmp_path_factory.mktemp("plane"))


def test_filter_depth(plane, tmp_path):
    run_unchanged(["filter-depth", str(plane.workspace), "--masks", str(plane.masks),
                   "-o", str(tmp_path / "filtered")], plane.workspace, plane.masks)
    assert any((tmp_path / "filtered").rglob("*.bin"))


def test_fuse(plane, tmp_path):
    run_unchanged(["fuse", str(plane.workspace), "--masks", str(plane.masks),
                   "-o", str(tmp_path / "cloud.ply")], plane.workspace, plane.masks)
    assert (tmp_path / "cloud.ply").is_file()


def test_a_failing_command_leaves_its_inputs_too(plane, tmp_path):
    # a mask that does not decode: the command fails part-way, the inputs stay as they were
    masks = tmp_path / "masks"
    masks.mkdir()
    for p in plane.masks.iterdir():
        (masks / p.name).write_bytes(p.read_bytes())
    first = sorted(masks.iterdir())[-1]
    first.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(40))
    run_unchanged(["filter-depth", str(plane.workspace), "--masks", str(masks),
                   "-o", str(tmp_path / "filtered")], plane.workspace, masks, code=2)


@pytest.fixture(scope="module")
def database(tmp_path_factory) -> tuple[Path, Path]:
    from test_colmap_db import HEIGHT, WIDTH, synthetic_database

    root = tmp_path_factory.mktemp("db")
    synthetic_database(root / "database.db", frames=3)
    valid = np.ones((HEIGHT, WIDTH), bool)
    valid[:, : WIDTH // 3] = False
    with closing(sqlite3.connect(root / "database.db")) as conn:
        for (name,) in conn.execute("SELECT name FROM images"):
            write_mask(root / "masks" / f"{name}.png", valid)
    return root / "database.db", root / "masks"


def test_apply_masks(database, tmp_path):
    db, masks = database
    # the database's folder too: no -journal, -wal or -shm beside it
    run_unchanged(["apply-masks", str(db), "--masks", str(masks), "-o", str(tmp_path / "m.db")],
                  db.parent)
    assert (tmp_path / "m.db").is_file()


@pytest.fixture(scope="module")
def distorted(tmp_path_factory) -> Path:
    """A distorted synthetic model with images and masks, undistorted into ``dense/``."""
    import cv2
    import pycolmap

    root = tmp_path_factory.mktemp("undistort")
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_frames_per_rig, options.num_points3D = 1, 3, 50
    options.camera_width, options.camera_height = 80, 60
    options.camera_params = [70.0, 40.5, 29.5, 0.08]  # SIMPLE_RADIAL
    pycolmap.set_random_seed(0)
    model = pycolmap.synthesize_dataset(options)
    (root / "sparse").mkdir()
    (root / "images").mkdir()
    model.write(str(root / "sparse"))
    rng = np.random.default_rng(0)
    valid = np.ones((60, 80), bool)
    valid[20:40, 30:50] = False
    for image in model.images.values():
        cv2.imwrite(str(root / "images" / image.name), rng.integers(0, 255, (60, 80, 3), np.uint8))
        write_mask(root / "masks" / f"{image.name}.png", valid)
    pycolmap.undistort_images(str(root / "dense"), str(root / "sparse"), str(root / "images"))
    return root


def test_undistort_masks(distorted, tmp_path):
    run_unchanged(["undistort-masks", str(distorted / "dense"), "--masks",
                   str(distorted / "masks"), "--model", str(distorted / "sparse"),
                   "-o", str(tmp_path / "undistorted")],
                  distorted / "dense", distorted / "masks", distorted / "sparse")
    assert len(list((tmp_path / "undistorted").glob("*.png"))) == 3


def test_eval_masks(tmp_path):
    rng = np.random.default_rng(0)
    for folder in ("pred", "gt"):
        for name in ("a.jpg", "b.jpg"):
            write_mask(tmp_path / folder / f"{name}.png", rng.random((12, 16)) > 0.2)
    ignore = write_mask(tmp_path / "ignore.png", np.ones((12, 16), bool))
    run_unchanged(["eval", "masks", str(tmp_path / "pred"), str(tmp_path / "gt"),
                   "--ignore", str(ignore), "--json", str(tmp_path / "out" / "m.json")],
                  tmp_path / "pred", tmp_path / "gt", ignore)
