"""``yolo-box`` in the core: the Darknet reader, decoding and NMS, and the real YOLOv3-tiny
COCO weights on DAVIS frames (benchmarks/get_yolov3_tiny.sh fetches them)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from colmask.cli import main
from colmask.errors import ColmaskError
from colmask.images import list_images
from colmask.io.mask_files import read_mask
from colmask.masks.segmenters.darknet import DarknetModel, parse_cfg
from colmask.masks.segmenters.yolo_box import COCO_NAMES, YoloBoxSegmenter, decode, fill_boxes


@pytest.fixture(scope="session")
def detector(yolov3_tiny):
    return YoloBoxSegmenter(checkpoint=yolov3_tiny / "yolov3-tiny.weights", device="cpu")


def _frame(shared_data: Path, sequence: str, stem: str):
    folder = shared_data / "davis" / sequence
    if not (folder / "images").is_dir():
        pytest.skip(f"DAVIS sequence {sequence} not in {shared_data}")
    image = cv2.cvtColor(cv2.imread(str(folder / "images" / f"{stem}.jpg")), cv2.COLOR_BGR2RGB)
    object_mask = cv2.imread(str(folder / "gt" / f"{stem}.png"), cv2.IMREAD_GRAYSCALE) > 127
    return image, object_mask


def _box_iou(a, b) -> float:
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - w * h
    return w * h / union


def _overlap(mask, truth):
    inter = float((mask & truth).sum())
    return inter / float((mask | truth).sum()), inter / float(truth.sum())


# -- real weights on real frames ----------------------------------------------------------------


@pytest.mark.parametrize("stem", ["00020", "00040", "00060"])
def test_a_person_on_davis_parkour_is_boxed(detector, shared_data, stem):
    # measured with these weights: best box vs object box 0.78-0.91, mask IoU 0.27-0.47,
    # recall 0.96-1.00 (a box holds the background around a body); bounds with margin
    image, truth = _frame(shared_data, "parkour", stem)
    boxes, scores, classes = detector.detect(image)
    assert boxes.shape == (len(scores), 4) and len(boxes) >= 1
    assert (scores >= 0.10).all() and (np.diff(scores) <= 0).all()  # Table A2's cut, best first
    ys, xs = np.nonzero(truth)
    object_box = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    person = COCO_NAMES.index("person")
    best = max(_box_iou(b, object_box) for b, c in zip(boxes, classes, strict=True)
               if c == person)
    assert best > 0.6
    iou, recall = _overlap(fill_boxes(boxes, image.shape[:2]), truth)
    assert iou > 0.2 and recall > 0.85


def test_coco_names_are_darknet_s_eighty_in_class_id_order():
    # two-word names ("traffic light") are one class each: split, the ids after them shift
    assert len(COCO_NAMES) == 80
    assert COCO_NAMES.index("traffic light") == 9 and COCO_NAMES.index("sheep") == 18
    assert COCO_NAMES[-1] == "toothbrush"


def test_class_filter_keeps_exactly_the_named_classes(yolov3_tiny, detector, shared_data):
    weights = yolov3_tiny / "yolov3-tiny.weights"
    image, truth = _frame(shared_data, "drift-chicane", "00040")
    boxes, scores, classes = detector.detect(image)
    car, truck = COCO_NAMES.index("car"), COCO_NAMES.index("truck")
    assert {car, truck} <= set(classes.tolist())  # measured: cars and trucks, 9 boxes
    only_cars = YoloBoxSegmenter(checkpoint=weights, classes="car", device="cpu")
    assert only_cars.class_ids == [car]
    b, s, c = only_cars.detect(image)
    # NMS is per class, so the filter removes the other classes' boxes and nothing else
    np.testing.assert_allclose(b, boxes[classes == car], atol=1e-4)
    assert set(c.tolist()) == {car}
    iou, recall = _overlap(fill_boxes(b, image.shape[:2]), truth)
    assert iou > 0.3 and recall > 0.9  # measured 0.47 and 1.00
    movers = YoloBoxSegmenter(checkpoint=weights, classes="person,car,truck,bus,motorcycle")
    assert movers.class_ids == sorted(COCO_NAMES.index(n) for n in
                                      ("person", "car", "truck", "bus", "motorbike"))
    people, _ = _frame(shared_data, "parkour", "00020")
    assert len(only_cars.detect(people)[0]) == 0


def test_cli_masks_with_real_weights(yolov3_tiny, shared_data, tmp_path, capsys):
    """The documented command, core only: boxes filled as occluders in COLMAP polarity."""
    images = tmp_path / "images"
    images.mkdir()
    truths = {}
    for stem in ("00020", "00040"):
        image, truths[stem] = _frame(shared_data, "parkour", stem)
        cv2.imwrite(str(images / f"{stem}.jpg"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    out = tmp_path / "masks"
    code = main(["masks", str(images), "-o", str(out), "--segmenter", "yolo-box",
                 "--checkpoint", str(yolov3_tiny / "yolov3-tiny.weights"),
                 "--option", f"config={yolov3_tiny / 'yolov3-tiny.cfg'}",
                 "--option", "classes=person,car,truck,bus,motorbike"])
    assert code == 0, capsys.readouterr().err
    for stem, truth in truths.items():
        occluder = ~read_mask(out / f"{stem}.jpg.png")
        assert _overlap(occluder, truth)[1] > 0.85


@pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::UserWarning")  # the exporter
def test_onnx_through_opencv_dnn_gives_the_darknet_boxes(yolov3_tiny, detector, shared_data,
                                                          tmp_path):
    """The real network exported to ONNX (YOLOv5 layout: rows of box, objectness, classes)
    and run by OpenCV's DNN module finds what the PyTorch Darknet reader finds."""
    pytest.importorskip("onnx", reason="exporting a model to ONNX needs the onnx package (dev)")
    model = detector.backend.model
    onnx_path = tmp_path / "yolov3-tiny.onnx"
    torch.onnx.export(model, (torch.zeros(1, 3, 416, 416),), str(onnx_path), dynamo=False,
                      opset_version=13)
    onnx = YoloBoxSegmenter(checkpoint=onnx_path, imgsz=416)
    assert onnx.backend_name == "opencv-onnx" and onnx.names == list(COCO_NAMES)
    for sequence, stem in (("parkour", "00020"), ("drift-chicane", "00040")):
        image, _ = _frame(shared_data, sequence, stem)
        want, got = detector.detect(image), onnx.detect(image)
        assert len(got[0]) == len(want[0]) > 0
        # the letterbox grey differs (Darknet's 127, Ultralytics' 114): sub-pixel changes,
        # which may swap boxes of near-equal score, so each box is paired with its nearest
        distance = np.abs(got[0][:, None] - want[0][None]).max(axis=2)
        pair = distance.argmin(axis=1)
        assert sorted(pair.tolist()) == list(range(len(pair)))
        assert distance[np.arange(len(pair)), pair].max() < 2.0
        np.testing.assert_allclose(got[1], want[1][pair], atol=0.02)
        np.testing.assert_array_equal(got[2], want[2][pair])
    with pytest.raises(ColmaskError, match="config= is for Darknet"):
        YoloBoxSegmenter(checkpoint=onnx_path, config=yolov3_tiny / "yolov3-tiny.cfg")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(ColmaskError, match="OpenCV cannot read the ONNX model"):
        YoloBoxSegmenter(checkpoint=tmp_path / "junk.onnx")


