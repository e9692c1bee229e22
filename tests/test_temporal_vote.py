"""The temporal vote (``colmask.masks.segmenters.geometry.temporal``): the neighbours' masks,
carried along the optical flow, restore an image's missed object and drop a false positive
of one image."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from colmask.interfaces import Segmentation
from colmask.masks.segmenters.geometry import cues
from colmask.masks.segmenters.geometry.temporal import carried, rig_regions, staying, vote, zone


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _moving_square(frames: int = 9, step: int = 3):
    """A textured square sliding ``step`` px per frame across a textured background that
    pans 1 px per frame the other way: grey frames [240 x 320] and the square's true masks."""
    rng = np.random.default_rng(0)
    background = cv2.resize(rng.integers(0, 256, (40, 70), np.uint8), (420, 240),
                            interpolation=cv2.INTER_CUBIC)
    patch = cv2.resize(rng.integers(0, 256, (6, 6), np.uint8), (60, 60),
                       interpolation=cv2.INTER_CUBIC)  # bold blobs, not periodic
    greys, truths = [], []
    for t in range(frames):
        grey = background[:, t:t + 320].copy()
        x = 60 + step * t
        grey[90:150, x:x + 60] = patch
        truth = np.zeros((240, 320), bool)
        truth[90:150, x:x + 60] = True
        greys.append(grey)
        truths.append(truth)
    return greys, truths


def test_a_mask_carried_along_the_flow_lands_on_the_moved_object():
    greys, truths = _moving_square()
    flow = cues.FlowField()(greys[3], greys[5])
    moved = carried(truths[5].astype(np.float32), flow) > 0.5
    assert _iou(moved, truths[3]) > 0.85  # measured 0.89
    assert _iou(truths[5], truths[3]) < 0.82  # left where it was in the other image
    backwards = carried(truths[5].astype(np.float32), -flow) > 0.5
    assert _iou(backwards, truths[3]) < 0.75  # the flow's sense matters


def test_the_vote_restores_a_missed_frame_and_drops_a_one_frame_false_positive():
    greys, truths = _moving_square()
    masks = [t.copy() for t in truths]
    masks[4][:] = False                      # the cues abstained here
    masks[6][10:50, 240:300] = True          # a false positive in one frame only
    results = [Segmentation(index=i, occluder=m, probability=m.astype(np.float32))
               for i, m in enumerate(masks)]
    out = list(vote(zip(results, greys, [None] * 9, strict=True), 2, 0.5, cues.FlowField()))
    assert [r.index for r in out] == list(range(9))
    assert _iou(out[4].occluder, truths[4]) > 0.8
    assert not out[6].occluder[10:50, 240:300].any()
    assert out[4].info["temporal"]["added_px"] > 0.8 * 60 * 60
    assert out[6].info["temporal"]["removed_px"] >= 40 * 60
    assert out[4].info["temporal"]["votes"] == 5 and out[0].info["temporal"]["votes"] == 3
    # --soft: the share of the votes where the vote decided, on the decided side of 0.5
    assert (out[4].probability[out[4].occluder & ~masks[4]] >= 0.5).all()
    assert (out[6].probability[10:50, 240:300] < 0.5).all()
    # elsewhere the mask stays what it was
    for k in (1, 2, 3, 5, 7):
        assert _iou(out[k].occluder, truths[k]) > 0.8


@pytest.mark.parametrize("frames", [1, 2, 5])
def test_a_sequence_shorter_than_the_window_is_voted_on_whole(frames):
    greys, truths = _moving_square(frames)
    results = [Segmentation(index=i, occluder=t.copy()) for i, t in enumerate(truths)]
    out = list(vote(zip(results, greys, [None] * frames, strict=True), 4, 0.5,
                    cues.FlowField()))
    assert [r.index for r in out] == list(range(frames))
    assert [r.info["temporal"]["votes"] for r in out] == [frames] * frames
    for r, t in zip(out, truths, strict=True):
        assert _iou(r.occluder, t) > 0.8
        assert r.probability is None  # none given, none made


