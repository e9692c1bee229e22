"""``text-prompt``: the paper's open-vocabulary baseline (section 4.5, Table A2).

Two backends, both transformers models loaded with ``from_pretrained`` from
local folders (``HF_HUB_OFFLINE=1``, ``local_files_only``):

- ``sam3``: ``Sam3Model`` + ``Sam3Processor`` (the paper's SAM3 text prompt;
  needs torchvision). Table A2: concept confidence 0.05, mask threshold 0.5,
  input resized to 1008 x 1008 by the processor, output at the original size.
- ``grounding-sam``: GroundingDINO boxes for the prompt, each box segmented
  by SAM (v1); for installs without torchvision. Box / text thresholds are
  GroundingDINO's usual 0.35 / 0.25 (not in the paper).

The occluder is the union of the instance masks. Clean-up is Table A2's
(``colmask.masks.postprocess.PRESETS["text-prompt"]``), applied by the caller.
"""

from __future__ import annotations

import importlib.util
import json
import os
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from colmask.errors import ColmaskError
from colmask.images import ImageSequence
from colmask.interfaces import Segmentation, Segmenter, option
from colmask.masks.postprocess import PRESETS as POSTPROCESS_PRESETS

BACKENDS = ("auto", "sam3", "grounding-sam")


def has_torchvision() -> bool:
    return importlib.util.find_spec("torchvision") is not None


def import_transformers():
    """transformers, with the hub switched off before it is first imported."""
    os.environ["HF_HUB_OFFLINE"] = "1"
    os.environ["TRANSFORMERS_OFFLINE"] = "1"
    try:
        import transformers
    except ImportError as exc:
        raise ImportError(
            f"text-prompt needs transformers ({exc}): pip install ./plugins/colmask-text "
            "(it brings transformers)"
        ) from exc
    return transformers


def model_folder(path: str | Path | None, expected: str, option: str) -> Path:
    """A local transformers folder whose config.json says ``model_type == expected``."""
    if path is None:
        raise ColmaskError(f"text-prompt needs a local {expected} model folder: {option}")
    path = Path(path).expanduser()
    config = path / "config.json"
    if not config.is_file():
        raise ColmaskError(
            f"{path} is not a transformers model folder (no config.json); expected {expected} "
            "saved with save_pretrained (colmask never downloads models)"
        )
    try:
        model_type = json.loads(config.read_text()).get("model_type")
    except json.JSONDecodeError as exc:
        raise ColmaskError(f"{config} is not valid JSON: {exc}") from exc
    if model_type != expected:
        raise ColmaskError(f"{path} holds a {model_type!r} model, expected {expected!r}")
    return path


def grounding_text(prompt: str) -> str:
    """GroundingDINO wants lower case phrases each ending in a period: ``"hook. cable."``."""
    phrases = [p.strip().lower() for p in prompt.replace(",", ".").split(".") if p.strip()]
    if not phrases:
        raise ColmaskError("the text prompt is empty")
    return " ".join(f"{p}." for p in phrases)


