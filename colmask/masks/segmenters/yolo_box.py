"""``yolo-box``: the paper's explicit detector baseline (section 4.5, Table A2).

Every box that the detector keeps after its confidence cut and NMS is filled as
occluder; Table A2's post-processing is nothing more (``postprocess.PRESETS
["yolo-box"]``: the boxes as they are, merged with the common border by the mask
stage). Table A2's inference thresholds are the defaults: confidence 0.10, NMS IoU
0.70, ``max_det`` 300. The backend follows the checkpoint's suffix:

- ``.weights`` + ``config=NET.cfg``: Darknet YOLOv3 / YOLOv3-tiny, read by
  ``colmask.masks.segmenters.darknet`` and run in PyTorch (core only; OpenCV 5 no longer
  reads Darknet files). The official COCO YOLOv3-tiny weights are the real baseline
  the tests and benchmarks run (``benchmarks/get_yolov3_tiny.sh``);
- ``.onnx``: an exported YOLOv5/YOLOv8-style detector, run by OpenCV's DNN module;
- ``.pt``: Ultralytics YOLO (the paper's fine-tuned YOLOv8s), through the
  ``yolo-box-ultralytics`` segmenter of ``plugins/colmask-yolo`` (AGPL-3.0).

Weights always come from a local path; nothing is downloaded.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from colmask.errors import ColmaskError, UnknownComponentError
from colmask.images import ImageSequence
from colmask.interfaces import Segmentation, Segmenter, option
from colmask.masks.postprocess import PRESETS as POSTPROCESS_PRESETS

#: Darknet's coco.names, in class-id order (80; "_" stands for the space inside a name)
_DARKNET_COCO = (
    "person bicycle car motorbike aeroplane bus train truck boat traffic_light fire_hydrant "
    "stop_sign parking_meter bench bird cat dog horse sheep cow elephant bear zebra giraffe "
    "backpack umbrella handbag tie suitcase frisbee skis snowboard sports_ball kite "
    "baseball_bat baseball_glove skateboard surfboard tennis_racket bottle wine_glass cup "
    "fork knife spoon bowl banana apple sandwich orange broccoli carrot hot_dog pizza donut "
    "cake chair sofa pottedplant bed diningtable toilet tvmonitor laptop mouse remote "
    "keyboard cell_phone microwave oven toaster sink refrigerator book clock vase scissors "
    "teddy_bear hair_drier toothbrush"
)
COCO_NAMES = tuple(name.replace("_", " ") for name in _DARKNET_COCO.split())
#: Ultralytics' spelling of the Darknet COCO names that differ
ALIASES = {"motorcycle": "motorbike", "airplane": "aeroplane", "couch": "sofa",
           "potted plant": "pottedplant", "dining table": "diningtable", "tv": "tvmonitor"}
ULTRALYTICS = "yolo-box-ultralytics"  # the plugin's segmenter that runs .pt weights


def box_window(box, shape: tuple[int, int]) -> tuple[slice, slice] | None:
    """(rows, columns) of the pixels a (x0, y0, x1, y1) px box touches, clipped to an image
    of ``shape`` (pixel i spans [i, i + 1)); None when the box misses the image."""
    height, width = shape
    c0, r0 = max(0, math.floor(box[0])), max(0, math.floor(box[1]))
    c1, r1 = min(width, math.ceil(box[2])), min(height, math.ceil(box[3]))
    if c1 <= c0 or r1 <= r0:
        return None
    return slice(r0, r1), slice(c0, c1)


def fill_boxes(boxes_xyxy: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """[H x W] bool with every (x0, y0, x1, y1) px box filled, covering each touched pixel.

    Box corners are continuous coordinates (pixel i spans [i, i + 1)); a box is
    clipped to the image.
    """
    mask = np.zeros(shape, bool)
    for box in np.asarray(boxes_xyxy, np.float64).reshape(-1, 4):
        window = box_window(box, shape)
        if window is not None:
            mask[window] = True
    return mask


def box_segmentations(sequence: ImageSequence, detect, counts: Counter,
                      names: list[str] | None = None) -> Iterator[Segmentation]:
    """One :class:`Segmentation` per image from a box detector: ``detect(image)`` ->
    boxes [B x 4] (x0, y0, x1, y1) px, scores [B], class ids [B]; every box filled (the
    paper's YOLO-box baseline). ``counts`` gathers images, boxes and images without boxes;
    ``names`` adds each box's class name to the per-image info."""
    for index in range(len(sequence)):
        image = sequence.read(index)
        boxes, scores, classes = detect(image)
        counts["images"] += 1
        counts["boxes"] += len(boxes)
        counts["images_without_boxes"] += not len(boxes)
        info = {
            "boxes": boxes.round(1).tolist(),
            "box_scores": scores.round(4).tolist(),
            "box_classes": classes.tolist(),
        }
        if names is not None:
            info["box_names"] = [names[c] for c in classes]
        yield Segmentation(index, fill_boxes(boxes, image.shape[:2]), info=info)


def letterbox(image: np.ndarray, size_hw: tuple[int, int], fill: int):
    """``image`` [H x W x 3] scaled to fit ``size_hw`` with its aspect kept, padded centred.

    Returns the padded image, the scale and the (x, y) px offset: a point p of the
    padded image is (p - offset) / scale in the original.
    """
    h, w = image.shape[:2]
    scale = min(size_hw[0] / h, size_hw[1] / w)
    nh, nw = round(h * scale), round(w * scale)
    top, left = (size_hw[0] - nh) // 2, (size_hw[1] - nw) // 2
    out = np.full((*size_hw, 3), fill, np.uint8)
    out[top:top + nh, left:left + nw] = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA
                                                   if scale < 1 else cv2.INTER_LINEAR)
    return out, scale, np.array([left, top], np.float32)


