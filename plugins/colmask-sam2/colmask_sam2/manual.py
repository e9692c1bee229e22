"""``manual-sam2``: the paper's interactive reference (Table A2, "Manually prompted SAM2.1").

A user prompts file (points with positive/negative labels on a few frames)
is propagated through the whole sequence with the SAM2.1 video predictor;
foreground = mask logits > 0, the union over objects. The file format is
in this plugin's README:

    {"objects": [{"id": 1, "frames": [
        {"image": "f0001.jpg", "points": [[x, y], ...], "labels": [1, 0, ...]},
        {"frame": 12, "points": [[x, y]], "labels": [1]}]}]}

``frames`` may also sit at the top level (one object, id 1). Labels: 1 =
positive (occluder), 0 = negative (not occluder). Points are (x, y) px of
the original image.
"""

from __future__ import annotations

import json
import tempfile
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
from colmask_sam2 import model as sam2_model
from colmask_sam2.geometry import check_points

#: accepted label spellings (JSON true/false hash like 1/0)
LABELS = {1: 1, 0: 0, "positive": 1, "negative": 0, "pos": 1, "neg": 0}


@dataclass(frozen=True)
class FramePrompt:
    """Clicks on one frame for one object: points [P x 2] float32 (x, y) px, labels [P] 1/0."""

    frame: int
    obj_id: int
    points: np.ndarray
    labels: np.ndarray


def _entry_frame(entry: dict, where: str, sequence: ImageSequence) -> int:
    if "image" in entry:
        try:
            return sequence.names.index(str(entry["image"]))
        except ValueError:
            raise ColmaskError(
                f"{where}: image {entry['image']!r} is not in {sequence.root}"
            ) from None
    frame = entry.get("frame")
    if isinstance(frame, bool) or not isinstance(frame, int):
        raise ColmaskError(f"{where}: needs \"image\" (a name) or \"frame\" (a 0-based index)")
    if not 0 <= frame < len(sequence):
        raise ColmaskError(f"{where}: frame {frame} outside 0..{len(sequence) - 1}")
    return frame


def read_prompts(path: str | Path, sequence: ImageSequence) -> list[FramePrompt]:
    """Parse and check a prompts file against ``sequence``; one FramePrompt per (frame, object).

    Several entries for the same frame and object are merged (SAM2 replaces
    a frame's clicks when given new ones). Every error names the file and entry.
    """
    path = Path(path)
    if not path.is_file():
        raise ColmaskError(f"prompts file not found: {path}")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ColmaskError(f"prompts file {path} is not valid JSON: {exc}") from exc
    if isinstance(data, dict) and "frames" in data:
        data = {"objects": [{"id": data.get("id", 1), "frames": data["frames"]}]}
    if not isinstance(data, dict) or not isinstance(data.get("objects"), list):
        raise ColmaskError(f"prompts file {path} needs a top-level \"frames\" or \"objects\" list")
    merged: dict[tuple[int, int], tuple[list, list]] = {}
    for i, obj in enumerate(data["objects"]):
        obj_id = obj.get("id", 1) if isinstance(obj, dict) else None
        if isinstance(obj_id, bool) or not isinstance(obj_id, int):
            raise ColmaskError(f"{path}: objects[{i}] needs an integer \"id\"")
        for j, entry in enumerate(obj.get("frames", [])):
            where = f"{path}: objects[{i}].frames[{j}]"
            if not isinstance(entry, dict):
                raise ColmaskError(f"{where}: must be an object")
            frame = _entry_frame(entry, where, sequence)
            points, labels = entry.get("points"), entry.get("labels")
            try:
                points = np.asarray(points, np.float32).reshape(-1, 2)
            except (TypeError, ValueError):
                raise ColmaskError(f"{where}: points must be a list of [x, y] pairs") from None
            if not isinstance(labels, list) or len(labels) != len(points) or not len(points):
                raise ColmaskError(f"{where}: needs as many labels as points (at least one)")
            try:
                labels = [LABELS[label] for label in labels]
            except (KeyError, TypeError):
                raise ColmaskError(f"{where}: labels are 1 (positive) or 0 (negative)") from None
            try:
                check_points(points, sequence.sizes[frame])
            except ValueError as exc:
                raise ColmaskError(f"{where}: {exc}") from None
            pts, lbl = merged.setdefault((frame, obj_id), ([], []))
            pts.extend(points.tolist())
            lbl.extend(labels)
    if not merged:
        raise ColmaskError(f"prompts file {path} has no prompted frame")
    return [
        FramePrompt(frame, obj_id, np.array(pts, np.float32), np.array(lbl, np.int32))
        for (frame, obj_id), (pts, lbl) in sorted(merged.items())
    ]


