"""Database-level masks: v_ij match filtering and ``apply-masks`` on a copy."""

from __future__ import annotations

import hashlib
import sqlite3
from contextlib import closing
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from colmask.errors import ColmaskError
from colmask.io.mask_files import write_mask
from colmask.sparse.database import (
    apply_masks,
    filter_matches,
    keypoint_validity,
    pair_id_to_images,
)

WIDTH, HEIGHT = 320, 240


def synthetic_database(path: Path, frames: int = 6, seed: int = 0) -> pycolmap.Reconstruction:
    """A pycolmap-synthesised database: keypoints, descriptors, matches, verified geometries."""
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = 1
    options.num_frames_per_rig = frames
    options.num_points3D = 300
    options.camera_width, options.camera_height = WIDTH, HEIGHT
    options.camera_params = [300.0, WIDTH / 2, HEIGHT / 2, 0.0]
    pycolmap.set_random_seed(seed)
    db = pycolmap.Database.open(str(path))
    reconstruction = pycolmap.synthesize_dataset(options, db)
    db.close()
    return reconstruction


def _keypoints(db: Path) -> dict[str, np.ndarray]:
    with closing(sqlite3.connect(db)) as conn:
        names = dict(conn.execute("SELECT image_id, name FROM images"))
        return {
            names[i]: np.frombuffer(d, np.float32).reshape(n, c)[:, :2]
            for i, n, c, d in conn.execute("SELECT image_id, rows, cols, data FROM keypoints")
        }


def _matched_coordinates(db: Path) -> set[tuple]:
    """Every raw match as (name1, x1, y1, name2, x2, y2): index-free, survives renumbering."""
    kps = _keypoints(db)
    with closing(sqlite3.connect(db)) as conn:
        names = dict(conn.execute("SELECT image_id, name FROM images"))
        out = set()
        for pair_id, n, data in conn.execute("SELECT pair_id, rows, data FROM matches"):
            if not n:
                continue
            id1, id2 = pair_id_to_images(pair_id)
            for a, b in np.frombuffer(data, np.uint32).reshape(n, 2):
                x1, y1 = kps[names[id1]][a]
                x2, y2 = kps[names[id2]][b]
                out.add((names[id1], round(float(x1), 3), round(float(y1), 3),
                         names[id2], round(float(x2), 3), round(float(y2), 3)))
    return out


