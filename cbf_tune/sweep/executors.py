"""Where the cells run: a local process pool (the default), or a Dask distributed cluster.

Each backend submits :func:`cbf_tune.sweep.engine.run_cell` for a cell and yields the
finished futures as they complete; the driver (:func:`cbf_tune.sweep.engine.run_sweep`) writes
each result as it arrives, in the calling process, so workers need no shared file system.

* :class:`LocalPool` — :class:`concurrent.futures.ProcessPoolExecutor` with processes
  started by ``spawn`` that ignore SIGINT (the driver handles it and ends them). A worker
  that dies breaks the pool: the pool is started again and the unfinished cells are
  submitted again.
* :class:`DaskBackend` — a :class:`distributed.Client`: connected to a running scheduler
  (``tcp://HOST:8786``), or to a :class:`distributed.LocalCluster` of N worker processes
  that it starts and stops. A worker that dies mid-cell is replaced by the cluster and the
  scheduler runs its cells again elsewhere (up to ``distributed.scheduler.allowed-failures``
  deaths per cell, default 3; then the cell is failed).
* :class:`InProcess` — runs cells one at a time in this process (one cell to run, or
  ``processes=1``), with no start-up cost.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import logging
import multiprocessing
import os
import signal
import sys
import uuid
from collections.abc import Iterable, Iterator
from typing import Any

from ..errors import CBFTuneError, ConfigError, SolverNotFoundError

__all__ = ["Backend", "DaskBackend", "InProcess", "LocalPool", "PoolBroken", "make_backend"]

log = logging.getLogger(__name__)


#: Dask settings of the local clusters that ``--workers N`` starts (passed to the workers).
LOCAL_CLUSTER_CONFIG = {"distributed.worker.profile.enabled": False}


class PoolBroken(CBFTuneError, RuntimeError):
    """The worker processes died; the backend must be restarted (:meth:`Backend.restart`)."""


class Backend:
    """The interface the driver uses (see the module docstring)."""

    #: Number of cells that run at once.
    workers: int = 1
    #: Shown in the progress line and the log.
    description: str = ""

    def submit(self, fn: Any, *args: Any) -> Any:
        raise NotImplementedError

    def as_completed(self, futures: Iterable[Any]) -> Iterator[Any]:
        raise NotImplementedError

    def result(self, future: Any) -> Any:
        """The future's value; raises :class:`PoolBroken` if its worker process died."""
        raise NotImplementedError

    def restart(self) -> None:
        """Start again after :class:`PoolBroken`."""

    def close(self, *, kill: bool = False) -> None:
        """Stop (``kill``: end running cells now, as on SIGINT)."""


class InProcess(Backend):
    """Run each cell when it is submitted, in this process."""

    description = "in this process"

    def submit(self, fn: Any, *args: Any) -> Any:
        fut: cf.Future = cf.Future()
        try:
            fut.set_result(fn(*args))
        except Exception as exc:  # the driver records it as the cell's failure
            fut.set_exception(exc)
        return fut

    def as_completed(self, futures: Iterable[Any]) -> Iterator[Any]:
        return iter(list(futures))

    def result(self, future: Any) -> Any:
        return future.result()


