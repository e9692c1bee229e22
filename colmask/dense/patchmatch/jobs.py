"""The built-in PatchMatch's jobs: where and how many reference views are matched at once.

A run's :class:`Task` carries paths and settings, never arrays, to a job process or a
Dask worker, which reads its :class:`Job` (workspace and masks) from them and keeps one
:class:`Matcher` (PatchMatch and bounded frame caches) per run and thread. On the CPU
``jobs`` views are matched at once, each in its own job process on one core: per image
that is faster than spreading one image over the cores, whose kernels are too small to
split well, and than threads, which the GIL serialises through PatchMatch's many small
torch calls (docs/dense.md). With a Dask ``scheduler`` (colmask.executors) batches of
neighbouring reference views are tasks of the cluster, whose workers read the workspace
from its path and skip maps already written, so that a lost worker's task reruns
cleanly (docs/scale-out.md).
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from colmask import executors
from colmask.dense.patchmatch.estimator import PatchMatch
from colmask.dense.patchmatch.frames import FrameCache
from colmask.dense.patchmatch.maps import complete, read_result, write_result
from colmask.dense.patchmatch.options import PatchMatchOptions
from colmask.dense.validity import DenseMasks
from colmask.dense.workspace import View, Workspace, read_workspace
from colmask.errors import ColmaskError
from colmask.io.depth_maps import depth_map_path, read_array
from colmask.progress import progress
from colmask.reports.timing import peak_rss_mib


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

@dataclasses.dataclass(frozen=True)
class Task:
    """What a depth task carries to its job process or Dask worker: paths and settings, never
    arrays (a worker may be another machine on the shared filesystem). plan: per planned
    view index its ``sources`` (view indices) and depth ``range``; ``token`` names the run,
    for each worker's cached matcher; ``redo_before``: under --overwrite, complete maps older
    than this (s since the epoch) are matched again, newer ones (a lost attempt's) kept."""

    workspace: Path
    masks_dir: Path | None
    mask_margin: float
    options: PatchMatchOptions
    device: str
    plan: dict[int, dict[str, Any]]
    token: str
    redo_before: float | None = None

    def done(self, name: str, kind: str) -> bool:
        """Whether ``name``'s ``kind`` maps are complete and of this run's settings (the
        state record refuses others), so that a rerun task skips them."""
        if not complete(self.workspace, name, kind):
            return False
        made = depth_map_path(self.workspace, name, kind).stat().st_mtime
        return self.redo_before is None or made >= self.redo_before


@dataclasses.dataclass(frozen=True)
class Job:
    """A task's workspace and masks as read, beside it: what a matcher needs."""

    task: Task
    ws: Workspace
    masks: DenseMasks | None

    @classmethod
    def read(cls, task: Task) -> Job:
        """The job of ``task`` read from its paths, in a worker that got only the task."""
        ws = read_workspace(task.workspace)
        masks = None if task.masks_dir is None else DenseMasks(ws, task.masks_dir,
                                                               task.mask_margin)
        return cls(task, ws, masks)


class Matcher:
    """One job's PatchMatch state and bounded caches: matches a view and writes its maps."""

    def __init__(self, job: Job) -> None:
        import torch

        self.job, self.task, self.o = job, job.task, job.task.options
        self.pm = PatchMatch(self.o, job.task.device)
        self.cache = FrameCache(job.ws, job.masks, torch.device(job.task.device),
                                self.o.source_cache)
        self.depths: dict[int, np.ndarray | None] = {}

    def __call__(self, kind: str, index: int) -> float:
        """Seconds taken to match view ``index``'s ``kind`` pass and write its maps."""
        start = time.perf_counter()
        task, view = self.task, self.job.ws.views[index]
        name, plan = view.name, task.plan[index]
        init = read_result(task.workspace, name, "photometric") if kind == "geometric" else None
        if init is not None and self.o.geometric_iterations <= 0:
            res = init
        else:
            res = self.pm.estimate(
                self._frames(view),
                [self._frames(self.job.ws.views[i]) for i in plan["sources"]],
                plan["range"],
                seed=index,
                init=init,
                source_depths=None if init is None else [
                    self._source_depth(i) for i in plan["sources"]
                ],
                full=self._full(view),
            )
        write_result(task.workspace, name, kind, res)
        return time.perf_counter() - start

    def _frames(self, view: View):
        return [self.cache.get(view, s) for s in self.o.scales]

    def _full(self, view: View):
        return None if self.o.scales[-1] == 1 else self.cache.get(view, 1)

    def _source_depth(self, i: int) -> np.ndarray | None:
        if i not in self.depths:
            path = depth_map_path(self.task.workspace, self.job.ws.views[i].name, "photometric")
            self.depths[i] = read_array(path) if path.is_file() else None
            while len(self.depths) > self.o.source_cache:
                self.depths.pop(next(iter(self.depths)))
        return self.depths[i]


#: a job process's or Dask worker's matchers, per (run token, thread): one run's at a time
_MATCHERS: dict[tuple[str, int], Matcher] = {}
_MATCHERS_LOCK = threading.Lock()


def _matcher(task: Task, job: Job | None = None) -> Matcher:
    """This thread's matcher for ``task``'s run, made (from ``job``, else read from the
    task's paths) on its first task; a later run's first task drops the earlier run's."""
    key = (task.token, threading.get_ident())
    with _MATCHERS_LOCK:
        matcher = _MATCHERS.get(key)
    if matcher is None:
        import torch

        torch.set_num_threads(1)  # one core per worker process, as the local job processes
        matcher = Matcher(job or Job.read(task))
        with _MATCHERS_LOCK:
            for other in [k for k in _MATCHERS if k[0] != task.token]:
                del _MATCHERS[other]
            _MATCHERS[key] = matcher
    return matcher


def _start_job(job: Job) -> None:
    """Initialiser of a local job process: its matcher from the job as the parent read it
    (a Dask worker reads its own from the task's paths)."""
    _matcher(job.task, job)


def _match_views(task: Task, kind: str, indices: Sequence[int]) -> list[tuple]:
    """Match views ``indices``' ``kind`` pass, in a job process or Dask worker: per view
    (index, seconds or None where its maps were done already, worker, peak RSS MiB so far).
    Idempotent: a task rerun after its worker died skips the maps that worker finished."""
    import socket

    matcher, results = _matcher(task), []
    worker = (socket.gethostname(), os.getpid())
    for index in indices:
        name = matcher.job.ws.views[index].name
        seconds = None if task.done(name, kind) else matcher(kind, index)
        results.append((index, seconds, worker, peak_rss_mib()))
    return results


#: Dask tasks per worker and pass (each a batch of consecutive reference views): enough that
#: a slow or lost worker delays a pass little, few enough that a task's neighbouring views
#: share its frame cache
TASKS_PER_WORKER = 4


@contextmanager
def open_jobs(job: Job, jobs: int, scheduler: str | None = None):
    """(match, job_peaks, workers): ``match(kind, indices, desc)`` yields (index, seconds or
    None) as each view finishes, ``jobs`` at a time, under a progress bar; ``job_peaks``
    {worker: peak RSS MiB} of the job processes; ``workers`` how many views run at once.
    One job runs here; several run in job processes on the CPU (spawned, each with one torch
    thread and its own caches for both passes) and in threads on CUDA; with ``scheduler``,
    batches of views run as tasks of that Dask cluster (colmask.executors). The first
    failure is raised and the views not yet started are dropped."""
    job_peaks: dict[Any, float] = {}
    if jobs <= 1 and scheduler is None:
        matcher = Matcher(job)

        def match(kind: str, indices: Sequence[int], desc: str):
            for index in progress(indices, desc=desc, total=len(indices)):
                yield index, matcher(kind, index)

        yield match, job_peaks, 1
        return
    if job.task.device != "cpu" and scheduler is None:
        pool = ThreadPoolExecutor(jobs, thread_name_prefix="colmask-mvs")
        local = threading.local()

        def in_thread(kind: str, batch: Sequence[int]) -> list[tuple]:
            if not hasattr(local, "matcher"):
                local.matcher = Matcher(job)
            return [(index, local.matcher(kind, index), None, 0.0) for index in batch]

        try:
            yield _matching(lambda kind, batch: pool.submit(in_thread, kind, batch), job_peaks,
                            scheduler, 0), job_peaks, jobs
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        return
    # a task on a GPU worker asks for its GPU: only workers started with GPU=1 take it
    resources = {"GPU": 1} if job.task.device != "cpu" else None
    # "" is the local job processes, whatever $COLMASK_SCHEDULER says
    with executors.make_executor(scheduler or "", jobs, initializer=_start_job, initargs=(job,),
                                 resources=resources) as pool:
        workers = executors.workers(pool)

        def submit(kind: str, batch: Sequence[int]):
            return pool.submit(_match_views, job.task, kind, list(batch))

        # the local job processes take one view at a time, as they always did
        size = 0 if scheduler is None else TASKS_PER_WORKER * workers
        yield _matching(submit, job_peaks, scheduler, size), job_peaks, workers


def _matching(submit: Callable, job_peaks: dict, scheduler: str | None, tasks: int):
    """``match`` of :func:`open_jobs`: the views in about ``tasks`` batches of neighbours (0: one
    view per task), each submitted by ``submit(kind, batch)`` for a future of
    :func:`_match_views`'s list."""

    def match(kind: str, indices: Sequence[int], desc: str):
        size = max(1, -(-len(indices) // tasks)) if tasks else 1
        batches = [indices[i:i + size] for i in range(0, len(indices), size)]
        futures = [submit(kind, batch) for batch in batches]

        def finished():
            for done in as_completed(futures):
                try:
                    results = done.result()
                except Exception as exc:
                    if not executors.lost_worker(exc):
                        raise
                    if scheduler is None:
                        raise ColmaskError(
                            "a PatchMatch job process died (out of memory?); try --jobs 1"
                        ) from exc
                    raise ColmaskError(
                        f"Dask workers of {scheduler} died running one PatchMatch task as "
                        "often as distributed.scheduler.allowed-failures allows (out of "
                        "memory?); the finished maps are kept: rerun to resume"
                    ) from exc
                for index, seconds, worker, peak in results:
                    if worker:
                        job_peaks[worker] = max(job_peaks.get(worker, 0.0), peak)
                    yield index, seconds

        try:
            yield from progress(finished(), desc=desc, total=len(indices))
        finally:
            for future in futures:
                future.cancel()

    return match

