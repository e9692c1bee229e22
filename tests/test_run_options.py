"""`colmask run` checks every option before any work, and gives the MVS stage its own
device flag (--mvs-device) apart from the segmenter's (--device)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from colmask import plugins
from colmask.cli import build_parser, main
from colmask.cli.run import run_options
from colmask.errors import ColmaskError
from colmask.hookspecs import hookimpl
from colmask.images import list_images
from colmask.interfaces import Segmentation, Segmenter, option
from colmask.pipeline.runner import check_options
from colmask.pipeline.state import RunOptions


@pytest.fixture
def images(tmp_path) -> Path:
    folder = tmp_path / "images"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(4):
        cv2.imwrite(str(folder / f"f{i}.png"), rng.integers(0, 255, (36, 64, 3), np.uint8))
    return folder


@pytest.mark.parametrize(("flags", "named"), [
    (["--mvs-preset", "fsat"], "'fsat'"),
    (["--sfm-preset", "fsat"], "--sfm-preset 'fsat'"),
    (["--backend", "patchmach"], "'patchmach'"),
    (["--segmenter", "geometri"], "'geometri'"),
    (["--segmenter", "geometry", "--preset", "fsat"], "'fsat'"),
    (["--camera-model", "PINHOL"], "'PINHOL'"),
    (["--camera-params", "500,500,32"], "'500,500,32'"),
    (["--mask-margin", "-1"], "--mask-margin"),
    (["--segmenter", "folder"], "--masks-from"),
    (["--device", "cuda", "--segmenter", "geometry"], "--mvs-device"),
    (["--mvs-option", "num_iteration=3"], "num_iteration"),
    (["--mvs-option", "num_iterations"], "--mvs-option takes KEY=VALUE"),
    (["--backend", "apd-mvs", "--mvs-option", "gpu_index=first"], "gpu_index"),
])
def test_a_bad_option_fails_before_any_work(images, tmp_path, capsys, flags, named):
    work = tmp_path / "work"
    args = ["run", str(images), "-o", str(work), "--segmenter", "none", *flags]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert named in err and err.count("\n") == 1
    assert not work.exists()  # no stage ran


def test_mixed_sizes_fail_before_any_work_and_suggest_no_flag(images, tmp_path, capsys):
    cv2.imwrite(str(images / "f9.png"), np.zeros((40, 64, 3), np.uint8))
    assert main(["run", str(images), "-o", str(tmp_path / "w"), "--segmenter", "none"]) == 2
    err = capsys.readouterr().err
    assert "mixed sizes" in err and "--allow-mixed-sizes" not in err
    assert not (tmp_path / "w").exists()
    with pytest.raises(SystemExit):  # the flag that could not work is gone
        build_parser().parse_args(["masks", str(images), "-o", "m", "--allow-mixed-sizes"])
    seq = list_images(images, allow_mixed_sizes=True)  # readers of single images still can
    assert len(set(seq.sizes)) == 2


def test_mvs_device_and_segmenter_device_are_separate_flags(tmp_path):
    parse = build_parser().parse_args
    base = ["run", str(tmp_path), "-o", str(tmp_path / "w")]
    mvs = run_options(parse([*base, "--mvs-device", "cuda:1"]))
    assert mvs.device == "cuda:1" and mvs.segmenter_options["device"] is None
    seg = run_options(parse([*base, "--device", "cuda"]))
    assert seg.device == "cpu" and seg.segmenter_options["device"] == "cuda"


def test_mvs_device_cuda_without_cuda_fails_before_any_work(images, tmp_path, capsys):
    import torch

    if torch.cuda.is_available():
        check_options(images, RunOptions(segmenter="none", device="cuda"))  # accepted
        return
    work = tmp_path / "work"
    args = ["run", str(images), "-o", str(work), "--segmenter", "none", "--mvs-device", "cuda"]
    assert main(args) == 2
    assert "MVS device cuda" in capsys.readouterr().err
    assert not work.exists()


class ModelSegmenter(Segmenter):
    """Stands for a segmenter that runs a model: it takes a device."""

    name = "test-model"

    @dataclass(frozen=True, kw_only=True)
    class Options:
        device: str = option("cpu", "where the model runs")

    def segment(self, sequence):
        for index, (w, h) in enumerate(sequence.sizes):
            yield Segmentation(index, np.zeros((h, w), bool))


class ModelPlugin:
    @hookimpl
    def register_segmenters(self, register):
        register(ModelSegmenter)


def test_device_goes_to_a_segmenter_that_runs_a_model(images):
    pm = plugins.get_plugin_manager()
    pm.register(ModelPlugin(), name="test-model-plugin")
    plugins.invalidate()
    try:
        options = RunOptions(segmenter="test-model", segmenter_options={"device": "cuda"})
        check_options(images, options)  # --device cuda is the segmenter's: no error
        with pytest.raises(ColmaskError, match="--mvs-device"):
            check_options(images, RunOptions(segmenter="none",
                                             segmenter_options={"device": "cuda"}))
    finally:
        pm.unregister(name="test-model-plugin")
        plugins.invalidate()


def test_mvs_option_reaches_the_backend_and_is_recorded_with_the_depth_stage(images):
    """--mvs-option is the backend's own option: recorded with the depth stage only when
    given (a run without it keeps the record older versions wrote)."""
    from colmask.pipeline.state import stage_options

    args = build_parser().parse_args(["run", str(images), "-o", "w", "--segmenter", "none",
                                      "--mvs-option", "seed=2"])
    options = run_options(args)
    assert options.backend_options == {"seed": 2}
    check_options(images, options)  # the backend declares it
    depth = stage_options(options, images, "depth")
    assert depth["backend_options"] == {"seed": 2}
    assert "backend_options" not in stage_options(RunOptions(segmenter="none"), images, "depth")
    assert "backend_options" not in stage_options(options, images, "sfm")