def decode(rows: np.ndarray, objectness: bool, conf: float, iou: float, max_det: int,
           keep_classes: list[int] | None):
    """Detector rows ``[N x (4 [+ 1] + C)]`` (cx, cy, w, h px, [obj,] class scores) ->
    boxes [B x 4] (x0, y0, x1, y1 px), scores [B], class ids [B] after the confidence
    cut, the class filter and per-class NMS, best first, at most ``max_det``."""
    start = 5 if objectness else 4
    scores_all = rows[:, start:] * (rows[:, 4:5] if objectness else 1.0)
    classes = scores_all.argmax(1)
    scores = scores_all[np.arange(len(rows)), classes]
    keep = scores >= conf
    if keep_classes is not None:
        keep &= np.isin(classes, keep_classes)
    rows, scores, classes = rows[keep], scores[keep], classes[keep]
    xywh = np.stack([rows[:, 0] - rows[:, 2] / 2, rows[:, 1] - rows[:, 3] / 2,
                     rows[:, 2], rows[:, 3]], 1)
    if len(rows):
        picked = np.asarray(cv2.dnn.NMSBoxesBatched(
            xywh.tolist(), scores.tolist(), classes.tolist(), conf, iou), np.int64).reshape(-1)
        picked = picked[np.argsort(-scores[picked], kind="stable")][:max_det]
    else:
        picked = np.zeros(0, np.int64)
    boxes = xywh[picked].copy()
    boxes[:, 2:] += boxes[:, :2]
    return boxes.astype(np.float32), scores[picked].astype(np.float32), classes[picked]


class _Darknet:
    """A Darknet cfg + weights in PyTorch; rows with objectness."""

    objectness, fill = True, 127  # Darknet letterboxes with grey 0.5

    def __init__(self, weights: Path, config: Path, imgsz: int | None, device: str):
        import torch

        from colmask.masks.segmenters.darknet import DarknetModel, parse_cfg

        self.torch = torch
        model = DarknetModel(parse_cfg(config))
        model.load_weights(weights)
        self.model = model.eval().to(device)
        self.device = device
        self.size_hw = (imgsz, imgsz) if imgsz else model.input_hw
        self.classes = model.classes

    def __call__(self, padded: np.ndarray) -> np.ndarray:
        x = self.torch.from_numpy(padded).permute(2, 0, 1)[None].float().div(255)
        with self.torch.inference_mode():
            return self.model(x.to(self.device))[0].cpu().numpy()


class _Onnx:
    """An ONNX detector in OpenCV DNN: YOLOv8 layout ``[1 x (4 + C) x N]`` (no objectness)
    or YOLOv5 layout ``[1 x N x (5 + C)]``, boxes in input px."""

    fill = 114  # Ultralytics' letterbox grey

    def __init__(self, weights: Path, imgsz: int | None):
        try:
            self.net = cv2.dnn.readNetFromONNX(str(weights))
        except cv2.error as exc:
            raise ColmaskError(f"OpenCV cannot read the ONNX model {weights}: "
                               f"{str(exc).strip().splitlines()[-1]}") from exc
        self.weights = weights
        self.size_hw = (imgsz, imgsz) if imgsz else (640, 640)  # Ultralytics' export size
        self.objectness, self.classes = None, None

    def __call__(self, padded: np.ndarray) -> np.ndarray:
        blob = cv2.dnn.blobFromImage(padded, 1 / 255.0)  # padded is RGB already
        self.net.setInput(blob)
        try:
            out = np.asarray(self.net.forward())
        except cv2.error as exc:
            raise ColmaskError(f"ONNX model {self.weights} failed on a {self.size_hw[1]} x "
                               f"{self.size_hw[0]} input (pass --option imgsz=N, its export "
                               f"size): {str(exc).strip().splitlines()[-1]}") from exc
        if out.ndim != 3 or out.shape[0] != 1:
            raise ColmaskError(f"ONNX model {self.weights} gives a {out.shape} output, not a "
                               "YOLO [1 x (4 + C) x N] or [1 x N x (5 + C)] one")
        v8 = out.shape[1] < out.shape[2]  # channels first: YOLOv8; rows first: YOLOv5
        rows = out[0].T if v8 else out[0]
        self.objectness = not v8
        self.classes = rows.shape[1] - (4 if v8 else 5)
        return rows


