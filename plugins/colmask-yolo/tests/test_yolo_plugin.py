"""colmask-yolo: random-weight YOLOv8n saved and reloaded through the segmenter, offline;
export-yolo datasets read back by Ultralytics' own loader and trained on."""

from __future__ import annotations

import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

pytest.importorskip("ultralytics")
pytest.importorskip("colmask_yolo", reason="plugins/colmask-yolo is not installed")

from colmask_yolo.segmenter import YoloBoxSegmenter, fill_boxes, import_ultralytics  # noqa: E402

from colmask.errors import ColmaskError  # noqa: E402
from colmask.images import list_images  # noqa: E402
from colmask.io.mask_files import write_mask  # noqa: E402
from colmask.io.yolo_dataset import YoloExportOptions, boxes_from_mask, export  # noqa: E402

torch = pytest.importorskip("torch")


@pytest.fixture(scope="module")
def eager_checkpoint(tmp_path_factory):
    """YOLOv8n with random weights whose class logits are pushed up, so that it
    detects plenty of boxes at the paper's conf 0.10 (a stock random init finds none)."""
    YOLO = import_ultralytics()
    torch.manual_seed(0)
    model = YOLO("yolov8n.yaml")
    head = model.model.model[-1]
    for branch in head.cv3:
        branch[-1].bias.data.fill_(2.0)
    model.model.names = {i: f"thing{i}" for i in range(80)}  # names that differ from ids
    path = tmp_path_factory.mktemp("yolo") / "eager_yolov8n.pt"
    model.save(str(path))
    return path


@pytest.fixture
def sequence(tmp_path):
    rng = np.random.default_rng(0)
    folder = tmp_path / "images"
    folder.mkdir()
    for i in range(2):
        image = cv2.GaussianBlur(rng.integers(0, 255, (72, 96, 3), np.uint8), (5, 5), 0)
        cv2.imwrite(str(folder / f"f{i}.png"), image)
    return list_images(folder)


def test_bad_weights_are_named(tmp_path):
    with pytest.raises(ColmaskError, match="--checkpoint PATH.pt"):
        YoloBoxSegmenter()
    with pytest.raises(ColmaskError, match=f"not found: {tmp_path / 'yolov8s.pt'}"):
        YoloBoxSegmenter(checkpoint=tmp_path / "yolov8s.pt")  # would be a download otherwise
    (tmp_path / "m.yaml").write_text("nc: 1\n")
    with pytest.raises(ColmaskError, match="model definition"):
        YoloBoxSegmenter(checkpoint=tmp_path / "m.yaml")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ColmaskError, match="cannot load YOLO weights"):
        YoloBoxSegmenter(checkpoint=tmp_path / "junk.pt")


def test_boxes_are_the_detectors_with_the_paper_settings(eager_checkpoint, sequence):
    segmenter = YoloBoxSegmenter(checkpoint=eager_checkpoint, device="cpu")
    assert segmenter.settings == {"conf": 0.10, "iou": 0.70, "max_det": 300, "imgsz": 1280}
    results = list(segmenter.segment(sequence))
    assert [r.index for r in results] == [0, 1]

    # the reference: Ultralytics called directly on the same BGR frame
    YOLO = import_ultralytics()
    reference = YOLO(str(eager_checkpoint))
    for r in results:
        bgr = cv2.imread(str(sequence.path(r.index)))
        (found,) = reference.predict(bgr, conf=0.10, iou=0.70, max_det=300, imgsz=1280,
                                     device="cpu", verbose=False)
        boxes = found.boxes.xyxy.numpy()
        assert 0 < len(boxes) <= 300
        np.testing.assert_allclose(np.array(r.info["boxes"]), boxes, atol=0.06)
        np.testing.assert_array_equal(r.occluder, fill_boxes(boxes, (72, 96)))
        assert r.occluder.dtype == bool and r.occluder.shape == (72, 96)
        assert min(r.info["box_scores"]) >= 0.10
    assert segmenter.report()["yolo"]["boxes"] == sum(len(r.info["boxes"]) for r in results)