def _worker_init(driver: int | None = None) -> None:
    """Pool worker initializer: SIGINT is the driver's to handle (it ends the workers).

    On Linux the worker also asks the kernel for SIGKILL when its parent dies
    (``prctl(PR_SET_PDEATHSIG)``), so a driver killed with SIGKILL leaves no orphan workers
    (nor the resource tracker, which exits once no process holds its pipe)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        import ctypes

        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
        if driver is not None and os.getppid() != driver:  # it died before the prctl
            os._exit(1)


class LocalPool(Backend):
    """A pool of ``processes`` local worker processes (default: every core)."""

    def __init__(self, processes: int | None = None) -> None:
        self.workers = int(processes or os.cpu_count() or 1)
        self.description = f"local pool of {self.workers} process(es)"
        self._pool = self._start()

    def _start(self) -> cf.ProcessPoolExecutor:
        return cf.ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_worker_init,
            initargs=(os.getpid(),),
        )

    def submit(self, fn: Any, *args: Any) -> Any:
        return self._pool.submit(fn, *args)

    def as_completed(self, futures: Iterable[Any]) -> Iterator[Any]:
        return cf.as_completed(list(futures))

    def result(self, future: Any) -> Any:
        try:
            return future.result()
        except cf.process.BrokenProcessPool as exc:
            raise PoolBroken(f"a worker process died ({exc})") from exc

    def restart(self) -> None:
        self.close(kill=True)
        self._pool = self._start()

    def close(self, *, kill: bool = False) -> None:
        pool = self._pool
        if kill:
            # the executor has no public way to end running tasks (Python < 3.14): end its
            # processes, then shut it down without waiting
            procs = list(getattr(pool, "_processes", {}).values())
            pool.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                if p.is_alive():
                    p.terminate()
            for p in procs:
                p.join(timeout=10)
        else:
            pool.shutdown(wait=True)


def _distributed() -> Any:
    try:
        import distributed
    except ImportError as exc:
        raise SolverNotFoundError(
            "running a sweep on Dask needs dask.distributed: pip install 'cbf-tune[sweep]'"
        ) from exc
    return distributed


class DaskBackend(Backend):
    """Cells as tasks of a Dask distributed cluster.

    Parameters
    ----------
    scheduler : str, optional
        Address of a running scheduler (``tcp://HOST:8786``).
    workers : int, optional
        Without ``scheduler``: start a local cluster of this many worker processes (one
        thread each), stopped by :meth:`close`.
    client : distributed.Client, optional
        Use this client (neither started nor closed here).
    """

    def __init__(
        self,
        *,
        scheduler: str | None = None,
        workers: int | None = None,
        client: Any = None,
    ) -> None:
        distributed = _distributed()
        self._dist = distributed
        self._own_client = client is None
        self._cluster = None
        self._token = uuid.uuid4().hex[:8]
        if client is not None:
            self.client = client
        elif scheduler:
            try:
                self.client = distributed.Client(scheduler, timeout="30s")
            except (OSError, TimeoutError, ValueError) as exc:
                raise ConfigError(
                    f"cannot reach the Dask scheduler at {scheduler!r} ({exc}); start one with "
                    f"'dask scheduler' (workers: 'dask worker {scheduler}') or check the address"
                ) from exc
        else:
            n = int(workers or os.cpu_count() or 1)
            import dask

            # A cell keeps its worker's one thread busy: Dask's statistical profiler (a stack
            # sample of that thread every 10 ms) only competes with it for the cores here
            with dask.config.set(LOCAL_CLUSTER_CONFIG):
                self._cluster = distributed.LocalCluster(
                    n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None
                )
            self.client = distributed.Client(self._cluster)
        info = self.client.scheduler_info()
        nthreads = sum(w.get("nthreads", 1) for w in info.get("workers", {}).values())
        self.workers = max(int(nthreads), 1)
        where = "local Dask cluster" if self._cluster is not None else "Dask cluster"
        self.description = f"{where} at {self.client.scheduler.address} ({self.workers} thread(s))"
        self._futures: list[Any] = []

    def submit(self, fn: Any, *args: Any) -> Any:
        # args[0] is the cell's key; the token keeps two sweeps' tasks apart on one cluster
        fut = self.client.submit(fn, *args, key=f"cbf-tune-cell-{args[0]}-{self._token}")
        self._futures.append(fut)
        return fut

    def as_completed(self, futures: Iterable[Any]) -> Iterator[Any]:
        return iter(self._dist.as_completed(list(futures)))

    def result(self, future: Any) -> Any:
        try:
            return future.result()
        finally:
            future.release()

    def close(self, *, kill: bool = False) -> None:
        if kill and self._futures:
            try:
                self.client.cancel(self._futures)
            except Exception as exc:  # the cluster may already be gone: nothing to cancel
                log.debug("cancel failed: %s", exc)
        self._futures = []
        if self._own_client:
            self.client.close()
        if self._cluster is not None:
            self._cluster.close()


def make_backend(
    *,
    n_cells: int,
    processes: int | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    client: Any = None,
) -> Backend:
    """The backend for a sweep: a client, a scheduler address (also from
    ``DASK_SCHEDULER_ADDRESS`` unless ``processes`` is given), a local Dask cluster of
    ``workers``, else a local pool of ``processes`` (default every core; at most one per
    cell; in this process for one)."""
    if sum(x is not None for x in (client, scheduler, workers)) > 1:
        raise ConfigError("give one of client, scheduler and workers (Dask), not several")
    if processes is not None and (client is not None or scheduler or workers is not None):
        raise ConfigError("processes sizes the local pool; with Dask the cluster has the workers")
    for name, val in (("processes", processes), ("workers", workers)):
        if val is not None and (isinstance(val, bool) or not isinstance(val, int) or val < 1):
            raise ConfigError(f"{name} must be a whole number ≥ 1, got {val!r}")
    if client is not None or scheduler or workers is not None:
        return DaskBackend(scheduler=scheduler, workers=workers, client=client)
    env = os.environ.get("DASK_SCHEDULER_ADDRESS")
    if env and processes is None:  # an explicit pool size means the local pool
        return DaskBackend(scheduler=env)
    n = min(processes or os.cpu_count() or 1, max(n_cells, 1))
    return InProcess() if n == 1 else LocalPool(n)
