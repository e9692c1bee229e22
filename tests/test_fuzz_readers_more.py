"""The callers of the hardened readers: every place that reads a COLMAP model or a JSON
file an earlier run (or the user) wrote goes through them, so a corrupt one there is
one ColmaskError naming the file too.

tests/test_fuzz_readers.py fuzzes the readers themselves (``io.colmap_model.read_model``,
``io.binary.read_json``, the database readers); here each caller gets the corruptions
that got past it before: a truncated or NaN-holding binary model that pycolmap reads
without a word, and JSON that is no object or no JSON at all.
"""

from __future__ import annotations

import dataclasses
import shutil
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from fakes import stand_in
from fakes.scenes import build_plane_workspace

from colmask.compare import methods as compare
from colmask.compare import tables as compare_tables
from colmask.dense import depth_filters
from colmask.dense.external.apd_mvs import export_apd_input
from colmask.dense.external.colmap_pm import write_patch_match_config
from colmask.dense.external.openmvs import OpenMVSBackend
from colmask.dense.patchmatch.backend import STATE, PatchMatchBackend
from colmask.dense.patchmatch.options import PRESETS
from colmask.errors import ColmaskError
from colmask.evaluate.sparse import evaluate
from colmask.files import INCOMPLETE
from colmask.io.binary import read_json
from colmask.io.mask_files import CAMERA_MASK, colmap_mask_name, write_mask
from colmask.io.ply import write_ply
from colmask.pipeline import layout
from colmask.pipeline import runner as pipeline
from colmask.pipeline.state import RunOptions
from colmask.reports import run_report
from colmask.synth import calibration
from colmask.synth.figure import contact_sheet


@pytest.fixture(scope="module")
def plane(tmp_path_factory):
    return build_plane_workspace(tmp_path_factory.mktemp("plane"))


def _one_line_naming(exc: pytest.ExceptionInfo, name: str) -> None:
    message = str(exc.value)
    assert "\n" not in message, message
    assert name in message, message


# --- COLMAP models --------------------------------------------------------------------------


def _truncated(sparse: Path) -> str:
    """cameras.bin cut inside its first camera's parameters: pycolmap reads it anyway."""
    path = sparse / "cameras.bin"
    path.write_bytes(path.read_bytes()[:40])
    return "cameras.bin"


def _nan_focal(sparse: Path) -> str:
    """A NaN focal length: pycolmap reads it, and every projection after it is NaN."""
    path = sparse / "cameras.bin"
    blob = bytearray(path.read_bytes())
    struct.pack_into("<d", blob, 8 + 24, float("nan"))  # count, then id/model/w/h, then fx
    path.write_bytes(bytes(blob))
    return "camera 1"


def _cloud(folder: Path) -> Path:
    xyz = np.random.default_rng(0).random((20, 3)).astype(np.float32)
    return write_ply(folder / "cloud.ply", xyz, np.zeros_like(xyz), np.zeros((20, 3), np.uint8))


def _openmvs(ws: Path, tmp: Path):
    folder = tmp / "openmvs-bin"
    for tool in ("InterfaceCOLMAP", "DensifyPointCloud"):
        stand_in(folder, "fake_openmvs.py", tool)
    return OpenMVSBackend(openmvs_bin=str(folder)).run(ws)


def _patch_match_cfg(ws: Path, tmp: Path):
    (ws / "stereo" / "patch-match.cfg").unlink(missing_ok=True)
    return write_patch_match_config(ws)


#: every reader of a COLMAP model outside colmask.sparse.reconstruct: (workspace, tmp) -> anything
MODEL_READERS = {
    "filter-depth image sizes": lambda ws, tmp: depth_filters.image_sizes(ws),
    "eval sparse": lambda ws, tmp: evaluate(ws / "sparse", ws / "sparse"),
    "apd-mvs input": lambda ws, tmp: export_apd_input(ws, tmp / "apd"),
    "colmap patch-match.cfg": _patch_match_cfg,
    "openmvs": _openmvs,
    "compare camera centres": lambda ws, tmp: compare_tables.camera_centres(ws / "sparse"),
    "compare alignment": lambda ws, tmp: compare_tables.camera_alignment(ws / "sparse",
                                                                         ws / "sparse"),
    "run report cloud figure": lambda ws, tmp: run_report.cloud_figure(
        _cloud(tmp), ws / "sparse", tmp / "cloud.png"),
}


@pytest.mark.parametrize("corrupt", [_truncated, _nan_focal], ids=["truncated", "nan"])
@pytest.mark.parametrize("reader", sorted(MODEL_READERS))
def test_every_model_reader_refuses_a_corrupt_model_naming_it(plane, tmp_path, reader,
                                                              corrupt):
    ws = tmp_path / "dense"
    shutil.copytree(plane.workspace, ws, symlinks=True)
    named = corrupt(ws / "sparse")
    with pytest.raises(ColmaskError) as exc:
        MODEL_READERS[reader](ws, tmp_path)
    _one_line_naming(exc, named)
    assert str(ws / "sparse") in str(exc.value)


# --- JSON an earlier run wrote --------------------------------------------------------------

#: not JSON, not UTF-8, nested past the parser's stack, or not an object
CORRUPT_JSON = [b"", b"{", b"[]", b"\xff\xfe{}", b"[" * 100000]


@pytest.fixture
def images(flat_images) -> Path:
    return flat_images


