"""`colmask run` end to end in the fast suite (about 15 s on 2 cores), and how a rerun
treats each stage: reused when its record matches, redone when cheap, refused when costly.

A 12-frame 256x144 crane sequence, `folder` masks from its ground truth, its calibration,
`fast` MVS.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from colmask import dense
from colmask.errors import ColmaskError
from colmask.files import INCOMPLETE, LOCK_SUFFIX
from colmask.io.depth_maps import depth_map_path, read_array
from colmask.pipeline import layout
from colmask.pipeline import runner as pipeline
from colmask.pipeline.state import STAGES, RunOptions


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    from colmask.synth import generate

    return generate(tmp_path_factory.mktemp("e2e") / "scene", preset="crane-small", seed=0,
                    frames=12, size=(256, 144))


@pytest.fixture(scope="module")
def options(scene) -> RunOptions:
    from colmask.synth import calibration

    # known intrinsics, as `colmask demo` runs: SfM of so few, so small frames registers
    # every frame with them, and only some of them without
    model, params = calibration(scene / "gt")
    return RunOptions(segmenter="folder", segmenter_options={"masks_from": scene / "gt" / "masks"},
                      sfm_preset="calibrated", camera_model=model, camera_params=params,
                      mvs_preset="fast")


@pytest.fixture(scope="module")
def work(scene, options, tmp_path_factory) -> Path:
    return pipeline.run(scene / "images", tmp_path_factory.mktemp("run") / "work", options)


def _json(path: Path) -> dict:
    return json.loads(path.read_text())


def _interrupted(work: Path, tmp_path: Path) -> Path:
    """A copy of ``work`` as a run killed after its stages, before its report, leaves it."""
    copy = tmp_path / "work"
    shutil.copytree(work, copy)
    (copy / INCOMPLETE).touch()
    (copy / layout.RUN_REPORT).unlink()
    return copy


def _depth_maps(work: Path) -> dict[str, int]:
    folder = work / "sfm" / "dense" / "stereo" / "depth_maps"
    return {p.name: p.stat().st_mtime_ns for p in sorted(folder.iterdir())}


def test_run_writes_every_stage(work, scene):
    for path in ("masks/masks_report.json", "sfm/sfm_report.json", "sfm/dense/mvs_report.json",
                 "cloud.ply", "fuse_report.json", "run_report.json"):
        assert (work / path).is_file(), path
    assert not (work / INCOMPLETE).exists()
    assert not list(work.parent.rglob(f"*{LOCK_SUFFIX}"))  # every lock released
    report = _json(work / layout.RUN_REPORT)
    assert report["images"] == 12, report
    assert report["registered_images"] >= 10 and report["points"] > 1000, report
    state = _json(work / layout.RUN_STATE)["stages"]
    assert list(state) == list(STAGES) and all(s["finished"] for s in state.values())
    assert state["depth"]["options"]["mvs_preset"] == "fast"


def test_a_finished_run_reruns_as_nothing_and_refuses_other_options(work, scene, options):
    import dataclasses

    before = (work / layout.RUN_REPORT).stat().st_mtime_ns
    assert pipeline.run(scene / "images", work, options) == work
    assert (work / layout.RUN_REPORT).stat().st_mtime_ns == before
    with pytest.raises(ColmaskError, match="--mvs-preset 'fast' -> 'paper'"):
        pipeline.run(scene / "images", work, dataclasses.replace(options, mvs_preset="paper"))


def test_an_interrupted_run_redoes_the_fusion_with_its_new_options(work, scene, options,
                                                                   tmp_path):
    import dataclasses

    copy = _interrupted(work, tmp_path)
    maps = _depth_maps(copy)
    pipeline.run(scene / "images", copy, dataclasses.replace(options, fuse_dynamic=False))
    fusion = _json(copy / layout.FUSE_REPORT)
    assert fusion["options"]["dynamic"] is False
    assert fusion["points"] > _json(work / layout.FUSE_REPORT)["points"]
    assert _depth_maps(copy) == maps  # the depth stage was reused
    assert _json(copy / layout.RUN_REPORT)["options"]["fuse_dynamic"] is False


@pytest.mark.parametrize(("change", "named"), [
    ({"segmenter": "none", "segmenter_options": None}, "--segmenter 'folder' -> 'none'"),
    ({"mvs_preset": "paper"}, "--mvs-preset 'fast' -> 'paper'"),
    ({"sparse_masks": False}, "--no-sparse-masks True -> False"),
])
def test_an_interrupted_run_refuses_options_that_would_discard_sfm_or_depth(
        work, scene, options, tmp_path, change, named):
    import dataclasses

    copy = _interrupted(work, tmp_path)
    masks = (copy / "masks" / "masks_report.json").read_bytes()
    with pytest.raises(ColmaskError, match=named):
        pipeline.run(scene / "images", copy, dataclasses.replace(options, **change))
    assert (copy / "masks" / "masks_report.json").read_bytes() == masks
    assert not (copy / layout.RUN_REPORT).exists()


def test_masks_of_other_options_are_redone_while_no_costly_stage_used_them(work, scene,
                                                                           options, tmp_path):
    import dataclasses

    copy = _interrupted(work, tmp_path)
    for later in ("sfm", "cloud.ply", "cloud.ref.npz", "fuse_report.json"):
        path = copy / later
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    state = _json(copy / layout.RUN_STATE)
    state["stages"] = {"masks": state["stages"]["masks"]}  # killed as SfM started
    (copy / layout.RUN_STATE).write_text(json.dumps(state))
    masks = copy / "masks" / "masks_report.json"
    before = masks.stat().st_mtime_ns
    pipeline.run(scene / "images", copy, dataclasses.replace(options, mask_preset="fast"))
    assert masks.stat().st_mtime_ns != before and _json(masks)["preset"] == "fast"
    assert _json(copy / layout.RUN_REPORT)["options"]["mask_preset"] == "fast"


def test_a_resumed_run_removes_what_a_killed_write_left(work, scene, options, tmp_path):
    """Killed while writing a depth map: the map is absent, its temporary file is not."""
    copy = _interrupted(work, tmp_path)
    maps = copy / "sfm" / "dense" / "stereo" / "depth_maps"
    (maps / "frame_0003.jpg.geometric.bin").unlink()
    state = _json(copy / layout.RUN_STATE)
    state["stages"]["depth"]["finished"] = False
    del state["stages"]["fusion"]
    (copy / layout.RUN_STATE).write_text(json.dumps(state))
    partial = [maps / ".frame_0003.jpg.geometric.bin.k2x_9abq.bin",
               copy / ".run_report.json.a1b2c3d4.json"]
    for path in partial:
        path.write_bytes(b"half a file")
    pipeline.run(scene / "images", copy, options)
    assert not [p for p in partial if p.exists()]
    assert (maps / "frame_0003.jpg.geometric.bin").is_file()
    assert _json(copy / layout.RUN_STATE)["stages"]["fusion"]["finished"]


def test_mvs_refuses_maps_of_other_settings_and_resumes_its_own(work, tmp_path):
    ws = tmp_path / "dense"
    shutil.copytree(work / "sfm" / "dense", ws)
    names = sorted(_json(ws / "mvs_report.json")["per_image"])
    redo = names[:3]
    for name in redo:  # as if killed before these images' geometric pass
        depth_map_path(ws, name, "geometric").unlink()
    with pytest.raises(ColmaskError, match="--preset 'fast' -> 'paper'"):
        dense.run(ws, ws / "masks", preset="paper")
    with pytest.raises(ColmaskError, match="--seed 0 -> 7"):
        dense.run(ws, ws / "masks", preset="fast", seed=7)
    assert not depth_map_path(ws, redo[0], "geometric").exists()  # nothing was mixed in
    kept = {n: depth_map_path(ws, n, "geometric").stat().st_mtime_ns for n in names[3:]}
    dense.run(ws, ws / "masks", preset="fast")
    assert {n: depth_map_path(ws, n, "geometric").stat().st_mtime_ns for n in names[3:]} == kept
    for name in redo:
        assert (read_array(depth_map_path(ws, name, "geometric")) > 0).mean() > 0.05
    # a complete workspace, too: another preset is refused, not reported as run
    with pytest.raises(ColmaskError, match="--preset"):
        dense.run(ws, ws / "masks", preset="paper")
    assert _json(ws / "mvs_report.json")["preset"] == "fast"
    dense.run(ws, ws / "masks", preset="fast", seed=7, overwrite=True)  # recomputes every map
    assert _json(ws / "mvs_report.json")["options"]["seed"] == 7
    assert all(depth_map_path(ws, n, "geometric").stat().st_mtime_ns != kept[n] for n in kept)


def test_overwrite_starts_an_interrupted_run_again(work, scene, options, tmp_path):
    import dataclasses

    copy = _interrupted(work, tmp_path)
    (copy / "leftover.txt").write_text("from the interrupted run")
    other = dataclasses.replace(options, mask_preset="fast", fuse_average=True)
    pipeline.run(scene / "images", copy, other, overwrite=True)  # nothing refused
    assert not (copy / "leftover.txt").exists()
    state = _json(copy / layout.RUN_STATE)["stages"]
    assert state["sfm"]["options"]["mask_preset"] == "fast"
    assert _json(copy / layout.FUSE_REPORT)["options"]["average"] is True
