"""Kill and resume: `colmask run` killed by SIGKILL at a random point in each of its stages
(masks, sfm, depth, fusion) and at the end of masks and SfM, rerun, ends as an uninterrupted
run does, with no half-written file, marker or lock left (slow: a few runs).

The kill point is reproducible: each test prints its seed, the stage, the delay and where the
kill landed; ``COLMASK_RESUME_SEED=N`` replays a run's choice.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from colmask.files import INCOMPLETE, LOCK_SUFFIX, lock_path
from colmask.io.depth_maps import read_array
from colmask.masks.generate import REPORT as MASKS_REPORT
from colmask.pipeline import layout, state

pytestmark = pytest.mark.slow

#: atomic_path's temporary names: ``.<name>.<8 random chars><suffix>``
PARTIAL = re.compile(r"^\..+\.[a-z0-9_]{8}(\.[^.]*)?$")
#: one seed per session, printed by each test: a failure names the seed that replays it
SEED = int(os.environ.get("COLMASK_RESUME_SEED") or random.SystemRandom().randrange(10**6))
#: the output each stage of `colmask run` locks while it works (pipeline._run_locked): its
#: lock file exists exactly while the stage runs, so its appearance is the stage's start
STAGE_OUTPUT = {
    "masks": lambda work: work / layout.MASKS,
    "sfm": lambda work: work / layout.SFM,
    "depth": lambda work: work / layout.SFM / "dense",
    "fusion": lambda work: work / layout.CLOUD,
}
#: run_report.json's name of each stage's time
REPORTED = {"masks": "frontend", "sfm": "sfm", "depth": "depth", "fusion": "fusion"}


@pytest.fixture(scope="module")
def command(tmp_path_factory) -> list[str]:
    from colmask.synth import calibration, generate

    scene = generate(tmp_path_factory.mktemp("kill") / "scene", preset="crane-small", seed=0,
                     frames=12, size=(256, 144))
    model, params = calibration(scene / "gt")
    return [sys.executable, "-m", "colmask", "run", str(scene / "images"), "--segmenter",
            "folder", "--masks-from", str(scene / "gt" / "masks"), "--sfm-preset", "calibrated",
            "--camera-model", model, "--camera-params", params, "--mvs-preset", "fast"]


@pytest.fixture(scope="module")
def reference(command, tmp_path_factory) -> Path:
    """An uninterrupted run, shared by the tests of this file."""
    work = tmp_path_factory.mktemp("reference") / "work"
    subprocess.run([*command, "-o", str(work)], env=_env(), check=True, capture_output=True)
    return work


def _env() -> dict[str, str]:
    return {**os.environ, "COLMASK_PROGRESS": "0"}


def _json(path: Path) -> dict:
    return json.loads(path.read_text())


def _stages(work: Path) -> dict:
    path = work / layout.RUN_STATE
    return _json(path)["stages"] if path.is_file() else {}


def _landed(work: Path) -> str:
    """The stage a killed run was in: the first one not recorded as finished."""
    stages = _stages(work)
    return next((s for s in state.STAGES if not stages.get(s, {}).get("finished")),
                "the run report")


def _kill_in(process: subprocess.Popen, work: Path, stage: str, delay: float,
             timeout: float = 300) -> str | None:
    """SIGKILL ``process`` ``delay`` s after it enters ``stage``; returns the stage the kill
    landed in, or None where the run ended first. A stage too short for the poll to see is
    not waited for: the kill then lands after it, and the caller says so."""
    lock = lock_path(STAGE_OUTPUT[stage](work))
    deadline = time.monotonic() + timeout
    while not lock.exists() and not _stages(work).get(stage, {}).get("finished"):
        if process.poll() is not None:
            return None
        assert time.monotonic() < deadline, f"the run never reached its {stage} stage"
        time.sleep(0.002)
    time.sleep(delay)
    if process.poll() is not None:
        return None
    os.kill(process.pid, signal.SIGKILL)  # a process that just exited is a zombie: no-op
    return None if process.wait() == 0 else _landed(work)


def _resume_and_compare(command: list[str], work: Path, reference: Path) -> None:
    """Rerun the killed ``work``; its outputs are the uninterrupted ``reference``'s."""
    result = subprocess.run([*command, "-o", str(work)], env=_env(), capture_output=True,
                            text=True)
    assert result.returncode == 0, result.stderr
    left = [p for p in work.parent.rglob("*")
            if p.name == INCOMPLETE or p.name.endswith((LOCK_SUFFIX, ".tmp", ".part"))
            or PARTIAL.match(p.name)]
    assert left == []
    assert all(s["finished"] for s in _stages(work).values())
    assert set(_stages(work)) == set(state.STAGES)

    # the masks are deterministic (the folder segmenter and OpenCV's morphology, no random
    # state): byte for byte those of the uninterrupted run
    names = sorted(p.relative_to(reference / "masks") for p in (reference / "masks").rglob("*.png"))
    assert names == sorted(p.relative_to(work / "masks") for p in (work / "masks").rglob("*.png"))
    for name in names:
        assert (work / "masks" / name).read_bytes() == (reference / "masks" / name).read_bytes(), \
            name
    # SfM (threaded COLMAP) and everything after it are not: equal within a tolerance
    ours, theirs = _json(work / layout.RUN_REPORT), _json(reference / layout.RUN_REPORT)
    assert ours["options"] == theirs["options"]
    assert ours["registered_images"] == theirs["registered_images"]
    assert ours["points"] == pytest.approx(theirs["points"], rel=0.3)
    maps = work / "sfm" / "dense" / "stereo" / "depth_maps"
    depth = sorted((reference / "sfm" / "dense" / "stereo" / "depth_maps").glob("*.geometric.bin"))
    assert len(depth) == theirs["registered_images"]
    for path in depth:
        a, b = read_array(maps / path.name), read_array(path)
        assert a.shape == b.shape
        assert np.mean(a > 0) == pytest.approx(np.mean(b > 0), abs=0.1), path.name
    mvs = _json(work / "sfm" / "dense" / "mvs_report.json")
    assert mvs["preset"] == "fast" and mvs["images"] == theirs["registered_images"]
    fused = _json(work / layout.FUSE_REPORT)
    assert fused["images"] == theirs["registered_images"] and (work / layout.CLOUD).is_file()


