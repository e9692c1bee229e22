"""The mask stage: image folder -> validity masks on disk (``colmask masks``).

segmenter -> clean-up -> degenerate screening -> merge with the common border
-> COLMAP (or OpenMVS) mask files, ``camera_mask.png``, ``prompts.json`` and
``masks_report.json``. A finished output folder is refused without
``overwrite``; an interrupted one is recomputed from the start, since the
stage is cheap next to SfM and a segmenter may need every neighbour's frame.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from colmask import plugins
from colmask.errors import ColmaskError
from colmask.files import finish_output, prepare_output, write_image, write_json
from colmask.images import ImageSequence, list_images
from colmask.io.mask_files import CAMERA_MASK, check_openmvs_names, mask_name, write_mask
from colmask.masks import postprocess
from colmask.progress import progress
from colmask.reports.timing import StageTimer

REPORT = "masks_report.json"
PROMPTS = "prompts.json"
SOFT = "soft"  # MASKS/soft/: 8-bit validity probabilities (--soft)


def make_segmenter(name: str, options: dict[str, Any] | None = None, preset: str | None = None):
    """The registered segmenter ``name`` built with ``options`` (None values are left at
    the segmenter's defaults); ``preset`` goes to a segmenter that declares one."""
    options = {k: v for k, v in (options or {}).items() if v is not None}
    if preset is not None and plugins.takes("segmenter", name, "preset"):
        options.setdefault("preset", preset)
    return plugins.create("segmenter", name, **options)


def border_mask(sequence: ImageSequence, threshold: int = postprocess.BORDER_THRESHOLD):
    """The sequence's common border, [H x W] bool, True = border."""
    return postprocess.common_border_mask(
        progress(sequence, desc="border mask", total=len(sequence)), threshold
    )


def write_soft(path: Path, result, border: np.ndarray, accepted: bool) -> Path:
    """One image's soft mask: round(255 x P(valid)), 0 on ``border``."""
    chance = result.probability if result.probability is not None else result.occluder
    if np.shape(chance) != border.shape:
        raise ColmaskError(f"segmenter returned a {np.shape(chance)} probability map for a "
                           f"{border.shape} image ({path.name})")
    occluder = np.clip(np.asarray(chance, np.float32), 0.0, 1.0) if accepted else 0.0
    valid = np.where(border, 0.0, 1.0 - occluder)
    path.parent.mkdir(exist_ok=True)
    return write_image(path, np.rint(255 * valid).astype(np.uint8))


def generate(
    images: str | Path,
    out: str | Path,
    *,
    segmenter: str = "geometry",
    segmenter_options: dict[str, Any] | None = None,
    preset: str = "paper",
    fmt: str = "colmap",
    overwrite: bool = False,
    border_threshold: int = postprocess.BORDER_THRESHOLD,
    soft: bool = False,
) -> Path:
    """Write a validity mask for every image of ``images`` into ``out``; returns ``out``.

    ``soft``: also ``out/soft/<mask name>``, the chance that each pixel is valid as 0-255
    (the segmenter's ``probability``, or its binary mask where it gives none; 0 on the
    border and wherever the screening rejected the mask's occluder as a whole, as there).

    The images share one size: the border mask and ``camera_mask.png`` are the sequence's,
    as COLMAP's ``camera_mask_path`` is (mixed sizes are refused by ``list_images``).
    """
    timer = StageTimer()
    sequence = list_images(images)
    width, height = sequence.size
    if fmt == "openmvs":
        check_openmvs_names(sequence.names)
    else:
        mask_name("x", fmt)  # validates fmt before any work
    seg = make_segmenter(segmenter, segmenter_options, preset)
    out = prepare_output(out, overwrite=overwrite, inputs=[images])

    with timer("border"):
        border = border_mask(sequence, border_threshold)
        write_mask(out / CAMERA_MASK, ~border)

    options = type(seg).postprocess
    per_image: list[dict[str, Any]] = []
    verdicts: Counter[str] = Counter()
    written = set()
    results = seg.segment(sequence)
    with timer("segmentation"):
        for result in progress(results, desc=f"masks ({segmenter})", total=len(sequence)):
            if result.occluder.shape != (height, width):
                raise ColmaskError(
                    f"segmenter {segmenter!r} returned a {result.occluder.shape[1]}x"
                    f"{result.occluder.shape[0]} mask for {sequence.names[result.index]} "
                    f"({width}x{height})"
                )
            occluder = postprocess.clean(result.occluder.astype(bool), options)
            verdict = postprocess.screen(occluder, border, options)
            verdicts[verdict.reason or "accepted"] += 1
            accepted = occluder if verdict.accepted else None
            valid = postprocess.validity_map(accepted, border)
            name = sequence.names[result.index]
            write_mask(out / mask_name(name, fmt), valid)
            if soft:
                write_soft(out / SOFT / mask_name(name, fmt), result, border, verdict.accepted)
            written.add(result.index)
            per_image.append({
                "image": name,
                "prompts": np.asarray(result.prompts, np.float32).round(2).tolist(),
                "screening": verdict.reason or "accepted",
                "foreground_ratio": round(float(accepted.mean()) if verdict.accepted else 0.0, 5),
                "raw_foreground_ratio": round(float(result.occluder.mean()), 5),
                **result.info,
            })
    missing = [sequence.names[i] for i in range(len(sequence)) if i not in written]
    if missing:
        shown = ", ".join(missing[:5])
        raise ColmaskError(f"segmenter {segmenter!r} produced no mask for: {shown}")

    seg_report = seg.report()
    write_json(out / PROMPTS, {"segmenter": segmenter, "images": per_image, **seg_report})
    write_json(out / REPORT, {
        "images": len(sequence),
        "seconds": timer.as_dict(),
        "prompts_per_image": float(np.mean([len(p["prompts"]) for p in per_image])),
        "mean_foreground_ratio": float(np.mean([p["foreground_ratio"] for p in per_image])),
        "segmenter": segmenter,
        "preset": preset,
        "format": fmt,
        "border_ratio": round(float(border.mean()), 5),
        "soft": soft,
        "screening": dict(verdicts),
        "warnings": seg_report.get("warnings", {}),
        # images the segmenter declined to judge (border-only masks), reasons in prompts.json
        "abstained": [p["image"] for p in per_image if p.get("abstained")],
    })
    finish_output(out)
    return out
