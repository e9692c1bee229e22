"""The built-in ``patchmatch`` MVS backend: a workspace in, COLMAP depth and normal maps out.

Two sweeps over the images, one reference view at a time (memory does not
grow with the image count): the photometric rounds write
``<name>.photometric.bin``; the geometric-consistency pass, which needs every
source's photometric depth, writes ``<name>.geometric.bin``. Beside depth and
normal maps it writes ``cost_maps/`` (aggregated NCC cost, 2 = none),
``confidence_maps/`` (1 - cost, clipped to [0, 1]) and ``weak_maps/``
(1 = unreliable pixel, which fusion tests with APD's stricter threshold).
Every file is written atomically; an image whose files all exist is skipped
on a rerun unless ``overwrite``. On the CPU, ``jobs`` reference views are
matched at once, each in its own thread on one core (torch releases the GIL
in its kernels): per image that is faster than spreading one image over the
cores, whose kernels are too small to split well (docs/dense.md).
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from colmask.dense.masks import MASK_MARGIN, DenseMasks
from colmask.dense.patchmatch import PRESETS, DepthResult, FrameCache, PatchMatch, PatchMatchOptions
from colmask.dense.views import ViewSelectionOptions, depth_range, rank_sources, require_points
from colmask.dense.workspace import View, Workspace, read_workspace
from colmask.depth_maps import depth_map_path, normal_map_path, read_array, write_array
from colmask.errors import ColmaskError
from colmask.files import write_json, write_text
from colmask.hookspecs import hookimpl
from colmask.interfaces import MVSBackend
from colmask.progress import progress
from colmask.report import StageTimer, gpu_peak_mib, peak_rss_mib

REPORT = "mvs_report.json"


def map_path(workspace: Path, folder: str, name: str, kind: str) -> Path:
    return Path(workspace) / "stereo" / folder / f"{name}.{kind}.bin"


def _paths(workspace: Path, name: str, kind: str) -> dict[str, Path]:
    return {
        "normal": normal_map_path(workspace, name, kind),
        "cost": map_path(workspace, "cost_maps", name, kind),
        "weak": map_path(workspace, "weak_maps", name, kind),
        "depth": depth_map_path(workspace, name, kind),  # last: its presence means complete
    }


def read_result(workspace: Path, name: str, kind: str) -> DepthResult:
    """The maps a finished pass wrote; a corrupt file raises naming itself."""
    p = _paths(workspace, name, kind)
    return DepthResult(
        depth=read_array(p["depth"]),
        normal=read_array(p["normal"]),
        cost=read_array(p["cost"]),
        weak=read_array(p["weak"]) > 0.5,
    )


def _write_result(workspace: Path, name: str, kind: str, res: DepthResult) -> None:
    p = _paths(workspace, name, kind)
    write_array(p["normal"], res.normal)
    write_array(p["cost"], res.cost)
    write_array(p["weak"], res.weak.astype(np.float32))
    if kind == "geometric":
        write_array(map_path(workspace, "confidence_maps", name, kind), np.clip(1 - res.cost, 0, 1))
    write_array(p["depth"], res.depth)


def _complete(workspace: Path, name: str, kind: str) -> bool:
    return all(path.is_file() for path in _paths(workspace, name, kind).values())


def _device(device: str):
    import torch

    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ColmaskError(
            f"--device {device} requested but torch sees no CUDA device; use --device cpu"
        )
    if device != "cpu" and not device.startswith("cuda"):
        raise ColmaskError(f"unknown device {device!r}; valid: cpu, cuda, cuda:N")
    return torch.device(device)


def cpu_cores() -> int:
    """Cores this process may run on (the affinity mask, not the host's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def busy_cores(samples: int = 5, interval: float = 0.05) -> float:
    """Threads running now besides this reader: the median over ``samples`` readings of the
    runnable count in /proc/loadavg, less one. The load average would count this run's own
    previous stages for a minute (SfM just used every core). Elsewhere: the load average."""
    counts = []
    for i in range(samples):
        try:
            with open("/proc/loadavg") as f:
                counts.append(int(f.read().split()[3].split("/")[0]) - 1)
        except (OSError, IndexError, ValueError):
            return os.getloadavg()[0]
        if i + 1 < samples:
            time.sleep(interval)
    return float(sorted(counts)[len(counts) // 2])


def each(items: Sequence, fn: Callable, jobs: int, desc: str) -> Iterator[tuple[Any, Any]]:
    """(item, fn(item)) for every item as each finishes, ``jobs`` at a time in threads, under a
    progress bar. The first failure is raised and the items not yet started are dropped."""
    if jobs <= 1 or len(items) <= 1:
        for item in progress(items, desc=desc, total=len(items)):
            yield item, fn(item)
        return
    with ThreadPoolExecutor(jobs, thread_name_prefix="colmask-mvs") as pool:
        futures = {pool.submit(fn, item): item for item in items}
        try:
            for done in progress(as_completed(futures), desc=desc, total=len(futures)):
                yield futures[done], done.result()
        finally:
            for future in futures:
                future.cancel()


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

    def __init__(
        self,
        *,
        preset: str = "paper",
        device: str = "cpu",
        depth_range: tuple[float, float] | None = None,
        overwrite: bool = False,
        options: PatchMatchOptions | None = None,
        threads: int | None = None,
        jobs: int | None = None,
        compile: bool = False,
        seed: int | None = None,
        mask_margin: float = MASK_MARGIN,
    ) -> None:
        if options is None:
            if preset not in PRESETS:
                raise ColmaskError(
                    f"unknown MVS preset {preset!r}; valid: {', '.join(sorted(PRESETS))}"
                )
            options = PRESETS[preset]
        if compile:
            options = dataclasses.replace(options, compile=True)
        if seed is not None:  # the base of the per-image seeds (options.seed, 0 by default)
            options = dataclasses.replace(options, seed=int(seed))
        if jobs is not None and jobs < 1:
            raise ColmaskError(f"--jobs needs a positive count, got {jobs}")
        if compile and jobs is not None and jobs > 1:
            raise ColmaskError("--compile runs one job at a time (torch.compile is not "
                               "thread-safe): drop --jobs or --compile")
        if depth_range is not None and not (0 < depth_range[0] < depth_range[1]):
            raise ColmaskError(
                f"--depth-range needs 0 < MIN < MAX, got {depth_range[0]} {depth_range[1]}"
            )
        self.preset, self.options, self.device_name = preset, options, device
        self.fixed_range, self.overwrite = depth_range, overwrite
        self.mask_margin = mask_margin  # px at 640 the occluders grow by (colmask.dense.masks)
        # torch's CPU threads per job and the jobs (views matched at once); None = chosen
        # in run(): on the CPU one job per core with one thread each. On a machine shared
        # with other work, 1 and 1: idle-spinning torch threads starve each other
        self.threads, self.jobs = threads, jobs

    def _parallelism(self, device) -> tuple[int, int | None]:
        """(jobs, torch threads or None = leave torch's setting) for this run."""
        cores = cpu_cores()
        if device.type != "cpu":
            return self.jobs or 1, self.threads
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
        if self.options.compile:
            return 1, self.threads
        if self.jobs is None:
            jobs = 1 if self.threads is not None else min(cores, 4)
        else:
            jobs = self.jobs
        return jobs, self.threads if self.threads is not None else (1 if jobs > 1 else None)

    def run(self, workspace: Path, masks_dir: Path | None = None) -> Path:
        import torch

        workspace = Path(workspace)
        device = _device(self.device_name)
        jobs, threads = self._parallelism(device)
        if threads is not None:
            torch.set_num_threads(max(1, int(threads)))
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        timer = StageTimer()
        o = self.options
        with timer("read_model"):
            ws = read_workspace(workspace)
            if self.fixed_range is None:
                require_points(ws)
            masks = None
            if masks_dir is not None:  # every image has a mask of its size, before any work
                masks = DenseMasks(ws, masks_dir, self.mask_margin)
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
        local = threading.local()  # per job: its PatchMatch state and bounded caches

        def worker():
            if not hasattr(local, "pm"):
                local.pm = PatchMatch(o, device)
                local.cache = FrameCache(ws, masks, device, o.source_cache)
                local.depths = {}
            return local

        def frames(view: View):
            return [worker().cache.get(view, s) for s in o.scales]

        def full(view: View):
            return None if o.scales[-1] == 1 else worker().cache.get(view, 1)

        def source_depth(i: int) -> np.ndarray | None:
            depths = worker().depths
            if i not in depths:
                path = depth_map_path(workspace, ws.views[i].name, "photometric")
                depths[i] = read_array(path) if path.is_file() else None
                while len(depths) > o.source_cache:
                    depths.pop(next(iter(depths)))
            return depths[i]

        def photometric(v: View) -> float:
            start = time.perf_counter()
            srcs = [frames(ws.views[i]) for i in plan[v.index]["sources"]]
            res = worker().pm.estimate(
                frames(v), srcs, plan[v.index]["range"], seed=v.index, full=full(v)
            )
            _write_result(workspace, v.name, "photometric", res)
            return time.perf_counter() - start

        def geometric(v: View) -> float:
            start = time.perf_counter()
            init = read_result(workspace, v.name, "photometric")
            if o.geometric_iterations <= 0:
                _write_result(workspace, v.name, "geometric", init)
                return time.perf_counter() - start
            src_ids = plan[v.index]["sources"]
            res = worker().pm.estimate(
                frames(v),
                [frames(ws.views[i]) for i in src_ids],
                plan[v.index]["range"],
                seed=v.index,
                init=init,
                source_depths=[source_depth(i) for i in src_ids],
                full=full(v),
            )
            _write_result(workspace, v.name, "geometric", res)
            return time.perf_counter() - start

        for kind, fn in (("photometric", photometric), ("geometric", geometric)):
            pending = [
                v for v in todo if self.overwrite or not _complete(workspace, v.name, kind)
            ]
            with timer(kind):
                for v, seconds in each(pending, fn, jobs, f"mvs {kind}"):
                    per_image.setdefault(v.name, {})[f"{kind}_s"] = round(seconds, 3)

        with timer("report"):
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
            "peak_rss_mib": peak_rss_mib(),
            "backend": self.name,
            "preset": self.preset,
            "device": str(device),
            "threads": torch.get_num_threads() if device.type == "cpu" else None,
            "jobs": jobs,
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