@pytest.mark.parametrize("stage", state.STAGES)
def test_a_run_killed_at_a_random_point_of_a_stage_resumes_to_an_uninterrupted_runs_result(
        command, reference, tmp_path, stage):
    # the kill point: a delay drawn in [0, 80 % of the stage's time in the reference run]
    # after the stage starts (its lock appears), so it falls inside the stage unless this run
    # is much faster than the reference (a shared machine's load varies)
    window = 0.8 * _json(reference / layout.RUN_REPORT)["seconds"][REPORTED[stage]]
    delay = random.Random(f"{SEED}-{stage}").uniform(0, window)
    work = tmp_path / "work"
    process = subprocess.Popen([*command, "-o", str(work)], env=_env(),
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    landed = _kill_in(process, work, stage, delay)
    print(f"COLMASK_RESUME_SEED={SEED}: SIGKILL {delay:.3f} s into the {stage} stage "
          f"(window {window:.3f} s) landed in "
          + (f"the {landed} stage" if landed in state.STAGES else landed or
             "nothing: the run had finished; checking its outputs all the same"))
    if landed in state.STAGES:
        assert (work / INCOMPLETE).exists()
        assert not _stages(work)[landed]["finished"]
        if state.STAGES.index(landed) < state.STAGES.index("fusion"):
            assert not (work / layout.CLOUD).exists()
    _resume_and_compare(command, work, reference)


#: kills a `colmask run` the moment one stage's function returns, before the run records
#: that stage as finished: the narrowest window, which random points all but never hit
KILL_AFTER = """
import os, signal, sys
from colmask.masks import generate as masks
from colmask.sparse import reconstruct as sparse
from colmask.cli import main
module, name = {"masks": (masks, "generate"), "sfm": (sparse, "reconstruct")}[sys.argv.pop(1)]
stage = getattr(module, name)
def stage_then_kill(*args, **kwargs):
    stage(*args, **kwargs)
    os.kill(os.getpid(), signal.SIGKILL)
setattr(module, name, stage_then_kill)
sys.exit(main())
"""


# depth and fusion need no such test: dense.run skips the maps already complete and fusion
# overwrites its cloud, so a finished output never stands in their way
@pytest.mark.parametrize("stage", ["masks", "sfm"])
def test_a_run_killed_between_a_stages_end_and_its_record_resumes(
        command, reference, tmp_path, stage):
    work = tmp_path / "work"
    killed = subprocess.run([sys.executable, "-c", KILL_AFTER, stage, *command[3:], "-o",
                             str(work)], env=_env(), capture_output=True, text=True)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    assert not _stages(work)[stage]["finished"]
    assert layout.finished(STAGE_OUTPUT[stage](work),
                             {"masks": MASKS_REPORT, "sfm": layout.SFM_REPORT}[stage])
    sfm_report = work / layout.SFM / layout.SFM_REPORT
    before = sfm_report.read_bytes() if stage == "sfm" else None
    _resume_and_compare(command, work, reference)
    if stage == "sfm":  # the finished SfM was kept, not redone
        assert sfm_report.read_bytes() == before
