"""``geometry-sam2``: the paper's automatic path (section 3.2.3).

Geometric anomaly prompts (``colmask.masks.segmenters.geometry.prompts``: temporal pairs, MAGSAC,
grid-aggregated epipolar outliers) go into the SAM2.1 image predictor as
positive foreground points, and SAM2 returns one binary mask per image
(logits > 0). An image without prompts gets an empty mask. Clean-up,
screening and the border are the caller's (``colmask.masks.generate.generate``).
"""

from __future__ import annotations

import dataclasses
import json
import typing
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from colmask.errors import ColmaskError
from colmask.images import ImageSequence
from colmask.interfaces import Segmentation, Segmenter, option
from colmask.masks.postprocess import PRESETS as POSTPROCESS_PRESETS
from colmask_sam2 import model as sam2_model

PROMPT_MODES = ("joint", "per-point")


def check_points(points: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """[P x 2] float32 (x, y) px inside an image of ``size`` = (width, height)."""
    points = np.asarray(points, np.float32).reshape(-1, 2)
    width, height = size
    outside = (points[:, 0] < -0.5) | (points[:, 0] > width - 0.5)
    outside |= (points[:, 1] < -0.5) | (points[:, 1] > height - 0.5)
    if outside.any():
        raise ValueError(f"prompt points outside the {width}x{height} image: {points[outside]}")
    return points


def _options() -> type:
    """Its own options, then every PromptOptions field (None = the preset's value), e.g.
    grid=false for the no-grid ablation."""
    from colmask.masks.segmenters.geometry import prompts

    own = [
        ("checkpoint", Path | None, option(None, "local SAM2.1 checkpoint (required)")),
        ("config", str, option(sam2_model.DEFAULT_CONFIG, "t, s, b+ or l (paper: l, Table A1)")),
        ("device", str | None, option(None, "cpu / cuda (default cuda when present)")),
        ("matcher", str, option("sift", "the prompts' matcher (colmask plugins: sift, ...)")),
        ("matcher_options", dict[str, Any] | str | None,
         option(None, "the matcher's options, a dict or a JSON object")),
        ("preset", str, option("paper", "geometry.prompts.PRESETS name (paper = Table A1)")),
        ("prompt_mode", str, option(
            "joint", "joint: all points -> one mask (paper); per-point: union")),
    ]
    hints = typing.get_type_hints(prompts.PromptOptions)
    extra = [(f.name, hints[f.name] | None, option(None, f"PromptOptions.{f.name} (None: the "
                                                         "preset's)"))
             for f in dataclasses.fields(prompts.PromptOptions)]
    return dataclasses.make_dataclass("Options", own + extra, frozen=True, kw_only=True)


class GeometrySam2Segmenter(Segmenter):
    """Geometric anomaly prompts -> SAM2.1 image predictor -> occluder masks."""

    name = "geometry-sam2"
    description = "geometric anomaly prompts as positive points into SAM2.1 (paper; checkpoint)"
    postprocess = POSTPROCESS_PRESETS["paper"]

    Options = _options()

    def __init__(self, options: Any = None, /, **overrides: Any) -> None:
        from colmask.masks.segmenters.geometry import prompts

        fields = [f.name for f in dataclasses.fields(prompts.PromptOptions)]
        unknown = set(overrides) - {f.name for f in dataclasses.fields(self.Options)}
        if unknown:  # from Python; plugins.create names the valid options itself
            raise ColmaskError(
                f"segmenter {self.name!r} does not take option(s) {', '.join(sorted(unknown))}; "
                f"prompt options are: {', '.join(sorted(fields))}"
            )
        super().__init__(options, **overrides)
        o = self.options
        checkpoint, config, device, matcher = o.checkpoint, o.config, o.device, o.matcher
        matcher_options, preset, prompt_mode = o.matcher_options, o.preset, o.prompt_mode
        prompt_overrides = {k: getattr(o, k) for k in fields if getattr(o, k) is not None}
        if prompt_mode not in PROMPT_MODES:
            raise ColmaskError(f"prompt_mode must be one of {', '.join(PROMPT_MODES)}")
        self.config_name = sam2_model.resolve_config(config)
        self.checkpoint = checkpoint
        self.device = sam2_model.resolve_device(device)
        self.prompt_mode = prompt_mode
        if isinstance(matcher_options, str):  # from the CLI: --option matcher_options='{...}'
            try:
                matcher_options = json.loads(matcher_options)
            except json.JSONDecodeError as exc:
                raise ColmaskError(f"matcher_options is not a JSON object: {exc}") from exc
        if not isinstance(matcher_options, dict | None):
            raise ColmaskError("matcher_options must be a JSON object of matcher options")
        self.matcher_name, self.matcher_options = matcher, dict(matcher_options or {})
        self.preset, self.prompt_overrides = preset, prompt_overrides
        # the checkpoint is checked now, so a bad path fails before any matching
        sam2_model.checkpoint_path(checkpoint, self.config_name)
        if prompt_overrides:
            self.prompt_options()  # unknown prompt options fail here too
        self._predictor = None
        self._counts: Counter[str] = Counter()
        self._pairs: Counter[str] = Counter()
        self._warnings: Counter[str] = Counter()

    @property
    def predictor(self):
        """``SAM2ImagePredictor`` around the checkpoint's model, built on first use."""
        if self._predictor is None:
            from sam2.sam2_image_predictor import SAM2ImagePredictor

            model = sam2_model.build(self.config_name, self.checkpoint, self.device)
            self._predictor = SAM2ImagePredictor(model, mask_threshold=0.0)
        return self._predictor

    def prompt_options(self):
        from colmask.masks.segmenters.geometry import prompts

        if self.preset not in prompts.PRESETS:
            raise ColmaskError(
                f"unknown prompt preset {self.preset!r}; valid: {', '.join(prompts.PRESETS)}"
            )
        base = prompts.PRESETS[self.preset]
        fields = {f.name for f in dataclasses.fields(base)}
        unknown = set(self.prompt_overrides) - fields
        if unknown:
            raise ColmaskError(
                f"segmenter {self.name!r} does not take option(s) {', '.join(sorted(unknown))}; "
                f"prompt options are: {', '.join(sorted(fields))}"
            )
        return dataclasses.replace(base, **self.prompt_overrides)

    def segment_image(self, image: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, dict]:
        """One RGB [H x W x 3] uint8 image and [P x 2] (x, y) px positive points -> mask, info.

        mask: [H x W] bool, True = occluder; empty without points.
        """
        height, width = image.shape[:2]
        points = check_points(points, (width, height))
        if not len(points):
            return np.zeros((height, width), bool), {"sam2_scores": []}
        import torch

        predictor = self.predictor
        with torch.inference_mode():
            predictor.set_image(image)
            if self.prompt_mode == "joint":
                # several points on one object: SAM's advice is a single output mask
                masks, scores, _ = predictor.predict(
                    point_coords=points, point_labels=np.ones(len(points), np.int32),
                    multimask_output=False,
                )
                occluder, kept = masks[0] > 0.5, scores[:1]
            else:
                occluder, kept = np.zeros((height, width), bool), []
                for point in points:
                    masks, scores, _ = predictor.predict(
                        point_coords=point[None], point_labels=np.ones(1, np.int32),
                        multimask_output=True,
                    )
                    best = int(np.argmax(scores))
                    occluder |= masks[best] > 0.5
                    kept.append(scores[best])
        return occluder, {"sam2_scores": [round(float(s), 4) for s in kept]}

    def segment(self, sequence: ImageSequence) -> Iterator[Segmentation]:
        from colmask import plugins
        from colmask.masks.segmenters.geometry.prompts import sequence_prompts

        options = self.prompt_options()
        matcher = plugins.create("matcher", self.matcher_name, **self.matcher_options)
        for found in sequence_prompts(sequence, matcher, options):
            width, height = sequence.sizes[found.index]
            # a keypoint rescaled to full resolution may land a hair outside the frame
            points = np.clip(np.asarray(found.points, np.float32).reshape(-1, 2), 0,
                             [width - 1, height - 1])
            occluder, info = self.segment_image(sequence.read(found.index), points)
            self._record(found)
            yield Segmentation(found.index, occluder, prompts=points, info={**found.info, **info})

    def _record(self, found) -> None:
        """Counts for the report: images, pair verdicts (each pair once), prompt warnings."""
        self._counts["images"] += 1
        self._counts["images_without_prompts"] += not len(found.points)
        for stats in found.info.get("pairs", []):
            if stats.get("pair", [None])[0] == found.index:
                self._pairs[str(stats.get("status", "unknown"))] += 1
        for key in found.info.get("warnings", []):
            self._warnings[key.split(": ")[-1]] += 1
        if not len(found.points):
            self._warnings["no_prompts"] += 1

    def report(self) -> dict[str, Any]:
        return {
            "warnings": dict(self._warnings),
            "pairs": dict(self._pairs),
            "sam2": {
                "config": self.config_name,
                "checkpoint": str(self.checkpoint),
                "device": self.device,
                "prompt_mode": self.prompt_mode,
                "matcher": self.matcher_name,
                **self._counts,
            }
        }
