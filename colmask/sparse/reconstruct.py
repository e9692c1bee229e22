"""Mask-constrained sparse reconstruction with COLMAP (paper section 3.3, Tables 3, 4, A1).

Stages, each timed and skipped on a resumed run:

1. ``features``: SIFT into a fresh ``WORK/database.db``; masks enter through
   ``ImageReaderOptions.mask_path`` (and ``camera_mask_path``), so masked
   keypoints never exist.
2. ``matching``: sequential matching, geometric verification held back.
3. ``mask_filter``: v_ij = M_i(x) * M_j(x') on the raw matches
   (:func:`colmask.sparse.database.filter_matches`; a no-op after step 1, a guard
   for anything else that put matches in the database).
4. ``verification``: COLMAP's two-view geometric verification.
5. ``mapping``: incremental mapping; models sorted by size, the largest is
   ``WORK/sparse/0``. With estimated intrinsics, a focal length that ran away or a model
   that misses images makes it map again with the focal length held (:func:`_map`).
6. ``undistortion``: ``WORK/dense/`` (COLMAP workspace) and the masks
   undistorted into ``WORK/dense/masks/`` (:mod:`colmask.sparse.undistort`).

``WORK/sfm_report.json`` holds the Table 3 numbers and the Table 4
two-view-graph diagnosis; ``WORK/two_view_graph.png`` is Figure 4.

Minimum triangulation angle "16" (Table A1, no unit): taken as COLMAP's
``Mapper.init_min_tri_angle`` = 16 degrees, the angle the initial pair must
reach. It is the only triangulation-angle option whose default is 16; read as
the per-point ``Triangulation.min_angle`` (default 1.5 deg) it would discard
nearly every point of a narrow-baseline crane sequence.
"""

from __future__ import annotations

import os
import shutil
import sys
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import pycolmap

from colmask.errors import ColmaskError
from colmask.files import finish_output, prepare_output, write_json
from colmask.images import list_images
from colmask.io.binary import read_json
from colmask.io.colmap_model import model_stats
from colmask.io.mask_files import CAMERA_MASK, find_masks, read_mask
from colmask.reports.timing import StageTimer, peak_rss_mib
from colmask.sparse.database import filter_matches
from colmask.sparse.two_view_graph import diagnose, plot_boundaries
from colmask.sparse.undistort import undistort_masks

STAGES = ("features", "matching", "mask_filter", "verification", "mapping", "undistortion")
#: stages that make up the paper's "SfM time" (Table 3): everything before dense
SFM_STAGES = STAGES[:5]
STATE = ".sfm_state.json"
#: plausible focal length over the image's longer side with estimated intrinsics (a field of
#: view of 14-118 degrees); outside it the mapping is tried again with the focal length held
FOCAL_RATIO_RANGE = (0.3, 4.0)


@dataclass(frozen=True, kw_only=True)
class SfMOptions:
    # camera (Table A1: PINHOLE, single camera, given or estimated intrinsics)
    camera_model: str = "PINHOLE"
    camera_params: str = ""  # "fx,fy,cx,cy" px; "" = COLMAP's guess (1.2 x longer side), refined
    single_camera: bool = True
    # SIFT (Table A1)
    max_image_size: int = 3200  # px, longer side; larger images are downscaled for extraction
    max_num_features: int = 8192
    # sequential matching (Table A1); from COLMAP 3.11 quadratic = offsets 2^k beyond the overlap
    overlap: int = 10  # frames
    quadratic_overlap: bool = True
    loop_detection: bool = False
    # two-view geometry (COLMAP defaults)
    min_num_inliers: int = 15
    ransac_max_error: float = 4.0  # px
    # mapper (Table A1: refine focal and extra parameters, not the principal point)
    refine_focal_length: bool = True
    refine_principal_point: bool = False
    refine_extra_params: bool = True
    init_min_tri_angle: float = 16.0  # deg; Table A1's "16", see module docstring
    min_model_size: int = 10  # images; COLMAP default
    # reproducibility and load
    random_seed: int = 0  # COLMAP's RANSAC and mapper PRNG; -1 = time-seeded
    num_threads: int = -1  # -1 = all cores


PRESETS = {
    "paper": SfMOptions(),
    # for quick looks and CI: fewer, coarser features and a shorter matching window
    "fast": SfMOptions(max_image_size=1600, max_num_features=4096, overlap=5),
    # calibrated cameras: the paper's settings with the given intrinsics kept fixed. Looking
    # straight down on a nearly flat site, focal length and scene depth explain the images
    # equally well, so refining the focal length lets the model shrink in depth
    # (docs/sparse.md); with known intrinsics there is nothing to gain from refining them.
    "calibrated": SfMOptions(refine_focal_length=False, refine_extra_params=False),
}


