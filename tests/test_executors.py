"""The execution seam (colmask.executors) and the depth stage on it: local job processes or
a Dask LocalCluster on 127.0.0.1 give the same maps, and a worker killed mid-stage costs
only its task's rerun."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
import toy_dense_scene as toy

from colmask import executors
from colmask.cli import main
from colmask.dense.patchmatch.backend import PatchMatchBackend
from colmask.errors import ColmaskError
from colmask.files import _PARTIAL

needs_dask = pytest.mark.skipif(
    importlib.util.find_spec("distributed") is None,
    reason="Dask is the optional extra colmask[dask]",
)


@pytest.fixture(scope="module")
def toy_ws(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("toy") / "ws"
    toy.build(root, size=(128, 96), n_views=4, box=False, occluder=True)
    return root


@pytest.fixture(scope="module")
def local_maps(toy_ws, tmp_path_factory) -> Path:
    """The local default's maps: two job processes."""
    work = tmp_path_factory.mktemp("local") / "ws"
    shutil.copytree(toy_ws, work)
    assert main(["mvs", str(work), "--masks", str(work / "masks"), "--preset", "fast",
                 "--jobs", "2"]) == 0
    return work


def _fresh(local_maps: Path, tmp_path: Path) -> Path:
    """A copy of the workspace without its maps."""
    work = tmp_path / "ws"
    shutil.copytree(local_maps, work)
    shutil.rmtree(work / "stereo")
    (work / "mvs_report.json").unlink()
    return work


def _maps(work: Path) -> dict[str, bytes]:
    stereo = work / "stereo"
    return {str(p.relative_to(stereo)): p.read_bytes() for p in sorted(stereo.rglob("*.bin"))}


def test_scheduler_forms_are_checked_before_any_work(monkeypatch):
    monkeypatch.delenv(executors.SCHEDULER_ENV, raising=False)
    assert executors.resolve(None) is None and executors.resolve("  ") is None
    for bad in ("local:0", "local:x", "local:-2"):
        with pytest.raises(ColmaskError, match="positive worker count"):
            executors.resolve(bad)
    monkeypatch.setenv(executors.SCHEDULER_ENV, "local:3")
    assert executors.local_workers(executors.resolve(None), 1) == 3
    assert executors.resolve("") is None  # an explicit "" is local, whatever the env says


def test_the_local_default_imports_no_dask(tmp_path):
    code = (
        "import os, sys\n"
        "from colmask import executors\n"
        "if __name__ == '__main__':\n"
        "    with executors.make_executor(None, 2) as pool:\n"
        "        assert pool.submit(os.getpid).result() != os.getpid()\n"
        "        assert executors.workers(pool) == 2\n"
        "    assert 'distributed' not in sys.modules and 'dask' not in sys.modules\n"
    )
    script = tmp_path / "local.py"
    script.write_text(code)
    env = {**os.environ, executors.SCHEDULER_ENV: ""}
    subprocess.run([sys.executable, str(script)], check=True, timeout=60, env=env)


