"""``geometry-objects``: which detector boxes are accepted, GrabCut completion in a box, and
the segmenter with the real YOLOv3-tiny COCO weights on DAVIS ``cows``."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from colmask.errors import ColmaskError
from colmask.images import list_images
from colmask.masks.generate import generate
from colmask.masks.segmenters.geometry import cues, temporal
from colmask.masks.segmenters.geometry.objects import (
    GeometryObjectsSegmenter,
    accept_boxes,
    box_iou,
    box_support,
    complete_in_box,
)
from colmask.masks.segmenters.geometry.segmenter import GeometrySegmenter


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_box_support_is_the_covered_share_of_the_box():
    mask = np.zeros((100, 200), bool)
    mask[10:30, 20:60] = True  # 20 x 40 px
    assert box_support(mask, np.array([20, 10, 60, 30])) == 1.0
    assert box_support(mask, np.array([20, 10, 100, 30])) == pytest.approx(0.5)
    assert box_support(mask, np.array([150, 50, 190, 90])) == 0.0
    assert box_support(mask, np.array([190, 90, 260, 140])) == 0.0  # clipped to the image
    assert box_iou(np.array([0, 0, 10, 10]), np.array([5, 0, 15, 10])) == pytest.approx(1 / 3)


def test_boxes_need_geometry_support_or_an_accepted_box_before_them():
    mask = np.zeros((100, 200), bool)
    mask[10:20, 10:20] = True
    boxes = np.array([[0, 0, 40, 40],        # 100 of 1600 px covered: 6 %
                      [100, 50, 140, 90],    # nothing covered, but last image's box
                      [150, 10, 190, 50]])   # nothing covered, nothing before it
    previous = [np.array([102, 52, 142, 92])]
    accepted = accept_boxes(boxes, mask, previous, support=0.05, track_iou=0.5)
    assert [(i, tracked) for i, _, tracked in accepted] == [(0, False), (1, True)]
    assert accepted[0][1] == pytest.approx(100 / 1600)
    # a stricter support test drops the first; without tracking only the supported stay
    assert [i for i, _, _ in accept_boxes(boxes, mask, previous, 0.1, 0.5)] == [1]
    assert [i for i, _, _ in accept_boxes(boxes, mask, [], 0.05, 0.5)] == [0]


def _flat_object_on_texture(seed: int = 0):
    """A plain ellipse (the object's flat flank) on a noisy background, 240 x 320."""
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (240, 320, 3), np.uint8)
    image = cv2.GaussianBlur(image, (5, 5), 0)
    truth = np.zeros((240, 320), np.uint8)
    cv2.ellipse(truth, (160, 120), (70, 45), 0, 0, 360, 1, -1)
    image[truth > 0] = (200, 60, 40)
    return image, truth > 0


@pytest.mark.parametrize("max_side", [1024, 160])
def test_grabcut_finds_a_flat_object_in_its_box(max_side):
    image, truth = _flat_object_on_texture()
    box = np.array([85.0, 70.0, 235.0, 170.0])  # a detector's box, a little loose
    found = complete_in_box(image, box, max_side=max_side)
    assert found is not None
    assert _iou(truth[70:170, 85:235], np.ones((100, 150), bool)) < 0.75  # the box alone
    assert _iou(found, truth) > 0.9  # measured 0.99 (1024) and 0.97 (160 px)
    assert not found[:, :70].any()  # nothing outside the box's margin


def test_a_box_that_fills_the_image_is_left_alone():
    image, truth = _flat_object_on_texture()
    assert complete_in_box(image, np.array([0.0, 0.0, 320.0, 240.0]), 1024) is None


def test_weights_are_required_and_named_in_one_line(tmp_path):
    with pytest.raises(ColmaskError, match="needs local detector weights"):
        GeometryObjectsSegmenter()
    with pytest.raises(ColmaskError, match="yolo-box-ultralytics"):
        GeometryObjectsSegmenter(checkpoint=tmp_path / "net.pt")
    with pytest.raises(ColmaskError, match="weights not found"):
        GeometryObjectsSegmenter(checkpoint=tmp_path / "missing.weights")