def parse_camera_params(model: str, params: str) -> list[float]:
    """``"fx,fy,cx,cy"`` -> floats, checked against ``model``'s parameter count."""
    if model not in pycolmap.CameraModelId.__members__ or model == "INVALID":
        valid = ", ".join(m for m in pycolmap.CameraModelId.__members__ if m != "INVALID")
        raise ColmaskError(f"unknown camera model {model!r}; valid: {valid}")
    camera = pycolmap.Camera.create_from_model_name(1, model, 1.0, 2, 2)
    expected = camera.params_info
    try:
        values = [float(v) for v in params.replace(" ", "").split(",")]
    except ValueError:
        raise ColmaskError(
            f"camera parameters {params!r} are not numbers; {model} takes {expected}"
        ) from None
    if len(values) != len(camera.params):
        raise ColmaskError(
            f"camera parameters {params!r} have {len(values)} values; {model} takes "
            f"{len(camera.params)} ({expected})"
        )
    if any(v != v or abs(v) == float("inf") for v in values) or values[0] <= 0:
        raise ColmaskError(f"camera parameters {params!r}: need finite values, focal length > 0")
    return values


def _condition(images: Path, masks: Path | None, options: SfMOptions) -> dict:
    """What a resumed run must share with the interrupted one."""
    return {"images": str(images.resolve()), "masks": str(masks.resolve()) if masks else None,
            "options": asdict(options)}


def _check_masks(masks: Path, sequence) -> None:
    """Every image has a mask of its size: COLMAP 3.8 would silently run unmasked otherwise."""
    for path, size in zip(find_masks(masks, sequence.names), sequence.sizes, strict=True):
        read_mask(path, size)
    if (masks / CAMERA_MASK).is_file():
        read_mask(masks / CAMERA_MASK, sequence.sizes[0])


def _reader_options(options: SfMOptions, masks: Path | None) -> pycolmap.ImageReaderOptions:
    # set fields one by one: ImageReaderOptions(**todict()) turns the empty mask_path into "."
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options.camera_model
    if options.camera_params:
        reader.camera_params = options.camera_params
    if masks is not None:
        reader.mask_path = str(masks)
        if (masks / CAMERA_MASK).is_file():
            reader.camera_mask_path = str(masks / CAMERA_MASK)
    return reader


def _two_view_options(options: SfMOptions) -> pycolmap.TwoViewGeometryOptions:
    tvg = pycolmap.TwoViewGeometryOptions()
    tvg.min_num_inliers = options.min_num_inliers
    tvg.ransac.max_error = options.ransac_max_error
    tvg.ransac.random_seed = options.random_seed
    return tvg


def _mapper_options(options: SfMOptions) -> pycolmap.IncrementalPipelineOptions:
    mapper = pycolmap.IncrementalPipelineOptions()
    mapper.ba_refine_focal_length = options.refine_focal_length
    mapper.ba_refine_principal_point = options.refine_principal_point
    mapper.ba_refine_extra_params = options.refine_extra_params
    mapper.mapper.abs_pose_refine_focal_length = options.refine_focal_length
    mapper.mapper.abs_pose_refine_extra_params = options.refine_extra_params
    mapper.mapper.init_min_tri_angle = options.init_min_tri_angle
    mapper.min_model_size = options.min_model_size
    mapper.min_num_matches = options.min_num_inliers
    mapper.random_seed = options.random_seed
    mapper.mapper.random_seed = options.random_seed
    mapper.triangulation.random_seed = options.random_seed
    mapper.num_threads = options.num_threads
    return mapper


def _extract(database: Path, images: Path, options: SfMOptions, masks: Path | None) -> None:
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = options.max_image_size
    extraction.num_threads = options.num_threads
    extraction.sift.max_num_features = options.max_num_features
    mode = pycolmap.CameraMode.SINGLE if options.single_camera else pycolmap.CameraMode.AUTO
    pycolmap.extract_features(
        str(database), str(images), camera_mode=mode,
        reader_options=_reader_options(options, masks), extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )


def _match(database: Path, options: SfMOptions) -> None:
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    # verification runs after the mask filter, on the matches that survive it
    matching.skip_geometric_verification = True
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = options.overlap
    pairing.quadratic_overlap = options.quadratic_overlap
    pairing.loop_detection = options.loop_detection
    pycolmap.match_sequential(
        str(database), matching_options=matching, pairing_options=pairing,
        verification_options=_two_view_options(options), device=pycolmap.Device.cpu,
    )


def _incremental(database: Path, images: Path, scratch: Path,
                 options: SfMOptions) -> list[pycolmap.Reconstruction]:
    """COLMAP's incremental mapper; the models, largest first."""
    shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir()
    pycolmap.set_random_seed(max(options.random_seed, 0))
    models = pycolmap.incremental_mapping(
        str(database), str(images), str(scratch), options=_mapper_options(options)
    )
    return sorted(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()),
                  reverse=True)


