"""Fuzzed readers: a corrupt file gives one ColmaskError naming it, within the file's budget.

Every format colmask reads is written valid by colmask's (or pycolmap's) own
writer, then truncated, byte-flipped, given huge or negative header fields,
NaN/inf payloads, or replaced by random bytes. The reader must either read
it or raise :class:`ColmaskError` with a one-line message naming the file;
any other exception, a hang (hypothesis' deadline) or a Python/numpy
allocation beyond what the file size justifies (tracemalloc) fails.

NaN/inf decisions (docs/reliability.md, "Fuzzed readers"):
- per-pixel map payloads (COLMAP .bin, OpenMVS .dmap maps, APD .dmb) are data
  and read bit-exactly; the readers are codecs, and fusion and filter-depth treat a
  non-finite depth as none (tests/test_non_finite_depths.py);
- geometry is refused: COLMAP model intrinsics, poses and points, .dmap K/R/C,
  APD camera files and pair scores, PLY vertex positions;
- JSON reports accept NaN/Infinity (Python's json writes them);
- database keypoints with non-finite coordinates lie on no pixel: masked out.
"""

from __future__ import annotations

import math
import shutil
import sqlite3
import struct
import tracemalloc
from contextlib import closing
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from colmask.errors import ColmaskError
from colmask.io import apd as apd_io
from colmask.io import openmvs as openmvs_io
from colmask.io.binary import read_json
from colmask.io.colmap_model import read_model
from colmask.io.depth_maps import read_array, write_array
from colmask.io.mask_files import read_mask, write_mask
from colmask.io.ply import read_points, write_ply
from colmask.sparse.database import filter_matches, remove_masked_keypoints
from colmask.sparse.two_view_graph import diagnose

