"""The built-in ``patchmatch`` MVS backend: a workspace in, COLMAP depth and normal maps out.

Two sweeps over the images, one reference view at a time (memory does not
grow with the image count): the photometric rounds write
``<name>.photometric.bin``; the geometric-consistency pass, which needs every
source's photometric depth, writes ``<name>.geometric.bin``. Beside depth and
normal maps it writes ``cost_maps/`` (aggregated NCC cost, 2 = none),
``confidence_maps/`` (1 - cost, clipped to [0, 1]) and ``weak_maps/``
(1 = unreliable pixel, which fusion tests with APD's stricter threshold)
(colmask.dense.patchmatch.maps).
Every file is written atomically; an image whose files all exist is skipped
on a rerun unless ``overwrite``. ``DENSE/stereo/.mvs_state.json`` records what the maps
depend on (preset, options, masks, depth range); a rerun with other settings is
refused, naming them, instead of mixing maps of two settings (or ``overwrite``
recomputes every image). How many views are matched at once, in job processes or
on a Dask cluster, is colmask.dense.patchmatch.jobs's.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import time
import uuid
import warnings
from contextlib import ExitStack, nullcontext
from pathlib import Path
from typing import Any

import numpy as np

from colmask import executors
from colmask.dense.patchmatch.estimator import resolve_kernel
from colmask.dense.patchmatch.jobs import Job, Task, busy_cores, cpu_cores, open_jobs
from colmask.dense.patchmatch.maps import complete
from colmask.dense.patchmatch.options import KERNELS, PRESETS, PatchMatchOptions
from colmask.dense.validity import MASK_MARGIN, DenseMasks
from colmask.dense.views import ViewSelectionOptions, depth_range, rank_sources, require_points
from colmask.dense.workspace import Workspace, read_workspace
from colmask.errors import ColmaskError
from colmask.files import remove_partial_files, write_json, write_text
from colmask.hookspecs import hookimpl
from colmask.interfaces import MVSBackend, MVSOptions, option
from colmask.io.binary import read_json
from colmask.io.depth_maps import depth_map_path, read_array
from colmask.reports.timing import StageTimer, gpu_peak_mib, peak_rss_mib

REPORT = "mvs_report.json"
STATE = "stereo/.mvs_state.json"  # beside the maps it describes, and gone with them
#: PatchMatchOptions fields that change the speed or memory of a run, not its maps
SPEED_ONLY = ("compile", "kernel", "batch_elements", "source_cache")
#: how the command line sets each recorded setting, for the messages
FLAGS = {"preset": "--preset", "masks": "--masks", "mask_margin": "--mask-margin",
         "depth_range": "--depth-range", "seed": "--seed", "normal_smoothing": "--normal-smoothing"}


def _device(device: str, here: bool = True):
    """torch's ``device``; ``here``: it must exist in this process (not so where the work
    runs on a Dask cluster's workers)."""
    import torch

    if here and device.startswith("cuda") and not torch.cuda.is_available():
        raise ColmaskError(
            f"MVS device {device} requested (colmask mvs --device, colmask run --mvs-device) "
            "but torch sees no CUDA device; use cpu"
        )
    if device != "cpu" and not device.startswith("cuda"):
        raise ColmaskError(f"unknown device {device!r}; valid: cpu, cuda, cuda:N")
    return torch.device(device)


def write_stereo_configs(ws: Workspace, names: list[str]) -> None:
    """``stereo/fusion.cfg`` and ``patch-match.cfg`` as image_undistorter writes them (if absent),
    so that COLMAP's stereo_fusion can read colmask's maps."""
    fusion_cfg = ws.stereo_dir / "fusion.cfg"
    if not fusion_cfg.is_file():
        write_text(fusion_cfg, "".join(f"{n}\n" for n in names))
    pm_cfg = ws.stereo_dir / "patch-match.cfg"
    if not pm_cfg.is_file():
        write_text(pm_cfg, "".join(f"{n}\n__auto__, 20\n" for n in names))