def focal_ratio(model: pycolmap.Reconstruction) -> float | None:
    """The largest focal length of ``model``'s cameras over the image's longer side."""
    ratios = [max(c.focal_length_x, c.focal_length_y) / max(c.width, c.height)
              for c in model.cameras.values()]
    return max(ratios) if ratios else None


def _focal_trouble(models: list[pycolmap.Reconstruction], n_images: int,
                   options: SfMOptions) -> tuple[bool, str | None]:
    """(whether the focal length is implausible, why the mapping needs a second try)."""
    if not options.refine_focal_length or options.camera_params:
        return False, None  # given intrinsics: nothing to guard
    if not models:
        return False, "no model"
    ratio = focal_ratio(models[0])
    low, high = FOCAL_RATIO_RANGE
    if ratio is not None and not low <= ratio <= high:
        return True, f"focal length {ratio:.2f} x the longer side, outside {low}-{high}"
    if models[0].num_reg_images() < n_images:
        return False, f"largest model registers {models[0].num_reg_images()} of {n_images}"
    return False, None


def _map(database: Path, images: Path, work: Path, options: SfMOptions) -> dict:
    """Incremental mapping with the focal guard; writes models largest first as sparse/0,
    1, ...; returns ``{"models": sizes, "focal_guard": record}``.

    The focal guard: with estimated intrinsics, a scene seen nearly flat (a downward
    camera over a site) lets bundle adjustment trade focal length against depth, and it
    can run away to a telephoto (low-rig variant: 3444 and 14989 px for a 554 px lens at
    640 px) and break the model into pieces. When the refined focal length leaves
    ``FOCAL_RATIO_RANGE`` or the largest model misses images, the mapping is run again
    with the focal length held at COLMAP's initial guess, and that model is taken if it
    registers more images, or as many when the first one's focal length was implausible.
    """
    scratch = work / ".mapper"
    n_images = len(list_images(images))
    ranked = _incremental(database, images, scratch, options)
    implausible, reason = _focal_trouble(ranked, n_images, options)
    guard: dict = {"reason": reason, "adopted": "refined"}
    if guard["reason"] is not None:
        guard["refined"] = {"registered": ranked[0].num_reg_images() if ranked else 0,
                            "focal_ratio": focal_ratio(ranked[0]) if ranked else None}
        fixed = _incremental(database, images, scratch, replace(options,
                                                                 refine_focal_length=False))
        guard["fixed"] = {"registered": fixed[0].num_reg_images() if fixed else 0,
                          "focal_ratio": focal_ratio(fixed[0]) if fixed else None}
        more = guard["fixed"]["registered"] > guard["refined"]["registered"]
        as_many = guard["fixed"]["registered"] == guard["refined"]["registered"] > 0
        if more or (as_many and implausible):
            ranked, guard["adopted"] = fixed, "fixed"
    sparse = work / "sparse"
    shutil.rmtree(sparse, ignore_errors=True)
    sparse.mkdir()
    for index, model in enumerate(ranked):
        (sparse / str(index)).mkdir()
        model.write(str(sparse / str(index)))
    shutil.rmtree(scratch, ignore_errors=True)
    return {"models": [r.num_reg_images() for r in ranked], "focal_guard": guard}


def _undistort(work: Path, images: Path, masks: Path | None) -> None:
    dense = work / "dense"
    shutil.rmtree(dense, ignore_errors=True)
    pycolmap.undistort_images(str(dense), str(work / "sparse" / "0"), str(images))
    if masks is not None:
        undistort_masks(dense, masks, work / "sparse" / "0", out=dense / "masks", overwrite=True)


@contextmanager
def _colmap_log():
    """COLMAP's INFO log is thousands of lines per run; keep warnings unless asked for all."""
    if os.environ.get("COLMASK_COLMAP_LOG") == "1":
        yield
        return
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 1  # WARNING
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = level