FUZZ = settings(
    max_examples=60, deadline=2000, derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
#: what a reader may allocate in Python/numpy beyond the file: a few copies of it, plus slack
_SLACK = 8 << 20

INT_EXTREMES = [0, 1, -1, 255, 65535, 100000, 2**31 - 1, -(2**31), 2**32 - 1, 2**63 - 1, 2**64 - 1]


def _fit(value: int, fmt: str) -> int:
    """``value`` wrapped into the range of the struct integer ``fmt`` (e.g. "<I")."""
    bits = struct.calcsize(fmt) * 8
    value %= 1 << bits
    signed = fmt[-1].islower()
    return value - (1 << bits) if signed and value >= 1 << (bits - 1) else value


@st.composite
def mutations(draw, base: bytes, fields=(), floats=()):
    """``base`` corrupted one way: truncated, flipped, a header field rewritten, NaN/inf
    injected at a float offset, bytes appended, or random bytes in its place.

    fields: (offset, struct format) of integer header fields; floats: (start, stop, item size)
    of float payload regions.
    """
    kinds = ["truncate", "flip", "append", "random"]
    kinds += ["field"] * bool(fields) * 2 + ["nan"] * bool(floats)
    kind = draw(st.sampled_from(kinds))
    data = bytearray(base)
    if kind == "truncate":
        return bytes(data[: draw(st.integers(0, max(len(base) - 1, 0)))])
    if kind == "flip":
        for _ in range(draw(st.integers(1, 8))):
            data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
        return bytes(data)
    if kind == "append":
        return bytes(data) + draw(st.binary(min_size=1, max_size=64))
    if kind == "random":
        return draw(st.binary(max_size=600))
    if kind == "field":
        offset, fmt = draw(st.sampled_from(list(fields)))
        value = draw(st.one_of(st.sampled_from(INT_EXTREMES), st.integers(-(2**64), 2**64)))
        struct.pack_into(fmt, data, offset, _fit(value, fmt))
        return bytes(data)
    start, stop, size = draw(st.sampled_from(list(floats)))
    index = draw(st.integers(0, (stop - start) // size - 1))
    value = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    struct.pack_into("<f" if size == 4 else "<d", data, start + index * size, value)
    return bytes(data)


def check_reader(read, path: Path, data: bytes):
    """Write ``data`` to ``path`` and read it: a result, or a one-line ColmaskError naming it."""
    path.write_bytes(data)
    tracemalloc.start()
    try:
        result = read(path)
    except ColmaskError as exc:
        message = str(exc)
        assert "\n" not in message, message
        assert path.name in message, message
        result = None
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    assert peak <= 4 * len(data) + _SLACK, f"{peak} bytes allocated for a {len(data)}-byte file"
    return result


# --- COLMAP depth and normal maps -------------------------------------------------------------


@pytest.fixture(scope="module")
def colmap_map(tmp_path_factory) -> bytes:
    normals = np.random.default_rng(0).random((6, 5, 3)).astype(np.float32)
    return write_array(tmp_path_factory.mktemp("map") / "n.bin", normals).read_bytes()


@FUZZ
@given(data=st.data())
def test_colmap_maps(colmap_map, tmp_path, data):
    header = len(b"5&6&3&")
    blob = data.draw(mutations(colmap_map, floats=[(header, len(colmap_map), 4)]))
    if data.draw(st.booleans()):  # a textual header with huge or negative sizes
        w, h = data.draw(st.sampled_from(INT_EXTREMES)), data.draw(st.sampled_from(INT_EXTREMES))
        c = data.draw(st.sampled_from([1, 3, -1, 2**40]))
        blob = f"{w}&{h}&{c}&".encode() + blob[header:]
    out = check_reader(read_array, tmp_path / "fuzz.geometric.bin", blob)
    if out is not None:
        # per-pixel payloads are data: NaN/inf read back bit-exactly
        assert out.dtype == np.float32


def test_colmap_map_claiming_100000_squared_is_refused_before_allocating(tmp_path):
    check_reader(read_array, tmp_path / "huge.bin", b"100000&100000&1&" + bytes(64))
    with pytest.raises(ColmaskError, match="huge.bin"):
        read_array(tmp_path / "huge.bin")


# --- OpenMVS .dmap ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dmap(tmp_path_factory) -> tuple[bytes, list, list]:
    rng = np.random.default_rng(1)
    d = openmvs_io.DepthData(
        image_path="images/a.png", ids=[0, 1, 2], image_size=(8, 6),
        K=np.eye(3), R=np.eye(3), C=np.zeros(3),
        depth=rng.random((6, 8)).astype(np.float32),
        normal=rng.random((6, 8, 3)).astype(np.float32),
        confidence=rng.random((6, 8)).astype(np.float32),
        views=rng.integers(0, 255, (6, 8, 4)).astype(np.uint8), depth_range=(0.5, 3.0),
    )
    blob = openmvs_io.encode_dmap(d)
    fields = [(2, "<B"), (3, "<B"), (4, "<I"), (8, "<I"), (12, "<I"), (16, "<I"), (28, "<H")]
    name_end = 30 + len(d.image_path)
    fields.append((name_end, "<I"))
    geometry = name_end + 4 + 4 * len(d.ids)
    maps = geometry + 21 * 8
    floats = [(geometry, maps, 8), (maps, maps + 48 * 4 * 5, 4)]
    return blob, fields, floats


@FUZZ
@given(data=st.data())
def test_openmvs_dmaps(dmap, tmp_path, data):
    blob, fields, floats = dmap
    out = check_reader(openmvs_io.read_dmap, tmp_path / "depth0000.dmap",
                       data.draw(mutations(blob, fields, floats)))
    if out is not None:
        for array in (out.K, out.R, out.C):
            assert np.isfinite(array).all()  # geometry is refused when not finite


# --- APD-MVS .dmb, cameras, pair.txt ------------------------------------------------------------


@pytest.fixture(scope="module")
def dmb() -> bytes:
    return apd_io.encode_mat(np.random.default_rng(2).random((5, 7, 3)).astype(np.float32))


@FUZZ
@given(data=st.data())
def test_apd_matrices(dmb, tmp_path, data):
    fields = [(0, "<i"), (4, "<i"), (8, "<i"), (12, "<i")]
    check_reader(apd_io.read_mat, tmp_path / "depths.dmb",
                 data.draw(mutations(dmb, fields, [(16, len(dmb), 4)])))


def _text_mutations(text: str):
    """Text formats: byte mutations, plus numbers swapped for NaN, inf, huge or empty tokens."""
    tokens = text.split(" ")
    swapped = st.builds(
        lambda i, t: " ".join(tokens[:i] + [t] + tokens[i + 1 :]).encode(),
        st.integers(0, len(tokens) - 1),
        st.sampled_from(["nan", "inf", "-inf", "1e999", "99999999999999999999", "", "x", "-1"]),
    )
    return st.one_of(mutations(text.encode()), swapped)


APD_CAMERA = apd_io.format_camera(apd_io.ApdCamera(
    cam_from_world=np.eye(4), K=np.array([[100, 0, 32], [0, 100, 24], [0, 0, 1.0]]),
    depth_min=0.5, depth_max=4.0,
))
APD_PAIRS = apd_io.format_pairs([[(1, 30.0), (2, 10.0)], [(0, 30.0)], [(0, 10.0)]])


@FUZZ
@given(blob=_text_mutations(APD_CAMERA))
def test_apd_cameras(tmp_path, blob):
    cam = check_reader(apd_io.read_camera, tmp_path / "00000000_cam.txt", blob)
    if cam is not None:
        assert np.isfinite(cam.cam_from_world).all() and np.isfinite(cam.K).all()
        assert math.isfinite(cam.depth_min) and math.isfinite(cam.depth_max)


@FUZZ
@given(blob=_text_mutations(APD_PAIRS))
def test_apd_pairs(tmp_path, blob):
    pairs = check_reader(apd_io.read_pairs, tmp_path / "pair.txt", blob)
    if pairs is not None:
        assert all(math.isfinite(s) for sources in pairs.values() for _, s in sources)


# --- PLY ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ply() -> tuple[bytes, int]:
    pytest.importorskip("open3d")  # imported here: its import is not the reader's allocation
    rng = np.random.default_rng(3)
    xyz = rng.random((12, 3)).astype(np.float32)
    normals = np.tile(np.array([0, 0, 1], np.float32), (12, 1))
    rgb = rng.integers(0, 255, (12, 3)).astype(np.uint8)
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        blob = write_ply(Path(tmp) / "c.ply", xyz, normals, rgb).read_bytes()
    return blob, blob.index(b"end_header\n") + len(b"end_header\n")


@FUZZ
@given(data=st.data())
def test_ply_point_clouds(ply, tmp_path, data):
    blob, body = ply
    stride = 27
    xyz_regions = [(body + i * stride, body + i * stride + 12, 4) for i in range(12)]
    blob = data.draw(mutations(blob, floats=xyz_regions))
    if data.draw(st.booleans()):  # the vertex count rewritten: huge, negative, not a number
        count = data.draw(st.sampled_from(["0", "-1", "13", "11", "4294967296", "99999999999",
                                           "1e9", "x"]))
        blob = blob.replace(b"element vertex 12\n", f"element vertex {count}\n".encode(), 1)
    xyz = check_reader(read_points, tmp_path / "cloud.ply", blob)
    if xyz is not None:
        assert xyz.ndim == 2 and xyz.shape[1] == 3 and np.isfinite(xyz).all()


# --- COLMAP models, binary and text -------------------------------------------------------------


def _small_model() -> pycolmap.Reconstruction:
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera.create_from_model_name(1, "PINHOLE", 100.0, 64, 48))
    for i in (1, 2):
        points = pycolmap.Point2DList([pycolmap.Point2D(np.array([10.0, 20.0])),
                                       pycolmap.Point2D(np.array([30.0, 5.0]))])
        image = pycolmap.Image(name=f"im{i}.png", camera_id=1, image_id=i, points2D=points)
        rec.add_image_with_trivial_frame(
            image, pycolmap.Rigid3d(pycolmap.Rotation3d(), np.array([float(i), 0, 0])))
    track = pycolmap.Track()
    track.add_element(1, 0)
    track.add_element(2, 0)
    rec.add_point3D(np.array([0.0, 0, 5]), track, np.array([1, 2, 3], np.uint8))
    return rec


@pytest.fixture(scope="module")
def model_dirs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("model")
    rec = _small_model()
    (root / "bin").mkdir()
    (root / "txt").mkdir()
    rec.write_binary(str(root / "bin"))
    rec.write_text(str(root / "txt"))
    return {"bin": root / "bin", "txt": root / "txt"}


#: integer header fields (offset, format) of the small model's binary files
MODEL_FIELDS = {
    "cameras.bin": [(0, "<Q"), (12, "<i"), (16, "<Q")],
    "images.bin": [(0, "<Q"), (68, "<I"), (0x50, "<Q")],
    "points3D.bin": [(0, "<Q"), (0x33, "<Q")],
    "rigs.bin": [(0, "<Q"), (12, "<I"), (16, "<i")],
    "frames.bin": [(0, "<Q"), (4 + 8, "<I"), (0x48 + 8, "<I")],
}
MODEL_FLOATS = {"cameras.bin": [(32, 64, 8)], "images.bin": [(12, 68, 8)],
                "points3D.bin": [(16, 40, 8)], "frames.bin": [(16, 72, 8)]}


def _fuzz_model(model_dirs, tmp_path, data, kind: str) -> None:
    work = tmp_path / "model"
    shutil.rmtree(work, ignore_errors=True)
    shutil.copytree(model_dirs[kind], work)
    name = data.draw(st.sampled_from(sorted(p.name for p in work.iterdir())))
    base = (work / name).read_bytes()
    if kind == "bin":
        blob = data.draw(mutations(base, MODEL_FIELDS[name], MODEL_FLOATS.get(name, ())))
    else:
        blob = data.draw(_text_mutations(base.decode()))
    model = check_reader(read_model, work / name, blob)
    if model is not None and kind == "bin":
        # counts fix a binary file's length: cut or padded, it cannot be read as a model
        assert len(blob) == len(base), "a binary model file of the wrong length was read"
    if model is not None:
        for camera in model.cameras.values():
            assert np.isfinite(camera.params).all()


@FUZZ
@given(data=st.data())
def test_colmap_binary_models(model_dirs, tmp_path, data):
    _fuzz_model(model_dirs, tmp_path, data, "bin")


@FUZZ
@given(data=st.data())
def test_colmap_text_models(model_dirs, tmp_path, data):
    _fuzz_model(model_dirs, tmp_path, data, "txt")


def test_truncated_binary_model_is_refused_not_read_as_garbage(model_dirs, tmp_path):
    """pycolmap alone reads a cameras.bin cut to 4 bytes as a model."""
    work = tmp_path / "m"
    shutil.copytree(model_dirs["bin"], work)
    (work / "cameras.bin").write_bytes((work / "cameras.bin").read_bytes()[:40])
    with pytest.raises(ColmaskError, match="cameras.bin"):
        read_model(work)


def test_huge_point_count_is_refused_before_pycolmap_allocates_it(model_dirs, tmp_path):
    """10^12 points in images.bin: std::bad_alloc after a huge reserve, without the walk."""
    work = tmp_path / "m"
    shutil.copytree(model_dirs["bin"], work)
    blob = bytearray((work / "images.bin").read_bytes())
    struct.pack_into("<Q", blob, 0x50, 10**12)
    (work / "images.bin").write_bytes(bytes(blob))
    with pytest.raises(ColmaskError, match=r"images.bin: points of image 1: 1000000000000 x 24"):
        read_model(work)


# --- mask PNGs ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mask_png(tmp_path_factory) -> bytes:
    valid = np.random.default_rng(4).random((24, 32)) > 0.3
    return write_mask(tmp_path_factory.mktemp("mask") / "m.png", valid).read_bytes()


@FUZZ
@given(data=st.data(), sized=st.booleans())
def test_mask_pngs(mask_png, tmp_path, data, sized):
    # IHDR width and height (big-endian) at 16 and 20
    blob = data.draw(mutations(mask_png, [(16, ">I"), (20, ">I")]))
    check_reader(lambda p: read_mask(p, (32, 24) if sized else None), tmp_path / "a.jpg.png", blob)


def test_mask_claiming_100000_squared_is_refused_before_decoding(mask_png, tmp_path):
    blob = bytearray(mask_png)
    struct.pack_into(">II", blob, 16, 100000, 100000)
    path = tmp_path / "big.png"
    check_reader(read_mask, path, bytes(blob))
    with pytest.raises(ColmaskError, match="big.png"):
        read_mask(path)


# --- COLMAP database ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def database(tmp_path_factory) -> tuple[Path, Path]:
    from test_colmap_db import HEIGHT, WIDTH, synthetic_database

    root = tmp_path_factory.mktemp("db")
    synthetic_database(root / "database.db", frames=3)
    masks = root / "masks"
    with closing(sqlite3.connect(root / "database.db")) as conn:
        for (name,) in conn.execute("SELECT name FROM images"):
            write_mask(masks / f"{name}.png", np.ones((HEIGHT, WIDTH), bool))
    return root / "database.db", masks


#: readers of a COLMAP database: (database, masks) -> anything
DATABASE_READERS = [filter_matches, remove_masked_keypoints, lambda db, _: diagnose(db)]


@settings(FUZZ, max_examples=40)
@given(data=st.data())
def test_database_files(database, tmp_path, data):
    """The file itself corrupted: sqlite's own errors become one ColmaskError."""
    db, masks = database
    base = db.read_bytes()
    page = 4096
    blob = data.draw(mutations(base, [(16, ">H"), (28, ">I")]))  # page size, page count
    if data.draw(st.booleans()) and len(base) > page:  # corrupt a whole page past the schema
        start = data.draw(st.integers(1, len(base) // page - 1)) * page
        blob = base[:start] + data.draw(st.binary(min_size=16, max_size=64)) + base[start + 64 :]
    read = data.draw(st.sampled_from(DATABASE_READERS))
    check_reader(lambda p: read(p, masks), tmp_path / "database.db", blob)


@settings(FUZZ, max_examples=40)
@given(data=st.data())
def test_database_blobs(database, tmp_path, data):
    """Rows and blobs disagreeing: keypoint/match blobs cut short, counts huge or negative."""
    db, masks = database
    path = tmp_path / "database.db"
    shutil.copyfile(db, path)
    table = data.draw(st.sampled_from(["keypoints", "descriptors", "matches"]))
    key = "pair_id" if table == "matches" else "image_id"
    with closing(sqlite3.connect(path)) as conn:
        keys = [k for (k,) in conn.execute(f"SELECT {key} FROM {table} WHERE rows > 0")]
        target = data.draw(st.sampled_from(keys))
        (blob,) = conn.execute(f"SELECT data FROM {table} WHERE {key} = ?", (target,)).fetchone()
        change = data.draw(st.sampled_from(["rows", "cols", "cut", "null", "nan"]))
        if change in ("rows", "cols") and not (change == "cols" and table == "matches"):
            value = data.draw(st.sampled_from([0, -1, 1, 3, 2**31 - 1, 2**62]))
            conn.execute(f"UPDATE {table} SET {change} = ? WHERE {key} = ?", (value, target))
        elif change == "cut":
            cut = data.draw(st.integers(0, max(len(blob) - 1, 0)))
            conn.execute(f"UPDATE {table} SET data = ? WHERE {key} = ?", (blob[:cut], target))
        elif change == "null":
            conn.execute(f"UPDATE {table} SET data = NULL WHERE {key} = ?", (target,))
        elif table == "keypoints":  # non-finite coordinates: outside every mask, dropped
            kp = np.frombuffer(blob, np.float32).copy()
            kp[data.draw(st.integers(0, len(kp) - 1))] = data.draw(
                st.sampled_from([np.nan, np.inf, -np.inf]))
            conn.execute(f"UPDATE {table} SET data = ? WHERE {key} = ?", (kp.tobytes(), target))
        conn.commit()
    read = data.draw(st.sampled_from(DATABASE_READERS))
    check_reader(lambda p: read(p, masks), path, path.read_bytes())


@settings(FUZZ, max_examples=40)
@given(data=st.data())
def test_database_values_the_graph_diagnosis_reads(database, tmp_path, data):
    """sqlite keeps any value in any column: ids, counts and names of another type."""
    db, _ = database
    path = tmp_path / "database.db"
    shutil.copyfile(db, path)
    table, column, key = data.draw(st.sampled_from([
        ("images", "image_id", "image_id"), ("images", "name", "image_id"),
        ("matches", "pair_id", "pair_id"), ("matches", "rows", "pair_id"),
        ("two_view_geometries", "pair_id", "pair_id"),
        ("two_view_geometries", "rows", "pair_id"),
        ("two_view_geometries", "config", "pair_id"),
    ]))
    value = data.draw(st.sampled_from([None, "x", b"\x00\x01", 1.5, -1, 2**62, 12]))
    with closing(sqlite3.connect(path)) as conn:
        keys = [k for (k,) in conn.execute(f"SELECT {key} FROM {table}")]
        target = data.draw(st.sampled_from(keys))
        try:
            conn.execute(f"UPDATE {table} SET {column} = ? WHERE {key} = ?", (value, target))
        except sqlite3.IntegrityError:  # a NULL or duplicate primary key / name
            return
        conn.commit()
    result = check_reader(diagnose, path, path.read_bytes())
    assert result is None or result["database_images"] >= 0


# --- JSON: prompts.json, reports and manifests read back ----------------------------------------


def _json_readers():
    from colmask.compare import tables as compare_tables
    from colmask.reports import run_report

    return {
        "binary_io.read_json": read_json,
        "compare_tables.read_json": compare_tables.read_json,  # prompts.json, *_report.json
        "run_report._json": run_report._json,
    }


PROMPTS = (b'{"images": {"a.jpg": {"points": [[1.5, 2.0]], "scores": [0.9], "status": "ok"}},'
           b' "options": {"cell": 32}}\n')


@FUZZ
@given(data=st.data())
def test_json_files(tmp_path, data):
    blob = data.draw(st.one_of(
        mutations(PROMPTS),
        st.sampled_from([b"[" * 100000, b"{" * 50000, b"[]", b"1", b'"x"', b"null",
                         b'{"a": NaN, "b": Infinity}', b"\xff\xfe{}", b""]),
    ))
    name = data.draw(st.sampled_from(sorted(_json_readers())))
    obj = check_reader(_json_readers()[name], tmp_path / "prompts.json", blob)
    assert obj is None or isinstance(obj, dict)