def test_the_vote_decides_only_near_the_boxes_of_its_window():
    # the square is a detected object (a box per frame, none in frame 4, where the cues
    # missed it too); a still "hook" far from any box keeps its mask even in the one frame
    # that has it, and a frame with no box in its window is left alone
    greys, truths = _moving_square()
    masks = [t.copy() for t in truths]
    masks[4][:] = False
    masks[6][10:50, 240:300] = True  # far from the boxes: not the vote's to judge
    boxes = [np.array([[60 + 3 * t, 90, 120 + 3 * t, 150]], float) for t in range(9)]
    boxes[4] = np.zeros((0, 4))
    results = [Segmentation(index=i, occluder=m) for i, m in enumerate(masks)]
    out = list(vote(zip(results, greys, boxes, strict=True), 2, 0.5, cues.FlowField()))
    assert _iou(out[4].occluder, truths[4]) > 0.8  # the neighbours' boxes make its zone
    assert out[6].occluder[10:50, 240:300].all()
    assert zone([np.array([100.0, 100.0, 140.0, 120.0])], (240, 320))[95:125, 90:150].all()
    alone = list(vote(zip([Segmentation(index=0, occluder=masks[6].copy())], greys[:1],
                          [np.zeros((0, 4))], strict=True), 2, 0.5, cues.FlowField()))
    assert (alone[0].occluder == masks[6]).all() and alone[0].info["temporal"]["votes"] == 0


def test_an_image_the_cues_abstained_on_has_no_say():
    # frames 1, 3 and 4 abstained (empty masks): frame 2's object stays (2 of 2 voters,
    # not 2 of 5) and frame 3 takes its voting neighbours' object
    greys, truths = _moving_square()
    masks = [t.copy() for t in truths]
    results = []
    for i, m in enumerate(masks):
        info = {}
        if i in (1, 3, 4):
            m[:] = False
            info["abstained"] = "motion_model_unfit: scene explains 0.41 of textured pixels"
        results.append(Segmentation(index=i, occluder=m, info=info))
    out = list(vote(zip(results, greys, [None] * 9, strict=True), 2, 0.5, cues.FlowField()))
    assert _iou(out[2].occluder, truths[2]) > 0.8 and out[2].info["temporal"]["votes"] == 2
    assert _iou(out[3].occluder, truths[3]) > 0.8 and out[3].info["temporal"]["votes"] == 2


def _hook_and_mover(frames: int = 21):
    """Masks [120 x 160] of a "hook" that sways 6 px about one place in the image and of a
    false positive that slides 8 px per image with the scene."""
    masks = []
    for t in range(frames):
        m = np.zeros((120, 160), bool)
        x = 40 + round(6 * np.sin(t))
        m[20:50, x:x + 12] = True  # the hook
        m[80:92, (5 + 8 * t) % 150:(5 + 8 * t) % 150 + 10] = True  # moves with the scene
        masks.append(m)
    return masks


def test_a_swaying_hook_stays_put_and_a_false_positive_on_the_scene_does_not():
    masks = _hook_and_mover()
    results = [Segmentation(index=i, occluder=m) for i, m in enumerate(masks)]
    out = list(staying(results, 6, 12, (160, 120)))
    assert [r.index for r, _ in out] == list(range(21))
    for result, stay in out:
        kept = rig_regions(result.occluder, stay, 0.8)
        assert kept[20:50].sum() == result.occluder[20:50].sum()  # the hook, whole
        assert not kept[80:92].any()  # the mover
    # without slack the sway breaks the hook's stay up: it is not kept whole
    _, stay = list(staying(results, 6, 0, (160, 120)))[10]
    assert rig_regions(masks[10], stay, 0.8)[20:50].sum() < masks[10][20:50].sum()


def test_the_stay_map_counts_only_the_images_the_cues_judged():
    masks = _hook_and_mover(9)
    results = [Segmentation(index=i, occluder=m) for i, m in enumerate(masks)]
    for r in results[2:7]:
        r.occluder = np.zeros_like(r.occluder)
        r.info["abstained"] = "motion_model_unfit"
    _, stay = list(staying(results, 4, 4, (160, 120)))[4]
    assert stay.max() == 1.0  # four judged images, all with the hook: not diluted
    assert stay[30, 48] == 1.0 and stay[100, 5] == 0.0
    alone = [Segmentation(index=0, occluder=np.zeros((120, 160), bool),
                          info={"abstained": "x"})]
    (_, empty), = staying(alone, 4, 4, (160, 120))
    assert not empty.any() and not rig_regions(masks[0], empty, 0.8).any()