# -- errors ---------------------------------------------------------------------------------------


def test_bad_checkpoints_are_one_line_errors(yolov3_tiny, tmp_path):
    with pytest.raises(ColmaskError, match="needs local weights"):
        YoloBoxSegmenter()
    with pytest.raises(ColmaskError, match="weights not found"):
        YoloBoxSegmenter(checkpoint=tmp_path / "yolov3.weights")
    lone = tmp_path / "lone.weights"
    lone.write_bytes((yolov3_tiny / "yolov3-tiny.weights").read_bytes()[:4096])
    with pytest.raises(ColmaskError, match="config=PATH.cfg"):
        YoloBoxSegmenter(checkpoint=lone)
    with pytest.raises(ColmaskError, match="too short"):
        YoloBoxSegmenter(checkpoint=lone, config=yolov3_tiny / "yolov3-tiny.cfg")
    (tmp_path / "x.bin").write_bytes(b"0")
    with pytest.raises(ColmaskError, match=r"\.weights \(\+ config=\.cfg\), \.onnx or \.pt"):
        YoloBoxSegmenter(checkpoint=tmp_path / "x.bin")
    (tmp_path / "best.pt").write_bytes(b"0")  # no Ultralytics plugin loads under tests
    with pytest.raises(ColmaskError, match="plugins/colmask-yolo"):
        YoloBoxSegmenter(checkpoint=tmp_path / "best.pt")
    with pytest.raises(ColmaskError, match="class 'crane hook' is not one of the model's 80"):
        YoloBoxSegmenter(checkpoint=yolov3_tiny / "yolov3-tiny.weights", classes="crane hook")


