"""COLMAP depth/normal map I/O: planar layout, round trips, malformed headers."""

from __future__ import annotations

import numpy as np
import pytest

from colmask.errors import ColmaskError
from colmask.io.depth_maps import read_array, write_array


def test_round_trip_and_planar_layout(tmp_path):
    normals = np.random.default_rng(0).random((4, 5, 3)).astype(np.float32)
    path = write_array(tmp_path / "n.bin", normals)
    data = path.read_bytes()
    assert data.startswith(b"5&4&3&")
    planes = np.frombuffer(data[len(b"5&4&3&") :], "<f4")
    # planar: all of channel 0 first, index c*W*H + row*W + col
    assert planes[1 * 20 + 2 * 5 + 3] == normals[2, 3, 1]
    np.testing.assert_array_equal(read_array(path), normals)
    depth = np.arange(6, dtype=np.float32).reshape(2, 3)
    np.testing.assert_array_equal(read_array(write_array(tmp_path / "d.bin", depth)), depth)


def test_pycolmap_reads_our_depth_maps(tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    depth = np.random.default_rng(1).random((6, 9)).astype(np.float32)
    path = write_array(tmp_path / "d.bin", depth)
    if not hasattr(pycolmap, "DepthMap"):
        pytest.skip("pycolmap without DepthMap")
    dm = pycolmap.DepthMap()
    dm.read(str(path))
    np.testing.assert_allclose(dm.to_array(), depth)


@pytest.mark.parametrize(
    "blob, message",
    [
        (b"", "no 'W&H&C&' header"),
        (b"garbage without ampersands", "no 'W&H&C&' header"),
        (b"4&x&1&" + bytes(64), "bad header field"),
        (b"0&4&1&", "header 0&4&1&"),
        (b"4&4&2&" + bytes(128), "header 4&4&2&"),
        (b"4&4&1&" + bytes(10), "64 bytes"),
        (b"99999999&99999999&3&" + bytes(8), "bytes"),  # huge claim, tiny file: no allocation
    ],
)
def test_malformed_maps_raise_naming_the_file(tmp_path, blob, message):
    path = tmp_path / "bad.bin"
    path.write_bytes(blob)
    with pytest.raises(ColmaskError, match=message) as info:
        read_array(path)
    assert "bad.bin" in str(info.value)
