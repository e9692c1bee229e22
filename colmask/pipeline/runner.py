"""End to end: masks -> sparse -> dense -> fusion -> report (``colmask run``, ``colmask demo``).

``WORK`` layout::

    WORK/masks/          validity masks (colmask masks)
    WORK/sfm/            database.db, sparse/0, dense/ (colmask sfm)
    WORK/sfm_first/      with --refine-masks: the first SfM, when the refinement changed
                         the masks enough for a second one into WORK/sfm
    WORK/masks_refined/  with --refine-masks: the masks the first SfM refined (colmask
                         refine-masks); SfM's second pass and the dense stage use them
    WORK/dense_masks/    masks undistorted for the dense stage, when SfM ran without them
    WORK/cloud.ply       fused cloud (colmask fuse), fuse_report.json beside it
    WORK/run_report.json per-stage times and resources (the paper's Table 7 columns)
    WORK/report.md       tables and figures (WORK/figures/)

Every option of the run is checked before any work (:func:`check_options`).
``WORK/.run_state.json`` records, per stage, the options its outputs depend on
(its own and those of the stages it reads) and whether it finished. A rerun
reuses a finished stage with the same record and resumes an unfinished one; a
stage recorded with other options is redone when it is cheap (masks, fusion)
and refused, naming the option, when redoing it would throw away hours (SfM,
depth maps). One process at a time: ``WORK`` is locked while a run writes it
(:func:`colmask.files.output_lock`). ``sparse_masks`` / ``dense_masks`` switch
the masks off per stage: the paper's Table 5 ablation.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from colmask.errors import ColmaskError
from colmask.files import (
    INCOMPLETE,
    finish_output,
    is_incomplete,
    output_lock,
    prepare_output,
    remove_partial_files,
    write_json,
)
from colmask.images import list_images
from colmask.io.binary import read_json
from colmask.masks import generate as mask_stage
from colmask.pipeline.layout import (
    CLOUD,
    DENSE_MASKS,
    FUSE_REPORT,
    MASKS,
    MASKS_REFINED,
    MVS_REPORT,
    RUN_REPORT,
    RUN_STATE,
    SFM,
    SFM_FIRST,
    SFM_REPORT,
    finished,
)
from colmask.pipeline.state import (
    COSTLY,
    SPEED_ONLY,
    STAGES,
    RunOptions,
    as_json,
    describe_changes,
    read_record,
    read_state,
    stage_options,
)
from colmask.reports.timing import StageTimer, gpu_peak_mib, peak_rss_mib


def _folder_gib(path: Path) -> float:
    if path.is_file():
        return path.stat().st_size / 2**30
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 2**30


def check_options(images: str | Path, options: RunOptions) -> None:
    """Every preset, backend, segmenter and option of the run, before any work: each stage
    would check its own only when it starts, after hours of the stages before it."""
    from colmask import dense, plugins
    from colmask.sparse import reconstruct as sparse

    images = Path(images)
    list_images(images)  # exists, holds images of one size
    seg_options = {k: v for k, v in (options.segmenter_options or {}).items() if v is not None}
    if "device" in seg_options and not plugins.takes("segmenter", options.segmenter, "device"):
        raise ColmaskError(
            f"segmenter {options.segmenter!r} runs no model: --device is for segmenters that "
            "do; the MVS stage's device is --mvs-device"
        )
    mask_stage.make_segmenter(options.segmenter, seg_options, options.mask_preset)
    if options.sfm_preset not in sparse.PRESETS:
        raise ColmaskError(
            f"unknown --sfm-preset {options.sfm_preset!r}; valid: {', '.join(sparse.PRESETS)}"
        )
    model = options.camera_model or sparse.PRESETS[options.sfm_preset].camera_model
    if options.camera_params:
        sparse.parse_camera_params(model, options.camera_params)
    elif model not in sparse.pycolmap.CameraModelId.__members__:
        sparse.parse_camera_params(model, "1")  # raises naming the valid models
    if options.refine_masks and not options.sparse_masks:
        raise ColmaskError("--refine-masks needs the masks in SfM: its first SfM's points "
                           "must come from unmasked pixels (drop --no-sparse-masks)")
    if options.mask_margin is not None and options.mask_margin < 0:
        raise ColmaskError(f"--mask-margin needs 0 or more px, got {options.mask_margin}")
    dense.make_backend(options.backend, preset=options.mvs_preset, device=options.device,
                       mask_margin=options.mask_margin, scheduler=options.scheduler,
                       options=options.backend_options)


def _plan(work: Path, images: Path, options: RunOptions, state: dict) -> list[str]:
    """The stages recorded with other options than this run's, to be redone from scratch;
    raises for a costly one (see COSTLY), naming the options."""
    stale = []
    for stage in STAGES:
        record = state["stages"].get(stage)
        wanted = stage_options(options, images, stage)
        if record is None or record["options"] == wanted:
            continue
        if stage in COSTLY:
            held = "a finished" if record["finished"] else "an interrupted"
            raise ColmaskError(
                f"{work} holds {held} {stage} stage made with other options "
                f"({describe_changes(record['options'], wanted)}); redoing it would discard "
                "hours of work: rerun with the recorded options to resume, or pass --overwrite"
            )
        stale.append(stage)
    return stale


def run(
    images: str | Path,
    work: str | Path,
    options: RunOptions | None = None,
    *,
    overwrite: bool = False,
) -> Path:
    """Masks, mask-constrained SfM, masked MVS and mask-consistent fusion; returns ``work``.

    ``overwrite`` starts again: a finished or an interrupted ``work`` is emptied first.
    """
    options = options or RunOptions()
    images, work = Path(images), Path(work)
    with output_lock(work):
        check_options(images, options)
        return _run_locked(images, work, options, overwrite)


def _run_locked(images: Path, work: Path, options: RunOptions, overwrite: bool) -> Path:
    from colmask import dense
    from colmask.dense.fusion import FusionOptions, fuse
    from colmask.sparse import reconstruct as sparse
    from colmask.sparse.undistort import undistort_masks

    previous = read_record(work / RUN_REPORT)
    if previous and not overwrite and not is_incomplete(work):
        # a run written before an option existed ran with its default
        recorded = {**as_json(vars(RunOptions())), **previous.get("options", {})}
        wanted = as_json(vars(options))
        for name in SPEED_ONLY:
            for held in (recorded, wanted, recorded.get("segmenter_options") or {},
                         wanted.get("segmenter_options") or {}):
                held.pop(name, None)
        if recorded == wanted:
            return work  # the same run, already complete: nothing to redo
        raise ColmaskError(
            f"{work} holds a finished run with other options "
            f"({describe_changes(recorded, wanted)}); pass --overwrite"
        )
    interrupted = is_incomplete(work)
    work = prepare_output(work, overwrite=overwrite, inputs=[images])
    if overwrite and interrupted:  # start again, not resume (as colmask sfm does)
        for child in work.iterdir():
            if child.is_dir():
                shutil.rmtree(child)
            elif child.name != INCOMPLETE:
                child.unlink()
    remove_partial_files(work, recursive=False)  # what a killed run was writing here
    state = read_state(work / RUN_STATE)
    stale = _plan(work, images, options, state)
    timer = StageTimer()
    masks_dir, sfm_dir = work / MASKS, work / SFM
    workspace = sfm_dir / "dense"
    cloud = work / CLOUD

    ran: list[str] = []  # stages run by this process: the stages after them must run too

    def start(stage: str) -> bool:
        """Whether ``stage`` has work to do; if so, its record says what it runs with."""
        record = state["stages"].get(stage)
        if record is not None and record["finished"] and stage not in stale and not ran:
            return False
        if record is None and stage not in stale and not ran and {
            # a folder from before the records: a stage whose report exists is kept
            "masks": finished(masks_dir, mask_stage.REPORT),
            "sfm": finished(sfm_dir, SFM_REPORT),
            "depth": finished(workspace, MVS_REPORT),
            "fusion": cloud.is_file() and (work / FUSE_REPORT).is_file(),
        }[stage]:
            return False
        state["stages"][stage] = {
            "options": stage_options(options, images, stage), "finished": False
        }
        write_json(work / RUN_STATE, state)
        return True

    def done(stage: str) -> None:
        ran.append(stage)
        state["stages"][stage]["finished"] = True
        write_json(work / RUN_STATE, state)

    with timer("frontend"):
        if start("masks"):
            with output_lock(masks_dir):  # also against `colmask masks` on WORK/masks
                if "masks" in stale:
                    shutil.rmtree(masks_dir, ignore_errors=True)
                remove_partial_files(masks_dir)
                # overwrite: a run killed after the masks were finished, before their record
                # said so, left a finished folder, which generate would refuse
                mask_stage.generate(
                    images, masks_dir, segmenter=options.segmenter,
                    segmenter_options=options.segmenter_options, preset=options.mask_preset,
                    overwrite=True, scheduler=options.scheduler,
                )
            done("masks")
    with timer("sfm"):
        if start("sfm"):
            with output_lock(sfm_dir):
                remove_partial_files(sfm_dir)
                # a run killed after SfM finished, before its record said so, left a finished
                # folder: made with these options (_plan refuses others), so kept, not refused
                if options.refine_masks and not finished(sfm_dir, SFM_REPORT):
                    _refined_sfm(images, work, options)
                elif not finished(sfm_dir, SFM_REPORT):
                    sparse.reconstruct(
                        images, sfm_dir, masks_dir if options.sparse_masks else None,
                        preset=options.sfm_preset, camera_model=options.camera_model,
                        camera_params=options.camera_params,
                    )
            done("sfm")
    with timer("depth"):
        dense_masks = None
        if options.dense_masks:
            dense_masks = workspace / "masks"
            if not options.sparse_masks:  # SfM ran unmasked, so it undistorted no masks
                dense_masks = work / DENSE_MASKS
        if start("depth"):
            undistorted = dense_masks is not None and dense_masks.parent == work
            if undistorted and (not dense_masks.is_dir() or is_incomplete(dense_masks)):
                shutil.rmtree(dense_masks, ignore_errors=True)
                undistort_masks(workspace, masks_dir, sfm_dir / "sparse" / "0", out=dense_masks)
            with output_lock(workspace):
                remove_partial_files(workspace)
                dense.run(
                    workspace, dense_masks, backend=options.backend, preset=options.mvs_preset,
                    device=options.device, mask_margin=options.mask_margin,
                    scheduler=options.scheduler, options=options.backend_options,
                )
            done("depth")
    with timer("fusion"):
        if start("fusion"):
            fusion = FusionOptions(dynamic=options.fuse_dynamic, average=options.fuse_average)
            with output_lock(cloud):
                fuse(workspace, cloud, masks_dir=dense_masks, options=fusion,
                     mask_margin=options.mask_margin, overwrite=True)
            done("fusion")

    write_run_report(work, images, options, timer)
    finish_output(work)
    return work


def _refined_sfm(images: Path, work: Path, options: RunOptions) -> None:
    """SfM with the masks, the pose-aware refinement, and SfM again with the refined masks
    when they changed enough (``RefineOptions.changed_share``); each step resumes.

    When they did not, the first SfM becomes ``WORK/sfm`` with the refined masks
    undistorted into its workspace, so that the dense stage always reads refined masks.
    """
    from colmask.masks.refine import REPORT, refine
    from colmask.sparse import reconstruct as sparse
    from colmask.sparse.undistort import undistort_masks

    first, refined, final = work / SFM_FIRST, work / MASKS_REFINED, work / SFM
    camera = {"preset": options.sfm_preset, "camera_model": options.camera_model,
              "camera_params": options.camera_params}
    if not finished(first, SFM_REPORT):
        with output_lock(first):
            remove_partial_files(first)
            sparse.reconstruct(images, first, work / MASKS, **camera)
    with output_lock(refined):
        if finished(refined, REPORT):
            report = read_json(refined / REPORT, "refinement report")
        else:
            report = refine(work / MASKS, images, first / "sparse" / "0", refined,
                            overwrite=True)
    if report["changed"]:
        sparse.reconstruct(images, final, refined, **camera)  # resumes an interrupted one
        return
    dense = first / "dense"
    undistort_masks(dense, refined, first / "sparse" / "0", out=dense / "masks", overwrite=True)
    shutil.rmtree(final, ignore_errors=True)
    first.rename(final)


def write_run_report(work: Path, images: Path, options: RunOptions, timer: StageTimer) -> Path:
    """Table 7 columns from this process's timings and the stages' own reports.

    A resumed stage took no time in this process; its own report's total is used.
    """
    stage_reports = {
        "frontend": read_record(work / MASKS / mask_stage.REPORT),
        "sfm": read_record(work / SFM / SFM_REPORT),
        "depth": read_record(work / SFM / "dense" / MVS_REPORT),
        "fusion": read_record(work / FUSE_REPORT),
    }
    seconds = {}
    for stage, report in stage_reports.items():
        own = report.get("seconds", {})
        total = own.get("total") if isinstance(own, dict) else None
        if total is None:
            total = timer.seconds.get(stage, 0.0)
        seconds[stage] = round(float(total), 3)
    seconds["total"] = round(sum(seconds.values()), 3)
    n_images = int(stage_reports["frontend"].get("images", 0)) or 1
    peaks = [r.get("peak_rss_mib") for r in stage_reports.values() if r.get("peak_rss_mib")]
    report = {
        "images": n_images,
        "seconds": seconds,
        "seconds_per_image": round(seconds["total"] / n_images, 3),
        "registered_images": stage_reports["sfm"].get("registered_images"),
        "points3D": stage_reports["sfm"].get("points3D"),
        "points": stage_reports["fusion"].get("points"),
        "peak_rss_mib": max(peaks + [peak_rss_mib()]),
        "gpu_peak_mib": gpu_peak_mib(),
        "output_gib": round(_folder_gib(work / SFM) + _folder_gib(work / CLOUD), 4),
        "options": vars(options),
    }
    refined = read_record(work / MASKS_REFINED / "refine_report.json")
    if refined:  # what the pose-aware pass did (docs/masks.md)
        first = read_record(work / SFM_FIRST / SFM_REPORT)
        report["refine"] = {
            "changed": refined.get("changed"),
            "mean_freed_ratio": refined.get("mean_freed_ratio"),
            "first_registered_images": first.get("registered_images",
                                                 report["registered_images"]),
        }
    return write_json(work / RUN_REPORT, report)


