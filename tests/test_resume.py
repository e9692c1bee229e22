"""Kill and resume: `colmask run` killed by SIGKILL in its depth stage, rerun, ends as an
uninterrupted run does, with no half-written file, marker or lock left (slow: two runs)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from colmask import pipeline
from colmask.depth_maps import read_array
from colmask.files import INCOMPLETE, LOCK_SUFFIX

pytestmark = pytest.mark.slow

#: atomic_path's temporary names: ``.<name>.<8 random chars><suffix>``
PARTIAL = re.compile(r"^\..+\.[a-z0-9_]{8}(\.[^.]*)?$")


@pytest.fixture(scope="module")
def command(tmp_path_factory) -> list[str]:
    from colmask.synth import calibration, generate

    scene = generate(tmp_path_factory.mktemp("kill") / "scene", preset="crane-small", seed=0,
                     frames=12, size=(256, 144))
    model, params = calibration(scene / "gt")
    return [sys.executable, "-m", "colmask", "run", str(scene / "images"), "--segmenter",
            "folder", "--masks-from", str(scene / "gt" / "masks"), "--sfm-preset", "calibrated",
            "--camera-model", model, "--camera-params", params, "--mvs-preset", "fast"]


def _env() -> dict[str, str]:
    return {**os.environ, "COLMASK_PROGRESS": "0"}


def _kill_when(process: subprocess.Popen, ready, timeout: float = 300) -> None:
    deadline = time.monotonic() + timeout
    while not ready():
        assert process.poll() is None, "the run ended before the point to kill it at"
        assert time.monotonic() < deadline, "the run never reached the point to kill it at"
        time.sleep(0.02)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()


def _json(path: Path) -> dict:
    return json.loads(path.read_text())


def test_a_run_killed_in_its_depth_stage_resumes_to_an_uninterrupted_runs_result(
        command, tmp_path):
    reference, work = tmp_path / "reference", tmp_path / "work"
    subprocess.run([*command, "-o", str(reference)], env=_env(), check=True,
                   capture_output=True)

    maps = work / "sfm" / "dense" / "stereo" / "depth_maps"
    process = subprocess.Popen([*command, "-o", str(work)], env=_env(),
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _kill_when(process, lambda: len(list(maps.glob("*.photometric.bin"))) >= 3)
    assert (work / INCOMPLETE).exists()
    state = _json(work / pipeline.RUN_STATE)["stages"]
    assert state["sfm"]["finished"] and not state["depth"]["finished"]
    assert not (work / "cloud.ply").exists()

    result = subprocess.run([*command, "-o", str(work)], env=_env(), capture_output=True,
                            text=True)
    assert result.returncode == 0, result.stderr
    left = [p for p in tmp_path.rglob(".*")
            if p.name == INCOMPLETE or p.name.endswith(LOCK_SUFFIX) or PARTIAL.match(p.name)]
    assert left == []
    assert all(s["finished"] for s in _json(work / pipeline.RUN_STATE)["stages"].values())

    # the masks are deterministic: byte for byte those of the uninterrupted run
    for path in sorted((reference / "masks").rglob("*.png")):
        assert (work / "masks" / path.relative_to(reference / "masks")).read_bytes() == \
            path.read_bytes(), path.name
    # SfM (threaded COLMAP) and everything after it are not: equal within a tolerance
    ours, theirs = _json(work / pipeline.RUN_REPORT), _json(reference / pipeline.RUN_REPORT)
    assert ours["options"] == theirs["options"]
    assert ours["registered_images"] == theirs["registered_images"]
    assert ours["points"] == pytest.approx(theirs["points"], rel=0.3)
    depth = sorted((reference / "sfm" / "dense" / "stereo" / "depth_maps").glob("*.geometric.bin"))
    assert len(depth) == theirs["registered_images"]
    for path in depth:
        a, b = read_array(maps / path.name), read_array(path)
        assert a.shape == b.shape
        assert np.mean(a > 0) == pytest.approx(np.mean(b > 0), abs=0.1), path.name
    mvs = _json(work / "sfm" / "dense" / "mvs_report.json")
    assert mvs["preset"] == "fast" and mvs["images"] == theirs["registered_images"]
