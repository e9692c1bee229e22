"""``colmask masks`` end to end with the built-in segmenters, and its bad-input behaviour."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from colmask.errors import ColmaskError
from colmask.files import INCOMPLETE
from colmask.images import natural_key
from colmask.io.mask_files import read_mask, write_mask
from colmask.masks.generate import generate


def _sequence(root, n=4, h=48, w=64, frame=3, sub=False):
    rng = np.random.default_rng(1)
    names = []
    for i in range(n):
        img = rng.integers(30, 255, (h, w, 3), dtype=np.uint8)
        img[:frame] = img[-frame:] = 0
        img[:, :frame] = img[:, -frame:] = 0
        name = f"{'sub/' if sub and i % 2 else ''}frame{i}.png"
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        assert cv2.imwrite(str(root / name), img)
        names.append(name)
    return names


def colmask(*args, cwd=None):
    env = {**os.environ, "COLMASK_PROGRESS": "0"}
    return subprocess.run(
        [sys.executable, "-m", "colmask", *map(str, args)],
        capture_output=True,
        text=True,
        env=env,
        cwd=cwd,
    )


def test_none_segmenter_writes_border_only_masks_and_report(tmp_path):
    images = tmp_path / "images"
    names = _sequence(images, sub=True)
    result = colmask("masks", images, "-o", tmp_path / "masks", "--segmenter", "none")
    assert result.returncode == 0, result.stderr
    out = tmp_path / "masks"
    for name in names:
        valid = read_mask(out / f"{name}.png", (64, 48))
        assert not valid[:3].any() and not valid[:, -3:].any() and valid[3:-3, 3:-3].all()
    assert (out / "sub" / "frame1.png.png").is_file()  # subfolders mirrored
    assert read_mask(out / "camera_mask.png").sum() == 58 * 42
    report = json.loads((out / "masks_report.json").read_text())
    for key in (
        "images",
        "seconds",
        "prompts_per_image",
        "mean_foreground_ratio",
        "segmenter",
        "preset",
    ):
        assert key in report
    assert report["images"] == 4 and report["segmenter"] == "none"
    assert report["mean_foreground_ratio"] == 0.0
    prompts = json.loads((out / "prompts.json").read_text())
    assert [p["image"] for p in prompts["images"]] == sorted(names, key=natural_key)
    assert not (out / INCOMPLETE).exists()


def test_folder_segmenter_passes_masks_through_post_processing(tmp_path):
    images = tmp_path / "images"
    names = _sequence(images, n=3)
    given = tmp_path / "given"
    for name in names:
        valid = np.ones((48, 64), bool)
        valid[20:30, 25:40] = False
        write_mask(given / f"{name}.png", valid)
    out = generate(
        images, tmp_path / "m", segmenter="folder", segmenter_options={"masks_from": given}
    )
    valid = read_mask(out / f"{names[0]}.png")
    assert not valid[20:30, 25:40].any() and not valid[:3].any() and valid[10, 10]
    report = json.loads((out / "masks_report.json").read_text())
    assert report["screening"] == {"accepted": 3}
    assert report["mean_foreground_ratio"] == pytest.approx(150 / (48 * 64), abs=1e-4)


def test_openmvs_format(tmp_path):
    images = tmp_path / "images"
    _sequence(images, n=2)
    out = generate(images, tmp_path / "m", segmenter="none", fmt="openmvs")
    assert sorted(p.name for p in out.glob("*.mask.png")) == ["frame0.mask.png", "frame1.mask.png"]


def test_refuses_to_overwrite_then_overwrites(tmp_path):
    images = tmp_path / "images"
    _sequence(images, n=2)
    out = tmp_path / "m"
    generate(images, out, segmenter="none")
    before = (out / "frame0.png.png").stat().st_mtime_ns
    result = colmask("masks", images, "-o", out, "--segmenter", "none")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"colmask: error: output {out} already exists; pass --overwrite to replace it"
    ]
    assert (out / "frame0.png.png").stat().st_mtime_ns == before
    result = colmask("masks", images, "-o", out, "--segmenter", "none", "--overwrite")
    assert result.returncode == 0, result.stderr


def _one_line_error(result):
    assert result.returncode != 0
    lines = [ln for ln in result.stderr.strip().splitlines() if "colmask: warning:" not in ln]
    assert len(lines) == 1 and lines[0].startswith("colmask: error: "), result.stderr
    return lines[0]


@pytest.mark.parametrize(
    "case",
    [
        "missing",
        "empty",
        "corrupt",
        "mixed",
        "non_image_only",
        "unknown_segmenter",
        "bad_option",
        "folder_without_dir",
        "folder_missing_mask",
        "inside_input",
    ],
)
def test_bad_input_gives_one_line_and_no_complete_looking_output(tmp_path, case):
    images = tmp_path / "images"
    images.mkdir()
    out = tmp_path / "out"
    extra = ["--segmenter", "none"]
    if case == "missing":
        images = tmp_path / "nope"
    elif case == "corrupt":
        _sequence(images, n=2)
        (images / "frame1.png").write_bytes(b"\xff\xd8 broken")
    elif case == "mixed":
        _sequence(images, n=1)
        cv2.imwrite(str(images / "other.png"), np.zeros((10, 10, 3), np.uint8))
    elif case == "non_image_only":
        (images / "a.txt").write_text("x")
    elif case == "unknown_segmenter":
        _sequence(images, n=1)
        extra = ["--segmenter", "bogus"]
    elif case == "bad_option":
        _sequence(images, n=1)
        extra += ["--option", "speed=3"]
    elif case == "folder_without_dir":
        _sequence(images, n=1)
        extra = ["--segmenter", "folder"]
    elif case == "folder_missing_mask":
        _sequence(images, n=2)
        (tmp_path / "given").mkdir()
        extra = ["--segmenter", "folder", "--masks-from", tmp_path / "given"]
    elif case == "inside_input":
        _sequence(images, n=1)
        out = images / "masks"
    line = _one_line_error(colmask("masks", images, "-o", out, *extra))
    expected = {
        "missing": "image folder not found",
        "empty": "no images found",
        "corrupt": "frame1.png",
        "mixed": "mixed sizes",
        "non_image_only": "no images found",
        "unknown_segmenter": "installed:",
        "bad_option": "does not take option(s) speed",
        "folder_without_dir": "--masks-from",
        "folder_missing_mask": "have no mask",
        "inside_input": "overlaps input",
    }[case]
    assert expected in line
    # nothing that looks finished: either no output, or one still marked incomplete
    if out.exists():
        assert (out / INCOMPLETE).exists() and not (out / "masks_report.json").exists()


def test_unwritable_output_is_a_clear_error(tmp_path):
    images = tmp_path / "images"
    _sequence(images, n=1)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ColmaskError, match="not a folder"):
        generate(images, blocker, segmenter="none")
    if os.geteuid() != 0:  # root ignores permission bits
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        with pytest.raises(ColmaskError, match="cannot write"):
            generate(images, ro / "m", segmenter="none")


def test_interrupted_run_is_resumed(tmp_path):
    images = tmp_path / "images"
    _sequence(images, n=2)
    out = tmp_path / "m"
    out.mkdir()
    (out / INCOMPLETE).touch()
    (out / "frame0.png.png").write_bytes(b"half")  # left by a killed run
    generate(images, out, segmenter="none")
    assert read_mask(out / "frame0.png.png").shape == (48, 64)
    assert not (out / INCOMPLETE).exists()
