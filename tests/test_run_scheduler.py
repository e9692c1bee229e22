"""`colmask run --scheduler local:2` against the local default on one small crane: the depth
stage on a Dask LocalCluster writes the same maps (bytes) and the same cloud; and masks do
not depend on what ran before them in the process."""

from __future__ import annotations

import filecmp
import importlib.util
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from colmask.files import INCOMPLETE
from colmask.masks.generate import generate as masks
from colmask.pipeline import layout
from colmask.pipeline import runner as pipeline
from colmask.pipeline.state import RunOptions


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    from colmask.synth import generate

    return generate(tmp_path_factory.mktemp("sched") / "scene", preset="crane-small", seed=0,
                    frames=12, size=(256, 144))


def _files(root: Path, pattern: str) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.glob(pattern))}


@pytest.mark.skipif(importlib.util.find_spec("distributed") is None,
                    reason="Dask is the optional extra colmask[dask]")
def test_depth_stage_on_a_local_cluster_matches_the_local_default(scene, tmp_path):
    from colmask.synth import calibration

    model, params = calibration(scene / "gt")
    options = RunOptions(sfm_preset="calibrated", camera_model=model, camera_params=params,
                         mvs_preset="fast")
    local = pipeline.run(scene / "images", tmp_path / "local", options)
    # the same masks and SfM (COLMAP's threaded mapper is not bit-stable between runs):
    # a copy whose depth and fusion stages never ran, resumed on the cluster
    dask = tmp_path / "dask"
    shutil.copytree(local, dask)
    shutil.rmtree(dask / "sfm" / "dense" / "stereo")
    (dask / "sfm" / "dense" / layout.MVS_REPORT).unlink()
    for name in (layout.CLOUD, "cloud.ref.npz", layout.FUSE_REPORT, layout.RUN_REPORT):
        (dask / name).unlink(missing_ok=True)
    state = json.loads((dask / layout.RUN_STATE).read_text())
    for stage in ("depth", "fusion"):
        state["stages"].pop(stage)
    (dask / layout.RUN_STATE).write_text(json.dumps(state))
    (dask / INCOMPLETE).touch()
    pipeline.run(scene / "images", dask, RunOptions(**{**vars(options), "scheduler": "local:2"}))
    stereo = "sfm/dense/stereo/*_maps/*.bin"
    assert _files(local, stereo) and _files(local, stereo) == _files(dask, stereo)
    reports = [json.loads((w / layout.RUN_REPORT).read_text()) for w in (local, dask)]
    assert reports[0]["points"] == reports[1]["points"] > 0
    # the scheduler changes where tasks run, not what they write: the same run is complete
    assert pipeline.run(scene / "images", dask, options) == dask


def test_masks_do_not_depend_on_what_ran_before(scene, tmp_path):
    """OpenCV's MAGSAC and FLANN draw from one global generator: each pair seeds it."""
    first = masks(scene / "images", tmp_path / "a", preset="fast")
    cv2.setRNGSeed(12345)
    cv2.randu(np.zeros(16), 0, 1)  # another task's draws in the same worker process
    second = masks(scene / "images", tmp_path / "b", preset="fast")
    pngs = sorted(p.name for p in first.glob("*.png"))
    assert pngs and all(filecmp.cmp(first / n, second / n, shallow=False) for n in pngs)