def test_class_filter_by_name_or_id(eager_checkpoint, sequence):
    everything = list(YoloBoxSegmenter(checkpoint=eager_checkpoint, device="cpu").segment(sequence))
    all_classes = {c for r in everything for c in r.info["box_classes"]}
    keep = sorted(all_classes)[0]
    name = YoloBoxSegmenter(checkpoint=eager_checkpoint).model.names[keep]
    assert len(all_classes) > 1  # else the filter would have nothing to remove
    for classes in (name, str(keep), [keep]):
        filtered = YoloBoxSegmenter(checkpoint=eager_checkpoint, classes=classes, device="cpu")
        assert filtered.class_ids == [keep]
        for r in filtered.segment(sequence):
            assert set(r.info["box_classes"]) == {keep}
            np.testing.assert_array_equal(r.occluder, fill_boxes(np.array(r.info["boxes"]),
                                                                 (72, 96)))
    with pytest.raises(ColmaskError, match="class 'crane hook' is not in .*0=thing0, 1=thing1"):
        YoloBoxSegmenter(checkpoint=eager_checkpoint, classes="crane hook")


def test_ultralytics_import_stays_offline_and_out_of_home(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("YOLO_")}
    env["HOME"] = str(tmp_path / "home")
    code = (
        "import os; from colmask_yolo.segmenter import import_ultralytics; import_ultralytics(); "
        "print(os.environ['YOLO_OFFLINE'], os.environ['YOLO_CONFIG_DIR'])"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True).stdout.splitlines()[-1].split()
    assert out[0] == "1"
    assert not out[1].startswith(str(tmp_path / "home"))
    assert not (tmp_path / "home").exists()  # no settings file written under HOME


def _masks_with_boxes(tmp_path, n=6):
    rng = np.random.default_rng(0)
    images, masks = tmp_path / "images", tmp_path / "masks"
    images.mkdir()
    masks.mkdir()
    for i in range(n):
        image = cv2.GaussianBlur(rng.integers(0, 255, (64, 96, 3), np.uint8), (5, 5), 0)
        occluder = np.zeros((64, 96), bool)
        occluder[10:40, 20 + 5 * i : 40 + 5 * i] = True
        image[occluder] = 255
        cv2.imwrite(str(images / f"f{i}.png"), image)
        write_mask(masks / f"f{i}.png.png", ~occluder)
    return images, masks


def test_export_yolo_dataset_reads_back_through_ultralytics(tmp_path):
    from ultralytics.data.dataset import YOLODataset
    from ultralytics.data.utils import check_det_dataset

    images, masks = _masks_with_boxes(tmp_path)
    data_yaml = export(masks, images, tmp_path / "ds", options=YoloExportOptions(val_fraction=0.34))
    data = check_det_dataset(str(data_yaml))
    assert data["names"] == {0: "hook"} and data["nc"] == 1
    for subset in ("train", "val"):
        dataset = YOLODataset(img_path=data[subset], data=data, task="detect", imgsz=96,
                              augment=False, cache=False)
        assert dataset.labels, subset
        for label in dataset.labels:
            name = os.path.basename(label["im_file"])
            from colmask.io.mask_files import read_mask

            truth = boxes_from_mask(~read_mask(masks / f"{name}.png"))
            cx, cy, w, h = label["bboxes"][0]
            got = np.array([(cx - w / 2) * 96, (cy - h / 2) * 64, (cx + w / 2) * 96,
                            (cy + h / 2) * 64])
            np.testing.assert_allclose(got, truth[0], atol=1e-3)
            assert label["cls"].tolist() == [[0.0]]


@pytest.mark.slow
def test_train_on_an_export_then_segment_with_the_trained_weights(tmp_path):
    """The user's loop: colmask masks -> export-yolo -> Ultralytics training -> yolo-box."""
    images, masks = _masks_with_boxes(tmp_path)
    data_yaml = export(masks, images, tmp_path / "ds", options=YoloExportOptions(val_fraction=0.34))
    YOLO = import_ultralytics()
    model = YOLO("yolov8n.yaml")
    model.train(data=str(data_yaml), epochs=1, imgsz=64, batch=2, workers=0, device="cpu",
                plots=False, amp=False, project=str(tmp_path / "runs"), name="t", verbose=False)
    best = tmp_path / "runs" / "t" / "weights" / "best.pt"
    segmenter = YoloBoxSegmenter(checkpoint=best, classes="hook", imgsz=64, device="cpu")
    assert segmenter.class_ids == [0]
    results = list(segmenter.segment(list_images(images)))
    assert len(results) == 6 and all(r.occluder.shape == (64, 96) for r in results)
