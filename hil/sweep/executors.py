"""Where a sweep's runs execute. Every executor takes a list of tasks (plain dicts, see
point.execute) and calls `done(i, result)` once per task as it completes, in any order.

- SerialExecutor: in this process, one at a time (real-time points: never two at once, and the
  launcher needs the main thread for its signal handling).
- LocalExecutor: a ProcessPoolExecutor with the spawn start method (each worker imports the
  package fresh; no state inherited from this process), as many workers as CPUs this process may run on.
- DaskExecutor: a dask.distributed Client on a scheduler address (the optional extra `[dask]`);
  workers need the package installed (and, with outputs: all, the output directory on a shared filesystem).
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from ..errors import HilError
from .point import error_line, execute

Done = Callable[[int, dict[str, Any]], None]


def allowed_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


class SerialExecutor:
    name = "serial"

    def run(self, tasks: list[dict[str, Any]], done: Done) -> None:
        for i, t in enumerate(tasks):
            done(i, execute(t))

    def close(self) -> None:
        pass


class LocalExecutor:
    """One pool for the executor's life (find-margin runs several batches through it)."""

    name = "local"

    def __init__(self, workers: int | None = None) -> None:
        self.workers = workers or allowed_cpus()
        self.pool: ProcessPoolExecutor | None = None
        self.size = 0

    def _pool(self, n_tasks: int) -> ProcessPoolExecutor:
        n = max(1, min(self.workers, n_tasks))
        if self.pool is not None and self.size < n:
            self.pool.shutdown()
            self.pool = None
        if self.pool is None:
            # the runs do tiny linear algebra: one BLAS thread per worker (read at numpy import)
            for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
                os.environ.setdefault(var, "1")
            self.pool = ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"))
            self.size = n
        return self.pool

    def run(self, tasks: list[dict[str, Any]], done: Done) -> None:
        if not tasks:
            return
        pool = self._pool(len(tasks))
        pending = {pool.submit(execute, t): i for i, t in enumerate(tasks)}
        try:
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for f in finished:
                    i = pending.pop(f)
                    try:
                        r = f.result()
                    except Exception as e:  # a worker died (e.g. killed): its task fails, the others go on
                        r = {"ok": False, "error": f"worker process failed: {error_line(e)}", "traceback": ""}
                        if isinstance(e, BrokenProcessPool):
                            self.pool = None  # the next batch gets a fresh pool
                    done(i, r)
        except BaseException:
            for f in pending:
                f.cancel()
            raise

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)
            self.pool = None


class DaskExecutor:
    name = "dask"

    def __init__(self, scheduler: Any) -> None:
        try:
            from distributed import Client
        except ImportError:
            raise HilError("--executor dask needs dask.distributed: pip install 'hil-emulator[dask]'") from None
        if scheduler is None:
            raise HilError("--executor dask needs a scheduler address (--scheduler tcp://HOST:PORT, or executor.scheduler)")
        try:
            self.client = Client(scheduler, timeout="20s", set_as_default=False)
        except (OSError, TimeoutError) as e:
            raise HilError(f"cannot reach the Dask scheduler at {scheduler}: {e}") from None
        self.scheduler = scheduler

    def run(self, tasks: list[dict[str, Any]], done: Done) -> None:
        if not tasks:
            return
        from distributed import as_completed

        futures = self.client.map(execute, tasks, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            with self.client.as_current():
                finished = as_completed(futures)
            for f in finished:
                i = index[f.key]
                try:
                    r = f.result()
                except Exception as e:  # lost worker, serialization, ...
                    r = {"ok": False, "error": f"dask task failed: {error_line(e)}", "traceback": ""}
                done(i, r)
        except BaseException:
            self.client.cancel(futures)
            raise

    def close(self) -> None:
        self.client.close()


def make(kind: str, *, workers: int | None = None, scheduler: Any = None, mode: str = "virtual"):
    if mode == "realtime":
        return SerialExecutor()  # real-time points never run in parallel, whatever was asked
    if kind == "local":
        return LocalExecutor(workers)
    if kind == "dask":
        return DaskExecutor(scheduler)
    if kind == "serial":
        return SerialExecutor()
    raise HilError(f"unknown executor {kind!r} (local, dask)")