def _left_half_masks(folder: Path, names) -> Path:
    valid = np.ones((HEIGHT, WIDTH), bool)
    valid[:, : WIDTH // 2] = False
    for name in names:
        write_mask(folder / f"{name}.png", valid)
    return folder


@pytest.fixture()
def database(tmp_path) -> Path:
    path = tmp_path / "in" / "database.db"
    path.parent.mkdir()
    synthetic_database(path)
    return path


@pytest.fixture()
def masks(tmp_path, database) -> Path:
    return _left_half_masks(tmp_path / "masks", _keypoints(database))


def test_keypoint_validity_uses_colmaps_pixel_lookup():
    valid = np.zeros((4, 6), bool)
    valid[1, 2] = True
    # COLMAP looks up (int(x), int(y)): x in [2, 3), y in [1, 2) is pixel (row 1, col 2)
    xy = np.array([[2.0, 1.0], [2.99, 1.99], [3.0, 1.5], [2.5, 0.99], [-0.5, 1.5], [6.1, 1.0]])
    assert keypoint_validity(xy, valid).tolist() == [True, True, False, False, False, False]


def test_pair_ids_decode_like_pycolmap():
    for id1, id2 in [(1, 2), (3, 70), (1000, 123456)]:
        assert pair_id_to_images(pycolmap.image_pair_to_pair_id(id1, id2)) == (id1, id2)


def test_filter_matches_keeps_only_valid_valid_pairs(database, masks):
    before = _matched_coordinates(database)
    stats = filter_matches(database, masks)
    after = _matched_coordinates(database)
    expected = {m for m in before if m[1] >= WIDTH / 2 and m[4] >= WIDTH / 2}
    assert after == expected
    assert 0 < len(after) < len(before)
    assert stats.matches_before == len(before) and stats.matches_after == len(after)
    # keypoints stay: the matches index them
    assert stats.keypoints_after < stats.keypoints_before
    assert sum(len(k) for k in _keypoints(database).values()) == stats.keypoints_before


def test_apply_masks_copies_removes_remaps_and_reverifies(tmp_path, database, masks):
    digest = hashlib.sha256(database.read_bytes()).hexdigest()
    before = _matched_coordinates(database)
    out = apply_masks(database, masks, tmp_path / "out" / "masked.db")

    assert hashlib.sha256(database.read_bytes()).hexdigest() == digest  # original untouched
    kps = _keypoints(out)
    assert all((k[:, 0] >= WIDTH / 2).all() for k in kps.values())
    with closing(sqlite3.connect(out)) as conn:
        for image_id, n_kp, n_desc in conn.execute(
            "SELECT k.image_id, k.rows, d.rows FROM keypoints k JOIN descriptors d "
            "ON k.image_id = d.image_id"
        ):
            assert n_kp == n_desc, image_id
        geometries = conn.execute("SELECT rows, config FROM two_view_geometries").fetchall()
    # renumbered indices still point at the same keypoint coordinates
    assert _matched_coordinates(out) == {
        m for m in before if m[1] >= WIDTH / 2 and m[4] >= WIDTH / 2
    }
    assert geometries and all(rows >= 15 for rows, _ in geometries)
    assert out.with_name("masked.db.report.json").is_file()


def test_apply_masks_descriptors_follow_their_keypoints(tmp_path, database, masks):
    """The descriptor rows kept are those of the kept keypoints, in the same order."""

    def rows(db):
        with closing(sqlite3.connect(db)) as conn:
            return {
                i: (np.frombuffer(k, np.float32).reshape(n, c)[:, :2],
                    np.frombuffer(d, np.uint8).reshape(n, -1))
                for i, n, c, k, d in conn.execute(
                    "SELECT k.image_id, k.rows, k.cols, k.data, d.data FROM keypoints k "
                    "JOIN descriptors d ON k.image_id = d.image_id")
            }

    old, new = rows(database), rows(apply_masks(database, masks, tmp_path / "m.db"))
    for image_id, (xy, desc) in old.items():
        keep = xy[:, 0] >= WIDTH / 2
        np.testing.assert_array_equal(new[image_id][0], xy[keep])
        np.testing.assert_array_equal(new[image_id][1], desc[keep])


def test_apply_masks_refuses_existing_output_and_the_input(tmp_path, database, masks):
    out = tmp_path / "m.db"
    out.write_bytes(b"keep me")
    with pytest.raises(ColmaskError, match="already exists"):
        apply_masks(database, masks, out)
    assert out.read_bytes() == b"keep me"
    apply_masks(database, masks, out, overwrite=True)
    assert out.stat().st_size > 100
    with pytest.raises(ColmaskError, match="is the input database"):
        apply_masks(database, masks, database, overwrite=True)


def test_missing_masks_are_listed(tmp_path, database, masks):
    gone = sorted(masks.iterdir())[:2]
    for path in gone:
        path.unlink()
    with pytest.raises(ColmaskError, match="2 image") as info:
        apply_masks(database, masks, tmp_path / "m.db")
    for path in gone:
        assert path.name.removesuffix(".png") in str(info.value)
    assert not (tmp_path / "m.db").exists()


def test_mask_of_the_wrong_size_names_both_sizes(tmp_path, database, masks):
    victim = sorted(masks.iterdir())[0]
    write_mask(victim, np.ones((HEIGHT // 2, WIDTH // 2), bool))
    with pytest.raises(ColmaskError, match=rf"{WIDTH // 2}x{HEIGHT // 2}.*{WIDTH}x{HEIGHT}"):
        filter_matches(database, masks)


def test_not_a_database(tmp_path, masks):
    bogus = tmp_path / "x.db"
    bogus.write_text("hello")
    with pytest.raises(ColmaskError, match="not a COLMAP database"):
        filter_matches(bogus, masks)