def write_frames(sequence: ImageSequence, folder: Path, quality: int = 95) -> None:
    """The video predictor reads a folder of ``<int>.jpg`` frames: write them there."""
    for index in range(len(sequence)):
        bgr = cv2.cvtColor(sequence.read(index), cv2.COLOR_RGB2BGR)
        path = folder / f"{index:06d}.jpg"
        if not cv2.imwrite(str(path), bgr, [cv2.IMWRITE_JPEG_QUALITY, quality]):
            raise ColmaskError(f"could not write a temporary frame into {folder}")


class ManualSam2Segmenter(Segmenter):
    """User clicks on a few frames -> SAM2.1 video propagation -> occluder masks."""

    name = "manual-sam2"
    description = "user prompts file propagated by the SAM2.1 video predictor (needs a checkpoint)"
    postprocess = POSTPROCESS_PRESETS["manual-sam2"]

    @dataclass(frozen=True, kw_only=True)
    class Options:
        prompts: Path | None = option(None, "the user prompts file (JSON, see README; required)")
        checkpoint: Path | None = option(None, "local SAM2.1 checkpoint (required)")
        config: str = option(sam2_model.DEFAULT_CONFIG, "model size: t, s, b+ or l (Table A2: l)")
        device: str | None = option(None, "cpu / cuda (default cuda when present)")
        offload_video_to_cpu: bool = option(True, "keep decoded frames in RAM, not GPU memory")
        jpeg_quality: int = option(95, "of the temporary frames the video predictor reads")

    def __init__(self, options: Options | None = None, /, **overrides: Any) -> None:
        super().__init__(options, **overrides)
        o = self.options
        prompts, checkpoint, config, device = o.prompts, o.checkpoint, o.config, o.device
        offload_video_to_cpu, jpeg_quality = o.offload_video_to_cpu, o.jpeg_quality
        if prompts is None:
            raise ColmaskError("manual-sam2 needs a prompts file: --option prompts=FILE.json")
        self.prompts_path = Path(prompts)
        if not self.prompts_path.is_file():
            raise ColmaskError(f"prompts file not found: {self.prompts_path}")
        self.config_name = sam2_model.resolve_config(config)
        self.checkpoint = sam2_model.checkpoint_path(checkpoint, self.config_name)
        self.device = sam2_model.resolve_device(device)
        self.offload_video_to_cpu, self.jpeg_quality = offload_video_to_cpu, jpeg_quality
        self._report: dict[str, Any] = {}

    def propagate(self, sequence: ImageSequence, prompts: list[FramePrompt]) -> Iterator[tuple]:
        """(index, occluder [H x W] bool) for every frame, in sequence order."""
        import torch

        predictor = sam2_model.build(self.config_name, self.checkpoint, self.device, video=True)
        first = min(p.frame for p in prompts)
        with tempfile.TemporaryDirectory(prefix="colmask-sam2-") as tmp, torch.inference_mode():
            write_frames(sequence, Path(tmp), self.jpeg_quality)
            state = predictor.init_state(
                video_path=tmp, offload_video_to_cpu=self.offload_video_to_cpu
            )
            for p in prompts:
                predictor.add_new_points_or_box(
                    state, frame_idx=p.frame, obj_id=p.obj_id, points=p.points, labels=p.labels
                )
            # frames before the first prompt come from a reverse pass, run first so
            # that the forward pass can yield every frame in order as it goes
            earlier: dict[int, np.ndarray] = {}
            if first > 0:
                for index, _, logits in predictor.propagate_in_video(
                    state, start_frame_idx=first, reverse=True
                ):
                    if index < first:
                        earlier[index] = np.packbits((logits > 0).any(0)[0].cpu().numpy())
            height, width = sequence.sizes[0][1], sequence.sizes[0][0]
            for index in range(first):
                yield index, np.unpackbits(earlier.pop(index), count=height * width).reshape(
                    height, width
                ).astype(bool)
            for index, _, logits in predictor.propagate_in_video(state, start_frame_idx=first):
                yield index, (logits > 0).any(0)[0].cpu().numpy()

    def segment(self, sequence: ImageSequence) -> Iterator[Segmentation]:
        _ = sequence.size  # the video predictor needs one frame size (raises for mixed sizes)
        prompts = read_prompts(self.prompts_path, sequence)
        clicks = {}
        for p in prompts:
            clicks.setdefault(p.frame, []).append(p.points[p.labels == 1])
        self._report = {
            "prompt_frames": len({p.frame for p in prompts}),
            "objects": len({p.obj_id for p in prompts}),
            "positive_points": int(sum((p.labels == 1).sum() for p in prompts)),
            "negative_points": int(sum((p.labels == 0).sum() for p in prompts)),
        }
        for index, occluder in self.propagate(sequence, prompts):
            points = np.concatenate(clicks.get(index, [np.zeros((0, 2), np.float32)]))
            yield Segmentation(index, occluder, prompts=points, info={"prompted": index in clicks})

    def report(self) -> dict[str, Any]:
        return {
            "sam2": {
                "config": self.config_name,
                "checkpoint": str(self.checkpoint),
                "device": self.device,
                "prompts_file": str(self.prompts_path),
                **self._report,
            }
        }
