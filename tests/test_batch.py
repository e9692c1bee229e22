"""``colmask batch``: a manifest of sequences, run in parallel, reported per sequence,
resumed; a broken sequence is reported with its reason and costs the others nothing.

The sequences are the fast end-to-end setup (tests/test_e2e_fast.py): a 12-frame 256x144
crane sequence, `folder` masks from its ground truth, its calibration, `fast` MVS; manifest
entries share its images (each has its own WORK folder). The fast suite runs one such
sequence beside a broken one (about 15 s on 2 idle cores); two run on a real Dask cluster
in the slow suite.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from colmask.cli import main
from colmask.errors import ColmaskError
from colmask.pipeline import batch, layout, state


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    from colmask.synth import generate

    return generate(tmp_path_factory.mktemp("batch") / "scene", preset="crane-small", seed=0,
                    frames=12, size=(256, 144))


def _manifest(scene: Path, folder: Path, names: tuple[str, ...] = ("a",)) -> Path:
    """Sequences ``names`` on ``scene`` (``b`` with averaged fusion) and one on an empty
    image folder, ``broken0``; relative paths, from the manifest's folder."""
    from colmask.synth import calibration

    model, params = calibration(scene / "gt")
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "empty0").mkdir(exist_ok=True)
    images = os.path.relpath(scene / "images", folder)
    manifest = {
        "defaults": {"segmenter": "folder", "sfm_preset": "calibrated", "camera_model": model,
                     "camera_params": params, "mvs_preset": "fast",
                     "segmenter_options": {"masks_from": os.path.relpath(scene / "gt" / "masks",
                                                                         folder)}},
        "sequences": [{"name": n, "images": images, "options": {"fuse_average": n == "b"}}
                      for n in names] + [{"name": "broken0", "images": "empty0"}],
    }
    path = folder / "manifest.json"
    path.write_text(json.dumps(manifest))
    return path


@pytest.fixture(scope="module")
def batch_done(scene, tmp_path_factory):
    root = tmp_path_factory.mktemp("out")
    manifest = _manifest(scene, root / "in")
    out = root / "out"
    code = main(["batch", str(manifest), "-o", str(out), "--jobs", "2"])
    return manifest, out, code


def _rows(out: Path) -> dict[str, dict]:
    return {r["name"]: r for r in json.loads((out / batch.REPORT_JSON).read_text())["sequences"]}


def test_batch_runs_each_sequence_and_reports_the_broken_one(batch_done):
    manifest, out, code = batch_done
    assert code == 1  # one sequence failed
    rows = _rows(out)
    assert list(rows) == ["a", "broken0"]  # manifest order
    _check_done(out, rows, "a")
    broken = rows["broken0"]
    assert broken["status"] == "failed" and broken["points"] is None
    assert broken["reason"] == f"no images found in {manifest.parent / 'empty0'}", broken
    table = (out / batch.REPORT_MD).read_text()
    assert "| broken0 | failed |" in table and "no images found in" in table
    assert "1 done, 1 failed" in table


def _check_done(out: Path, rows: dict[str, dict], name: str) -> None:
    row = rows[name]
    assert row["status"] == "done" and row["reason"] is None, row
    assert row["images"] == 12 and row["registered_images"] >= 10, row
    assert row["points"] > 1000 and row["seconds"]["total"] > 0 and row["wall_s"] > 0, row
    assert layout.finished(out / name, layout.RUN_REPORT)
    options = json.loads((out / name / layout.RUN_REPORT).read_text())["options"]
    assert options["fuse_average"] is (name == "b")  # the sequence's own option


def test_a_second_call_skips_finished_sequences(batch_done, capsys):
    manifest, out, _ = batch_done
    before = (out / "a" / layout.RUN_REPORT).stat().st_mtime_ns
    assert main(["batch", str(manifest), "-o", str(out)]) == 1
    rows = _rows(out)
    assert [rows[n]["status"] for n in ("a", "broken0")] == ["skipped", "failed"]
    assert rows["a"]["points"] > 1000 and rows["a"]["wall_s"] is None  # numbers kept
    assert (out / "a" / layout.RUN_REPORT).stat().st_mtime_ns == before
    printed = capsys.readouterr().out
    assert "2 sequences: 1 skipped, 1 failed" in printed and "broken0 failed: no images" in printed


