"""OpenMVS ``.dmap`` I/O and the ``openmvs`` depth filter, on files packed by hand.

The writer here packs bytes field by field from ../shared/notes/colmap-openmvs.md,
independently of colmask.io.openmvs, so a layout mistake in colmask cannot
cancel out in a round trip.
"""

from __future__ import annotations

import struct
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from colmask.dense.depth_filters import filter_depth, mask_to_depth_size
from colmask.errors import ColmaskError
from colmask.io.mask_files import read_mask, write_mask
from colmask.io.openmvs import HAS_CONF, HAS_DEPTH, HAS_NORMAL, HAS_VIEWS, encode_dmap, read_dmap

IMAGE_W, IMAGE_H, DEPTH_W, DEPTH_H = 40, 30, 20, 15


def documented_dmap(
    *, bits=HAS_DEPTH | HAS_NORMAL | HAS_CONF | HAS_VIEWS, image_path="../images/00003.jpg",
    ids=(3, 1, 7), seed=0, depth_size=(DEPTH_W, DEPTH_H), image_size=(IMAGE_W, IMAGE_H),
    padding=0,
):
    """(bytes, fields) of a dmap packed by hand from the documented layout."""
    rng = np.random.default_rng(seed)
    dw, dh = depth_size
    f = {
        "K": np.array([[30.0, 0, 19.5], [0, 31.0, 14.5], [0, 0, 1]]),
        "R": np.linalg.qr(rng.normal(size=(3, 3)))[0],
        "C": rng.normal(size=3),
        "depth": rng.uniform(1, 5, (dh, dw)).astype("<f4"),
        "normal": rng.normal(size=(dh, dw, 3)).astype("<f4"),
        "conf": rng.uniform(0, 1, (dh, dw)).astype("<f4"),
        "views": rng.integers(0, 255, (dh, dw, 4), dtype=np.uint8),
    }
    out = b"DR" + struct.pack("<BB", bits, padding)
    out += struct.pack("<IIII", *image_size, dw, dh) + struct.pack("<ff", 0.5, 6.0)
    assert len(out) == 28
    name = image_path.encode()
    out += struct.pack("<H", len(name)) + name
    out += struct.pack("<I", len(ids)) + struct.pack(f"<{len(ids)}I", *ids)
    out += struct.pack("<9d", *f["K"].ravel()) + struct.pack("<9d", *f["R"].ravel())
    out += struct.pack("<3d", *f["C"])
    out += f["depth"].tobytes()
    if bits & HAS_NORMAL:
        out += f["normal"].tobytes()
    if bits & HAS_CONF:
        out += f["conf"].tobytes()
    if bits & HAS_VIEWS:
        out += f["views"].tobytes()
    return out, f


def test_read_documented_layout(tmp_path):
    raw, f = documented_dmap()
    path = tmp_path / "depth0003.dmap"
    path.write_bytes(raw)
    d = read_dmap(path)
    assert d.image_path == "../images/00003.jpg" and d.ids == [3, 1, 7]
    assert d.image_size == (IMAGE_W, IMAGE_H) and d.depth_size == (DEPTH_W, DEPTH_H)
    assert d.depth_range == (0.5, 6.0)
    for key, value in (("K", d.K), ("R", d.R), ("C", d.C)):
        assert np.array_equal(value, f[key])
    assert np.array_equal(d.depth, f["depth"]) and np.array_equal(d.normal, f["normal"])
    assert np.array_equal(d.confidence, f["conf"]) and np.array_equal(d.views, f["views"])
    assert encode_dmap(d) == raw  # byte-exact round trip


@pytest.mark.parametrize("bits", [HAS_DEPTH, HAS_DEPTH | HAS_NORMAL, HAS_DEPTH | HAS_CONF,
                                  HAS_DEPTH | HAS_VIEWS, HAS_DEPTH | HAS_NORMAL | HAS_CONF])
def test_optional_maps_round_trip(tmp_path, bits):
    raw, _ = documented_dmap(bits=bits, padding=7)
    path = tmp_path / "depth0000.dmap"
    path.write_bytes(raw)
    d = read_dmap(path)
    assert (d.normal is not None) == bool(bits & HAS_NORMAL)
    assert (d.confidence is not None) == bool(bits & HAS_CONF)
    assert (d.views is not None) == bool(bits & HAS_VIEWS)
    assert d.padding == 7 and encode_dmap(d) == raw


# --- malformed files: a clear error, quickly, without a large allocation ---------------------