def test_bad_thresholds_are_refused(yolov3_tiny):
    weights = yolov3_tiny / "yolov3-tiny.weights"
    with pytest.raises(ColmaskError, match="support and track_iou"):
        GeometryObjectsSegmenter(checkpoint=weights, support=1.5)
    with pytest.raises(ColmaskError, match="object_size"):
        GeometryObjectsSegmenter(checkpoint=weights, object_size=8)
    with pytest.raises(ColmaskError, match="temporal_radius"):
        GeometryObjectsSegmenter(checkpoint=weights, temporal_radius=-1)
    with pytest.raises(ColmaskError, match="temporal_share"):
        GeometryObjectsSegmenter(checkpoint=weights, temporal_share=0.0)


@pytest.fixture(scope="module")
def cows(shared_data):
    folder = shared_data / "davis" / "cows"
    if not (folder / "images").is_dir():
        pytest.skip(f"DAVIS cows not in {shared_data}")
    return folder


def test_the_cow_s_flat_flank_is_completed_on_real_footage(cows, yolov3_tiny, tmp_path):
    # 12 frames of DAVIS cows (tuning split): the geometry finds the cow's textured parts;
    # the detector's "cow" box, supported by them, is completed by GrabCut
    sequence = list_images(cows / "images")
    sequence = dataclasses.replace(sequence, names=sequence.names[20:32],
                                   sizes=sequence.sizes[20:32])
    truth = [cv2.imread(str(cows / "gt" / name.replace(".jpg", ".png")),
                        cv2.IMREAD_GRAYSCALE) > 0 for name in sequence.names]
    plain = [r.occluder for r in GeometrySegmenter().segment(sequence)]
    segmenter = GeometryObjectsSegmenter(checkpoint=yolov3_tiny / "yolov3-tiny.weights",
                                         device="cpu", temporal_radius=0, exclusive=False)
    results = list(segmenter.segment(sequence))
    assert [r.index for r in results] == list(range(12))
    before = np.mean([_iou(m, t) for m, t in zip(plain, truth, strict=True)])
    after = np.mean([_iou(r.occluder, t) for r, t in zip(results, truth, strict=True)])
    assert before < 0.3 and after > 0.65  # measured 0.211 -> 0.760
    # the temporal vote over the same masks (the default) improves them: measured 0.760 -> 0.801
    greys = [cv2.resize(cv2.cvtColor(sequence.read(i), cv2.COLOR_RGB2GRAY), (640, 360),
                        interpolation=cv2.INTER_AREA) for i in range(12)]
    boxes = [np.array([b["box"] for b in r.info["objects"]]).reshape(-1, 4) for r in results]
    voted = temporal.vote(zip([dataclasses.replace(r, info={}) for r in results], greys, boxes,
                              strict=True), 4, 0.5, cues.FlowField())
    assert np.mean([_iou(r.occluder, t) for r, t in zip(voted, truth, strict=True)]) > after + 0.02
    for r, m in zip(results, plain, strict=True):
        assert (r.occluder | m).sum() == r.occluder.sum()  # it only adds
        assert (r.probability[r.occluder & ~m] >= 0.75).all()  # --soft: added, likely
    assert all(b["class"] == "cow" for r in results for b in r.info["objects"])
    report = segmenter.report()["objects"]
    assert report["images"] == 12 and report["images_with_objects"] >= 10  # measured 12
    assert report["added_px"] > 0 and report["removed_px"] == 0  # not exclusive: a union
    # exclusive (the default) drops geometry regions beside the cow; few here (860 px)
    exclusive = GeometryObjectsSegmenter(checkpoint=yolov3_tiny / "yolov3-tiny.weights",
                                         device="cpu", temporal_radius=0)
    kept = list(exclusive.segment(sequence))
    assert exclusive.report()["objects"]["removed_px"] > 0
    assert np.mean([_iou(r.occluder, t) for r, t in zip(kept, truth, strict=True)]) > after - 0.01