def test_cli_errors_are_one_line(yolov3_tiny, flat_images, tmp_path, capsys):
    masks = ["masks", str(flat_images), "-o", str(tmp_path / "out"), "--segmenter", "yolo-box"]
    cases = [
        ([], "needs local weights"),
        (["--checkpoint", str(tmp_path / "missing.weights")], "weights not found"),
    ]
    for extra, message in cases:
        assert main([*masks, *extra]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("colmask: error:") and message in lines[0]
    # one in a fresh process: nothing but the line reaches stderr
    proc = subprocess.run(
        [sys.executable, "-m", "colmask", *masks, "--checkpoint",
         str(yolov3_tiny / "yolov3-tiny.weights"), "--option", f"config={tmp_path / 'no.cfg'}"],
        capture_output=True, text=True, env={**os.environ, "COLMASK_PROGRESS": "0"})
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"colmask: error: Darknet weights need their network cfg: --option config=PATH.cfg "
        f"({tmp_path / 'no.cfg'} not found)"]
    assert not (tmp_path / "out").exists()


# -- the Darknet reader without the real weights ------------------------------------------------

TINY_CFG = """[net]
width=64
height=32
channels=3

[convolutional]
batch_normalize=1
filters=4
size=3
stride=1
pad=1
activation=leaky

[maxpool]
size=2
stride=2

[maxpool]
size=2
stride=1

[convolutional]
filters=21
size=1
stride=1
pad=1
activation=linear

[yolo]
mask=0,1,2
anchors=4,6, 8,10, 16,20
classes=2
"""


def _tiny(tmp_path, values: np.ndarray, header=(0, 2, 0)) -> tuple[Path, Path]:
    cfg, weights = tmp_path / "tiny.cfg", tmp_path / "tiny.weights"
    cfg.write_text(TINY_CFG)
    weights.write_bytes(np.array(header, np.int32).tobytes() + np.zeros(1, np.int64).tobytes()
                        + values.astype(np.float32).tobytes())
    return cfg, weights


# conv 1: 4 biases, scales, means, variances + 4*3*3*3 kernel; conv 2: 21 biases + 21*4 kernel
TINY_VALUES = 4 * 4 + 108 + 21 + 84


def test_darknet_weights_land_in_darknet_order(tmp_path):
    values = np.arange(TINY_VALUES, dtype=np.float32)
    cfg, weights = _tiny(tmp_path, values)
    model = DarknetModel(parse_cfg(cfg))
    model.load_weights(weights)
    first, second = model.modules_[0], model.modules_[3]
    np.testing.assert_array_equal(first.bn.bias.detach(), values[0:4])
    np.testing.assert_array_equal(first.bn.weight.detach(), values[4:8])
    np.testing.assert_array_equal(first.bn.running_mean, values[8:12])
    np.testing.assert_array_equal(first.bn.running_var, values[12:16])
    np.testing.assert_array_equal(first.conv.weight.detach().flatten(), values[16:124])
    np.testing.assert_array_equal(second.conv.bias.detach(), values[124:145])
    np.testing.assert_array_equal(second.conv.weight.detach().flatten(), values[145:])
    with pytest.raises(ColmaskError, match="more than this cfg needs"):
        model.load_weights(_tiny(tmp_path, np.zeros(TINY_VALUES + 3))[1])
    with pytest.raises(ColmaskError, match="too short"):
        model.load_weights(_tiny(tmp_path, np.zeros(TINY_VALUES - 1))[1])


def test_darknet_forward_decodes_cells_and_anchors(tmp_path):
    """Darknet's maxpool keeps the size at stride 1; a zero net puts every box at its cell
    centre with its anchor's size, objectness and class scores 0.5."""
    cfg, weights = _tiny(tmp_path, np.zeros(TINY_VALUES))
    model = DarknetModel(parse_cfg(cfg))
    model.load_weights(weights)
    model.eval()
    with torch.no_grad():
        rows = model(torch.rand(1, 3, 32, 64))[0].numpy()
    assert rows.shape == (3 * 16 * 32, 7)  # 3 anchors on the 16 x 32 grid, 5 + 2 columns
    grid = rows.reshape(3, 16, 32, 7)
    np.testing.assert_allclose(grid[0, 0, 0, :4], [1, 1, 4, 6], atol=1e-5)  # 2 px cells
    np.testing.assert_allclose(grid[2, 5, 7, :4], [15, 11, 16, 20], atol=1e-5)
    np.testing.assert_allclose(grid[..., 4:], 0.5, atol=1e-6)


def test_unsupported_cfg_layers_are_named(tmp_path):
    cfg = tmp_path / "v4.cfg"
    cfg.write_text("[net]\nwidth=32\n\n[sam]\nfrom=-1\n")
    with pytest.raises(ColmaskError, match=r"layer \[sam\] is not supported"):
        parse_cfg(cfg)
    (tmp_path / "junk.cfg").write_text("hello\n")
    with pytest.raises(ColmaskError, match=r"junk.cfg:1: not a \[section\]"):
        parse_cfg(tmp_path / "junk.cfg")