def test_scheduler_without_dask_is_one_line_naming_the_extra(toy_ws, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "distributed", None)  # as if not installed
    assert main(["mvs", str(toy_ws), "--scheduler", "local:2"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "colmask: error: --scheduler needs Dask: pip install 'colmask[dask]'"
    assert not (toy_ws / "stereo" / "depth_maps").exists()  # refused before any work


@needs_dask
def test_an_unreachable_scheduler_is_one_line(monkeypatch):
    monkeypatch.setattr(executors, "CONNECT_TIMEOUT_S", 2)
    with pytest.raises(ColmaskError, match=r"cannot reach the Dask scheduler tcp://127.0.0.1:9"), \
            executors.make_executor("tcp://127.0.0.1:9"):
        pass


@needs_dask
@pytest.mark.timeout(60)
def test_local_workers_keep_malloc_adaptive(monkeypatch):
    # Dask's default MALLOC_TRIM_THRESHOLD_ made every view's arrays fresh mmaps: the depth
    # stage ran ~20 % slower on a local:N worker than in a local job process
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    with executors.make_executor("local:1") as pool:
        env = pool.submit(os.environ.get, "MALLOC_TRIM_THRESHOLD_").result(timeout=30)
        threads = pool.submit(os.environ.get, "OMP_NUM_THREADS").result(timeout=30)
    assert env is None
    assert threads == "1"  # the rest of Dask's worker environment stays


@needs_dask
@pytest.mark.slow  # the fast suite's killed-worker test compares the same maps
@pytest.mark.timeout(180)
def test_local_cluster_writes_the_local_default_maps(local_maps, tmp_path):
    """Bytes, not a tolerance: each view is seeded by its own index and matched on one torch
    thread by the same code wherever it runs, so no sum's order differs."""
    work = _fresh(local_maps, tmp_path)
    PatchMatchBackend(preset="fast", scheduler="local:2").run(work, work / "masks")
    assert _maps(work) == _maps(local_maps)


@contextmanager
def _killing_a_worker(work: Path):
    """While the block runs, SIGKILL once a LocalCluster worker that is running a task, when
    the first photometric map of ``work`` exists; yields {"pid", "maps_done"} once it has.
    The worker is found through this process's Dask client (the one colmask made)."""
    import distributed

    maps = work / "stereo" / "depth_maps"
    killed: dict[str, object] = {}
    stop = threading.Event()

    def killer() -> None:
        while not stop.is_set():
            time.sleep(0.02)
            done = list(maps.glob("*.photometric.bin")) if maps.is_dir() else []
            if not done:
                continue
            try:
                client = distributed.default_client()
                busy = [a for a, keys in client.processing().items() if keys]
                pids = client.run(os.getpid, workers=busy[:1]) if busy else {}
            except (ValueError, OSError):  # no client yet, or closing
                continue
            if pids:
                killed["pid"], killed["maps_done"] = pids[busy[0]], len(done)
                os.kill(pids[busy[0]], signal.SIGKILL)
                return

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    try:
        yield killed
    finally:
        stop.set()
        thread.join(5)


@needs_dask
@pytest.mark.timeout(240)
def test_a_worker_killed_mid_stage_costs_only_its_task(local_maps, tmp_path, capsys):
    """``colmask mvs --scheduler local:2``, one of its two Dask workers SIGKILLed in the middle
    of a task once the first photometric map is written: the scheduler reruns the lost task
    on a live or restarted worker, the task skips what was finished, and the maps are byte
    for byte those of the local default (see the test above for why bytes)."""
    work = _fresh(local_maps, tmp_path)
    with _killing_a_worker(work) as killed:
        assert main(["mvs", str(work), "--masks", str(work / "masks"), "--preset", "fast",
                     "--scheduler", "local:2"]) == 0
    assert killed, "the killer never saw a worker running a task after a finished map"
    assert _maps(work) == _maps(local_maps)
    assert "Dask local cluster of 2 workers at tcp://127.0.0.1:" in capsys.readouterr().err
    report = json.loads((work / "mvs_report.json").read_text())
    assert report["scheduler"] == "local:2" and report["jobs"] == 2, report
    assert "workers" in report["seconds"] and report["images"] == 4
    partial = [p for p in (work / "stereo").rglob(".*") if re.match(_PARTIAL, p.name)]
    assert not partial  # what the killed worker was writing is gone


@needs_dask
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_ctrl_c_closes_the_cluster_and_a_rerun_resumes(local_maps, tmp_path):
    """SIGINT to ``colmask mvs --scheduler local:2`` once a map is written: exit 130 with the
    one-line resume hint, no worker process left behind; the rerun writes the local maps."""
    work = _fresh(local_maps, tmp_path)
    maps = work / "stereo" / "depth_maps"
    command = [sys.executable, "-m", "colmask", "mvs", str(work), "--masks", str(work / "masks"),
               "--preset", "fast", "--scheduler", "local:2"]
    env = {**os.environ, "COLMASK_PROGRESS": "0"}
    proc = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    start = time.time()
    while not (maps.is_dir() and any(maps.iterdir())) and time.time() - start < 200:
        time.sleep(0.05)
    import psutil

    workers = psutil.Process(proc.pid).children(recursive=True)
    assert len(workers) >= 2  # the two workers (and their nannies' helpers)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "colmask: interrupted; rerun the same command to resume" in err
    _, alive = psutil.wait_procs(workers, timeout=10)
    assert not alive  # the LocalCluster's workers are gone
    subprocess.run(command, env=env, check=True, timeout=200, capture_output=True)
    assert _maps(work) == _maps(local_maps)


@needs_dask
@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_task_whose_workers_keep_dying_is_one_line(local_maps, tmp_path):
    """With no failure allowed, the killed worker's task fails with KilledWorker: one
    ColmaskError naming the cluster, as a dead local job process is; the maps finished by
    then are kept and a rerun finishes the rest."""
    import dask
    import distributed  # noqa: F401  its config defaults first: set() restores on exit to what was

    work = _fresh(local_maps, tmp_path)
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}), \
            _killing_a_worker(work) as killed, \
            pytest.raises(ColmaskError, match=r"Dask workers of local:2 died running one "
                          r"PatchMatch task .*allowed-failures.*rerun to resume"):
        PatchMatchBackend(preset="fast", scheduler="local:2").run(work, work / "masks")
    assert killed
    kept = {p.name for p in (work / "stereo" / "depth_maps").glob("*.bin")}
    assert kept  # the finished maps stay
    PatchMatchBackend(preset="fast", scheduler="local:2").run(work, work / "masks")
    assert _maps(work) == _maps(local_maps)
