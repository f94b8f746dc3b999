"""One bench cell: the typed `Task`, the pure `run_cell` and its `CellOutput`.

A cell is one (env, method, seed) at one configuration. `run_cell` builds the env, calls the
method through `ni4c_learn.judge.methods.Method` (``factory(env, seed, **options)``, then
``fit(log_dir=..., quiet=..., **budget)``), saves the model to a temporary folder, reloads it,
evaluates the reloaded policy with `ni4c_learn.judge.roa.estimate_roa` and returns everything as a
`CellOutput`: it writes nothing outside its temporary folder, so any backend (local processes, a
cluster) can run it and the driver alone writes the results (`benchmarks.store.write_cell`).

`run_cell` is importable and picklable by reference as ``benchmarks.cells.run_cell``; a `Task`
and a `CellOutput` pickle (a `Task`'s only ``bytes`` are pickles made by the driver in the same
run, see `Task.entry_point`).
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import re
import tempfile
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.cell_eval import (
    closed_loop_field,
    error_record,
    evaluate,
    paper_slice,
    response_start,
    select_slice,
    simulate,
)
from ni4c_learn.io import to_jsonable

__all__ = [
    "Task", "EvalSettings", "CellOutput", "run_cell", "error_output", "simulate",
    "closed_loop_field", "env_tag", "paper_slice", "select_slice", "response_start", "make_env",
    "key_versions", "SCHEMA",
]

SCHEMA = 2
# Fitted attributes worth keeping in a cell's JSON when a method has them (LQR: R, K, ...).
EXTRA_ATTRS = ("tuning_steps", "R", "K", "eigenvalues", "hyperparameters", "design_choice")
# Distributions whose versions change a cell's numbers: part of every cell's key.
KEY_DISTRIBUTIONS = ("ni4c", "torch", "numpy", "gymnasium", "stable-baselines3")


def key_versions() -> dict[str, str | None]:
    """Installed versions of `KEY_DISTRIBUTIONS` (None when not installed)."""
    from importlib import metadata

    out: dict[str, str | None] = {}
    for dist in KEY_DISTRIBUTIONS:
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    return out


def _digest(obj: Any) -> str:
    text = json.dumps(to_jsonable(obj), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# ------------------------------------------------------------------------------------ the task
@dataclass(frozen=True)
class EvalSettings:
    """How every cell of a run is judged (the same for all its cells).

    ``n`` ROA starts uniform in the ROA box drawn with ``seed``; ``horizon`` seconds per start;
    ``slice`` the 2-D map's coordinates (None for nx < 2) on a ``grid`` x ``grid`` grid (the
    paper's per plant: `paper_slice`; another: `select_slice`, e.g. ``"contrast"`` or
    ``"theta1,theta2"``); the closed-loop response from ``response_x0`` for
    ``response_seconds``. ``v_loose``: the looser convergence threshold of the ``roa_loose``
    column (the same trajectories re-judged); ``certify``: the certificate's budget
    (`benchmarks.cell_eval.certify_budget`: ``"auto"`` follows the cell's budget level,
    ``"none"`` skips it, or a level name).
    """

    n: int
    seed: int
    horizon: float
    grid: int
    slice: tuple[int, int] | None
    response_seconds: float
    response_x0: tuple[float, ...]
    v_loose: float = 5e-2
    certify: str = "auto"

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["slice"] = None if self.slice is None else list(self.slice)
        d["response_x0"] = [float(v) for v in self.response_x0]
        return d


@dataclass(frozen=True)
class Task:
    """Everything one cell needs; ``cell_key`` hashes everything that changes its result.

    Fields in the key: ``env_id``, ``env_kwargs``, ``method``, ``seed``, ``budget_level``,
    ``options`` (constructor options), ``budget`` (fit budget), ``eval`` and ``versions``. The
    others say where (``out_dir``, driver-side only) and how (``quiet``, ``entry_point``,
    ``factory_pickle``, ``in_process``) the cell runs. Mapping fields make a `Task` unhashable:
    use ``cell_key`` (or ``(env_tag, stem)``) as a dictionary key.

    ``entry_point`` re-registers a user's env in a spawned worker: an import string, or *bytes
    pickled by the driver in this run* from the entry point the user registered (in-memory
    transfer only: pickles are never written to, or read from, files). ``factory_pickle`` is the
    same for a user-registered method (pickled by reference). ``in_process``: the method or env
    cannot be pickled, so the cell must run in the driver's process.
    """

    env_id: str
    env_kwargs: Mapping[str, Any]
    env_tag: str
    method: str
    seed: int
    budget_level: str
    options: Mapping[str, Any]
    budget: Mapping[str, Any]
    eval: EvalSettings
    versions: Mapping[str, str | None]
    out_dir: str = ""
    quiet: bool = True
    entry_point: str | bytes | None = None
    max_episode_steps: int | None = None
    factory_pickle: bytes | None = field(default=None, repr=False)
    in_process: bool = False

    @property
    def stem(self) -> str:
        """File stem of the cell, ``<method>_seed<k>``."""
        return f"{self.method}_seed{self.seed}"

    def table_payload(self) -> dict[str, Any]:
        """The part of the key shared by every cell of one table (not method, seed, budget)."""
        return {"env_id": self.env_id, "env_kwargs": dict(self.env_kwargs),
                "budget_level": self.budget_level, "eval": self.eval.to_dict(),
                "versions": dict(self.versions)}

    def key_payload(self) -> dict[str, Any]:
        """Everything that changes the cell's result (hashed into `cell_key`)."""
        return {**self.table_payload(), "method": self.method, "seed": int(self.seed),
                "options": dict(self.options), "budget": dict(self.budget)}

    @property
    def cell_key(self) -> str:
        return _digest(self.key_payload())

    @property
    def table_key(self) -> str:
        return _digest(self.table_payload())

    # Driver-side paths (the worker never uses them).
    @property
    def env_dir(self) -> Path:
        return Path(self.out_dir) / self.env_tag

    @property
    def cell_json(self) -> Path:
        return self.env_dir / "cells" / f"{self.stem}.json"

    @property
    def cell_npz(self) -> Path:
        return self.env_dir / "cells" / f"{self.stem}.npz"

    @property
    def model_dir(self) -> Path:
        return self.env_dir / "cells" / f"{self.stem}_model"

    @property
    def tb_dir(self) -> Path:
        return Path(self.out_dir) / "tb" / self.env_tag / self.stem


