"""Where a stage's independent tasks run: local job processes (the default) or a Dask cluster.

:func:`make_executor` is the one seam: a context manager yielding a
``concurrent.futures.Executor`` for ``scheduler``:

- ``None`` or ``""`` (and ``COLMASK_SCHEDULER`` unset): a ``ProcessPoolExecutor`` of
  ``jobs`` spawned processes, as colmask always ran; Dask is not imported;
- ``"local:N"`` (``"local"``: N = ``jobs``): an in-process ``distributed.LocalCluster`` of
  N worker processes with one thread each on 127.0.0.1, for one big machine and tests;
- anything else: the address of a running Dask scheduler (``tcp://HOST:8786``).

On Dask a task that raises is retried ``retries`` times, and the scheduler reruns a
task whose worker died (up to ``distributed.scheduler.allowed-failures`` times, 3 by
default) before it fails with ``KilledWorker``: tasks must be idempotent (docs/scale-out.md).
Dask is the optional extra ``colmask[dask]``.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from collections.abc import Callable, Iterator
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from typing import Any

from colmask.errors import ColmaskError

SCHEDULER_ENV = "COLMASK_SCHEDULER"
#: times a Dask task that raises is submitted again (an NFS hiccup; a lost worker is the
#: scheduler's allowed-failures)
RETRIES = 2
#: how long a Client waits for a scheduler that does not answer, s
CONNECT_TIMEOUT_S = 20
NO_DASK = "--scheduler needs Dask: pip install 'colmask[dask]'"
#: the Dask settings a ``local:N`` cluster starts with, each of which made PatchMatch
#: slower on a worker than in a local job process (docs/scale-out.md, "Keep the workers'
#: CPU for the tasks": together 12-24 % of the depth stage): glibc's MALLOC_TRIM_THRESHOLD_,
#: which turns off malloc's adaptive mmap threshold, so that every large array is mapped
#: and unmapped afresh; the statistical profiler, which takes the GIL every 10 ms to walk
#: the task's stack; the event loop's 20 ms health tick
LOCAL_WORKER_CONFIG = {
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
}


def resolve(scheduler: str | None) -> str | None:
    """``scheduler``, else ``$COLMASK_SCHEDULER``; None = the local job processes. Checks
    the form and that Dask is installed, before any work (one-line ColmaskError)."""
    if scheduler is None:
        scheduler = os.environ.get(SCHEDULER_ENV)
    scheduler = (scheduler or "").strip() or None
    if scheduler is None:
        return None
    local_workers(scheduler, 1)  # a malformed local:N fails here
    if importlib.util.find_spec("distributed") is None:
        raise ColmaskError(NO_DASK)
    return scheduler


def local_workers(scheduler: str, jobs: int) -> int | None:
    """N of ``local:N`` (``jobs`` for ``local``); None for a scheduler address."""
    if scheduler != "local" and not scheduler.startswith("local:"):
        return None
    count = scheduler.partition(":")[2] or str(jobs)
    if not count.isdigit() or int(count) < 1:
        raise ColmaskError(f"--scheduler local:N needs a positive worker count, got {scheduler!r}")
    return int(count)


class DaskExecutor(Executor):
    """A ``concurrent.futures`` executor on a Dask ``Client`` (its ``get_executor``), with
    the cluster's address, dashboard and live worker count."""

    def __init__(self, client, *, retries: int, resources: dict[str, float] | None,
                 local: bool = False) -> None:
        kwargs: dict[str, Any] = {"retries": retries, "pure": False}
        if resources:
            kwargs["resources"] = resources
        self.client, self.local = client, local
        self._executor = client.get_executor(**kwargs)

    def submit(self, fn: Callable, /, *args, **kwargs) -> Future:
        return self._executor.submit(fn, *args, **kwargs)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        self._executor.shutdown(wait=wait and not cancel_futures)

    @property
    def address(self) -> str:
        return self.client.scheduler.address

    @property
    def dashboard(self) -> str | None:
        """The dashboard's link; a scheduler without bokeh serves none at it (the link is
        formatted from the config), as does an in-process LocalCluster here without bokeh."""
        if self.local and importlib.util.find_spec("bokeh") is None:
            return None
        return self.client.dashboard_link

    @property
    def workers(self) -> int:
        """Workers the scheduler knows now (at least 1: an adaptive cluster may be growing)."""
        return max(1, len(self.client.scheduler_info().get("workers", {})))


def workers(executor: Executor) -> int:
    """How many tasks ``executor`` runs at once."""
    if isinstance(executor, DaskExecutor):
        return executor.workers
    return max(1, int(getattr(executor, "_max_workers", 1)))


def lost_worker(exc: BaseException) -> bool:
    """Whether ``exc`` says the process running a task died (killed, out of memory)."""
    if isinstance(exc, BrokenProcessPool):
        return True
    scheduler = sys.modules.get("distributed.scheduler")  # never imported for this check
    return scheduler is not None and isinstance(exc, scheduler.KilledWorker)


@contextmanager
def make_executor(
    scheduler: str | None = None,
    jobs: int = 1,
    *,
    initializer: Callable[..., Any] | None = None,
    initargs: tuple = (),
    retries: int = RETRIES,
    resources: dict[str, float] | None = None,
) -> Iterator[Executor]:
    """The executor for ``scheduler`` (see the module docstring), shut down on exit, also
    on Ctrl-C: pending tasks are cancelled, a LocalCluster is closed.

    ``initializer(*initargs)`` runs in each local job process only (a warm-up: a task must
    not need it, as Dask workers never run it). ``retries`` and ``resources`` (e.g.
    ``{"GPU": 1}``: only workers started with ``--resources GPU=1`` take the tasks) apply
    to Dask only."""
    scheduler = resolve(scheduler)
    if scheduler is None:
        import multiprocessing

        pool = ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=initializer, initargs=initargs)
        try:
            yield pool
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        return
    with _client(scheduler, jobs) as client:
        local = local_workers(scheduler, jobs) is not None
        pool = DaskExecutor(client, retries=retries, resources=resources, local=local)
        where = f"local cluster of {pool.workers} workers" if local else "cluster"
        dashboard = pool.dashboard
        print(f"colmask: Dask {where} at {pool.address}; dashboard "
              f"{dashboard or 'off (pip install bokeh)'}", file=sys.stderr)
        try:
            yield pool
        finally:
            pool.shutdown(wait=False, cancel_futures=True)


@contextmanager
def _client(scheduler: str, jobs: int):
    """A connected ``distributed.Client`` (and its LocalCluster for ``local:N``), closed on
    exit."""
    try:
        import dask
        import distributed
    except ImportError as exc:
        raise ColmaskError(NO_DASK) from exc
    count = local_workers(scheduler, jobs)
    cluster = None
    if count is not None:
        # the dashboard needs bokeh, which dask[distributed] does not bring
        dashboard = ":0" if importlib.util.find_spec("bokeh") is not None else None
        with dask.config.set(LOCAL_WORKER_CONFIG):
            cluster = distributed.LocalCluster(
                n_workers=count, threads_per_worker=1, processes=True, host="127.0.0.1",
                dashboard_address=dashboard,
            )
        address = cluster
    else:
        address = scheduler
    try:
        try:
            client = distributed.Client(address, timeout=f"{CONNECT_TIMEOUT_S}s")
        except OSError as exc:  # refused, unknown host, no answer in time
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise ColmaskError(f"cannot reach the Dask scheduler {scheduler}: {reason}") from exc
        try:
            yield client
        finally:
            client.close()
    finally:
        if cluster is not None:
            cluster.close()