class TextPromptSegmenter(Segmenter):
    """Open-vocabulary instance masks for a text prompt, their union as occluder."""

    name = "text-prompt"
    description = "text prompt (default 'hook') via SAM3, or GroundingDINO + SAM (local models)"
    postprocess = POSTPROCESS_PRESETS["text-prompt"]

    @dataclass(frozen=True, kw_only=True)
    class Options:
        prompt: str = option("hook", "the open-vocabulary concept (Table A2)")
        checkpoint: Path | None = option(None, "SAM3 folder (Sam3Model + Sam3Processor)")
        detector: Path | None = option(None, "GroundingDINO folder (model + processor)")
        sam: Path | None = option(None, "SAM v1 folder (SamModel + SamProcessor)")
        backend: str = option(
            "auto", "auto: sam3 with torchvision and a checkpoint, else grounding")
        threshold: float = option(0.05, "SAM3 concept confidence (Table A2)")
        mask_threshold: float = option(0.5, "SAM3 mask probability threshold (Table A2)")
        box_threshold: float = option(0.35, "GroundingDINO box score (its usual default)")
        text_threshold: float = option(0.25, "GroundingDINO phrase score (its usual default)")
        device: str | None = option(None, "cpu / cuda; default cuda when present")

    def __init__(self, options: Options | None = None, /, **overrides: Any) -> None:
        super().__init__(options, **overrides)
        o = self.options
        prompt, checkpoint, detector = o.prompt, o.checkpoint, o.detector
        sam, backend, threshold = o.sam, o.backend, o.threshold
        mask_threshold, box_threshold = o.mask_threshold, o.box_threshold
        text_threshold, device = o.text_threshold, o.device
        if backend not in BACKENDS:
            raise ColmaskError(
                f"unknown text-prompt backend {backend!r}; valid: {', '.join(BACKENDS)}"
            )
        if not prompt.strip():
            raise ColmaskError("the text prompt is empty")
        if backend == "auto":
            if checkpoint is not None and has_torchvision():
                backend = "sam3"
            elif detector is not None or sam is not None:
                backend = "grounding-sam"
            elif checkpoint is not None:
                raise ColmaskError(
                    "SAM3 needs torchvision, which is not installed: install it, or pass "
                    "--option detector=GROUNDING_DINO_DIR --option sam=SAM_DIR"
                )
            else:
                raise ColmaskError(
                    "text-prompt needs local models: --checkpoint SAM3_DIR, or "
                    "--option detector=GROUNDING_DINO_DIR --option sam=SAM_DIR"
                )
        if backend == "sam3" and not has_torchvision():
            raise ColmaskError("the sam3 backend needs torchvision: pip install torchvision")
        import torch

        if device is None:
            device = "cuda" if torch.cuda.is_available() else "cpu"
        elif str(device).startswith("cuda") and not torch.cuda.is_available():
            raise ColmaskError(f"device {device!r} requested but torch sees no CUDA device")
        self.backend, self.prompt, self.device = backend, prompt, torch.device(device)
        self.thresholds = {
            "threshold": threshold, "mask_threshold": mask_threshold,
            "box_threshold": box_threshold, "text_threshold": text_threshold,
        }
        transformers = import_transformers()
        if backend == "sam3":
            folder = model_folder(checkpoint, "sam3", "--checkpoint DIR")
            self.folders = {"sam3": folder}
            self.model = self._load(transformers.Sam3Model, folder)
            self.processor = self._load(transformers.Sam3Processor, folder)
        else:
            det = model_folder(detector, "grounding-dino", "--option detector=DIR")
            seg = model_folder(sam, "sam", "--option sam=DIR")
            self.folders = {"detector": det, "sam": seg}
            self.detector = self._load(transformers.GroundingDinoForObjectDetection, det)
            self.detector_processor = self._load(transformers.GroundingDinoProcessor, det)
            self.sam = self._load(transformers.SamModel, seg)
            self.sam_processor = self._load(transformers.SamProcessor, seg)
        self._counts: Counter[str] = Counter()

    def _load(self, cls, folder: Path):
        try:
            loaded = cls.from_pretrained(folder, local_files_only=True)
        except (OSError, ValueError) as exc:
            raise ColmaskError(f"cannot load {cls.__name__} from {folder}: {exc}") from exc
        if hasattr(loaded, "eval"):
            loaded = loaded.to(self.device).eval()
        return loaded

    def _inputs(self, batch):
        return {k: v.to(self.device) if hasattr(v, "to") else v for k, v in batch.items()}

    def instances_sam3(self, image: np.ndarray) -> np.ndarray:
        """[N x H x W] bool instance masks of ``self.prompt`` in an RGB uint8 image."""
        height, width = image.shape[:2]
        inputs = self._inputs(self.processor(images=image, text=self.prompt, return_tensors="pt"))
        outputs = self.model(**inputs)
        (found,) = self.processor.post_process_instance_segmentation(
            outputs, threshold=self.thresholds["threshold"],
            mask_threshold=self.thresholds["mask_threshold"], target_sizes=[(height, width)],
        )
        return found["masks"].bool().cpu().numpy().reshape(-1, height, width)

    def instances_grounding_sam(self, image: np.ndarray) -> np.ndarray:
        """GroundingDINO boxes for the prompt, one SAM mask per box: [N x H x W] bool."""
        height, width = image.shape[:2]
        inputs = self._inputs(self.detector_processor(
            images=image, text=grounding_text(self.prompt), return_tensors="pt"
        ))
        outputs = self.detector(**inputs)
        (found,) = self.detector_processor.post_process_grounded_object_detection(
            outputs, inputs["input_ids"], threshold=self.thresholds["box_threshold"],
            text_threshold=self.thresholds["text_threshold"], target_sizes=[(height, width)],
        )
        boxes = found["boxes"].float().cpu()
        if not len(boxes):
            return np.zeros((0, height, width), bool)
        sam_inputs = self.sam_processor(images=image, input_boxes=[boxes.tolist()],
                                        return_tensors="pt")
        predicted = self.sam(**self._inputs(sam_inputs), multimask_output=False)
        (masks,) = self.sam_processor.image_processor.post_process_masks(
            predicted.pred_masks.cpu(), sam_inputs["original_sizes"],
            sam_inputs["reshaped_input_sizes"],
        )
        return masks.bool().numpy().reshape(-1, height, width)

    def segment_image(self, image: np.ndarray) -> tuple[np.ndarray, int]:
        """The union of the instance masks ([H x W] bool) and the number of instances."""
        import torch

        with torch.inference_mode():
            if self.backend == "sam3":
                instances = self.instances_sam3(image)
            else:
                instances = self.instances_grounding_sam(image)
        if not len(instances):
            return np.zeros(image.shape[:2], bool), 0
        return instances.any(axis=0), len(instances)

    def segment(self, sequence: ImageSequence) -> Iterator[Segmentation]:
        for index in range(len(sequence)):
            occluder, n = self.segment_image(sequence.read(index))
            self._counts["images"] += 1
            self._counts["instances"] += n
            self._counts["images_without_instances"] += not n
            yield Segmentation(index, occluder, info={"instances": n})

    def report(self) -> dict[str, Any]:
        return {
            "text_prompt": {
                "backend": self.backend,
                "prompt": self.prompt,
                "models": {k: str(v) for k, v in self.folders.items()},
                "device": str(self.device),
                **self.thresholds,
                **self._counts,
            }
        }
