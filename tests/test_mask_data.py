"""benchmarks/mask_data.py: composites with exact GT and the data registry (no shared data)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from colmask.errors import ColmaskError

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "mask_data.py"


@pytest.fixture(scope="module")
def mask_data():
    # benchmarks/ is scripts, not a package: load the file itself
    spec = importlib.util.spec_from_file_location("mask_data", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["mask_data"] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> Path:
    """Five 160 x 120 textured frames panning right by 3 px each, and a DAVIS-style gt/."""
    root = tmp_path_factory.mktemp("video")
    rng = np.random.default_rng(0)
    wide = cv2.GaussianBlur(rng.integers(0, 256, (120, 200, 3), dtype=np.uint8), (5, 5), 0)
    for i in range(5):
        (root / "images").mkdir(exist_ok=True)
        cv2.imwrite(str(root / "images" / f"{i:05d}.jpg"), wide[:, 3 * i:3 * i + 160])
        obj = np.zeros((120, 160), np.uint8)
        obj[80:110, 10 + 4 * i:40 + 4 * i] = 255
        (root / "gt").mkdir(exist_ok=True)
        cv2.imwrite(str(root / "gt" / f"{i:05d}.png"), obj)
    return root


def _files(out: Path) -> dict[str, bytes]:
    return {p.relative_to(out).as_posix(): p.read_bytes()
            for p in sorted(out.rglob("*")) if p.is_file() and p.name != "manifest.json"}


@pytest.mark.parametrize("kind", ["rig", "overlay", "rig+overlay"])
def test_composite_layout_and_exact_binary_masks(mask_data, frames, tmp_path, kind):
    out = mask_data.composite(frames / "images", tmp_path / "out", seed=3, kind=kind)
    images = sorted((out / "images").glob("*.jpg"))
    assert [p.name for p in images] == [f"{i:05d}.jpg" for i in range(5)]
    for image in images:
        mask = cv2.imread(str(out / "gt" / "masks" / f"{image.name}.png"), cv2.IMREAD_UNCHANGED)
        assert mask.dtype == np.uint8 and mask.ndim == 2
        assert mask.shape == cv2.imread(str(image)).shape[:2] == (120, 160)
        assert set(np.unique(mask)) <= {0, 255}
        assert 0 < (mask == 0).mean() < 0.4
    camera = cv2.imread(str(out / "gt" / "camera_mask.png"), cv2.IMREAD_UNCHANGED)
    assert camera.shape == (120, 160) and (camera == 255).all()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["kind"] == kind and manifest["seed"] == 3 and manifest["frames"] == 5
    assert 0 < manifest["occluder_share"] < 0.4
    assert not (out / ".colmask-incomplete").exists()


def test_rig_changes_exactly_the_pixels_it_covers(mask_data, frames, tmp_path):
    out = mask_data.composite(frames / "images", tmp_path / "out", seed=1, kind="rig")
    source = cv2.imread(str(frames / "images" / "00002.jpg")).astype(int)
    drawn = cv2.imread(str(out / "images" / "00002.jpg")).astype(int)
    valid = cv2.imread(str(out / "gt" / "masks" / "00002.jpg.png"), cv2.IMREAD_GRAYSCALE) > 0
    diff = np.abs(drawn - source).max(axis=2)
    # away from the occluder only the JPEG re-encoding differs; on it, the rig shows
    far = cv2.erode(valid.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    assert np.percentile(diff[far], 99) < 30
    assert np.median(diff[~valid]) > np.median(diff[far])


def test_object_gt_counts_as_occluder(mask_data, frames, tmp_path):
    out = mask_data.composite(frames / "images", tmp_path / "out", seed=0, kind="overlay",
                              object_gt_dir=frames / "gt")
    for i in range(5):
        obj = cv2.imread(str(frames / "gt" / f"{i:05d}.png"), cv2.IMREAD_GRAYSCALE) > 0
        valid = cv2.imread(str(out / "gt" / "masks" / f"{i:05d}.jpg.png"),
                           cv2.IMREAD_GRAYSCALE) > 0
        assert not valid[obj].any()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["object_share"] > 0
    assert manifest["occluder_share"] > manifest["drawn_share"]


def test_same_seed_same_bytes_other_seed_differs(mask_data, frames, tmp_path):
    a = _files(mask_data.composite(frames / "images", tmp_path / "a", seed=5, kind="rig+overlay"))
    b = _files(mask_data.composite(frames / "images", tmp_path / "b", seed=5, kind="rig+overlay"))
    c = _files(mask_data.composite(frames / "images", tmp_path / "c", seed=6, kind="rig+overlay"))
    assert a == b
    assert a.keys() == c.keys() and a != c


def test_existing_output_refused_without_overwrite(mask_data, frames, tmp_path):
    out = mask_data.composite(frames / "images", tmp_path / "out", seed=0, kind="rig")
    with pytest.raises(ColmaskError, match="already exists"):
        mask_data.composite(frames / "images", out, seed=1, kind="rig")
    mask_data.composite(frames / "images", out, seed=1, kind="rig", overwrite=True)
    assert json.loads((out / "manifest.json").read_text())["seed"] == 1


def test_unknown_kind_and_missing_object_mask(mask_data, frames, tmp_path):
    with pytest.raises(ColmaskError, match="valid: rig, overlay, rig\\+overlay"):
        mask_data.composite(frames / "images", tmp_path / "x", seed=0, kind="crane")
    (tmp_path / "gt").mkdir()
    with pytest.raises(ColmaskError, match="object mask not found"):
        mask_data.composite(frames / "images", tmp_path / "y", seed=0, kind="rig",
                            object_gt_dir=tmp_path / "gt")


def test_data_root_and_photo_sets(mask_data, tmp_path, monkeypatch):
    for folder in ("sceaux/images", "extra/lund/images", "extra/notes", "davis/cows/images"):
        (tmp_path / folder).mkdir(parents=True)
    monkeypatch.setenv("COLMASK_DATA", str(tmp_path))
    assert mask_data.data_root() == tmp_path
    assert mask_data.photo_sets(tmp_path) == {"sceaux": tmp_path / "sceaux" / "images",
                                              "lund": tmp_path / "extra" / "lund" / "images"}
    assert mask_data.davis_sets(tmp_path, ("cows",)) == {"cows": tmp_path / "davis" / "cows"}
    with pytest.raises(ColmaskError, match="soapbox"):
        mask_data.davis_sets(tmp_path, mask_data.DAVIS_TUNE)
    monkeypatch.setenv("COLMASK_DATA", str(tmp_path / "missing"))
    with pytest.raises(ColmaskError, match="COLMASK_DATA"):
        mask_data.data_root()
    assert not set(mask_data.DAVIS_TUNE) & set(mask_data.DAVIS_HELD_OUT)
