"""``colmask run`` / ``colmask demo`` end to end on a tiny synthetic crane sequence."""

from __future__ import annotations

import json

import pytest

from colmask.errors import ColmaskError
from colmask.files import INCOMPLETE
from colmask.pipeline import demo, layout
from colmask.pipeline import runner as pipeline
from colmask.pipeline.state import RunOptions
from colmask.reports import run_report


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from colmask.synth import generate

    return generate(
        tmp_path_factory.mktemp("tiny") / "scene",
        preset="crane-small",
        seed=0,
        frames=12,
    )


@pytest.fixture(scope="module")
def finished_run(tiny, tmp_path_factory):
    work = tmp_path_factory.mktemp("run") / "work"
    options = RunOptions(
        segmenter="folder",
        segmenter_options={"masks_from": tiny / "gt" / "masks"},
        mvs_preset="fast",
    )
    pipeline.run(tiny / "images", work, options)
    return work, options


@pytest.mark.slow
def test_run_writes_every_stage_and_the_table7_report(finished_run, tiny):
    work, _ = finished_run
    for path in (
        "masks/masks_report.json",
        "sfm/sfm_report.json",
        "sfm/dense/mvs_report.json",
        "cloud.ply",
        "fuse_report.json",
        "run_report.json",
    ):
        assert (work / path).is_file(), path
    assert not (work / INCOMPLETE).exists()
    report = json.loads((work / "run_report.json").read_text())
    assert set(report["seconds"]) == {"frontend", "sfm", "depth", "fusion", "total"}
    assert report["registered_images"] >= 5 and report["points"] > 0
    assert report["options"]["segmenter"] == "folder"
    md = run_report.write(work, tiny / "images")
    text = md.read_text()
    assert "Table 7" in text and "figures/masks.png" in text
    assert "data:image/png;base64," in (work / "report.html").read_text()


@pytest.mark.slow
def test_rerun_is_a_no_op_and_other_options_are_refused(finished_run, tiny):
    work, options = finished_run
    before = (work / "run_report.json").stat().st_mtime_ns
    assert pipeline.run(tiny / "images", work, options) == work
    assert (work / "run_report.json").stat().st_mtime_ns == before
    with pytest.raises(ColmaskError, match="other options"):
        pipeline.run(tiny / "images", work, RunOptions(segmenter="none"))


@pytest.mark.slow
def test_evaluation_against_ground_truth(finished_run, tiny):
    work, _ = finished_run
    tables = demo.evaluate_against_gt(work, tiny / "gt")
    result = json.loads((work / "evaluation.json").read_text())
    assert result["masks"]["mIoU"] > 0.99  # the run used the ground-truth masks
    registered = json.loads((work / "run_report.json").read_text())["registered_images"]
    assert result["sparse"]["fraction_registered"] == pytest.approx(registered / 12, abs=1e-4)
    assert result["sparse"]["center_error_rel"] < 0.05
    assert result["dense"]["points"] > 0
    assert len(tables) == 3


@pytest.mark.slow
def test_dense_only_ablation_undistorts_masks_itself(tiny, tmp_path):
    options = RunOptions(
        segmenter="folder",
        segmenter_options={"masks_from": tiny / "gt" / "masks"},
        mvs_preset="fast",
        sparse_masks=False,
    )
    work = pipeline.run(tiny / "images", tmp_path / "w", options)
    assert (work / layout.DENSE_MASKS).is_dir()
    assert not (work / "sfm" / "dense" / "masks").exists()
    mvs = json.loads((work / "sfm" / "dense" / "mvs_report.json").read_text())
    assert mvs["masks"].endswith(layout.DENSE_MASKS)


def test_run_refuses_a_folder_that_is_not_a_colmask_run(tiny, tmp_path):
    work = tmp_path / "w"
    work.mkdir()
    (work / "precious.txt").write_text("x")
    with pytest.raises(ColmaskError, match="--overwrite"):
        pipeline.run(tiny / "images", work)
    assert (work / "precious.txt").exists()


def test_run_passes_the_fusion_flags(tmp_path):
    from colmask.cli import build_parser
    from colmask.cli.run import run_options

    parse = build_parser().parse_args
    plain = run_options(parse(["run", str(tmp_path), "-o", str(tmp_path / "w")]))
    assert plain.fuse_dynamic is None and plain.fuse_average  # chosen from the maps
    flags = run_options(parse(["run", str(tmp_path), "-o", str(tmp_path / "w"),
                               "--no-dynamic", "--no-average"]))
    assert flags.fuse_dynamic is False and not flags.fuse_average
    always = run_options(parse(["run", str(tmp_path), "-o", str(tmp_path / "w"), "--dynamic"]))
    assert always.fuse_dynamic is True
    with pytest.raises(SystemExit):
        parse(["run", str(tmp_path), "-o", str(tmp_path / "w"), "--dynamic", "--no-dynamic"])


@pytest.mark.slow
def test_fusion_flags_reach_the_fusion_and_older_runs_resume(finished_run, tiny, tmp_path):
    """The run's fusion takes --no-dynamic / --average; a finished run whose report predates
    an option (it lacks the key) counts as run with that option's default."""
    import dataclasses
    import shutil

    work, options = finished_run
    old = tmp_path / "old"
    shutil.copytree(work, old)
    report = json.loads((old / "run_report.json").read_text())
    del report["options"]["fuse_average"]
    (old / "run_report.json").write_text(json.dumps(report))
    assert pipeline.run(tiny / "images", old, options) == old  # resumed: nothing to redo
    with pytest.raises(ColmaskError, match="other options"):
        pipeline.run(tiny / "images", old, dataclasses.replace(
            options, fuse_average=not options.fuse_average))
    # an interrupted run that had not fused yet: only the fusion is redone, with the flags
    (old / "cloud.ply").unlink()
    (old / "run_report.json").unlink()
    (old / INCOMPLETE).touch()
    flags = dataclasses.replace(options, fuse_dynamic=False,
                                fuse_average=not options.fuse_average)
    pipeline.run(tiny / "images", old, flags)
    fusion = json.loads((old / "fuse_report.json").read_text())["options"]
    assert not fusion["dynamic"] and fusion["average"] == (not options.fuse_average)
    before = json.loads((work / "fuse_report.json").read_text())["points"]
    assert json.loads((old / "fuse_report.json").read_text())["points"] > before
