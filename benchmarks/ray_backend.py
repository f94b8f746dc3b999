"""`RayBackend`: bench cells as Ray tasks, on this machine or on a Ray cluster.

Every cell is one Ray task (``num_cpus=1``, torch at one thread, ``max_retries=0``) running the
pure `benchmarks.cells.run_cell`; its `CellOutput` comes back to the driver through Ray's object
store, and the driver alone writes the cell (the ``on_result`` callback of
`benchmarks.backends.Backend`), so an ``--out`` folder is the same whichever backend filled it and
a run started on one backend resumes on the other.

* ``address=None``: a private local Ray instance (``num_cpus=jobs``, no dashboard), shut down at
  the end of `RayBackend.run`. ``address="auto"`` (the cluster this node belongs to, see
  ``ray start``) or ``"ray://HOST:10001"`` (Ray Client): join a running cluster, disconnect at the
  end. When Ray is already initialised in this process (a test fixture, a notebook), that instance
  is used and left running.
* A worker or node that dies while running a cell (``WorkerCrashedError``, ``NodeDiedError``,
  ``ObjectLostError``, ... every ``ray.exceptions.RayError``) gives an error cell
  (`benchmarks.cells.error_output`); the other cells go on. ``max_retries=0``: a killed cell is
  not silently rerun.
* ``KeyboardInterrupt`` while waiting cancels every outstanding task (``ray.cancel(force=True)``
  kills their workers) and propagates; cells already handed to ``on_result`` stay written.
* Tasks with ``task.in_process`` run in the driver, after the remote ones.

Workers import the project as the driver does: the driver's ``sys.path`` entries that exist on
the worker's node are appended to its ``sys.path`` (a user's env or method defined in an importable
module of the driver's checkout, e.g. a test module, is found on this machine); on a cluster,
install ni4c (and the modules of user-registered methods / envs) on every node.

Ray is imported lazily: `benchmarks.backends` and ``--backend local`` never need it.
"""

from __future__ import annotations

import os
import sys
import warnings
from collections.abc import Sequence
from typing import Any

from benchmarks.backends import OnResult
from benchmarks.cells import CellOutput, Task, error_output, run_cell

__all__ = ["RayBackend", "import_ray", "RAY_MISSING", "ray_cell", "worker_setup"]

RAY_MISSING = ('Ray is not installed: `pip install -e ".[ray]"` (or `pip install "ray[default]"`) '
               "to use --backend ray")
WAIT_SECONDS = 1.0  # ray.wait's timeout: how often the driver wakes up (Ctrl-C is seen anyway)


def import_ray() -> Any:
    """``import ray``, or `ImportError` with `RAY_MISSING`."""
    try:
        import ray
    except ImportError as exc:
        raise ImportError(RAY_MISSING) from exc
    return ray


def worker_setup(paths: Sequence[str]) -> None:
    """One thread, the driver's import paths (those present here), no deprecation noise."""
    for p in paths:  # appended: the worker's own environment comes first
        if p and p not in sys.path and os.path.isdir(p):
            sys.path.append(p)
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["MKL_NUM_THREADS"] = "1"
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    warnings.filterwarnings("ignore", category=DeprecationWarning)


def ray_cell(task: Task, paths: Sequence[str] = ()) -> CellOutput:
    """The body of a cell's Ray task: `run_cell` in a one-thread worker."""
    worker_setup(paths)
    return run_cell(task)


class RayBackend:
    """Cells as Ray tasks (see the module docstring).

    Parameters
    ----------
    jobs : int
        CPUs of the private local instance started when ``address`` is None (ignored when joining
        a cluster: the cluster's CPUs bound the parallelism there).
    address : str, optional
        ``None`` (a private local instance), ``"auto"`` or ``"HOST:PORT"`` (a cluster this machine
        reaches, as ``ray start --address``), or ``"ray://HOST:10001"`` (Ray Client).
    init_kwargs : dict, optional
        More keyword arguments of ``ray.init``.
    """

    def __init__(self, jobs: int = 1, address: str | None = None,
                 init_kwargs: dict[str, Any] | None = None) -> None:
        if int(jobs) < 1:
            raise ValueError(f"jobs must be >= 1, got {jobs}")
        self.jobs = int(jobs)
        self.address = address or None
        self.init_kwargs = dict(init_kwargs or {})

    # ------------------------------------------------------------------------- ray's lifetime
    def _connect(self, ray: Any) -> bool:
        """Initialise Ray unless it already is; True when this call did (and shuts it down)."""
        if ray.is_initialized():
            return False
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                  "logging_level": "warning", **self.init_kwargs}
        if self.address is None:
            kwargs.setdefault("num_cpus", self.jobs)
        else:
            kwargs["address"] = self.address
            if self.address.startswith("ray://"):  # Ray Client: no local-instance options
                kwargs.pop("include_dashboard", None)
        ray.init(**kwargs)
        return True

    # ------------------------------------------------------------------------------- the run
    def run(self, tasks: Sequence[Task], on_result: OnResult) -> None:
        remote = [t for t in tasks if not t.in_process]
        in_proc = [t for t in tasks if t.in_process]
        if remote:
            ray = import_ray()
            started = self._connect(ray)
            try:
                self._run_remote(ray, remote, on_result)
            finally:
                if started:
                    ray.shutdown()
        for task in in_proc:
            on_result(task, run_cell(task))

    @staticmethod
    def _run_remote(ray: Any, tasks: Sequence[Task], on_result: OnResult) -> None:
        fn = ray.remote(ray_cell).options(num_cpus=1, max_retries=0, retry_exceptions=False,
                                          name="ni4c-bench-cell")
        paths = [p for p in sys.path if p]
        pending: dict[Any, Task] = {}
        try:
            for t in tasks:  # submitted in the given order (longest first)
                pending[fn.remote(t, paths)] = t
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1, timeout=WAIT_SECONDS)
                for ref in done:
                    task = pending.pop(ref)
                    try:
                        out = ray.get(ref)
                    except Exception as exc:  # noqa: BLE001 - RayError: a lost worker or node
                        out = error_output(task, exc)
                    on_result(task, out)
        except BaseException:
            for ref in pending:
                try:
                    ray.cancel(ref, force=True)
                except Exception:  # noqa: BLE001 - already finished, or the cluster is gone
                    pass
            raise
