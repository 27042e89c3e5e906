"""Where many independent pipeline runs execute: a local process pool, or a Dask distributed cluster.

``flockmap sweep`` and ``flockmap tune`` hand their runs (each a plain function call with
picklable arguments) to one of these; neither schedules anything itself.

- ``local``: :class:`concurrent.futures.ProcessPoolExecutor`. A worker that dies breaks the pool:
  the runs it held come back as errors (a rerun of a sweep picks them up); there are no retries.
- ``dask``: :mod:`distributed`. ``address`` connects to a running scheduler (``tcp://host:8786``);
  without one a ``LocalCluster`` of ``workers`` single-threaded worker processes is started here.
  A worker that dies while running a task is rescheduled by the scheduler on another worker, up
  to ``retries`` times for a cluster started here (``distributed.scheduler.allowed-failures``; a
  remote scheduler applies its own setting); a task that raises something other than a
  :class:`FlockmapError` (an OSError on a shared filesystem, say) is resubmitted ``retries`` times
  (``Client.submit(retries=...)``).

Dask distributed was chosen over Ray by measurement (docs/SWEEP.md): 46 MB installed against
268 MB, 0.9 s against 3.5 s to start a 2-worker local cluster, the task's own exception type back
in the client, both retrying a killed worker's task.
"""

from __future__ import annotations

import functools
import logging
import multiprocessing
import os
import warnings
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures import as_completed as _local_as_completed
from typing import Any, Callable, Iterable, Iterator

from flockmap.errors import FlockmapError

log = logging.getLogger(__name__)

EXECUTORS = ("local", "dask")


class ExecutorError(FlockmapError):
    """An engine cannot be started or reached (not installed, a bad address)."""