@dataclass
class CellOutput:
    """What `run_cell` returns: the cell's JSON record (``status`` ``"ok"`` or ``"error"``), its
    numpy arrays (ROA starts and successes, map, field, response), the saved model's files
    ``{path relative to the model folder: bytes}`` (the model's stem inside it is ``model``)
    and the TensorBoard files the method wrote under its ``log_dir`` (same form)."""

    record: dict[str, Any]
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    model_files: dict[str, bytes] = field(default_factory=dict)
    tb_files: dict[str, bytes] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.record.get("status") == "ok"


# ----------------------------------------------------------------------------- env helpers
def env_tag(env_id: str, env_kwargs: Mapping[str, Any]) -> str:
    """File-system-safe folder name for an env and its kwargs, e.g. ``NLinkPendulum-v0_n=3``."""
    parts = [env_id] + [f"{k}={env_kwargs[k]!r}".replace("'", "") for k in sorted(env_kwargs)]
    tag = "_".join(parts)
    return re.sub(r"[^A-Za-z0-9._=+-]+", "-", tag).strip("-") or "env"


def make_env(env_id: str, env_kwargs: Mapping[str, Any]) -> Any:
    """``gym.make(env_id, **env_kwargs)`` after importing ``ni4c_envs``."""
    import gymnasium as gym

    import ni4c_envs  # noqa: F401

    return gym.make(env_id, **dict(env_kwargs))


def _ensure_registered(task: Task) -> None:
    import gymnasium as gym

    import ni4c_envs  # noqa: F401  (registers the shipped ids)

    entry = task.entry_point
    if task.env_id in gym.registry or entry is None:
        return
    if isinstance(entry, bytes):  # pickled by this run's driver (see Task.entry_point)
        entry = pickle.loads(entry)
    gym.register(id=task.env_id, entry_point=entry, max_episode_steps=task.max_episode_steps)


# ------------------------------------------------------------------------------------ the cell
def _resolve_factory(task: Task) -> Any:
    if task.factory_pickle is not None:  # pickled by reference by this run's driver
        return pickle.loads(task.factory_pickle)
    from ni4c_learn.judge.methods import get_method

    return get_method(task.method)


_error_record = error_record


def base_record(task: Task) -> dict[str, Any]:
    """The fields every cell record starts with (identity and key)."""
    return {
        "schema": SCHEMA,
        "env_id": task.env_id,
        "env_kwargs": dict(task.env_kwargs),
        "method": task.method,
        "seed": int(task.seed),
        "cell_key": task.cell_key,
        "table_key": task.table_key,
        "key": task.key_payload(),
        "budget_level": task.budget_level,
        "options": dict(task.options),
        "budget": dict(task.budget),
        "eval": task.eval.to_dict(),
    }


