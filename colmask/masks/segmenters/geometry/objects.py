"""``geometry-objects``: the ``geometry`` segmenter with a detector's help on movable objects.

The geometry cues find a moving object where it has texture and moves off the scene's
motion; a cow's flat flank, a person's plain clothes give them nothing, so on real
footage their masks are scatters of an object's textured parts (docs/masks.md,
"Detector-assisted object completion"). A box detector (YOLOv3-tiny COCO, the weights
``benchmarks/get_yolov3_tiny.sh`` fetches; any ``yolo-box`` checkpoint) says where the
objects are. Per image:

1. the detector's boxes of movable COCO classes (:data:`MOVABLE`) at ``conf`` or above;
2. a box is **accepted** when the geometry mask covers at least ``support`` of it: the
   cues saw something move there, so a parked car or a statue stays out. A box that
   overlaps (IoU > ``track_iou``) a box accepted in the previous image is accepted too,
   so an image where the cues saw little, or abstained, keeps a tracked object;
3. ``exclusive`` (below): the geometry regions that neither touch an accepted box nor
   stay put in the image go;
4. GrabCut in each accepted box (the box probably object, a margin around it surely
   not) adds the object's pixels to the mask;
5. the temporal vote (:mod:`.temporal`): near the boxes accepted in the window, the masks
   of ``temporal_radius`` images on each side, carried along the optical flow, and this
   image's own decide each pixel, so an image whose object went unseen takes its
   neighbours' and a one-image false positive goes. Away from them (a hook, a cable) the
   mask stays the geometry's.

By default (``exclusive``) an image with an accepted object keeps, of the geometry's
regions, those that touch its boxes and those that **stay put** in the image: a region
whose pixels the masks of the ``rig_radius`` images on each side cover, within
``rig_slack`` px of sway, ``rig_share`` of the time on average (``temporal.staying``).
That is a rig-attached occluder (a crane hook, its cables, an overlay), which no detector
knows; a false positive on the moving scene goes. ``exclusive=false`` gives the union of
the release before (the detector can only add). It needs weights, so it is not the
``colmask masks`` default; ``colmask masks IMAGES -o OUT --segmenter geometry-objects
--checkpoint W``.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from colmask.errors import ColmaskError
from colmask.images import ImageSequence
from colmask.interfaces import Segmentation, option
from colmask.masks.segmenters.geometry import temporal
from colmask.masks.segmenters.geometry.segmenter import GeometrySegmenter
from colmask.masks.segmenters.yolo_box import YoloBoxSegmenter, box_window

#: COCO classes that move through a scene (people, vehicles, animals, what they ride)
MOVABLE = ("person", "bicycle", "car", "motorbike", "bus", "train", "truck", "boat", "bird",
           "cat", "dog", "horse", "sheep", "cow", "elephant", "bear", "zebra", "giraffe",
           "skis", "snowboard", "kite", "skateboard", "surfboard")


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two (x0, y0, x1, y1) boxes."""
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    inter = max(0.0, w) * max(0.0, h)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def box_support(mask: np.ndarray, box: np.ndarray) -> float:
    """The share of ``box`` (x0, y0, x1, y1 px) that ``mask`` [H x W] bool covers."""
    window = box_window(box, mask.shape)
    return 0.0 if window is None else float(mask[window].mean())


def accept_boxes(boxes: np.ndarray, mask: np.ndarray, previous: list[np.ndarray],
                 support: float, track_iou: float) -> list[tuple[int, float, bool]]:
    """(index, support, tracked) for each of ``boxes`` [B x 4] that the geometry ``mask``
    supports (covers at least ``support`` of it) or that continues one of ``previous``
    (IoU above ``track_iou``)."""
    accepted = []
    for i, box in enumerate(np.asarray(boxes, np.float64).reshape(-1, 4)):
        share = box_support(mask, box)
        tracked = share < support and any(box_iou(box, p) > track_iou for p in previous)
        if share >= support or tracked:
            accepted.append((i, share, tracked))
    return accepted


def touching(mask: np.ndarray, boxes: list[np.ndarray]) -> np.ndarray:
    """The connected regions (8-connected) of ``mask`` [H x W] bool that overlap any of
    ``boxes`` (x0, y0, x1, y1 px), whole."""
    n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    for box in boxes:
        window = box_window(box, mask.shape)
        if window is not None:
            keep[np.unique(labels[window])] = True
    keep[0] = False
    return keep[labels]