class YoloBoxSegmenter(Segmenter):
    """Detector boxes -> filled occluder masks (Darknet/ONNX in the core, .pt via Ultralytics)."""

    name = "yolo-box"
    halo = 0  # each image on its own
    description = ("detector boxes filled as occluders: Darknet .weights+.cfg or .onnx "
                   "(core), .pt (plugins/colmask-yolo); local weights")
    postprocess = POSTPROCESS_PRESETS["yolo-box"]

    @dataclass(frozen=True, kw_only=True)
    class Options:
        checkpoint: Path | None = option(
            None, "local weights: .weights (with config=), .onnx or .pt (required)")
        config: Path | None = option(
            None, "Darknet .cfg (default: <checkpoint stem>.cfg beside it)")
        names: Path | None = option(
            None, "class names, one a line (default: coco.names beside the weights, else "
            "COCO's 80 for an 80-class model)")
        classes: str | int | list | None = option(
            None, "class names or ids to fill, \"person,car\" (None = all)")
        conf: float = option(0.10, "confidence threshold (Table A2: lowered from 0.25)")
        iou: float = option(0.70, "NMS IoU (Table A2)")
        max_det: int = option(300, "detections kept per image (Table A2)")
        imgsz: int | None = option(
            None, "square input size (default: the cfg's, 640 for ONNX, 1280 for .pt, Table "
            "A2)", unit="px")
        device: str | None = option(
            None, "cpu / cuda (default cuda when present; Darknet, .pt)")

    def __init__(self, options: Options | None = None, /, **overrides: Any) -> None:
        super().__init__(options, **overrides)
        o = self.options
        checkpoint, config, names, classes = o.checkpoint, o.config, o.names, o.classes
        conf, iou, max_det, imgsz, device = o.conf, o.iou, o.max_det, o.imgsz, o.device
        if checkpoint is None:
            raise ColmaskError(
                "yolo-box needs local weights: --checkpoint NET.weights --option config=NET.cfg "
                "(Darknet), NET.onnx, or NET.pt (Ultralytics); colmask never downloads weights")
        path = Path(checkpoint).expanduser()
        if not path.is_file():
            raise ColmaskError(f"yolo-box weights not found: {path}")
        if not 0.0 <= conf <= 1.0 or not 0.0 <= iou <= 1.0:
            raise ColmaskError(f"conf and iou must be in [0, 1], got {conf} and {iou}")
        if imgsz is not None and (int(imgsz) <= 0 or int(imgsz) % 32):
            raise ColmaskError(f"imgsz must be a positive multiple of 32, got {imgsz}")
        suffix = path.suffix.lower()
        self.checkpoint = path
        self.settings = {"conf": conf, "iou": iou, "max_det": max_det}
        self._counts: Counter[str] = Counter()
        self.delegate: Segmenter | None = None
        if suffix == ".pt":
            if config is not None or names is not None:
                raise ColmaskError("config= and names= are for Darknet/ONNX weights; a .pt "
                                   "checkpoint carries its own")
            self.backend_name = "ultralytics"
            self.delegate = _ultralytics(path, classes=classes, conf=conf, iou=iou,
                                         max_det=max_det, imgsz=imgsz or 1280, device=device)
            return
        if suffix == ".weights":
            config_path = Path(config).expanduser() if config else path.with_suffix(".cfg")
            if not config_path.is_file():
                raise ColmaskError(
                    f"Darknet weights need their network cfg: --option config=PATH.cfg "
                    f"({config_path} not found)")
            self.backend_name, self.config = "darknet", config_path
            self.backend = _Darknet(path, config_path, imgsz, _torch_device(device))
            self.n_classes = self.backend.classes
        elif suffix == ".onnx":
            if config is not None:
                raise ColmaskError("config= is for Darknet .weights; an .onnx file is complete")
            self.backend_name, self.config = "opencv-onnx", None
            self.backend = _Onnx(path, imgsz)
            self.n_classes = None
        else:
            raise ColmaskError(f"yolo-box does not know weights of type {suffix or path.name!r}:"
                               " use .weights (+ config=.cfg), .onnx or .pt")
        self.names = self._names(names)
        self._default_names = names is None and not self.checkpoint.with_name(
            "coco.names").is_file()
        self.class_ids = None if classes in (None, "") else self._class_ids(classes)

    def _names(self, names) -> list[str] | None:
        path = Path(names).expanduser() if names else self.checkpoint.with_name("coco.names")
        if path.is_file():
            found = [line.strip() for line in path.read_text().splitlines() if line.strip()]
            if self.n_classes is not None and len(found) != self.n_classes:
                raise ColmaskError(f"{path} names {len(found)} classes, the model has "
                                   f"{self.n_classes}")
            return found
        if names:
            raise ColmaskError(f"class names file not found: {path}")
        if self.n_classes in (None, len(COCO_NAMES)):
            return list(COCO_NAMES)  # the ONNX class count shows only at the first image
        return [f"class{i}" for i in range(self.n_classes)]

    def _class_ids(self, classes) -> list[int]:
        by_name = {n.lower(): i for i, n in enumerate(self.names)}
        items = classes.split(",") if isinstance(classes, str) else (
            list(classes) if isinstance(classes, (list, tuple)) else [classes])
        ids = []
        for item in items:
            key = str(item).strip().lower()
            key = key if key in by_name else ALIASES.get(key, key)
            if key in by_name:
                ids.append(by_name[key])
            elif key.isdigit() and int(key) < len(self.names):
                ids.append(int(key))
            else:
                raise ColmaskError(f"class {str(item).strip()!r} is not one of the model's "
                                   f"{len(self.names)}: {', '.join(self.names[:20])}, ...")
        return sorted(set(ids))

    def detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Boxes [B x 4] float32 (x0, y0, x1, y1) px in ``image``, confidences [B], class ids
        [B], for an [H x W x 3] uint8 RGB image."""
        if self.delegate is not None:
            return self.delegate.detect(image)
        padded, scale, offset = letterbox(image, self.backend.size_hw, self.backend.fill)
        rows = self.backend(padded)
        if self.backend.classes != len(self.names):
            if not self._default_names or self.class_ids is not None:
                raise ColmaskError(f"the model has {self.backend.classes} classes but "
                                   f"{len(self.names)} names (pass --option names=FILE)")
            self.names = [f"class{i}" for i in range(self.backend.classes)]
        boxes, scores, classes = decode(rows, self.backend.objectness, max_det=
                                        self.settings["max_det"], conf=self.settings["conf"],
                                        iou=self.settings["iou"], keep_classes=self.class_ids)
        boxes = (boxes - np.tile(offset, 2)) / scale
        h, w = image.shape[:2]
        boxes = np.clip(boxes, 0, [w, h, w, h]).astype(np.float32)
        return boxes, scores, classes.astype(np.int64)

    def segment(self, sequence: ImageSequence) -> Iterator[Segmentation]:
        if self.delegate is not None:
            yield from self.delegate.segment(sequence)
            return
        yield from box_segmentations(sequence, self.detect, self._counts, self.names)

    def report(self) -> dict[str, Any]:
        if self.delegate is not None:
            out = self.delegate.report()
            out.setdefault("yolo", {})["backend"] = self.backend_name
            return out
        return {
            "yolo": {
                "backend": self.backend_name,
                "checkpoint": str(self.checkpoint),
                "config": None if self.config is None else str(self.config),
                "input_hw": list(self.backend.size_hw),
                "classes": None if self.class_ids is None
                else [self.names[i] for i in self.class_ids],
                **self.settings,
                **self._counts,
            }
        }


def _torch_device(device: str | None) -> str:
    import torch

    if device is None:
        return "cuda" if torch.cuda.is_available() else "cpu"
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise ColmaskError(f"device {device!r} requested but torch sees no CUDA device")
    return str(device)


def _ultralytics(path: Path, **options) -> Segmenter:
    """The plugin's Ultralytics segmenter for a .pt checkpoint; one line if it is absent."""
    from colmask import plugins

    try:
        plugins.get("segmenter", ULTRALYTICS)
    except UnknownComponentError:
        raise ColmaskError(
            f"{path.name}: .pt weights run on Ultralytics, which is not installed: pip install "
            "./plugins/colmask-yolo (or pass Darknet .weights or an .onnx export)"
        ) from None
    try:
        return plugins.create("segmenter", ULTRALYTICS, checkpoint=path, **options)
    except ImportError as exc:  # the plugin is installed, Ultralytics is not
        raise ColmaskError(str(exc)) from exc