def error_output(task: Task, exc: BaseException, phase: str = "worker") -> CellOutput:
    """The `CellOutput` of a cell whose worker died or could not be reached."""
    rec = base_record(task)
    rec.update(status="error", error=_error_record(exc, phase))
    return CellOutput(record=to_jsonable(rec))


def _read_tree(root: Path) -> dict[str, bytes]:
    if not root.is_dir():
        return {}
    return {p.relative_to(root).as_posix(): p.read_bytes()
            for p in sorted(root.rglob("*")) if p.is_file()}


def run_cell(task: Task) -> CellOutput:
    """Train, save, reload and evaluate one cell; return everything, write nothing.

    Never raises for a method's failure (`Exception`): the error (type, message, traceback,
    phase) goes into the returned record. `KeyboardInterrupt` and `SystemExit` propagate.
    """
    t_start = time.time()
    rec = base_record(task)
    rec.update(status="running", pid=os.getpid(),
               started=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t_start)))
    arrays: dict[str, np.ndarray] = {}
    model_files: dict[str, bytes] = {}
    tb_files: dict[str, bytes] = {}
    phase = "setup"
    with tempfile.TemporaryDirectory(prefix="ni4c-cell-") as tmp:
        tmp_path = Path(tmp)
        try:
            _ensure_registered(task)
            env = make_env(task.env_id, task.env_kwargs)
            system = env.unwrapped.system
            factory = _resolve_factory(task)

            phase = "init"
            method = factory(env, seed=int(task.seed), **dict(task.options))

            phase = "fit"
            log_dir = tmp_path / "tb"
            t0 = time.perf_counter()
            method.fit(log_dir=str(log_dir), quiet=bool(task.quiet), **dict(task.budget))
            wall = time.perf_counter() - t0
            tb_files = _read_tree(log_dir)
            rec["fit_wall_seconds"] = wall
            fs = getattr(method, "fit_seconds", None)
            rec["fit_seconds"] = float(fs) if fs is not None else wall
            su = getattr(method, "samples_used", None)
            rec["samples_used"] = None if su is None else int(su)
            ps = getattr(method, "plant_samples", None)
            rec["plant_samples"] = None if ps is None else int(ps)
            curves = getattr(method, "learning_curves", None) or {}
            rec["learning_curves"] = {
                str(k): [None if v is None else float(v) for v in vals]
                for k, vals in curves.items()
            }
            rec["tensorboard_files"] = len(tb_files)
            rec["extras"] = {k: to_jsonable(getattr(method, k)) for k in EXTRA_ATTRS
                             if getattr(method, k, None) is not None}

            phase = "save"
            model_dir = tmp_path / "model"
            model_dir.mkdir()
            method.save(str(model_dir / "model"))
            model_files = _read_tree(model_dir)
            rec["model_files"] = sorted(model_files)

            phase = "load"
            policy_obj = method
            try:
                policy_obj = factory.load(str(model_dir / "model"), env)
                rec["evaluated"] = "reloaded model"
            except Exception as exc:  # noqa: BLE001 - record and evaluate the in-memory policy
                rec["load_error"] = _error_record(exc, "load")
                rec["evaluated"] = "in-memory model (reload failed)"

            phase = "eval"
            arrays = evaluate(env, system, policy_obj, task.eval, rec, task.budget_level)
            rec["status"] = "ok"
            env.close()
        except Exception as exc:  # noqa: BLE001 - a failing cell must not stop the others
            rec["status"] = "error"
            rec["error"] = _error_record(exc, phase)
            arrays = {}
    rec["cell_seconds"] = time.time() - t_start
    return CellOutput(record=to_jsonable(rec), arrays=arrays, model_files=model_files,
                      tb_files=tb_files)


def pickled(obj: Any) -> bytes | None:
    """``obj`` pickled for in-memory transfer to this run's workers (by reference for classes and
    functions), or None when it cannot be (a lambda, a local class): then its cells run in the
    driver's process. Never written to a file: cells are JSON / npz, and no pickle is loaded
    from disk."""
    try:
        data = pickle.dumps(obj)
        pickle.loads(data)
        return data
    except Exception:  # noqa: BLE001 - lambdas, local classes, closures
        return None