#: what a Dask nanny gives each worker (``distributed.nanny.pre-spawn-environ``), and so what the local
#: pool's fresh (spawned) workers get before anything loads OpenMP: one thread per task, the same
#: floating-point sums on either engine, and no oversubscription (the tasks are the parallelism)
SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def quiet_worker(distributed_level: int = logging.ERROR) -> None:
    """Workers log warnings only (a run's loop-by-loop info would drown the progress bar) and leave
    Ctrl-C to the parent, which stops with one line instead of a traceback per worker. A Dask
    worker's own chatter (a cancelled task, a scheduler gone first at shutdown) is kept below
    ``distributed_level``: what matters comes back to the client with the task."""
    import signal

    logging.getLogger().setLevel(logging.WARNING)
    logging.getLogger("distributed").setLevel(distributed_level)
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread (a Dask worker's callback): its nanny handles signals
        pass


class Executor:
    """``submit(fn, *args) -> future``; ``as_completed(futures)``; ``map`` in order; ``close``."""

    kind = "?"
    workers: int | None = None

    def submit(self, fn: Callable, *args: Any):
        raise NotImplementedError

    def as_completed(self, futures: Iterable) -> Iterator:
        raise NotImplementedError

    def result(self, future) -> Any:
        return future.result()

    def map(self, fn: Callable, *iterables: Iterable, on_done: Callable[[], None] | None = None) -> list:
        """``[fn(*args) for args in zip(*iterables)]``, in parallel, in order; ``on_done()`` after each."""
        futures = [self.submit(fn, *args) for args in zip(*iterables)]
        try:
            for f in self.as_completed(futures):
                self.result(f)  # the first error stops the map
                if on_done is not None:
                    on_done()
            return [self.result(f) for f in futures]
        except BaseException:
            self.cancel(futures)
            raise

    def cancel(self, futures: Iterable) -> None:
        for f in futures:
            f.cancel()

    def close(self, cancel: bool = False) -> None:
        raise NotImplementedError

    def describe(self) -> str:
        return self.kind

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(cancel=exc_type is not None)


def _quiet_resource_tracker() -> None:
    """Worker processes that a Ctrl-C stops leave semaphores for Python's resource tracker (started
    with this environment) to reap, which it reports at exit: expected, and not news to the user."""
    warn = os.environ.get("PYTHONWARNINGS", "")
    if "resource_tracker" not in warn:
        os.environ["PYTHONWARNINGS"] = ",".join(filter(None, [warn, "ignore:resource_tracker:UserWarning"]))


def pin_to_one_cpu(rank: int) -> int | None:
    """Keep this worker process on one CPU of those it may use (the ``rank``-th, cyclically).

    Open3D's and kiss-icp's TBB loops size themselves from the CPUs a process may run on, and their
    parallel sums are not reproducible: two runs of the same data in one process differ in the last
    bits of the ATE (measured: 0.0056258938657457215, ...456235, ...457345 m). On one CPU they are
    bit-identical run after run, on either engine; and with one task per worker per CPU, pinning
    costs nothing in throughput."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    cpu = cpus[rank % len(cpus)]
    os.sched_setaffinity(0, {cpu})
    return cpu


def _local_worker(counter) -> None:
    os.environ.update(SINGLE_THREAD_ENV)  # before the task's first import of Open3D, NumPy, kiss-icp
    with counter.get_lock():
        rank = counter.value
        counter.value += 1
    pin_to_one_cpu(rank)
    quiet_worker()


class LocalExecutor(Executor):
    kind = "local"

    def __init__(self, workers: int = 2):
        self.workers = max(1, int(workers))
        _quiet_resource_tracker()
        # spawned, not forked: a fork would inherit this process's OpenMP, already started with every core
        ctx = multiprocessing.get_context("spawn")
        self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx, initializer=_local_worker,
                                         initargs=(ctx.Value("i", 0),))

    def submit(self, fn, *args):
        return self._pool.submit(fn, *args)

    def as_completed(self, futures):
        return _local_as_completed(list(futures))

    def close(self, cancel: bool = False) -> None:
        # Ctrl-C or an error: no waiting for the queued runs, nor for the running ones (a task's
        # result.json is written last, so a task stopped halfway is simply run again next time)
        if cancel:
            for proc in list(getattr(self._pool, "_processes", {}).values()):
                proc.terminate()
        self._pool.shutdown(wait=not cancel, cancel_futures=cancel)

    def describe(self) -> str:
        return f"local process pool, {self.workers} workers"


def _guarded(fn: Callable, *args: Any):
    """A Dask task: an expected error (a :class:`FlockmapError`: bad data, a failed run) comes back
    as a value, so the engine does not retry what would fail again; anything else raises, and is
    retried (``retries``)."""
    try:
        return "ok", fn(*args)
    except FlockmapError as exc:
        return "error", exc


class DaskExecutor(Executor):
    kind = "dask"

    def __init__(self, workers: int = 2, address: str | None = None, retries: int = 2):
        try:
            import dask
            from distributed import Client, LocalCluster
        except ImportError:
            raise ExecutorError("--executor dask needs Dask distributed: pip install 'flockmap[cluster]'") from None
        self.retries = int(retries)
        self.address = address
        self._cluster = None
        # the cluster's chatter (worker start/stop, a restarted worker) stays below warnings
        for name in ("distributed", "distributed.nanny", "distributed.scheduler", "distributed.worker"):
            logging.getLogger(name).setLevel(logging.ERROR)
        _quiet_resource_tracker()
        try:
            if address is None:
                self.workers = max(1, int(workers))
                with dask.config.set({"distributed.scheduler.allowed-failures": self.retries}), \
                        warnings.catch_warnings():
                    # its HTTP server moves off a port another cluster holds: news to no one here
                    warnings.filterwarnings("ignore", message=r"Port \d+ is already in use")
                    self._cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                                 dashboard_address=None)
                self._client = Client(self._cluster)
            else:
                self._client = Client(address, timeout="10s")
                self.workers = len(self._client.scheduler_info().get("workers", {}))
                if not self.workers:
                    log.warning("the Dask scheduler at %s has no workers yet: the tasks wait for one", address)
        except (OSError, TimeoutError) as exc:
            self._close_cluster()
            where = f"--address {address}: cannot reach a Dask scheduler" if address else \
                "cannot start a local Dask cluster"
            raise ExecutorError(f"{where} ({exc})") from None
        # the local cluster's workers share this terminal (and its Ctrl-C): silent unless critical
        self._client.register_worker_callbacks(functools.partial(
            quiet_worker, logging.CRITICAL if self._cluster is not None else logging.ERROR))
        self._pin_workers()

    def _pin_workers(self) -> None:
        """Each single-threaded worker onto its own CPU of its host (see :func:`pin_to_one_cpu`), before
        any task loads Open3D; a worker with several threads is left as it is."""
        by_host: dict[str, list[str]] = {}
        workers = self._client.scheduler_info().get("workers", {})
        for addr, w in sorted(workers.items(), key=lambda kv: (str(kv[1].get("name")), kv[0])):
            if w.get("nthreads", 1) == 1:
                by_host.setdefault(w.get("host", addr), []).append(addr)
        for addrs in by_host.values():
            for rank, addr in enumerate(addrs):
                self._client.run(pin_to_one_cpu, rank, workers=[addr])

    def submit(self, fn, *args):
        return self._client.submit(_guarded, fn, *args, pure=False, retries=self.retries)

    def result(self, future):
        status, value = future.result()
        if status == "error":  # a FlockmapError on the worker: raised here, as the local pool does
            raise value
        return value

    def as_completed(self, futures):
        from distributed import as_completed

        return as_completed(list(futures))

    def cancel(self, futures):
        futures = list(futures)
        if futures:
            self._client.cancel(futures, force=True)

    def close(self, cancel: bool = False) -> None:
        try:
            self._client.close(timeout=5 if cancel else 30)
        except Exception as exc:  # noqa: BLE001 - a scheduler already gone must not mask the real outcome
            log.debug("closing the Dask client: %s", exc)
        self._close_cluster()

    def _close_cluster(self) -> None:
        if self._cluster is not None:
            try:
                self._cluster.close(timeout=10)
            except Exception as exc:  # noqa: BLE001
                log.debug("closing the local Dask cluster: %s", exc)
            self._cluster = None

    def describe(self) -> str:
        where = f"scheduler {self.address}" if self.address else "local cluster"
        return f"dask ({where}, {self.workers} workers, {self.retries} retries)"


def noop(i: int) -> int:
    """An engine probe (``flockmap bench sweep``): a task that does nothing, for the per-task cost."""
    return i


def die_once(flag: str) -> str:
    """An engine probe: the first attempt kills its worker process (``os._exit``) after leaving
    ``flag``; a retry, in another process, finds the flag and returns. In this light module so a
    fresh worker imports nothing heavy to run it."""
    if not os.path.exists(flag):
        open(flag, "w").close()
        os._exit(1)
    return "ok"


def open_executor(kind: str = "local", workers: int = 2, address: str | None = None, retries: int = 2) -> Executor:
    """An executor of ``kind`` (``local`` or ``dask``); use it as a context manager."""
    if kind == "local":
        if address is not None:
            raise ExecutorError("--address names a cluster's scheduler; it needs --executor dask")
        return LocalExecutor(workers)
    if kind == "dask":
        return DaskExecutor(workers, address, retries)
    if kind == "ray":
        raise ExecutorError("--executor ray: Ray is not supported (Dask distributed was chosen by measurement; "
                            "see docs/SWEEP.md); use --executor dask")
    raise ExecutorError(f"unknown executor {kind!r}; choose from {', '.join(EXECUTORS)}")


def cpu_count() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
