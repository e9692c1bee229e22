"""APD-MVS file formats: matrix files, cameras, pair.txt, view scores, depth ranges."""

from __future__ import annotations

import struct
import tracemalloc

import numpy as np
import pytest

from colmask.errors import ColmaskError
from colmask.io import apd as apd_io


@pytest.mark.parametrize("dtype,channels,code", [("<f4", 1, 5), ("<f4", 3, 21), ("u1", 1, 0),
                                                 ("<i4", 1, 4)])
def test_mat_layout(tmp_path, dtype, channels, code):
    rng = np.random.default_rng(0)
    shape = (5, 7) if channels == 1 else (5, 7, channels)
    array = (rng.random(shape) * 100).astype(dtype)
    path = apd_io.write_mat(tmp_path / "m.dmb", array)
    raw = path.read_bytes()
    # the documented layout: int32 version 1, rows, cols, OpenCV type, then row-major data
    assert struct.unpack_from("<iiii", raw) == (1, 5, 7, code)
    assert raw[16:] == np.ascontiguousarray(array).tobytes()
    back = apd_io.read_mat(path)
    assert back.dtype == np.dtype(dtype) and np.array_equal(back, array)


def test_mat_rejects_other_types():
    with pytest.raises(ValueError, match="no APD matrix type"):
        apd_io.encode_mat(np.zeros((2, 2), np.float64))


@pytest.mark.parametrize("raw,message", [
    (b"", "shorter than a header"),
    (struct.pack("<iiii", 2, 4, 4, 5), "version 2"),
    (struct.pack("<iiii", 1, 4, 4, 6), "unsupported OpenCV type 6"),
    (struct.pack("<iiii", 1, -4, 4, 5), "size 4x-4"),
    (struct.pack("<iiii", 1, 2**30, 2**30, 21) + b"\0" * 64, "header says"),
    (struct.pack("<iiii", 1, 4, 4, 5) + b"\0" * 63, "but 63 bytes follow"),
])
def test_mat_malformed(tmp_path, raw, message):
    path = tmp_path / "depths.dmb"
    path.write_bytes(raw)
    tracemalloc.start()
    try:
        with pytest.raises(ColmaskError, match=message):
            apd_io.read_mat(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 2**20


def test_camera_round_trip(tmp_path):
    extrinsic = np.eye(4)
    extrinsic[:3, 3] = [0.5, -1, 6]
    cam = apd_io.ApdCamera(extrinsic, np.array([[50, 0, 31.5], [0, 51, 23.5], [0, 0, 1]]),
                           4.5, 7.5, 0.0157, 192)
    path = tmp_path / "00000003_cam.txt"
    path.write_text(apd_io.format_camera(cam))
    tokens = path.read_text().split()
    assert tokens[0] == "extrinsic" and tokens[17] == "intrinsic" and len(tokens) == 31
    back = apd_io.read_camera(path)
    assert np.allclose(back.cam_from_world, extrinsic) and np.allclose(back.K, cam.K)
    assert (back.depth_min, back.depth_max) == (4.5, 7.5)


def test_pairs_round_trip(tmp_path):
    pairs = [[(1, 60.0), (2, 0.0)], [(0, 60.0), (2, 12.0)], [(1, 12.0), (0, 0.0)]]
    path = tmp_path / "pair.txt"
    path.write_text(apd_io.format_pairs(pairs))
    assert path.read_text().splitlines()[:3] == ["3", "0", "2 1 60 2 0"]
    assert apd_io.read_pairs(path) == dict(enumerate(pairs))
    path.write_text("2\n0\n3 1 5\n")
    with pytest.raises(ColmaskError, match="malformed APD-MVS pair file"):
        apd_io.read_pairs(path)


def test_view_scores_count_shared_points_and_drop_narrow_baselines():
    xyz = {k: np.array([k * 0.1, 0.0, 0.0]) for k in range(10)}
    centers = np.array([[0, 0, 6.0], [1, 0, 6.0], [1.001, 0, 6.0]])
    ids = [np.arange(10), np.arange(5, 10), np.arange(10)]
    scores = apd_io.view_scores(centers, ids, xyz)
    assert scores[0, 1] == 5 and scores[0, 2] == 10  # shared points, wide baseline
    assert scores[1, 2] == 0  # ~0.01 deg triangulation angle: no score
    assert np.array_equal(scores, scores.T)
    sources = apd_io.select_sources(scores, max_sources=1)
    assert sources == [[(2, 10.0)], [(0, 5.0)], [(0, 10.0)]]


def test_depth_range_percentiles():
    z = np.arange(1, 101, dtype=float)
    dmin, dmax = apd_io.depth_range(z)
    assert dmin == pytest.approx(2 * 0.75) and dmax == pytest.approx(100 * 1.25)
    assert apd_io.depth_range(np.array([-1.0])) == (0.0, 0.0)
