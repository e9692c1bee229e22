"""The mask stage: image folder -> validity masks on disk (``colmask masks``).

segmenter -> clean-up -> degenerate screening -> merge with the common border
-> COLMAP (or OpenMVS) mask files, ``camera_mask.png``, ``prompts.json`` and
``masks_report.json``. A finished output folder is refused without
``overwrite``; an interrupted one is recomputed from the start, since the
stage is cheap next to SfM and a segmenter may need every neighbour's frame.

With a ``scheduler`` (colmask.executors) the sequence is cut into windows of core frames
plus the segmenter's read-only halo (colmask.masks.windows), one task each; a task reads
its frames from their paths, writes its core frames' masks (atomically, so a rerun task
rewrites the same bytes) and returns their ``prompts.json`` records and the segmenter's
report, which this process merges (docs/scale-out.md, "Masks").
"""

from __future__ import annotations

import time
from collections import Counter
from concurrent.futures import as_completed
from pathlib import Path
from typing import Any

import numpy as np

from colmask import executors, plugins
from colmask.errors import ColmaskError
from colmask.files import finish_output, prepare_output, write_image, write_json
from colmask.images import ImageSequence, list_images
from colmask.io.mask_files import (
    CAMERA_MASK,
    check_openmvs_names,
    mask_name,
    read_mask,
    write_mask,
)
from colmask.masks import postprocess, windows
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
    scheduler: str | None = None,
    window: int | None = None,
) -> Path:
    """Write a validity mask for every image of ``images`` into ``out``; returns ``out``.

    ``soft``: also ``out/soft/<mask name>``, the chance that each pixel is valid as 0-255
    (the segmenter's ``probability``, or its binary mask where it gives none; 0 on the
    border and wherever the screening rejected the mask's occluder as a whole, as there).

    The images share one size: the border mask and ``camera_mask.png`` are the sequence's,
    as COLMAP's ``camera_mask_path`` is (mixed sizes are refused by ``list_images``).

    ``scheduler`` (``local:N`` or a Dask scheduler's address; None: ``$COLMASK_SCHEDULER``,
    else this process as always): windows of ``window`` core frames (default
    :func:`colmask.masks.windows.window_size`) run as tasks there; a segmenter whose
    ``halo`` is None runs as one task. The masks are those of a run without it.
    """
    if window is not None:
        windows.window_size(1, 1, 0, window)  # a window under 1 frame: before any work
    scheduler = executors.resolve(scheduler)  # a bad address or no Dask: before any work
    timer = StageTimer()
    sequence = list_images(images)
    if fmt == "openmvs":
        check_openmvs_names(sequence.names)
    else:
        mask_name("x", fmt)  # validates fmt before any work
    seg = make_segmenter(segmenter, segmenter_options, preset)
    out = prepare_output(out, overwrite=overwrite, inputs=[images])

    with timer("border"):
        border = border_mask(sequence, border_threshold)
        write_mask(out / CAMERA_MASK, ~border)

    per_image: list[dict[str, Any]] = []
    verdicts: Counter[str] = Counter()
    written = set()
    tasks: dict[str, Any] = {}
    with timer("segmentation"):
        if scheduler is None:
            results = seg.segment(sequence)
            for result in progress(results, desc=f"masks ({segmenter})", total=len(sequence)):
                record, verdict = _finish(result, sequence, border, out, type(seg), segmenter,
                                          fmt, soft)
                verdicts[verdict] += 1
                written.add(result.index)
                per_image.append(record)
            seg_report = seg.report()
        else:
            seg_report, tasks = _windowed(
                seg, sequence, out, scheduler, window, per_image, verdicts, written,
                job={"segmenter": segmenter, "options": segmenter_options, "preset": preset,
                     "fmt": fmt, "soft": soft, "out": out})
    missing = [sequence.names[i] for i in range(len(sequence)) if i not in written]
    if missing:
        shown = ", ".join(missing[:5])
        raise ColmaskError(f"segmenter {segmenter!r} produced no mask for: {shown}")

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
        **tasks,
    })
    finish_output(out)
    return out


def _finish(result, sequence: ImageSequence, border: np.ndarray, out: Path, kind: type,
            segmenter: str, fmt: str, soft: bool) -> tuple[dict[str, Any], str]:
    """One segmentation post-processed, screened and written (its mask, and soft mask):
    its ``prompts.json`` record and screening verdict. ``result.index`` is in ``sequence``."""
    width, height = sequence.size
    if result.occluder.shape != (height, width):
        raise ColmaskError(
            f"segmenter {segmenter!r} returned a {result.occluder.shape[1]}x"
            f"{result.occluder.shape[0]} mask for {sequence.names[result.index]} "
            f"({width}x{height})"
        )
    options = kind.postprocess
    occluder = postprocess.clean(result.occluder.astype(bool), options)
    verdict = postprocess.screen(occluder, border, options)
    accepted = occluder if verdict.accepted else None
    valid = postprocess.validity_map(accepted, border)
    name = sequence.names[result.index]
    write_mask(out / mask_name(name, fmt), valid)
    if soft:
        write_soft(out / SOFT / mask_name(name, fmt), result, border, verdict.accepted)
    record = {
        "image": name,
        "prompts": np.asarray(result.prompts, np.float32).round(2).tolist(),
        "screening": verdict.reason or "accepted",
        "foreground_ratio": round(float(accepted.mean()) if verdict.accepted else 0.0, 5),
        "raw_foreground_ratio": round(float(result.occluder.mean()), 5),
        **result.info,
    }
    return record, verdict.reason or "accepted"