def test_changed_options_are_not_skipped(batch_done, tmp_path):
    """A finished sequence whose manifest options changed is run, which refuses (one line)
    rather than mix two settings."""
    manifest, out, _ = batch_done
    data = json.loads(manifest.read_text())
    data["sequences"] = [{"name": "a", "images": data["sequences"][0]["images"],
                          "options": {"fuse_average": True}}]
    changed = manifest.parent / "changed.json"
    changed.write_text(json.dumps(data))
    rows = batch.run(changed, out)
    assert rows[0]["status"] == "failed"
    assert "holds a finished run with other options (--average/--no-average False -> True)" in \
        rows[0]["reason"]


def test_sequence_options_override_the_defaults(tmp_path):
    path = tmp_path / "m.json"
    path.write_text(json.dumps({
        "defaults": {"mvs_preset": "fast", "segmenter": "folder",
                     "segmenter_options": {"masks_from": "gt/masks"}},
        "sequences": [{"images": "x/images"},
                      {"name": "y", "images": "/abs/y", "options": {"mvs_preset": "paper"}}]}))
    x, y = batch.read_manifest(path)
    assert (x.name, x.images, x.options.mvs_preset) == ("x", tmp_path / "x" / "images", "fast")
    assert (y.name, y.images, y.options.mvs_preset) == ("y", Path("/abs/y"), "paper")
    assert x.options.segmenter_options == {"masks_from": tmp_path / "gt" / "masks"}
    assert y.options.segmenter == "folder"


def test_a_folder_of_sequence_folders_is_a_manifest(tmp_path):
    for name in ("s1", "s2"):
        (tmp_path / name / "images").mkdir(parents=True)
    (tmp_path / "s3").mkdir()
    (tmp_path / ".hidden").mkdir()
    (tmp_path / "out").mkdir()
    seqs = batch.read_manifest(tmp_path, out=tmp_path / "out")  # the batch's own output: not
    assert [(s.name, s.images) for s in seqs] == [
        ("s1", tmp_path / "s1" / "images"), ("s2", tmp_path / "s2" / "images"),
        ("s3", tmp_path / "s3")]
    assert seqs[0].options == state.RunOptions()


@pytest.mark.parametrize(("manifest", "message"), [
    ({"sequences": [{"images": "x", "options": {"mvs_presett": "fast"}}]},
     r"sequences\[0\].options: unknown option\(s\) mvs_presett; valid: segmenter"),
    ({"sequences": [{"name": "a", "images": "x"}, {"name": "a", "images": "y"}]},
     "two sequences are named 'a'"),
    ({"sequences": [{"name": "../a", "images": "x"}]}, "is no folder name"),
    ({"sequences": []}, "lists no sequences"),
    ({"sequence": []}, 'needs a "sequences" list'),
    ({"sequences": [{"images": 3}]}, r'sequences\[0\] needs "images"'),
])
def test_a_malformed_manifest_is_one_line(tmp_path, manifest, message, capsys):
    path = tmp_path / "m.json"
    path.write_text(json.dumps(manifest))
    with pytest.raises(ColmaskError, match=message):
        batch.read_manifest(path)
    assert main(["batch", str(path), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("colmask: error: ")
    assert not (tmp_path / "out").exists()  # refused before any work


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_batch_on_a_real_dask_scheduler_and_two_workers(scene, tmp_path):
    """``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1, three sequences,
    one broken: two finish, the broken one is reported with its reason."""
    pytest.importorskip("distributed", reason="Dask is the optional extra colmask[dask]")
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    bin_dir = Path(sys.executable).parent
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    procs = [subprocess.Popen([str(bin_dir / "dask"), "scheduler", "--host", "127.0.0.1",
                               "--port", str(port), "--no-dashboard"], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        time.sleep(3)
        procs += [subprocess.Popen([str(bin_dir / "dask"), "worker", address, "--nthreads", "1",
                                    "--nworkers", "1", "--host", "127.0.0.1",
                                    "--no-dashboard"], env=env, stdout=subprocess.DEVNULL,
                                   stderr=subprocess.DEVNULL) for _ in range(2)]
        manifest = _manifest(scene, tmp_path / "in", names=("a", "b"))
        out = tmp_path / "out"
        assert main(["batch", str(manifest), "-o", str(out), "--scheduler", address]) == 1
        rows = _rows(out)
        assert list(rows) == ["a", "b", "broken0"]
        for name in ("a", "b"):
            _check_done(out, rows, name)
        assert rows["broken0"]["status"] == "failed"
        assert rows["broken0"]["reason"].startswith("no images found in")
    finally:
        for proc in procs[::-1]:
            proc.terminate()
        for proc in procs:
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
        shutil.rmtree(tmp_path / "out", ignore_errors=True)