def _corrupt_cases():
    raw, _ = documented_dmap()
    huge = bytearray(raw)
    struct.pack_into("<IIII", huge, 4, 2**31, 2**31, 2**30, 2**30)  # 4 GiB-pixel maps
    many_ids = bytearray(raw)
    name_len = struct.unpack_from("<H", raw, 28)[0]
    struct.pack_into("<I", many_ids, 30 + name_len, 2**31)
    long_name = bytearray(raw)
    struct.pack_into("<H", long_name, 28, 65535)
    bigger_depth = bytearray(raw)
    struct.pack_into("<II", bigger_depth, 12, IMAGE_W + 1, DEPTH_H)
    return {
        "empty": (b"", "header needs 28 bytes"),
        "short header": (raw[:20], "header needs 28 bytes"),
        "bad magic": (b"XX" + raw[2:], "magic"),
        "no depth bit": (raw[:2] + bytes([HAS_NORMAL]) + raw[3:], "content type"),
        "unknown bits": (raw[:2] + bytes([0x31]) + raw[3:], "content type"),
        "huge size": (bytes(huge), "header says"),
        "many ids": (bytes(many_ids), "view IDs"),
        "long name": (bytes(long_name), "needs"),
        "depth bigger than image": (bytes(bigger_depth), "no larger than the image"),
        "truncated in K": (raw[:60], "header says 20x15 px maps"),
        "truncated in depth": (raw[:400], "header says 20x15 px maps"),
        "truncated in views": (raw[:-1], "views map needs"),
    }


@pytest.mark.parametrize("case", list(_corrupt_cases()))
def test_malformed_dmap(tmp_path, case):
    data, message = _corrupt_cases()[case]
    path = tmp_path / "depth0001.dmap"
    path.write_bytes(data)
    tracemalloc.start()
    try:
        with pytest.raises(ColmaskError, match=message) as info:
            read_dmap(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert str(path) in str(info.value)
    assert peak < 10 * len(data) + 2**20  # nothing sized from the header was allocated


# --- the openmvs depth filter -----------------------------------------------------------------


def _folder(tmp_path: Path, n: int = 2):
    work, masks = tmp_path / "mvs", tmp_path / "masks"
    work.mkdir()
    valids = []
    for i in range(n):
        raw, _ = documented_dmap(image_path=f"../images/{i:05d}.jpg", ids=(i, 1 - i), seed=i)
        (work / f"depth{i:04d}.dmap").write_bytes(raw)
        valid = np.ones((IMAGE_H, IMAGE_W), bool)
        valid[5 + i : 17, 3:21 + i] = False
        write_mask(masks / f"{i:05d}.jpg.png", valid)  # COLMAP naming, as colmask writes
        valids.append(valid)
    return work, masks, valids


def test_openmvs_filter_keeps_unchanged_fields(tmp_path):
    work, masks, valids = _folder(tmp_path)
    before = {p.name: p.read_bytes() for p in work.iterdir()}
    out = filter_depth(work, masks, tmp_path / "out", fmt="openmvs")
    assert {p.name: p.read_bytes() for p in work.iterdir()} == before
    for i, valid in enumerate(valids):
        d0 = read_dmap(work / f"depth{i:04d}.dmap")
        d1 = read_dmap(out / f"depth{i:04d}.dmap")
        small = mask_to_depth_size(valid, d0.depth_size, rule="opencv")
        assert (~small).any()
        assert (d1.depth[~small] == 0).all() and (d1.normal[~small] == 0).all()
        assert (d1.confidence[~small] == 0).all()
        assert np.array_equal(d1.depth[small], d0.depth[small])
        assert np.array_equal(d1.normal[small], d0.normal[small])
        assert np.array_equal(d1.confidence[small], d0.confidence[small])
        assert np.array_equal(d1.views, d0.views)
        for key in ("image_path", "ids", "image_size", "depth_range", "padding"):
            assert getattr(d1, key) == getattr(d0, key)
        for key in ("K", "R", "C"):
            assert np.array_equal(getattr(d1, key), getattr(d0, key))
        # DensifyPointCloud --mask-path OUT/masks --ignore-mask-label 0: basename.mask.png
        exported = read_mask(out / "masks" / f"{i:05d}.mask.png")
        assert np.array_equal(exported, valid)


def test_openmvs_filter_accepts_openmvs_mask_names(tmp_path):
    work, masks, valids = _folder(tmp_path, n=1)
    (masks / "00000.jpg.png").rename(masks / "00000.mask.png")
    out = filter_depth(work, masks, tmp_path / "out", fmt="openmvs")
    assert (read_dmap(out / "depth0000.dmap").depth == 0).any()


def test_openmvs_filter_bad_input(tmp_path):
    work, masks, _ = _folder(tmp_path)
    write_mask(masks / "00001.jpg.png", np.ones((15, 20), bool))  # depth size, not image size
    with pytest.raises(ColmaskError, match=r"20x15 px but its undistorted image is 40x30"):
        filter_depth(work, masks, tmp_path / "out", fmt="openmvs")
    assert not (tmp_path / "out" / "depth0000.dmap").exists()  # nothing written before checks
    (masks / "00001.jpg.png").unlink()
    with pytest.raises(ColmaskError, match=r"no mask for ../images/00001.jpg.*00001.mask.png"):
        filter_depth(work, masks, tmp_path / "out2", fmt="openmvs")
    with pytest.raises(ColmaskError, match="no OpenMVS depth maps"):
        filter_depth(tmp_path / "masks", masks, tmp_path / "out3", fmt="openmvs")


def test_openmvs_filter_in_place(tmp_path):
    work, masks, valids = _folder(tmp_path, n=1)
    out = filter_depth(work, masks, tmp_path / "out", fmt="openmvs", in_place=True)
    assert not (out / "depth0000.dmap").exists() and (out / "masks" / "00000.mask.png").is_file()
    assert (read_dmap(work / "depth0000.dmap").depth == 0).any()