def test_the_mask_stage_records_each_image_s_objects(cows, yolov3_tiny, tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    for p in sorted((cows / "images").iterdir())[40:48]:
        (images / p.name).symlink_to(p)
    out = generate(images, tmp_path / "masks", segmenter="geometry-objects",
                   segmenter_options={"checkpoint": str(yolov3_tiny / "yolov3-tiny.weights")})
    record = json.loads((out / "prompts.json").read_text())
    prompts = record["images"]
    assert len(prompts) == 8
    objects = [b for p in prompts for b in p["objects"]]
    assert objects and {"class", "score", "box", "support", "tracked", "completed"} <= set(
        objects[0])
    assert record["objects"]["images"] == 8
    assert record["objects"]["boxes"] == len(objects)
    # the temporal vote (on by default) says per image what it changed, and in sum
    assert all(p["temporal"]["votes"] == 5 for p in (prompts[0], prompts[-1]))
    assert all(p["temporal"]["votes"] == 8 for p in prompts[3:5])
    assert record["objects"]["temporal_added_px"] == sum(p["temporal"]["added_px"]
                                                         for p in prompts)


def test_exclusive_keeps_only_the_regions_that_touch_an_accepted_box():
    from colmask.masks.segmenters.geometry.objects import touching

    mask = np.zeros((60, 80), bool)
    mask[10:20, 10:20] = True  # inside the box
    mask[15:18, 18:40] = True  # the same region, reaching out of it: kept whole
    mask[40:50, 60:70] = True  # elsewhere: dropped
    kept = touching(mask, [np.array([5.0, 5.0, 25.0, 25.0])])
    assert kept[10:20, 10:20].all() and kept[15:18, 18:40].all()
    assert not kept[40:50, 60:70].any()
    assert not touching(mask, []).any()


def test_exclusive_keeps_a_hook_that_stays_put_beside_a_detected_object(crane_small,
                                                                        yolov3_tiny):
    # crane-small: the geometry finds the hook and its cables, which no detector knows. A
    # "truck" box in the bottom-left corner of every image (the detector stood in for,
    # support 0 so that it is accepted) makes each image exclusive: the regions that stay
    # put in the image are kept, plain exclusive (rig_radius 0) drops them
    from colmask.masks.segmenters.geometry.segmenter import GeometrySegmenter

    sequence = list_images(crane_small / "images")
    plain = [r.occluder for r in GeometrySegmenter().segment(sequence)]
    w, h = sequence.size
    truck = np.array([[0.0, h - 30.0, 40.0, h]], np.float32)

    def masks(**options):
        segmenter = GeometryObjectsSegmenter(
            checkpoint=yolov3_tiny / "yolov3-tiny.weights", device="cpu", support=0.0,
            temporal_radius=0, **options)
        segmenter.detector.detect = lambda image: (truck, np.ones(1, np.float32),
                                                   np.array([7]))  # COCO "truck"
        return [r.occluder for r in segmenter.segment(sequence)], segmenter.report()

    camera = cv2.imread(str(crane_small / "gt" / "camera_mask.png"), cv2.IMREAD_GRAYSCALE) == 0
    truth = [(cv2.imread(str(crane_small / "gt" / "masks" / f"{name}.png"),
                         cv2.IMREAD_GRAYSCALE) == 0) & ~camera for name in sequence.names]

    def iou(found):
        return np.mean([_iou(m & ~camera, t) for m, t in zip(found, truth, strict=True)])

    kept, report = masks()
    dropped, _ = masks(rig_radius=0)
    # measured: geometry 0.679, exclusive 0.740 (its false positives on the ground go),
    # plain exclusive 0.370
    assert iou(kept) > iou(plain)
    assert iou(dropped) < iou(plain) - 0.2
    assert report["objects"]["rig_kept_px"] > 0
