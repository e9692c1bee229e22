"""The mask stage on the execution seam: crane-small masked in windows on a Dask
LocalCluster (127.0.0.1) gives the local default's masks byte for byte, prompts.json's
per-image entries and the screening; a segmenter that needs the whole sequence runs as one
task."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import pytest

from colmask.cli import main
from colmask.errors import ColmaskError
from colmask.masks import windows
from colmask.masks.generate import PROMPTS, REPORT, SOFT, generate
from colmask.masks.segmenters.basic import FolderSegmenter

needs_dask = pytest.mark.skipif(
    importlib.util.find_spec("distributed") is None,
    reason="Dask is the optional extra colmask[dask]",
)


def _files(out: Path) -> dict[str, bytes]:
    """Every mask PNG under ``out`` (soft masks included), by relative path."""
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*.png"))}


def _json(out: Path, name: str) -> dict:
    return json.loads((out / name).read_text())


@pytest.fixture(scope="module")
def local_masks(crane_small, tmp_path_factory) -> Path:
    """The local default's masks of crane-small, soft masks too."""
    return generate(crane_small / "images", tmp_path_factory.mktemp("local") / "masks",
                    soft=True)


def test_windows_cover_the_sequence_once(crane_small):
    from colmask.images import list_images

    sequence = list_images(crane_small / "images")
    parts = windows.plan(sequence, halo=4, size=6)
    cores = [i for part in parts for i in part.core]
    assert cores == list(range(len(sequence)))
    for part in parts:
        assert part.names == sequence.names[part.start:part.start + len(part)]
        assert part.start == max(0, part.core.start - 4)
        assert part.start + len(part) == min(len(sequence), part.core.stop + 4)
    assert windows.window_size(24, workers=2, halo=4) == 16  # 4 x halo beats 24 / 8
    assert windows.window_size(400, workers=2, halo=4) == 50
    with pytest.raises(ColmaskError, match="at least 1 frame"):
        windows.window_size(24, 2, 4, window=0)


@needs_dask
def test_windows_on_local_cluster_give_the_default_masks(crane_small, local_masks, tmp_path):
    out = generate(crane_small / "images", tmp_path / "masks", soft=True,
                   scheduler="local:2", window=6)
    report, expected = _json(out, REPORT), _json(local_masks, REPORT)
    assert report["tasks"] >= 3 and report["scheduler"] == "local:2"
    assert report["halo"] == 4 and len(report["task_seconds"]) == report["tasks"]
    got, want = _files(out), _files(local_masks)
    assert sorted(got) == sorted(want) and any(k.startswith(SOFT) for k in want)
    assert [k for k in want if got[k] != want[k]] == []
    prompts, local_prompts = _json(out, PROMPTS), _json(local_masks, PROMPTS)
    assert prompts["images"] == local_prompts["images"]
    assert {k: v for k, v in prompts.items() if k != "images"} == {
        k: v for k, v in local_prompts.items() if k != "images"}
    for key in ("screening", "abstained", "warnings", "mean_foreground_ratio"):
        assert report[key] == expected[key], key


@needs_dask
def test_halo_none_runs_as_one_task(crane_small, local_masks, tmp_path, monkeypatch):
    # a third-party segmenter written before halos existed declares none: the caller, which
    # plans the tasks, must then hand the whole sequence to one task
    monkeypatch.setattr(FolderSegmenter, "halo", None)
    options = {"masks_from": str(local_masks)}
    local = generate(crane_small / "images", tmp_path / "local", segmenter="folder",
                     segmenter_options=options)
    out = generate(crane_small / "images", tmp_path / "dask", segmenter="folder",
                   segmenter_options=options, scheduler="local:1", window=2)
    report = _json(out, REPORT)
    assert report["tasks"] == 1 and report["halo"] is None and report["window"] == 24
    assert _files(out) == _files(local)
    assert _json(out, PROMPTS) == _json(local, PROMPTS)


@needs_dask
def test_cli_masks_scheduler(crane_small, local_masks, tmp_path, capsys):
    out = tmp_path / "masks"
    assert main(["masks", str(crane_small / "images"), "-o", str(out), "--soft",
                 "--scheduler", "local:2", "--window", "8"]) == 0
    assert _json(out, REPORT)["tasks"] == 3
    assert _files(out) == _files(local_masks)


@pytest.mark.parametrize("bad", ["local:0", "local:x"])
def test_cli_bad_scheduler_is_one_line_before_any_work(crane_small, tmp_path, capsys, bad):
    out = tmp_path / "masks"
    assert main(["masks", str(crane_small / "images"), "-o", str(out),
                 "--scheduler", bad]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("colmask: error:") and "local:N" in err and "\n" not in err
    assert not out.exists()


@needs_dask
def test_a_mask_propagated_across_a_window_border(crane_small, tmp_path):
    # frames 6 and 7 featureless: no pair of theirs matches, so a run over the whole sequence
    # gives them frame 5's mask. Frame 6 starts the second window of 6: that window must be
    # redone with the first, not give them frame 8's mask
    import cv2
    import numpy as np

    images = tmp_path / "images"
    shutil.copytree(crane_small / "images", images)
    frames = sorted(images.iterdir())
    flat = np.full_like(cv2.imread(str(frames[6])), 128)
    for k in (6, 7):
        assert cv2.imwrite(str(frames[k]), flat)
    local = generate(images, tmp_path / "local")
    records = _json(local, PROMPTS)["images"]
    assert [r["geometry"] for r in records[5:9]] == [True, False, False, True]
    assert "mask_propagated" in records[6]["warnings"]
    out = generate(images, tmp_path / "dask", scheduler="local:2", window=6)
    report = _json(out, REPORT)
    assert report["merged_windows"] == 1 and report["tasks"] == 3
    assert _files(out) == _files(local)
    assert _json(out, PROMPTS) == _json(local, PROMPTS)
    assert report["warnings"] == _json(local, REPORT)["warnings"]


def test_cli_window_without_scheduler_is_refused(crane_small, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("COLMASK_SCHEDULER", raising=False)
    out = tmp_path / "masks"
    assert main(["masks", str(crane_small / "images"), "-o", str(out), "--window", "4"]) == 2
    assert "--window" in capsys.readouterr().err and not out.exists()
    with pytest.raises(ColmaskError, match="at least 1 frame"):
        generate(crane_small / "images", out, scheduler="local:1", window=0)
    assert not out.exists()