@pytest.mark.parametrize("blob", CORRUPT_JSON, ids=range(len(CORRUPT_JSON)))
def test_run_refuses_a_corrupt_run_report(images, tmp_path, blob):
    work = tmp_path / "work"
    work.mkdir()
    (work / layout.RUN_REPORT).write_bytes(blob)
    with pytest.raises(ColmaskError) as exc:
        pipeline.run(images, work, RunOptions(segmenter="none"))
    _one_line_naming(exc, layout.RUN_REPORT)


@pytest.mark.parametrize("blob", CORRUPT_JSON, ids=range(len(CORRUPT_JSON)))
def test_run_refuses_a_corrupt_state_record(images, tmp_path, blob):
    work = tmp_path / "work"
    work.mkdir()
    (work / INCOMPLETE).touch()  # an interrupted run: resumed from its record
    (work / layout.RUN_STATE).write_bytes(blob)
    with pytest.raises(ColmaskError) as exc:
        pipeline.run(images, work, RunOptions(segmenter="none"))
    _one_line_naming(exc, layout.RUN_STATE)


@pytest.mark.parametrize("blob", [*CORRUPT_JSON, b'{"options": [1, 2]}'],
                         ids=range(len(CORRUPT_JSON) + 1))
def test_compare_refuses_a_corrupt_run_report_of_a_method(tmp_path, blob):
    work = tmp_path / "methods" / "none"
    work.mkdir(parents=True)
    (work / layout.RUN_REPORT).write_bytes(blob)
    method = compare.Method("none", RunOptions(segmenter="none"))
    with pytest.raises(ColmaskError) as exc:
        compare.method_state(work, method)
    _one_line_naming(exc, layout.RUN_REPORT)


@pytest.mark.parametrize("blob", CORRUPT_JSON, ids=range(len(CORRUPT_JSON)))
def test_compare_refuses_a_corrupt_earlier_report(images, tmp_path, blob):
    report = tmp_path / "report"
    report.mkdir()
    (report / compare.COMPARE_JSON).write_bytes(blob)
    with pytest.raises(ColmaskError) as exc:
        compare.compare(images, report, ["none"])
    _one_line_naming(exc, compare.COMPARE_JSON)
    assert not (report / INCOMPLETE).exists()  # refused before anything was touched


@pytest.mark.parametrize("blob", CORRUPT_JSON, ids=range(len(CORRUPT_JSON)))
def test_mvs_refuses_a_corrupt_state_record(plane, tmp_path, blob):
    ws = tmp_path / "dense"
    shutil.copytree(plane.workspace, ws, symlinks=True)  # with depth maps: a record to read
    (ws / STATE).write_bytes(blob)
    with pytest.raises(ColmaskError) as exc:
        PatchMatchBackend(preset="fast", threads=1, jobs=1).run(ws)
    _one_line_naming(exc, str(ws / STATE))


def test_mvs_overwrite_replaces_a_corrupt_state_record(plane, tmp_path):
    ws = tmp_path / "dense"
    shutil.copytree(plane.workspace, ws, symlinks=True)
    (ws / STATE).write_bytes(b"{")
    quick = dataclasses.replace(PRESETS["fast"], scales=(1,), iterations=(1,),
                                geometric_iterations=0)
    PatchMatchBackend(options=quick, overwrite=True, threads=1, jobs=1).run(ws)
    assert read_json(ws / STATE)["scales"] == [1]  # the record of this run


def _sequence(tmp_path: Path, meta: bytes) -> Path:
    """A synthetic sequence's layout (one frame, its masks) with ``meta`` as gt/meta.json."""
    seq = tmp_path / "seq"
    (seq / "images").mkdir(parents=True)
    cv2.imwrite(str(seq / "images" / "f0.png"), np.full((24, 32, 3), 90, np.uint8))
    write_mask(seq / "gt" / CAMERA_MASK, np.ones((24, 32), bool))
    write_mask(seq / "gt" / "masks" / colmap_mask_name("f0.png"), np.ones((24, 32), bool))
    (seq / "gt" / "meta.json").write_bytes(meta)
    return seq


#: valid JSON objects without a camera of the shape calibration() reads
NO_CAMERA = [b"{}", b'{"camera": 3}', b'{"camera": {"model": "PINHOLE"}}',
             b'{"camera": {"model": "PINHOLE", "params": ["a"]}}']


@pytest.mark.parametrize("blob", CORRUPT_JSON + NO_CAMERA,
                         ids=range(len(CORRUPT_JSON) + len(NO_CAMERA)))
def test_synth_calibration_refuses_a_corrupt_meta(tmp_path, blob):
    seq = _sequence(tmp_path, blob)
    with pytest.raises(ColmaskError) as exc:
        calibration(seq / "gt")
    _one_line_naming(exc, str(seq / "gt" / "meta.json"))


@pytest.mark.parametrize("blob", CORRUPT_JSON, ids=range(len(CORRUPT_JSON)))
def test_synth_contact_sheet_refuses_a_corrupt_meta(tmp_path, blob):
    seq = _sequence(tmp_path, blob)
    with pytest.raises(ColmaskError) as exc:
        contact_sheet(seq, tmp_path / "sheet.png", [0])
    _one_line_naming(exc, str(seq / "gt" / "meta.json"))
    assert not (tmp_path / "sheet.png").exists()
