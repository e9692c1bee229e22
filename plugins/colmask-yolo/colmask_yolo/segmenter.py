"""``yolo-box-ultralytics``: the paper's explicit detector baseline on Ultralytics YOLO
(section 4.5, Table A2). The core ``yolo-box`` sends ``.pt`` checkpoints here; it runs
Darknet and ONNX weights itself (``colmask.masks.segmenters.yolo_box``).

Every box that Ultralytics YOLO keeps after its confidence cut and NMS is
filled as occluder. Table A2's inference settings are the defaults:
confidence 0.10, NMS IoU 0.70, ``max_det`` 300, the original frame
letterboxed to ``imgsz`` 1280. Weights come from a local ``.pt`` file (the
paper fine-tuned YOLOv8s on 471 SAM2.1 pseudo-labelled frames; ``colmask
export-yolo`` writes such a dataset from any colmask masks).

Ultralytics probes the network and writes a settings file under the home
folder at import; ``import_ultralytics`` sets ``YOLO_OFFLINE=1`` and a private
temporary ``YOLO_CONFIG_DIR`` first, so neither happens.
"""

from __future__ import annotations

import os
import sys
import tempfile
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from colmask.errors import ColmaskError
from colmask.images import ImageSequence
from colmask.interfaces import Segmentation, Segmenter, option
from colmask.masks.postprocess import PRESETS as POSTPROCESS_PRESETS
from colmask.masks.segmenters.yolo_box import box_segmentations, fill_boxes

__all__ = ["YoloBoxSegmenter", "fill_boxes", "import_ultralytics"]


def import_ultralytics():
    """``ultralytics.YOLO``, imported offline with settings in a private temporary folder."""
    if "ultralytics" not in sys.modules:
        os.environ.setdefault("YOLO_OFFLINE", "1")
        os.environ.setdefault("YOLO_CONFIG_DIR", tempfile.mkdtemp(prefix="colmask-yolo-"))
    try:
        from ultralytics import YOLO
    except ImportError as exc:
        raise ImportError(
            f"yolo-box needs Ultralytics ({exc}): pip install ./plugins/colmask-yolo "
            "(it brings Ultralytics)"
        ) from exc
    return YOLO


class YoloBoxSegmenter(Segmenter):
    """Ultralytics YOLO detections -> filled boxes -> occluder masks."""

    name = "yolo-box-ultralytics"  # colmask.masks.segmenters.yolo_box.ULTRALYTICS: .pt weights
    description = "Ultralytics YOLO boxes filled as occluders (AGPL-3.0; local .pt weights)"
    postprocess = POSTPROCESS_PRESETS["yolo-box"]

    @dataclass(frozen=True, kw_only=True)
    class Options:
        checkpoint: Path | None = option(None, "local YOLO .pt weights (required)")
        classes: str | int | list | None = option(
            None, "names or ids, \"hook,person\"; None = all")
        conf: float = option(0.10, "confidence threshold (Table A2: lowered from 0.25)")
        iou: float = option(0.70, "NMS IoU (Table A2)")
        max_det: int = option(300, "detections kept per image (Table A2)")
        imgsz: int = option(1280, "letterbox size of inference (Table A2; trained at 640)")
        device: str | None = option(None, "cpu / cuda / 0; default cuda when present")

    def __init__(self, options: Options | None = None, /, **overrides: Any) -> None:
        super().__init__(options, **overrides)
        o = self.options
        checkpoint, classes, conf = o.checkpoint, o.classes, o.conf
        iou, max_det, imgsz = o.iou, o.max_det, o.imgsz
        device = o.device
        if checkpoint is None:
            raise ColmaskError(
                "yolo-box needs local weights: --checkpoint PATH.pt (e.g. a YOLOv8s "
                "fine-tuned on `colmask export-yolo` data; colmask never downloads weights)"
            )
        path = Path(checkpoint).expanduser()
        # Ultralytics treats an unknown name as a hub model to download: check first
        if not path.is_file():
            raise ColmaskError(f"YOLO weights not found: {path}")
        if path.suffix in (".yaml", ".yml"):
            raise ColmaskError(f"{path} is a model definition, not weights (pass a .pt file)")
        if not 0.0 <= conf <= 1.0 or not 0.0 <= iou <= 1.0:
            raise ColmaskError(f"conf and iou must be in [0, 1], got {conf} and {iou}")
        import torch

        if device is None:
            device = "cuda" if torch.cuda.is_available() else "cpu"
        elif str(device).startswith("cuda") and not torch.cuda.is_available():
            raise ColmaskError(f"device {device!r} requested but torch sees no CUDA device")
        YOLO = import_ultralytics()
        try:
            self.model = YOLO(str(path), task="detect")
        except Exception as exc:
            raise ColmaskError(f"cannot load YOLO weights {path}: {exc}") from exc
        self.checkpoint, self.device = path, str(device)
        # Ultralytics names GPUs by index ("0"), not "cuda"
        self._device = str(device).removeprefix("cuda:").replace("cuda", "0")
        self.settings = {"conf": conf, "iou": iou, "max_det": max_det, "imgsz": imgsz}
        self.class_ids = self._class_ids(classes)
        self._counts: Counter[str] = Counter()

    def _class_ids(self, classes) -> list[int] | None:
        if classes is None or classes == "":
            return None
        names: dict[int, str] = dict(self.model.names)
        by_name = {v.lower(): k for k, v in names.items()}
        items = classes.split(",") if isinstance(classes, str) else (
            list(classes) if isinstance(classes, (list, tuple)) else [classes]
        )
        ids = []
        for item in items:
            key = str(item).strip()
            if key.lower() in by_name:
                ids.append(by_name[key.lower()])
            elif key.isdigit() and int(key) in names:
                ids.append(int(key))
            else:
                shown = ", ".join(f"{k}={v}" for k, v in list(names.items())[:20])
                raise ColmaskError(f"class {key!r} is not in {self.checkpoint}: {shown}")
        return sorted(set(ids))

    def detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Boxes [B x 4] float32 (x0, y0, x1, y1) px, confidences [B], class ids [B]."""
        bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)  # Ultralytics reads arrays as OpenCV BGR
        (result,) = self.model.predict(
            bgr, classes=self.class_ids, device=self._device, verbose=False, **self.settings
        )
        boxes = result.boxes
        return (
            boxes.xyxy.cpu().numpy().astype(np.float32).reshape(-1, 4),
            boxes.conf.cpu().numpy().astype(np.float32).reshape(-1),
            boxes.cls.cpu().numpy().astype(np.int64).reshape(-1),
        )

    def segment(self, sequence: ImageSequence) -> Iterator[Segmentation]:
        yield from box_segmentations(sequence, self.detect, self._counts)

    def report(self) -> dict[str, Any]:
        names = dict(self.model.names)
        return {
            "yolo": {
                "checkpoint": str(self.checkpoint),
                "device": self.device,
                "classes": None if self.class_ids is None else [names[i] for i in self.class_ids],
                **self.settings,
                **self._counts,
            }
        }
