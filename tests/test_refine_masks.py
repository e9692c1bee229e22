"""Pose-aware mask refinement (colmask.masks.refine): a toy scene with a true sparse model."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from toy_dense_scene import build

from colmask.cli import main
from colmask.errors import ColmaskError
from colmask.masks.refine import RefineOptions, refine, refine_image


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("refine")
    truth = build(root, size=(160, 120), n_views=5, occluder=True, box=False,
                  hidden_observations=False)
    # a false occluder: a block of textured ground masked in view 2, as the segmenter does
    false = np.zeros((120, 160), bool)
    false[70:100, 10:40] = True
    name = truth["views"][2]["name"]
    path = root / "masks" / f"{name}.png"
    valid = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) > 0
    cv2.imwrite(str(path), np.where(valid & ~false, 255, 0).astype(np.uint8))
    (root / "masks" / "prompts.json").write_text(json.dumps({"segmenter": "geometry",
                                                              "images": []}))
    return root, truth, false


def test_frees_masked_scene_and_keeps_the_occluder(scene, tmp_path):
    root, truth, false = scene
    report = refine(root / "masks", root / "images", root / "sparse", tmp_path / "out")
    kept_false = cv2.imread(str(tmp_path / "out" / f"{truth['views'][2]['name']}.png"), 0) == 0
    assert (kept_false & false).sum() < 0.2 * false.sum()
    for view in truth["views"]:
        refined = cv2.imread(str(tmp_path / "out" / f"{view['name']}.png"), 0) == 0
        occ = view["occ"] & ~false
        assert (refined & occ).sum() >= 0.95 * occ.sum(), view["name"]
    assert report["registered"] == 5 and report["changed"]
    assert report["per_image"][2]["scene_points"] > 0
    assert json.loads((tmp_path / "out" / "prompts.json").read_text())["refined"]


def test_pixels_are_only_ever_freed(scene, tmp_path):
    root, truth, _ = scene
    refine(root / "masks", root / "images", root / "sparse", tmp_path / "out")
    for view in truth["views"]:
        before = cv2.imread(str(root / "masks" / f"{view['name']}.png"), 0) > 0
        after = cv2.imread(str(tmp_path / "out" / f"{view['name']}.png"), 0) > 0
        assert not (before & ~after).any()


def test_occluder_points_protect_a_region():
    occluder = np.zeros((60, 80), bool)
    occluder[20:40, 20:60] = True
    xy = np.array([[25.0, 30.0], [30.0, 30.0], [50.0, 30.0], [55.0, 30.0]])
    # the region's evidence is split: not freed whole; the occluder points keep their reach
    out, info = refine_image(occluder, xy, np.array([0.95, 0.95, 0.1, 0.1]),
                             RefineOptions(radius=4))
    assert info["regions_freed"] == 0
    assert out[30, 50] and out[30, 55] and not out[30, 25]
    assert out.sum() < occluder.sum()


def test_refuses_existing_output_and_foreign_model(scene, tmp_path):
    root, _, _ = scene
    out = tmp_path / "out"
    assert main(["refine-masks", str(root / "masks"), "--images", str(root / "images"),
                 "--model", str(root / "sparse"), "-o", str(out)]) == 0
    with pytest.raises(ColmaskError, match="exists"):
        refine(root / "masks", root / "images", root / "sparse", out)
    other = tmp_path / "images"
    other.mkdir()
    for name in ("view_00.png", "view_01.png"):
        (other / name).write_bytes((root / "images" / name).read_bytes())
    with pytest.raises(ColmaskError, match="not in"):
        refine(root / "masks", other, root / "sparse", tmp_path / "o2")


@pytest.mark.slow  # two SfM runs and the dense stage: about a minute on 2 idle cores
def test_run_refine_masks_end_to_end(tmp_path):
    """`colmask run --refine-masks` on a 12-frame crane whose masks also hide a block of
    ground: the refined masks free most of it, SfM runs again with them, and the dense
    stage reads them."""
    from colmask.pipeline import layout, state
    from colmask.pipeline import runner as pipeline
    from colmask.synth import calibration, generate

    scene = generate(tmp_path / "scene", preset="crane-small", seed=0, frames=12,
                     size=(256, 144))
    masks = tmp_path / "masks"
    masks.mkdir()
    block = np.zeros((144, 256), bool)
    block[60:100, 150:220] = True  # textured ground right of the hook
    for path in sorted((scene / "gt" / "masks").iterdir()):
        valid = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) > 0
        if path.name[:10] in {f"frame_{k:04d}" for k in range(3, 9)}:
            valid &= ~block
        cv2.imwrite(str(masks / path.name), np.where(valid, 255, 0).astype(np.uint8))
    model, params = calibration(scene / "gt")
    options = state.RunOptions(
        segmenter="folder", segmenter_options={"masks_from": masks}, sfm_preset="calibrated",
        camera_model=model, camera_params=params, mvs_preset="fast", refine_masks=True)
    work = pipeline.run(scene / "images", tmp_path / "work", options)
    report = json.loads((work / layout.RUN_REPORT).read_text())
    assert report["refine"]["changed"] and report["refine"]["mean_freed_ratio"] > 0.002
    freed = kept = 0
    for k in range(3, 9):
        name = f"frame_{k:04d}.jpg.png"
        refined = cv2.imread(str(work / layout.MASKS_REFINED / name), 0) == 0
        dense = cv2.imread(str(work / layout.SFM / "dense" / "masks" / name), 0) == 0
        freed += (block & ~refined).sum()
        kept += (block & refined).sum()
        assert (dense == refined).mean() > 0.99  # calibrated PINHOLE: undistortion is identity
    assert freed > kept
    sfm = json.loads((work / layout.SFM / "sfm_report.json").read_text())
    assert sfm["masks"].endswith(layout.MASKS_REFINED)
    assert (work / layout.SFM_FIRST / "sparse" / "0").is_dir()
    # the same run again is complete; without --refine-masks the SfM stage is refused
    assert pipeline.run(scene / "images", work, options) == work
    with pytest.raises(ColmaskError, match="--refine-masks"):
        pipeline.run(scene / "images", work, state.RunOptions(**{
            **vars(options), "refine_masks": False}))


def test_refine_masks_needs_masked_sfm(tmp_path):
    from colmask.pipeline import runner as pipeline
    from colmask.pipeline import state
    from colmask.synth import generate

    scene = generate(tmp_path / "scene", preset="crane-small", seed=0, frames=4,
                     size=(128, 72))
    with pytest.raises(ColmaskError, match="--refine-masks needs the masks in SfM"):
        pipeline.run(scene / "images", tmp_path / "work",
                     state.RunOptions(refine_masks=True, sparse_masks=False))
    assert not (tmp_path / "work").exists()