class PatchMatchBackend(MVSBackend):
    """Mask-constrained PatchMatch in the APD-MVS family, PyTorch on CPU or CUDA."""

    name = "patchmatch"
    description = "built-in mask-constrained PatchMatch (APD-MVS family), PyTorch CPU/CUDA"

    @dataclasses.dataclass(frozen=True, kw_only=True)
    class Options(MVSOptions):
        depth_range: tuple[float, float] | None = option(
            None, "MIN MAX instead of the sparse points' range", unit="m")
        threads: int | None = option(
            None, "torch CPU threads per job (None: 1 with several jobs, else torch's)")
        jobs: int | None = option(
            None, "views matched at once (None: one per core on the CPU, at most 4; 1 on CUDA)")
        compile: bool = option(False, "torch.compile the matching cost (one job at a time)")
        seed: int | None = option(None, "base of the per-image random seeds (None: 0)")
        mask_margin: float = option(
            MASK_MARGIN, "occluder growth of the masks at a 640 px longest side", unit="px")
        normal_smoothing: int | None = option(
            None, "normal smoothing radius at the matching scale (None: the preset's; 0 = "
            "off)", unit="px")
        kernel: str | None = option(
            None, f"matching cost implementation: {', '.join(KERNELS)} (None: auto)")
        scheduler: str | None = option(
            None, "where the tasks run: local:N or a Dask address (None: $COLMASK_SCHEDULER, "
            "else local job processes)")
        params: PatchMatchOptions | None = option(
            None, "Python only: the whole PatchMatchOptions, instead of the preset's")

    def __init__(self, options: Options | None = None, /, **overrides: Any) -> None:
        if isinstance(overrides.get("options"), PatchMatchOptions):  # the older keyword
            overrides["params"] = overrides.pop("options")
        super().__init__(options, **overrides)
        given = self.options
        preset, device, depth_range = given.preset, given.device, given.depth_range
        compile, seed, jobs = given.compile, given.seed, given.jobs
        normal_smoothing, kernel = given.normal_smoothing, given.kernel
        params = given.params
        if params is not None and not isinstance(params, PatchMatchOptions):
            raise ColmaskError("params takes a PatchMatchOptions (Python only); from the "
                               "command line use --preset and the other options")
        if params is None:
            if preset not in PRESETS:
                raise ColmaskError(
                    f"unknown MVS preset {preset!r}; valid: {', '.join(sorted(PRESETS))}"
                )
            params = PRESETS[preset]
        if compile:
            params = dataclasses.replace(params, compile=True)
        if seed is not None:  # the base of the per-image seeds (params.seed, 0 by default)
            params = dataclasses.replace(params, seed=int(seed))
        if normal_smoothing is not None:
            if normal_smoothing < 0:
                raise ColmaskError(
                    f"--normal-smoothing needs 0 or more px, got {normal_smoothing}"
                )
            params = dataclasses.replace(params, normal_smoothing=int(normal_smoothing))
        if kernel is not None:
            if kernel not in KERNELS:
                raise ColmaskError(f"unknown --kernel {kernel!r}; valid: {', '.join(KERNELS)}")
            params = dataclasses.replace(params, kernel=kernel)
        if jobs is not None and jobs < 1:
            raise ColmaskError(f"--jobs needs a positive count, got {jobs}")
        if compile and jobs is not None and jobs > 1:
            raise ColmaskError("--compile runs one job at a time (each job process would "
                               "compile anew): drop --jobs or --compile")
        # None = the local job processes; $COLMASK_SCHEDULER is read here (colmask.executors)
        self.scheduler = executors.resolve(given.scheduler)
        if compile and self.scheduler is not None:
            raise ColmaskError("--compile runs one job at a time (each Dask worker would "
                               "compile anew): drop --scheduler or --compile")
        if depth_range is not None and not (0 < depth_range[0] < depth_range[1]):
            raise ColmaskError(
                f"--depth-range needs 0 < MIN < MAX, got {depth_range[0]} {depth_range[1]}"
            )
        # an unknown or absent device fails here, before any work
        _device(device, here=self.scheduler is None)
        #: the resolved PatchMatchOptions (``options`` are the backend's declared Options)
        self.params = params
        self.preset, self.device_name = preset, device
        self.fixed_range, self.overwrite = depth_range, given.overwrite
        self.mask_margin = given.mask_margin  # px at 640 the occluders grow by (dense.validity)
        # torch's CPU threads per job and the jobs (views matched at once); None = chosen
        # in run(): on the CPU one job per core with one thread each. On a machine shared
        # with other work, 1 and 1: idle-spinning torch threads starve each other
        self.threads, self.jobs = given.threads, jobs

    def _parallelism(self, device) -> tuple[int, int | None]:
        """(jobs, torch threads or None = leave torch's setting) for this run."""
        cores = cpu_cores()
        if self.scheduler is not None:  # the cluster's workers; local:N says N itself
            return self.jobs or cores, self.threads
        if device.type != "cpu":
            return self.jobs or 1, self.threads
        if multiprocessing.current_process().daemon:
            # a daemonic process (a Dask worker running a whole sequence: colmask batch)
            # may start no job processes; its cluster spreads the work
            return 1, self.threads if self.threads is not None else 1
        busy = busy_cores() if self.threads is None and self.jobs is None else 0
        if busy >= cores:
            # an oversubscribed machine: torch's spinning workers would starve each other
            # (measured 10x slower with 2 threads than with 1 at load 10 on 2 cores)
            warnings.warn(
                f"{busy:.0f} other tasks running on {cores} cores: PatchMatch runs one view "
                "on 1 CPU thread (--jobs N / --threads N to choose)",
                stacklevel=3,
            )
            return 1, 1
        if self.params.compile:
            return 1, self.threads
        if self.jobs is None:
            jobs = 1 if self.threads is not None else min(cores, 4)
        else:
            jobs = self.jobs
        return jobs, self.threads if self.threads is not None else (1 if jobs > 1 else None)

    def _settings(self, workspace: Path, o: PatchMatchOptions,
                  masks_dir: Path | None) -> dict[str, Any]:
        """What this run's maps depend on, as it reads back from ``STATE``; masks inside the
        workspace by their relative path, so that a moved workspace still resumes."""
        options = {k: v for k, v in dataclasses.asdict(o).items() if k not in SPEED_ONLY}
        masks = None if masks_dir is None else Path(masks_dir).resolve()
        if masks is not None and masks.is_relative_to(workspace.resolve()):
            masks = masks.relative_to(workspace.resolve())
        return json.loads(json.dumps({
            "preset": self.preset,
            "masks": None if masks is None else str(masks),
            "mask_margin": self.mask_margin,
            "depth_range": self.fixed_range,
            **options,
        }))

    def _check_settings(self, workspace: Path, settings: dict[str, Any]) -> None:
        """Refuse maps made with other settings (hours of work), naming them; else record."""
        path = workspace / STATE
        maps = path.parent / "depth_maps"
        made = maps.is_dir() and any(maps.iterdir())  # a record without maps holds nothing
        # not read under --overwrite, so that it replaces a corrupt record too
        recorded = (read_json(path, "MVS state record")
                    if path.is_file() and made and not self.overwrite else None)
        if recorded is not None and recorded != settings:
            changes = ", ".join(
                f"{FLAGS.get(k, k)} {recorded.get(k)!r} -> {settings.get(k)!r}"
                for k in sorted(set(recorded) | set(settings), key=lambda k: k not in FLAGS)
                if recorded.get(k) != settings.get(k)
            )
            raise ColmaskError(
                f"{workspace} holds depth maps made with other settings ({changes}); rerun "
                "with those to resume, or pass --overwrite to recompute every image"
            )
        if recorded != settings:
            write_json(path, settings)

    @staticmethod
    def _cost_cut(o: PatchMatchOptions, masks: DenseMasks | None):
        """The options with the final cost cut this run applies, and mvs_report's
        ``cost_cut``: ``occluder_max_cost`` when the masks mark an occluder in any image
        (their missed parts are what the looser cut lets through), else ``max_cost``."""
        found = None
        if o.occluder_max_cost is not None and masks is not None:
            found = masks.occluder_image()
        if found is None:
            why = ("no mask marks an occluder" if masks is not None else "no masks")
            return o, {"max_cost": o.max_cost, "why": why}
        return dataclasses.replace(o, max_cost=o.occluder_max_cost), {
            "max_cost": o.occluder_max_cost,
            "why": f"the masks mark occluders ({found} and maybe others): the stricter cut "
                   "in every image"}

    def run(self, workspace: Path, masks_dir: Path | None = None) -> Path:
        import torch

        workspace = Path(workspace)
        started = time.time()  # under --overwrite, maps written from now on are this run's
        device = _device(self.device_name, here=self.scheduler is None)
        jobs, threads = self._parallelism(device)
        if threads is not None:
            torch.set_num_threads(max(1, int(threads)))
        if device.type == "cuda" and self.scheduler is None:
            torch.cuda.reset_peak_memory_stats(device)
        timer = StageTimer()
        # the kernel is chosen (and the native one built) here, once, not in every job
        o = self.params
        o = dataclasses.replace(o, kernel=resolve_kernel(
            "torch" if o.compile and o.kernel == "auto" else o.kernel, device))
        with timer("read_model"):
            ws = read_workspace(workspace)
            if self.fixed_range is None:
                require_points(ws)
            masks = None
            if masks_dir is not None:  # every image has a mask of its size, before any work
                masks = DenseMasks(ws, masks_dir, self.mask_margin)
        self._check_settings(workspace, self._settings(workspace, o, masks_dir))
        o, cut = self._cost_cut(o, masks)
        selection = ViewSelectionOptions(max_candidates=o.max_candidates, num_sources=o.num_sources)
        plan: dict[int, dict[str, Any]] = {}
        skipped: list[dict[str, str]] = []
        with timer("view_selection"):
            for v in ws.views:
                ranked = rank_sources(ws, v, selection)
                rng = self.fixed_range or depth_range(ws, v, o.depth_range_scale)
                if not ranked:
                    skipped.append({"name": v.name, "reason": "no usable source view"})
                elif rng is None:
                    skipped.append(
                        {
                            "name": v.name,
                            "reason": "no sparse point in front of the camera; pass --depth-range",
                        }
                    )
                else:
                    plan[v.index] = {
                        "sources": [i for i, _ in ranked[: o.num_sources]],
                        "candidates": ranked,
                        "range": rng,
                    }
        # a skipped image has no depth map, so it cannot serve the geometric pass either
        for p in plan.values():
            p["sources"] = [i for i in p["sources"] if i in plan] or p["sources"]

        per_image: dict[str, dict[str, Any]] = {}
        todo = [v for v in ws.views if v.index in plan]
        pending = {
            kind: [v.index for v in todo
                   if self.overwrite or not complete(workspace, v.name, kind)]
            for kind in ("photometric", "geometric")
        }
        # no more job processes than views to match (none at all on a complete rerun)
        busy = min(jobs, max(len(p) for p in pending.values()))
        # what a worker needs to match views: the sources and ranges, not the candidates
        task = Task(workspace, None if masks_dir is None else Path(masks_dir),
                     self.mask_margin, o, str(device),
                     {i: {"sources": p["sources"], "range": p["range"]} for i, p in plan.items()},
                     uuid.uuid4().hex, started if self.overwrite else None)
        scheduler = self.scheduler if busy else None  # no cluster for a complete rerun
        with ExitStack() as stack:
            with timer("workers") if scheduler else nullcontext():  # a cluster's start-up
                match, job_peaks, workers = stack.enter_context(
                    open_jobs(Job(task, ws, masks), busy, scheduler))
            for kind, indices in pending.items():
                with timer(kind):
                    for index, seconds in match(kind, indices, f"mvs {kind}"):
                        if seconds is None:  # finished by a lost worker's attempt
                            continue
                        per_image.setdefault(ws.views[index].name, {})[f"{kind}_s"] = round(
                            seconds, 3
                        )

        with timer("report"):
            if scheduler:  # what writes cut short on the cluster's lost workers left
                remove_partial_files(ws.stereo_dir)
            write_stereo_configs(ws, [v.name for v in todo])
            points = 0
            images = []
            for v in todo:
                depth = read_array(depth_map_path(workspace, v.name, "geometric"))
                valid = int(np.count_nonzero(depth > 0))
                points += valid
                entry = per_image.setdefault(v.name, {})
                entry.update(
                    sources=[ws.views[i].name for i in plan[v.index]["sources"]],
                    depth_range_m=[round(x, 4) for x in plan[v.index]["range"]],
                    valid_ratio=round(valid / depth.size, 4),
                )
                images.append(v.name)
        seconds = timer.as_dict()
        computed = [e for e in per_image.values() if "photometric_s" in e or "geometric_s" in e]
        report: dict[str, Any] = {
            "images": len(images),
            "seconds": seconds,
            "seconds_per_image": round(
                (seconds.get("photometric", 0) + seconds.get("geometric", 0))
                / max(len(computed), 1),
                3,
            ),
            "points": points,
            # this process and every job process at its peak: a bound on the run's memory
            "peak_rss_mib": round(peak_rss_mib() + sum(job_peaks.values()), 1),
            "backend": self.name,
            "preset": self.preset,
            "device": str(device),
            "threads": (1 if scheduler else torch.get_num_threads())
            if device.type == "cpu" else None,
            "jobs": workers if scheduler else jobs,
            **({"scheduler": scheduler} if scheduler else {}),
            "kernel": o.kernel,
            "cost_cut": cut,
            **(masks.report() if masks is not None else {"masks": None}),
            "skipped": skipped,
            "size": [ws.views[0].width, ws.views[0].height],
            "options": dataclasses.asdict(o),
            "per_image": per_image,
        }
        gpu = gpu_peak_mib() if device.type == "cuda" else None
        if gpu is not None:
            report["gpu_peak_mib"] = gpu
        write_json(workspace / REPORT, report)
        return ws.stereo_dir


@hookimpl
def register_mvs_backends(register) -> None:
    register(PatchMatchBackend)
