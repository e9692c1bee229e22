"""colmask-sam2 with random-weight SAM2.1 hiera-t checkpoints saved here and loaded back.

Random weights prove the plumbing only: checkpoint loading, prompt points
reaching SAM2 in (x, y) order, video propagation over every frame, the mask
files. They say nothing about mask quality.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("sam2")
pytest.importorskip("colmask_sam2", reason="plugins/colmask-sam2 is not installed")

from colmask_sam2 import model as sam2_model  # noqa: E402
from colmask_sam2.geometry import GeometrySam2Segmenter  # noqa: E402
from colmask_sam2.manual import ManualSam2Segmenter, read_prompts  # noqa: E402

from colmask import plugins  # noqa: E402
from colmask.errors import ColmaskError  # noqa: E402
from colmask.images import list_images  # noqa: E402

TINY = "configs/sam2.1/sam2.1_hiera_t.yaml"


def _random_checkpoint(path, config=TINY, seed=0):
    from sam2.build_sam import build_sam2

    torch.manual_seed(seed)
    model = build_sam2(config, ckpt_path=None, device="cpu")
    torch.save({"model": model.state_dict()}, path)
    return path


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    return _random_checkpoint(tmp_path_factory.mktemp("sam2") / "random_hiera_t.pt")


@pytest.fixture
def frames(tmp_path):
    """3 textured 80x56 frames with a bright bar that moves: a small 'video'."""
    rng = np.random.default_rng(1)
    base = cv2.GaussianBlur(rng.integers(0, 255, (56, 120, 3), np.uint8), (5, 5), 0)
    folder = tmp_path / "images"
    folder.mkdir()
    for i in range(3):
        image = base[:, 4 * i : 4 * i + 80].copy()
        image[10:40, 30 + 2 * i : 38 + 2 * i] = 250
        cv2.imwrite(str(folder / f"frame{i}.png"), image)
    return list_images(folder)


def test_config_names_resolve_and_unknown_ones_list_the_valid():
    assert sam2_model.resolve_config("l") == "configs/sam2.1/sam2.1_hiera_l.yaml"
    assert sam2_model.resolve_config("b+") == "configs/sam2.1/sam2.1_hiera_b+.yaml"
    assert sam2_model.resolve_config("hiera_t") == TINY
    assert sam2_model.resolve_config("sam2.1_hiera_s.yaml").endswith("hiera_s.yaml")
    assert sam2_model.resolve_config(TINY) == TINY
    with pytest.raises(ColmaskError, match="valid: t, s, b\\+, l"):
        sam2_model.resolve_config("huge")


def test_missing_checkpoint_names_the_file_and_the_expected_one(tmp_path):
    with pytest.raises(ColmaskError, match="--checkpoint PATH.*sam2.1_hiera_large.pt"):
        GeometrySam2Segmenter()
    missing = tmp_path / "nope.pt"
    with pytest.raises(ColmaskError, match=f"{missing}.*sam2.1_hiera_tiny.pt.*hiera_t.yaml"):
        GeometrySam2Segmenter(checkpoint=missing, config="t", device="cpu")
    not_sam2 = tmp_path / "other.pt"
    torch.save({"state_dict": {}}, not_sam2)
    with pytest.raises(ColmaskError, match="not a SAM2 checkpoint"):
        sam2_model.build("t", not_sam2, "cpu")


def test_mismatched_checkpoint_names_file_config_and_the_right_config(tiny_checkpoint):
    with pytest.raises(ColmaskError) as err:
        sam2_model.build("s", tiny_checkpoint, "cpu")
    message = str(err.value)
    assert str(tiny_checkpoint) in message and "sam2.1_hiera_s.yaml" in message
    assert "pass config=t" in message


def test_loader_restores_the_saved_weights(tiny_checkpoint):
    saved = torch.load(tiny_checkpoint, weights_only=True)["model"]
    torch.manual_seed(123)  # a fresh random init would differ from the saved one
    model = sam2_model.build("t", tiny_checkpoint, "cpu")
    loaded = model.state_dict()
    assert loaded.keys() == saved.keys()
    key = "image_encoder.trunk.blocks.3.attn.qkv.weight"
    assert torch.equal(loaded[key], saved[key])
    assert not model.training


def test_cuda_request_without_a_gpu_is_an_error(tiny_checkpoint):
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    with pytest.raises(ColmaskError, match="no CUDA device"):
        GeometrySam2Segmenter(checkpoint=tiny_checkpoint, config="t", device="cuda")


@pytest.mark.slow
def test_geometry_sam2_points_reach_the_image_predictor_as_xy(tiny_checkpoint, frames):
    from sam2.build_sam import build_sam2
    from sam2.sam2_image_predictor import SAM2ImagePredictor

    image = frames.read(0)
    points = np.array([[20.0, 8.0], [33.0, 25.0]], np.float32)  # (x, y), image is 80x56
    segmenter = GeometrySam2Segmenter(checkpoint=tiny_checkpoint, config="t", device="cpu")
    mask, info = segmenter.segment_image(image, points)
    assert mask.shape == (56, 80) and mask.dtype == bool
    assert len(info["sam2_scores"]) == 1

    # the reference: sam2's own loader and predictor, called directly
    reference = SAM2ImagePredictor(build_sam2(TINY, ckpt_path=str(tiny_checkpoint), device="cpu"))
    with torch.inference_mode():
        reference.set_image(image)
        masks, _, _ = reference.predict(
            point_coords=points, point_labels=np.ones(2), multimask_output=False
        )
        swapped, _, _ = reference.predict(
            point_coords=points[:, ::-1].copy(), point_labels=np.ones(2), multimask_output=False
        )
    np.testing.assert_array_equal(mask, masks[0] > 0.5)
    assert not np.array_equal(masks[0], swapped[0])  # so an x/y swap would have been caught

    empty, info = segmenter.segment_image(image, np.zeros((0, 2), np.float32))
    assert not empty.any() and info["sam2_scores"] == []
    with pytest.raises(ValueError, match="outside"):
        segmenter.segment_image(image, np.array([[90.0, 10.0]]))


@pytest.fixture
def parallax_frames(tmp_path):
    """3 frames 240x160: two background layers translating at different speeds (parallax)
    and a textured patch moving across them, so the geometric prompts find anomalies."""
    rng = np.random.default_rng(2)
    far = cv2.GaussianBlur(rng.integers(0, 255, (160, 280, 3), np.uint8), (3, 3), 0)
    near = cv2.GaussianBlur(rng.integers(0, 255, (160, 320, 3), np.uint8), (3, 3), 0)
    patch = cv2.GaussianBlur(rng.integers(0, 255, (50, 40, 3), np.uint8), (3, 3), 0)
    folder = tmp_path / "parallax"
    folder.mkdir()
    for i in range(3):
        image = far[:, 8 * i : 8 * i + 240].copy()
        image[80:] = near[80:, 20 * i : 20 * i + 240]
        image[30 + 10 * i : 80 + 10 * i, 150:190] = patch
        cv2.imwrite(str(folder / f"f{i}.png"), image)
    return list_images(folder)


@pytest.mark.slow
def test_geometry_sam2_over_a_sequence_with_geometric_prompts(
    tiny_checkpoint, parallax_frames, monkeypatch
):
    prompts = pytest.importorskip("colmask.masks.segmenters.geometry.prompts")
    real, expected = prompts.sequence_prompts, []

    def recording(*args, **kwargs):  # the real prompts, kept to compare (MAGSAC is random)
        for found in real(*args, **kwargs):
            expected.append(found)
            yield found

    monkeypatch.setattr(prompts, "sequence_prompts", recording)
    segmenter = GeometrySam2Segmenter(checkpoint=tiny_checkpoint, config="t", device="cpu")
    results = list(segmenter.segment(parallax_frames))
    assert [r.index for r in results] == [0, 1, 2]
    assert any(len(p.points) for p in expected)  # else SAM2 would never have run here
    for r, p in zip(results, expected, strict=True):
        assert r.occluder.shape == (160, 240) and r.occluder.dtype == bool
        np.testing.assert_array_equal(r.prompts, p.points)
        assert len(r.info["sam2_scores"]) == (1 if len(p.points) else 0)
        assert r.info["pairs"] == p.info["pairs"]
    report = segmenter.report()
    assert report["sam2"]["images"] == 3 and report["sam2"]["config"] == TINY
    without = sum(not len(p.points) for p in expected)
    assert report["sam2"]["images_without_prompts"] == without
    assert report["warnings"].get("no_prompts", 0) == without
    assert sum(report["pairs"].values()) == 2  # pairs 0-1 and 1-2, each counted once


def test_unknown_prompt_option_lists_the_valid_ones(tiny_checkpoint):
    pytest.importorskip("colmask.masks.segmenters.geometry.prompts")
    with pytest.raises(ColmaskError, match="prompt options are: .*cell_size"):
        GeometrySam2Segmenter(checkpoint=tiny_checkpoint, config="t", cell_sise=16)
    segmenter = GeometrySam2Segmenter(checkpoint=tiny_checkpoint, config="t", grid=False)
    assert segmenter.prompt_options().grid is False
    from_cli = GeometrySam2Segmenter(
        checkpoint=tiny_checkpoint, config="t", matcher_options='{"max_size": 512}'
    )
    assert from_cli.matcher_options == {"max_size": 512}
    with pytest.raises(ColmaskError, match="matcher_options"):
        GeometrySam2Segmenter(checkpoint=tiny_checkpoint, config="t", matcher_options="{")


def _write_prompts(path, obj):
    path.write_text(json.dumps(obj))
    return path


def test_prompts_file_is_parsed_merged_and_checked(tmp_path, frames):
    good = _write_prompts(tmp_path / "p.json", {"objects": [
        {"id": 1, "frames": [
            {"image": "frame1.png", "points": [[30, 20], [5, 5]], "labels": [1, 0]},
            {"frame": 1, "points": [[33, 30]], "labels": ["positive"]},
            {"frame": 2, "points": [[35, 20]], "labels": [True]},
        ]},
        {"id": 2, "frames": [{"frame": 0, "points": [[10, 10]], "labels": [1]}]},
    ]})
    prompts = read_prompts(good, frames)
    assert [(p.frame, p.obj_id) for p in prompts] == [(0, 2), (1, 1), (2, 1)]
    merged = prompts[1]
    assert merged.points.tolist() == [[30, 20], [5, 5], [33, 30]]
    assert merged.labels.tolist() == [1, 0, 1]
    flat = _write_prompts(tmp_path / "flat.json", {"frames": [
        {"frame": 0, "points": [[1, 1]], "labels": [0]}]})
    assert read_prompts(flat, frames)[0].obj_id == 1

    bad = {
        "not in": {"frames": [{"image": "nope.png", "points": [[1, 1]], "labels": [1]}]},
        "outside 0..2": {"frames": [{"frame": 3, "points": [[1, 1]], "labels": [1]}]},
        "as many labels": {"frames": [{"frame": 0, "points": [[1, 1], [2, 2]], "labels": [1]}]},
        "labels are 1": {"frames": [{"frame": 0, "points": [[1, 1]], "labels": [2]}]},
        "outside the 80x56": {"frames": [{"frame": 0, "points": [[1, 60]], "labels": [1]}]},
        "no prompted frame": {"frames": []},
        "top-level": [1, 2],
    }
    for message, obj in bad.items():
        path = _write_prompts(tmp_path / "bad.json", obj)
        with pytest.raises(ColmaskError, match=message) as err:
            read_prompts(path, frames)
        assert str(path) in str(err.value)
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(ColmaskError, match="not valid JSON"):
        read_prompts(tmp_path / "broken.json", frames)


def test_manual_sam2_needs_a_prompts_file(tiny_checkpoint, tmp_path):
    with pytest.raises(ColmaskError, match="prompts=FILE.json"):
        ManualSam2Segmenter(checkpoint=tiny_checkpoint, config="t")
    with pytest.raises(ColmaskError, match="prompts file not found"):
        ManualSam2Segmenter(prompts=tmp_path / "x.json", checkpoint=tiny_checkpoint, config="t")


@pytest.mark.slow
def test_manual_sam2_propagates_to_every_frame_through_the_mask_stage(
    tiny_checkpoint, frames, tmp_path, fresh_registry
):
    """Prompts on frame 1 only: frame 0 comes from the reverse pass, frame 2 from the forward."""
    from colmask_sam2 import plugin

    from colmask.io.mask_files import read_mask
    from colmask.masks import generate as masks

    prompts = _write_prompts(tmp_path / "clicks.json", {"frames": [
        {"image": "frame1.png", "points": [[33, 25], [70, 50]], "labels": [1, 0]}]})
    pm = fresh_registry.get_plugin_manager()
    pm.register(plugin, name="colmask-sam2")
    fresh_registry.invalidate()
    out = masks.generate(
        frames.root, tmp_path / "masks", segmenter="manual-sam2",
        segmenter_options={"checkpoint": tiny_checkpoint, "config": "t", "device": "cpu",
                           "prompts": prompts},
    )
    for name in frames.names:
        assert read_mask(out / f"{name}.png", (80, 56)).shape == (56, 80)
    report = json.loads((out / "prompts.json").read_text())
    assert report["sam2"]["positive_points"] == 1 and report["sam2"]["negative_points"] == 1
    assert [i["prompted"] for i in report["images"]] == [False, True, False]
    assert report["images"][1]["prompts"] == [[33.0, 25.0]]
    assert plugins.get("segmenter", "manual-sam2").postprocess.closing == 5  # Table A2
