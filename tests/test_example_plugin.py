"""The tutorial's plugin package (plugins/colmask-example, docs/writing-plugins.md), installed
with pip and run through the command line, as a third-party plugin is."""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from fakes.scenes import build_plane_workspace

from colmask import plugins
from colmask.cli import main
from colmask.io.depth_maps import depth_map_path, normal_map_path, read_array, write_array
from colmask.io.mask_files import colmap_mask_name, read_mask

EXAMPLE = Path(__file__).resolve().parents[1] / "plugins" / "colmask-example"
SQUARE = (slice(10, 26), slice(20, 36))  # rows, columns of the saturated patch


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The package pip-installed (no dependencies, no index) into a folder of its own."""
    target = tmp_path_factory.mktemp("site")
    # built from a copy: setuptools writes build/ and *.egg-info beside the sources
    source = tmp_path_factory.mktemp("source") / EXAMPLE.name
    shutil.copytree(EXAMPLE, source, ignore=shutil.ignore_patterns("build", "*.egg-info"))
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-index",
         "--no-build-isolation", "--disable-pip-version-check", "--target", str(target),
         str(source)],
        check=True, capture_output=True, text=True,
    )
    assert list(target.glob("colmask_example-0.1.0.dist-info"))
    return target


@pytest.fixture
def installed(site, monkeypatch):
    """This process sees the installed package and loads it through its entry point, as
    colmask loads any (COLMASK_LOAD_PLUGINS names it, so that it loads under pytest)."""
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setenv("COLMASK_LOAD_PLUGINS", "colmask-example")
    plugins.reset()
    yield site
    plugins.reset()
    for module in [m for m in sys.modules if m.split(".")[0] == "colmask_example"]:
        del sys.modules[module]


def colmask(*args) -> tuple[int, str, str]:
    """``colmask ARGS`` in this process: exit code, stdout, stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in args])
    return code, out.getvalue(), err.getvalue()


def test_a_fresh_process_finds_both_components_through_the_entry_point(site):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        p for p in (str(site), os.environ.get("PYTHONPATH")) if p),
        "COLMASK_LOAD_PLUGINS": "colmask-example"}
    result = subprocess.run([sys.executable, "-m", "colmask", "plugins", "--json"],
                            capture_output=True, text=True, env=env)
    assert result.returncode == 0, result.stderr
    rows = {r["name"]: r for r in json.loads(result.stdout)}
    assert rows["example-brightness"]["kind"] == "segmenter"
    assert rows["example-max-depth"]["kind"] == "depth_filter"
    for name in ("example-brightness", "example-max-depth"):
        assert rows[name]["plugin"] == "colmask-example" and rows[name]["version"] == "0.1.0"


def test_colmask_plugins_name_prints_the_options(installed):
    code, out, err = colmask("plugins", "example-brightness")
    assert code == 0, err
    line = next(x for x in out.splitlines() if x.startswith("threshold"))
    assert "int" in line and "250" in line and "max(R, G, B)" in line
    described = json.loads(colmask("plugins", "example-max-depth", "--json")[1])
    (option,) = described[0]["options"]
    assert option["option"] == "max_depth" and option["default"] == 100.0
    assert option["unit"] == "m"


def _images(folder: Path, n: int = 3) -> None:
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(n):
        image = rng.integers(60, 200, (48, 64, 3), dtype=np.uint8)
        image[SQUARE] = 245  # saturated for threshold 240, not for the default 250
        assert cv2.imwrite(str(folder / f"frame{i}.png"), image)


def test_masks_with_the_example_segmenter_and_its_option(installed, tmp_path):
    images = tmp_path / "images"
    _images(images)
    code, _, err = colmask("masks", images, "-o", tmp_path / "masks",
                           "--segmenter", "example-brightness", "--option", "threshold=240")
    assert code == 0, err
    expected = np.ones((48, 64), bool)
    expected[SQUARE] = False
    for i in range(3):
        assert np.array_equal(read_mask(tmp_path / "masks" / f"frame{i}.png.png"), expected)
    prompts = json.loads((tmp_path / "masks" / "prompts.json").read_text())
    assert prompts["saturated_pixels"] == 3 * 16 * 16  # the segmenter's report()

    # the default threshold (250) finds nothing in these frames
    code, _, err = colmask("masks", images, "-o", tmp_path / "plain",
                           "--segmenter", "example-brightness")
    assert code == 0, err
    assert read_mask(tmp_path / "plain" / "frame0.png.png").all()


@pytest.mark.parametrize("option, message", [
    ("thresold=240", "segmenter 'example-brightness' does not take option(s) thresold; "
                     "it takes: threshold"),
    ("threshold=bright", "segmenter 'example-brightness' option threshold:"),
    ("threshold=300", "threshold must be in 0-255, got 300"),
])
def test_a_bad_option_is_one_line_naming_the_component(installed, tmp_path, option, message):
    images = tmp_path / "images"
    _images(images, n=1)
    code, _, err = colmask("masks", images, "-o", tmp_path / "masks",
                           "--segmenter", "example-brightness", "--option", option)
    assert code == 2
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "masks" / "masks_report.json").exists()


def test_filter_depth_with_the_example_filter(installed, tmp_path):
    scene = build_plane_workspace(tmp_path)  # a plane 6 m below the cameras
    for name in scene.names:  # the left half of each map 3 times as far
        for kind in ("geometric", "photometric"):
            depth = read_array(depth_map_path(scene.workspace, name, kind))
            depth[:, : depth.shape[1] // 2] *= 3
            write_array(depth_map_path(scene.workspace, name, kind), depth)
    max_depth = 10.0
    out = tmp_path / "out"
    code, _, err = colmask("filter-depth", scene.workspace, "--masks", scene.masks,
                           "-o", out, "--format", "example-max-depth",
                           "--option", f"max_depth={max_depth}")
    assert code == 0, err
    dropped = 0
    for name in scene.names:
        valid = read_mask(scene.masks / colmap_mask_name(name))
        for kind in ("geometric", "photometric"):
            before = read_array(depth_map_path(scene.workspace, name, kind))
            after = read_array(depth_map_path(out, name, kind))
            keep = valid & (before <= max_depth)
            assert np.array_equal(after[keep], before[keep]) and (after[~keep] == 0).all()
            assert (read_array(normal_map_path(out, name, kind))[~keep] == 0).all()
            dropped += int((valid & (before > max_depth)).sum())
    assert dropped > 0 and keep.any()
    report = json.loads((out / "filter_report.json").read_text())
    assert report["format"] == "example-max-depth"
    assert report["depths_beyond_max"] == dropped and report["depths_zeroed"] > 0