def complete_in_box(image: np.ndarray, box: np.ndarray, max_side: int,
                    iterations: int = 3) -> np.ndarray | None:
    """[H x W] bool: the object GrabCut finds in ``box`` of ``image`` [H x W x 3] uint8
    (None: no colour model could be fitted).

    GrabCut's own box prior: inside the box probably object, a margin of 10 % of the box
    (8 px at least) around it surely background, the colours the object is told apart
    from. (Marking only the box's centre and the geometry's pixels as probable object,
    tried first, left GrabCut shrinking to the seeds in half the frames of DAVIS cows,
    tuning split: 0.50 against 0.81 mean IoU.) The caller adds the result to the
    geometry's mask. The crop runs at most ``max_side`` px on the
    image's longer side (GrabCut's cost grows with the area)."""
    h, w = image.shape[:2]
    x0, y0, x1, y1 = box
    bw, bh = x1 - x0, y1 - y0
    cx0, cy0 = int(max(0, x0 - 0.1 * bw - 8)), int(max(0, y0 - 0.1 * bh - 8))
    cx1, cy1 = int(min(w, x1 + 0.1 * bw + 8)), int(min(h, y1 + 0.1 * bh + 8))
    bx0, by0 = int(max(0, x0)) - cx0, int(max(0, y0)) - cy0
    bx1, by1 = int(min(w, x1)) - cx0, int(min(h, y1)) - cy0
    if bx1 - bx0 < 4 or by1 - by0 < 4:
        return None
    labels = np.full((cy1 - cy0, cx1 - cx0), cv2.GC_BGD, np.uint8)
    labels[by0:by1, bx0:bx1] = cv2.GC_PR_FGD
    if (labels == cv2.GC_BGD).sum() < 50:
        return None  # the box fills the image: nothing to learn the background from
    crop = np.ascontiguousarray(image[cy0:cy1, cx0:cx1])
    scale = min(1.0, max_side / max(h, w))
    size = labels.shape[1], labels.shape[0]
    if scale < 1.0:
        small = (max(1, round(size[0] * scale)), max(1, round(size[1] * scale)))
        crop = cv2.resize(crop, small, interpolation=cv2.INTER_AREA)
        labels = cv2.resize(labels, small, interpolation=cv2.INTER_NEAREST)
    cv2.setRNGSeed(0)  # GrabCut's k-means: the same mask whatever ran before
    try:
        cv2.grabCut(crop, labels, None, np.zeros((1, 65), np.float64),
                    np.zeros((1, 65), np.float64), iterations, cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        return None  # a degenerate colour model (too few pixels of a class)
    found = ((labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD)).astype(np.uint8)
    if scale < 1.0:
        found = cv2.resize(found, size, interpolation=cv2.INTER_NEAREST)
    out = np.zeros((h, w), bool)
    out[cy0:cy1, cx0:cx1] = found > 0
    return out


class GeometryObjectsSegmenter(GeometrySegmenter):
    """``geometry``, plus GrabCut completion of the movable objects a box detector finds
    where the geometry saw motion (local detector weights)."""

    name = "geometry-objects"
    description = ("geometry + a box detector's movable objects completed by GrabCut where "
                   "the cues saw motion (local YOLO weights)")

    @dataclass(frozen=True, kw_only=True)
    class Options(GeometrySegmenter.Options):
        checkpoint: Path | None = option(
            None, "local detector weights, as yolo-box's: .weights (with config=) or .onnx "
            "(required)")
        config: Path | None = option(
            None, "Darknet .cfg (default: <checkpoint stem>.cfg beside it)")
        conf: float = option(0.2, "detector confidence a box needs")
        nms: float = option(0.5, "the detector's per-class NMS IoU")
        support: float = option(
            0.05, "share of a box the geometry mask must cover for it to be accepted")
        track_iou: float = option(
            0.5, "IoU with a box accepted in the previous image that accepts a box too")
        object_size: int = option(
            640, "longest side of the image at which GrabCut runs in its boxes", unit="px")
        device: str | None = option(None, "the detector's device: cpu / cuda")
        exclusive: bool = option(
            True, "in an image with an accepted object, drop the geometry regions that touch "
            "none of its boxes and do not stay put in the image (false: keep all, a union)")
        rig_radius: int = option(
            16, "images on each side over which a region must stay put to be kept as "
            "rig-attached by exclusive (0: none is)", unit="images")
        rig_share: float = option(
            0.8, "mean share of those images whose mask covers a region for it to stay put")
        rig_slack: int = option(
            16, "sway a region may have and still stay put (working-size px)", unit="px")
        temporal_radius: int = option(
            4, "images on each side whose masks, carried along the optical flow, vote on an "
            "image's mask (0: no vote)", unit="images")
        temporal_share: float = option(
            0.5, "share of the temporal votes a pixel needs to be occluder")

    def __init__(self, options: Options | None = None, /, **overrides: Any) -> None:
        super().__init__(options, **overrides)
        o = self.options
        if o.checkpoint is None:
            raise ColmaskError(
                "geometry-objects needs local detector weights: --checkpoint "
                "NET.weights [--option config=NET.cfg] or NET.onnx (benchmarks/"
                "get_yolov3_tiny.sh fetches YOLOv3-tiny COCO); colmask never downloads "
                "weights")
        if Path(o.checkpoint).suffix.lower() == ".pt":
            raise ColmaskError("geometry-objects runs .weights or .onnx detectors; a .pt "
                               "checkpoint needs the yolo-box-ultralytics plugin")
        if not 0.0 <= o.support <= 1.0 or not 0.0 <= o.track_iou <= 1.0:
            raise ColmaskError(
                f"support and track_iou must be in [0, 1], got {o.support} and {o.track_iou}")
        if int(o.temporal_radius) < 0 or not 0.0 < o.temporal_share <= 1.0:
            raise ColmaskError(
                f"temporal_radius must be 0 or more and temporal_share in (0, 1], got "
                f"{o.temporal_radius} and {o.temporal_share}")
        if int(o.rig_radius) < 0 or not 0.0 < o.rig_share <= 1.0 or int(o.rig_slack) < 0:
            raise ColmaskError(
                f"rig_radius and rig_slack must be 0 or more and rig_share in (0, 1], got "
                f"{o.rig_radius}, {o.rig_slack} and {o.rig_share}")
        if int(o.object_size) < 32:
            raise ColmaskError(f"object_size must be at least 32 px, got {o.object_size}")
        self.detector = YoloBoxSegmenter(checkpoint=o.checkpoint, config=o.config,
                                         conf=o.conf, iou=o.nms, device=o.device)
        self.objects: Counter[str] = Counter()

    def _movable(self) -> np.ndarray:
        names = [n.lower() for n in self.detector.names]
        return np.array([n in MOVABLE for n in names], bool)

    def segment(self, sequence: ImageSequence) -> Iterator[Segmentation]:
        o = self.options
        self.objects = Counter()
        completed = self._completed(sequence)
        if int(o.temporal_radius) > 0:
            results = temporal.vote(completed, int(o.temporal_radius), o.temporal_share,
                                    lambda a, b: self._flow(a, b))  # made as it starts
        else:
            results = (result for result, _, _ in completed)
        for result in results:
            change = result.info.get("temporal", {})
            self.objects["temporal_added_px"] += change.get("added_px", 0)
            self.objects["temporal_removed_px"] += change.get("removed_px", 0)
            yield result

    def _completed(self, sequence: ImageSequence
                   ) -> Iterator[tuple[Segmentation, np.ndarray, np.ndarray]]:
        """Each image's geometry mask with its accepted objects completed, the image in
        working-size grey and the accepted boxes [B x 4] px (for the temporal vote)."""
        o = self.options
        previous: list[np.ndarray] = []
        start = getattr(sequence, "start", 0)
        geometry = super().segment(sequence)
        if o.exclusive and int(o.rig_radius) > 0:
            self._sizes(sequence)  # the working size, as the geometry sets it on its start
            stays = temporal.staying(geometry, int(o.rig_radius), int(o.rig_slack),
                                     self._work)
        else:
            stays = ((result, None) for result in geometry)
        for result, stay in stays:
            image = sequence.read(result.index - start)
            boxes, scores, classes = self.detector.detect(image)
            movable = self._movable()
            keep = movable[classes] if len(classes) else np.zeros(0, bool)
            boxes, scores, classes = boxes[keep], scores[keep], classes[keep]
            accepted = accept_boxes(boxes, result.occluder, previous, o.support, o.track_iou)
            previous = [boxes[i] for i, _, _ in accepted]
            before = result.occluder
            if o.exclusive and accepted:
                before = touching(before, [boxes[i] for i, _, _ in accepted])
                if stay is not None:  # a rig-attached occluder is no false positive
                    rig = temporal.rig_regions(result.occluder, stay, o.rig_share) & ~before
                    result.info["rig_kept_px"] = int(rig.sum())
                    self.objects["rig_kept_px"] += int(rig.sum())
                    before |= rig
            grown = before.copy()
            info = []
            for i, share, tracked in accepted:
                box = boxes[i].astype(np.float64)
                found = complete_in_box(image, box, int(o.object_size))
                if found is not None:
                    grown |= found
                info.append({"class": self.detector.names[int(classes[i])],
                             "score": round(float(scores[i]), 3),
                             "box": [round(v, 1) for v in box.tolist()],
                             "support": round(share, 3), "tracked": tracked,
                             "completed": found is not None})
            added, removed = grown & ~result.occluder, result.occluder & ~grown
            if result.probability is not None:  # not calibrated where the detector decided
                p = np.where(added, np.maximum(result.probability, 0.75), result.probability)
                result.probability = np.where(removed, np.minimum(p, 0.25), p).astype(
                    np.float32)
            result.occluder = grown
            result.info["objects"] = info
            self.objects["images"] += 1
            self.objects["images_with_objects"] += bool(info)
            self.objects["boxes"] += len(info)
            self.objects["tracked"] += sum(b["tracked"] for b in info)
            self.objects["added_px"] += int(added.sum())
            self.objects["removed_px"] += int(removed.sum())
            # at working size, as the geometry's own frames (its cache has moved on)
            work = cv2.resize(image, self._work, interpolation=cv2.INTER_AREA) if (
                image.shape[1], image.shape[0]) != self._work else image
            grey = cv2.cvtColor(work, cv2.COLOR_RGB2GRAY)
            yield result, grey, np.array([boxes[i] for i, _, _ in accepted]).reshape(-1, 4)

    def report(self) -> dict[str, Any]:
        return {**super().report(), "objects": dict(self.objects)}

    def merge_reports(self, reports: list[dict[str, Any]],
                      sequence: ImageSequence) -> dict[str, Any]:
        self.objects = Counter()
        for part in reports:
            self.objects.update(part.get("objects", {}))
        return super().merge_reports(reports, sequence)
