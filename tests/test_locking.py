"""One process per output folder: a second colmask process is refused at once, naming the
first; a lock left by a killed process is stale and taken over."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from colmask.cli import main
from colmask.errors import ColmaskError
from colmask.files import lock_path, output_lock

HOLD = """
import sys, time
from colmask.files import output_lock
with output_lock(sys.argv[1]):
    print("locked", flush=True)
    time.sleep(120)
"""


@pytest.fixture
def holder(tmp_path):
    """Start another process that holds the lock of ``tmp_path/out``; yields (out, process)."""
    out = tmp_path / "out"
    process = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], stdout=subprocess.PIPE,
                               text=True)
    try:
        assert process.stdout.readline().strip() == "locked"
        yield out, process
    finally:
        process.kill()
        process.wait()


def _images(folder: Path, count: int = 3) -> Path:
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(count):
        cv2.imwrite(str(folder / f"f{i}.png"), rng.integers(0, 255, (32, 48, 3), np.uint8))
    return folder


def test_a_second_process_is_refused_naming_the_first(holder):
    out, process = holder
    with pytest.raises(ColmaskError, match=f"in use by colmask pid {process.pid} on "), \
            output_lock(out):
        pass
    assert lock_path(out).is_file()  # still the holder's


@pytest.mark.parametrize("command", ["masks", "sfm", "run"])
def test_the_commands_refuse_a_folder_in_use_before_any_work(holder, tmp_path, capsys, command):
    out, process = holder
    images = _images(tmp_path / "images")
    args = [command, str(images), "-o", str(out)]
    if command != "sfm":
        args += ["--segmenter", "none"]
    start = time.perf_counter()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"in use by colmask pid {process.pid}" in err
    assert err.count("\n") == 1  # one line
    assert not out.exists()  # nothing written
    assert time.perf_counter() - start < 5


def test_mvs_and_fuse_refuse_a_folder_in_use(tmp_path, capsys):
    dense, cloud = tmp_path / "dense", tmp_path / "cloud.ply"
    dense.mkdir()
    for target, args in ((dense, ["mvs", str(dense)]),
                         (cloud, ["fuse", str(dense), "-o", str(cloud)])):
        process = subprocess.Popen([sys.executable, "-c", HOLD, str(target)],
                                   stdout=subprocess.PIPE, text=True)
        try:
            assert process.stdout.readline().strip() == "locked"
            assert main(args) == 2
        finally:
            process.kill()
            process.wait()
        assert f"in use by colmask pid {process.pid}" in capsys.readouterr().err


def test_a_lock_left_by_a_killed_process_is_taken_over(tmp_path):
    out = tmp_path / "out"
    process = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], stdout=subprocess.PIPE,
                               text=True)
    assert process.stdout.readline().strip() == "locked"
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert f"pid {process.pid} " in lock_path(out).read_text()  # left behind
    with output_lock(out) as path:
        assert f"pid {os.getpid()} " in path.read_text()
    assert not lock_path(out).exists()  # released


def test_a_lock_file_nobody_holds_is_taken_over(tmp_path):
    out = tmp_path / "out"
    lock_path(out).write_text("pid 999999999 on elsewhere: colmask run\n")
    with output_lock(out):
        with output_lock(out):  # the same process may nest
            pass
        assert lock_path(out).is_file()
    assert not lock_path(out).exists()


def test_the_lock_lies_beside_the_folder_so_an_empty_folder_stays_empty(tmp_path):
    from colmask.files import prepare_output

    out = tmp_path / "out"
    out.mkdir()
    with output_lock(out):
        assert list(out.iterdir()) == []
        prepare_output(out)  # an empty folder is still fresh output, not "already exists"