def _windowed(seg, sequence: ImageSequence, out: Path, scheduler: str, window: int | None,
              per_image: list, verdicts: Counter, written: set, job: dict[str, Any]):
    """The segmentation as window tasks on ``scheduler``: fills ``per_image``, ``verdicts``
    and ``written`` in sequence order; returns the merged segmenter report and the
    masks_report.json entries of the tasks."""
    halo = seg.halo
    reruns = 0
    with executors.make_executor(scheduler, 1) as pool:
        if halo is None:  # the segmenter needs the whole sequence: one task
            parts, size = [sequence], len(sequence)
        else:
            size = windows.window_size(len(sequence), executors.workers(pool), halo, window)
            parts = windows.plan(sequence, halo, size)
        answers = _run_tasks(pool, parts, job, scheduler)
        while halo is not None:
            # a window whose masks depend on state from beyond its halo (a mask propagated
            # over frames without geometry) is redone together with its neighbour
            i = windows.regroup(parts, [a["report"].get("_window") for a in answers])
            if i is None:
                break
            merged = windows.window(sequence, range(parts[i].core.start, parts[i + 1].core.stop),
                                    halo)
            parts[i:i + 2], answers[i:i + 2] = [merged], _run_tasks(pool, [merged], job,
                                                                     scheduler)
            reruns += 1
    for answer in answers:
        per_image.extend(answer["records"])
        verdicts.update(answer["verdicts"])
        written.update(answer["written"])
    reports = [answer["report"] for answer in answers]
    merge = getattr(seg, "merge_reports", None)
    report = merge(reports, sequence) if merge and halo is not None else _summed(reports)
    return report, {
        "scheduler": scheduler,
        "tasks": len(parts),
        "window": size,
        "halo": halo,
        "merged_windows": reruns,
        "task_seconds": [answer["seconds"] for answer in answers],
    }


def _run_tasks(pool, parts: list[ImageSequence], job: dict[str, Any],
               scheduler: str) -> list[dict[str, Any]]:
    """:func:`_run_window` of every part on ``pool``: the answers in ``parts``' order."""
    futures = {pool.submit(_run_window, part, job): k for k, part in enumerate(parts)}
    answers: list[dict[str, Any]] = [{}] * len(parts)
    try:
        for done in progress(as_completed(futures), desc=f"masks ({job['segmenter']})",
                             total=len(futures)):
            try:
                answers[futures[done]] = done.result()
            except Exception as exc:
                if executors.lost_worker(exc):
                    raise ColmaskError(
                        f"Dask workers of {scheduler} died running one mask task as often "
                        "as distributed.scheduler.allowed-failures allows (out of "
                        "memory?); rerun to start the mask stage again") from exc
                raise
    finally:
        for future in futures:
            future.cancel()
    return answers


def _summed(reports: list[dict[str, Any]]) -> dict[str, Any]:
    """Window reports added up: numbers summed, nested dicts merged key by key, lists
    concatenated, anything else the first window's; keys starting with ``_`` (a window's
    own state) dropped. One report (one task on the whole sequence) is itself."""
    if len(reports) == 1:
        return reports[0]
    merged: dict[str, Any] = {}
    for report in reports:
        for key, value in report.items():
            if key.startswith("_"):  # a window's own state, for the stage
                continue
            if key not in merged:
                merged[key] = value
            elif isinstance(value, bool):
                continue
            elif isinstance(value, int | float):
                merged[key] = merged[key] + value
            elif isinstance(value, dict):
                merged[key] = _summed([merged[key], value])
            elif isinstance(value, list):
                merged[key] = merged[key] + value
    return merged


def _run_window(part: ImageSequence, job: dict[str, Any]) -> dict[str, Any]:
    """One mask task (on a worker): segment ``part`` (a window, or the whole sequence) and
    write its core frames' masks under ``job["out"]``, reading the common border from
    ``camera_mask.png`` there. Idempotent: a rerun rewrites the same files, atomically."""
    started = time.perf_counter()
    out = Path(job["out"])
    seg = make_segmenter(job["segmenter"], job["options"], job["preset"])
    border = ~read_mask(out / CAMERA_MASK, part.size)
    start = getattr(part, "start", 0)
    core = getattr(part, "core", range(len(part)))
    records, verdicts, written = [], Counter(), []
    for result in seg.segment(part):
        if start + result.index not in core:
            continue  # a halo frame: another window's core
        record, verdict = _finish(result, part, border, out, type(seg), job["segmenter"],
                                  job["fmt"], job["soft"])
        records.append(record)
        verdicts[verdict] += 1
        written.append(start + result.index)
    return {"records": records, "verdicts": verdicts, "written": written, "report": seg.report(),
            "seconds": round(time.perf_counter() - started, 3)}
