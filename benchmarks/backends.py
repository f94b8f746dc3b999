"""Where bench cells run: the `Backend` interface and the local process-pool backend.

A backend runs `benchmarks.cells.run_cell` on every task and hands each result to the driver::

    class Backend(Protocol):
        def run(self, tasks: Sequence[Task], on_result: Callable[[Task, CellOutput], None]
                ) -> None: ...

Contract:

* ``run`` calls ``on_result(task, output)`` exactly once per task, **in the caller's thread**
  (the driver writes the cell there), in completion order; tasks are started in the given order
  (the driver puts the longest first).
* A cell whose execution dies (worker crash, lost node) is reported as
  ``benchmarks.cells.error_output(task, exc)``, never by raising; the other cells go on.
* ``KeyboardInterrupt`` raised while ``run`` waits must cancel the queued tasks, stop the running
  ones and then propagate (results already handed to ``on_result`` stay written).
* Tasks with ``task.in_process`` (unpicklable method or env) must run in the caller's process.

`LocalBackend(jobs)` runs cells in spawned worker processes (``jobs == 1``: in the calling
process). Workers use one thread, ignore SIGINT (the driver stops them) and die with the driver:
``prctl(PR_SET_PDEATHSIG, SIGKILL)`` on Linux, and on every platform a daemon thread that exits
the worker when its parent pid changes.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Protocol

from benchmarks.cells import CellOutput, Task, error_output, run_cell

__all__ = ["Backend", "LocalBackend", "OnResult", "worker_init"]

OnResult = Callable[[Task, CellOutput], None]
PARENT_POLL_SECONDS = 0.5


class Backend(Protocol):
    """Runs cells; see the module docstring for the contract."""

    def run(self, tasks: Sequence[Task], on_result: OnResult) -> None:
        ...


# ------------------------------------------------------------------------------- the workers
def _die_with_parent(parent_pid: int) -> None:
    """Exit this process when ``parent_pid`` goes away (SIGKILL included)."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            pr_set_pdeathsig = 1
            libc.prctl(pr_set_pdeathsig, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):  # pragma: no cover - no prctl: the thread suffices
            pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(PARENT_POLL_SECONDS)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="ni4c-bench-parent-watch", daemon=True).start()


def worker_init(parent_pid: int) -> None:
    """Initializer of a bench worker: one thread, SIGINT ignored, dies with ``parent_pid``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent(parent_pid)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    warnings.filterwarnings("ignore", category=DeprecationWarning)


def _pool(jobs: int) -> cf.ProcessPoolExecutor:
    return cf.ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn"),
                                  initializer=worker_init, initargs=(os.getpid(),))


@contextlib.contextmanager
def _workers_ignore_sigint() -> Iterator[None]:
    """SIGINT ignored while workers are spawned (in `submit`): an ignored signal stays ignored
    across exec, so a terminal's Ctrl-C (sent to the whole process group) cannot interrupt a
    worker that is still starting up (before `worker_init`); the driver stops them instead."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def _stop(pool: cf.ProcessPoolExecutor) -> None:
    """Cancel queued cells and kill the workers now (Ctrl-C)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()
    deadline = time.monotonic() + 5.0
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join(1.0)


# ------------------------------------------------------------------------------- the backend
class LocalBackend:
    """Cells in ``jobs`` spawned worker processes on this machine (``jobs == 1``: in-process).

    A worker that dies (segfault, out of memory, ``os._exit``) breaks the pool: its unfinished
    cells are retried once, each in a worker of its own, and a cell that kills its worker again
    is reported as an error (``BrokenProcessPool``).
    """

    def __init__(self, jobs: int = 1) -> None:
        if int(jobs) < 1:
            raise ValueError(f"jobs must be >= 1, got {jobs}")
        self.jobs = int(jobs)

    def run(self, tasks: Sequence[Task], on_result: OnResult) -> None:
        in_proc = [t for t in tasks if t.in_process or self.jobs == 1]
        pooled = [t for t in tasks if not (t.in_process or self.jobs == 1)]
        broken: list[Task] = []
        if pooled:
            broken = self._run_pool(pooled, min(self.jobs, len(pooled)), on_result)
        for i in range(0, len(broken), self.jobs):  # retries, each cell in its own worker
            self._run_isolated(broken[i:i + self.jobs], on_result)
        for task in in_proc:
            on_result(task, run_cell(task))

    @staticmethod
    def _run_pool(tasks: Sequence[Task], jobs: int, on_result: OnResult) -> list[Task]:
        broken: list[Task] = []
        pool = _pool(jobs)
        try:
            with _workers_ignore_sigint():
                futs = {pool.submit(run_cell, t): t for t in tasks}
            for fut in cf.as_completed(futs):
                task = futs[fut]
                try:
                    out = fut.result()
                except cf.process.BrokenProcessPool:
                    broken.append(task)
                    continue
                except Exception as exc:  # noqa: BLE001 - pickling and the like
                    out = error_output(task, exc)
                on_result(task, out)
        except BaseException:
            _stop(pool)
            raise
        pool.shutdown(wait=True)
        return broken

    @staticmethod
    def _run_isolated(tasks: Sequence[Task], on_result: OnResult) -> None:
        pools = [_pool(1) for _ in tasks]
        try:
            with _workers_ignore_sigint():
                futs = {p.submit(run_cell, t): t for p, t in zip(pools, tasks, strict=True)}
            for fut in cf.as_completed(futs):
                task = futs[fut]
                try:
                    out = fut.result()
                except Exception as exc:  # noqa: BLE001 - the worker died again
                    out = error_output(task, exc)
                on_result(task, out)
        except BaseException:
            for p in pools:
                _stop(p)
            raise
        for p in pools:
            p.shutdown(wait=True)