# --- reading a model -------------------------------------------------------------------------
def reconstruct(
    images: str | Path,
    work: str | Path,
    masks: str | Path | None = None,
    *,
    options: SfMOptions | None = None,
    preset: str = "paper",
    camera_model: str | None = None,
    camera_params: str | None = None,
    overwrite: bool = False,
) -> Path:
    """Masked (or, with ``masks=None``, plain) COLMAP SfM of ``images`` into ``work``.

    ``options`` defaults to ``PRESETS[preset]``; ``camera_model`` / ``camera_params``
    override it. Returns ``work``. A finished ``work`` is refused unless
    ``overwrite``; an interrupted one resumes after its last finished stage.
    Raises :class:`ColmaskError` after writing the report when nothing registers.
    """
    if options is None:
        if preset not in PRESETS:
            raise ColmaskError(f"unknown sfm preset {preset!r}; valid: {', '.join(PRESETS)}")
        options = PRESETS[preset]
    if camera_model is not None:
        options = replace(options, camera_model=camera_model)
    if camera_params is not None:
        options = replace(options, camera_params=camera_params)
    if options.camera_params:
        parse_camera_params(options.camera_model, options.camera_params)
    elif options.camera_model not in pycolmap.CameraModelId.__members__:
        parse_camera_params(options.camera_model, "1")  # raises naming the valid models
    images, work = Path(images), Path(work)
    masks = Path(masks) if masks is not None else None
    sequence = list_images(images)
    if masks is not None:
        _check_masks(masks, sequence)
    work = prepare_output(work, overwrite=overwrite,
                          inputs=[images] + ([masks] if masks is not None else []))

    # resume only the same condition: a database never mixes masked and unmasked features
    state_path = work / STATE
    condition = _condition(images, masks, options)
    # --overwrite on an interrupted run means start again, not resume
    resumable = state_path.is_file() and not overwrite
    state = read_json(state_path, "interrupted-run state") if resumable else None
    if state is not None and state.get("condition") != condition:
        raise ColmaskError(
            f"{work} holds an interrupted run with other images, masks or options; "
            "pass --overwrite to start again"
        )
    if state is None:
        for stale in ("database.db", "sparse", "dense", "sfm_report.json"):
            path = work / stale
            if path.is_dir():
                shutil.rmtree(path)
            else:
                path.unlink(missing_ok=True)
        # fresh database per condition (Table A1): old features would keep old masks
        state = {"condition": condition, "done": {}, "mask_filter": None, "models": []}
    done: dict[str, float] = state["done"]
    cpu: dict[str, float] = state.setdefault("cpu_seconds", {})
    timer = StageTimer()
    database = work / "database.db"

    def run(stage: str, fn) -> None:
        if stage in done:
            timer.seconds[stage] = done[stage]
            return
        if os.environ.get("COLMASK_PROGRESS", "1") != "0":
            print(f"colmask sfm: {stage} ...", file=sys.stderr, flush=True)
        cpu_start = time.process_time()
        with timer(stage), _colmap_log():
            fn()
        # CPU seconds of all COLMAP threads: comparable across runs on a shared machine
        cpu.setdefault(stage, round(time.process_time() - cpu_start, 4))
        done[stage] = timer.seconds[stage]
        write_json(state_path, state)

    start = time.perf_counter()
    run("features", lambda: _extract(database, images, options, masks))
    run("matching", lambda: _match(database, options))

    def mask_filter() -> None:
        if masks is not None:
            state["mask_filter"] = filter_matches(database, masks).as_dict()

    run("mask_filter", mask_filter)
    run("verification", lambda: pycolmap.geometric_verification(
        str(database), two_view_geometry_options=_two_view_options(options)))

    def mapping() -> None:
        mapped = _map(database, images, work, options)
        state["models"], state["focal_guard"] = mapped["models"], mapped["focal_guard"]

    run("mapping", mapping)
    graph = diagnose(database, min_inliers=options.min_num_inliers)
    plot_boundaries({"with mask" if masks else "without mask": graph},
                    work / "two_view_graph.png")
    registered = bool(state["models"])
    if registered:
        run("undistortion", lambda: _undistort(work, images, masks))

    stats = model_stats(work / "sparse" / "0") if registered else {
        "registered_images": 0, "points3D": 0, "mean_track_length": 0.0,
        "mean_reprojection_error_px": None,
    }
    seconds = timer.as_dict()
    report = {
        "input_images": len(sequence),
        **stats,
        "registered_fraction": round(stats["registered_images"] / len(sequence), 4),
        "models": state["models"],
        "seconds": seconds,
        "sfm_seconds": round(sum(seconds.get(s, 0.0) for s in SFM_STAGES), 4),
        "cpu_seconds": cpu,
        "sfm_cpu_seconds": round(sum(cpu.get(s, 0.0) for s in SFM_STAGES), 4),
        "wall_seconds": round(time.perf_counter() - start, 4),
        "two_view_graph": graph,
        "mask_filter": state["mask_filter"],
        "focal_guard": state.get("focal_guard"),
        "masks": masks,
        "preset": preset if options == PRESETS.get(preset) else "custom",
        "options": asdict(options),
        "peak_rss_mib": peak_rss_mib(),
        "status": "ok" if registered else "failed",
    }
    if not registered:
        report["message"] = (
            f"SfM registered no images: no model of at least {options.min_model_size} images "
            f"({graph['verified_edges']} verified pairs over {graph['images']} images)"
        )
    write_json(work / "sfm_report.json", report)
    if not registered:
        raise ColmaskError(f"{report['message']}; see {work / 'sfm_report.json'}")
    state_path.unlink(missing_ok=True)
    finish_output(work)
    return work