def test_decode_cuts_filters_and_suppresses_per_class():
    rows = np.array([
        # cx, cy, w, h, obj, class 0, class 1
        [50, 50, 20, 20, 0.9, 0.9, 0.1],  # 0.81, class 0
        [51, 50, 20, 20, 0.9, 0.8, 0.1],  # 0.72, class 0, overlaps the first: suppressed
        [51, 50, 20, 20, 0.9, 0.1, 0.8],  # 0.72, class 1: kept, NMS is per class
        [10, 10, 4, 4, 0.5, 0.1, 0.15],  # 0.075 < conf 0.10: cut
        [90, 90, 6, 6, 0.4, 0.3, 0.0],  # 0.12, class 0
    ], np.float32)
    boxes, scores, classes = decode(rows, True, conf=0.10, iou=0.7, max_det=300,
                                    keep_classes=None)
    np.testing.assert_allclose(scores, [0.81, 0.72, 0.12], atol=1e-6)
    assert classes.tolist() == [0, 1, 0]
    np.testing.assert_allclose(boxes[0], [40, 40, 60, 60])
    assert decode(rows, True, conf=0.10, iou=0.7, max_det=2, keep_classes=None)[0].shape == (2, 4)
    only1 = decode(rows, True, conf=0.10, iou=0.7, max_det=300, keep_classes=[1])
    assert only1[2].tolist() == [1]
    none = decode(rows[:0], True, conf=0.1, iou=0.7, max_det=300, keep_classes=None)
    assert none[0].shape == (0, 4)


def test_fill_boxes_covers_every_touched_pixel_and_clips():
    mask = fill_boxes(np.array([[1.2, 2.0, 3.0, 4.5], [8.5, -3, 12, 2]]), (6, 10))
    expected = np.zeros((6, 10), bool)
    expected[2:5, 1:3] = True
    expected[0:2, 8:10] = True
    np.testing.assert_array_equal(mask, expected)
    assert not fill_boxes(np.zeros((0, 4)), (3, 3)).any()


def test_segment_maps_boxes_back_through_the_letterbox(tmp_path, flat_images):
    """A zero net on a 32 x 24 frame: boxes come back in frame px, clipped, one per cell."""
    cfg, weights = _tiny(tmp_path, np.zeros(TINY_VALUES))
    seg = YoloBoxSegmenter(checkpoint=weights, config=cfg, conf=0.2, iou=0.99, device="cpu")
    assert seg.names == ["class0", "class1"]  # no names file beside, not 80 classes
    results = list(seg.segment(list_images(flat_images)))
    assert len(results) == 3 and all(r.occluder.shape == (24, 32) for r in results)
    boxes = np.array(results[0].info["boxes"])
    assert len(boxes) > 0 and boxes.min() >= 0 and boxes[:, 2].max() <= 32
    assert boxes[:, 3].max() <= 24
    report = seg.report()["yolo"]
    assert report["backend"] == "darknet" and report["images"] == 3
    assert report["input_hw"] == [32, 64]


# -- colmask compare with the real baseline ---------------------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_compare_runs_the_real_yolov3_tiny_baseline(yolov3_tiny, crane_small, tmp_path):
    """``colmask compare`` with yolo-box on the real weights next to none and gt: every
    method's whole pipeline, and yolo-box's row in every table."""
    import json

    from colmask import synth

    report = tmp_path / "report"
    code = main([
        "compare", str(crane_small / "images"), "-o", str(report),
        "--segmenters", "none,yolo-box,gt", "--gt", str(crane_small / "gt"),
        "--option", f"yolo-box:checkpoint={yolov3_tiny / 'yolov3-tiny.weights'}",
        "--sfm-preset", "calibrated", "--camera-params", synth.calibration(crane_small / "gt")[1],
        "--mvs-preset", "fast",
    ])
    summary = json.loads((report / "compare.json").read_text())
    assert code == 0, [m["reason"] for m in summary["methods"]]
    assert [m["label"] for m in summary["methods"]] == ["none", "yolo-box", "gt"]
    for name in ("masks", "sparse", "runtime"):
        assert "yolo-box" in [r["method"] for r in summary["tables"][name]["rows"]], name
    work = report / next(m["work"] for m in summary["methods"] if m["label"] == "yolo-box")
    prompts = json.loads(next(work.rglob("prompts.json")).read_text())
    assert prompts["segmenter"] == "yolo-box" and prompts["yolo"]["backend"] == "darknet"
    assert prompts["yolo"]["images"] == len(list((crane_small / "images").iterdir()))
