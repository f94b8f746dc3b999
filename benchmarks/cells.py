"""One bench cell: the typed `Task`, the pure `run_cell` and its `CellOutput`.

A cell is one (env, method, seed) at one configuration. `run_cell` builds the env, calls the
method through `baselines.registry.Method` (``factory(env, seed, **options)``, then
``fit(log_dir=..., quiet=..., **budget)``), saves the model to a temporary folder, reloads it,
evaluates the reloaded policy with `ni4c_learn.roa.estimate_roa` and returns everything as a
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
import traceback
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ni4c_learn.io import to_jsonable

__all__ = [
    "Task", "EvalSettings", "CellOutput", "run_cell", "error_output", "simulate",
    "closed_loop_field", "env_tag", "paper_slice", "response_start", "make_env", "key_versions",
    "SCHEMA",
]

SCHEMA = 2
# Fitted attributes worth keeping in a cell's JSON when a method has them (LQR: R, K, ...).
EXTRA_ATTRS = ("tuning_steps", "R", "K", "eigenvalues", "hyperparameters")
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
    ``slice`` the 2-D map's coordinates (None for nx < 2) on a ``grid`` x ``grid`` grid; the
    closed-loop response from ``response_x0`` for ``response_seconds``.
    """

    n: int
    seed: int
    horizon: float
    grid: int
    slice: tuple[int, int] | None
    response_seconds: float
    response_x0: tuple[float, ...]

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


def paper_slice(env_id: str, system: Any) -> tuple[int, int] | None:
    """The paper's 2-D slice ``(i, j)`` for ROA maps and phase portraits, or ``None`` if nx < 2.

    n-link pendulum (and its tracking variant): the last link's (θ, ω); cart-pole: the pole's
    (θ, ω); vehicle: (d_e, θ_e). Other plants: the first angle and the velocity named after it
    when the state names say so, else coordinates (0, 1).
    """
    nx = int(system.state_dim)
    if nx < 2:
        return None
    names = [str(s).lower() for s in system.state_names]
    base = env_id.split(":")[-1]
    if base.startswith("NLinkPendulum"):
        thetas = [k for k, s in enumerate(names) if "theta" in s or "θ" in s]
        omegas = [k for k, s in enumerate(names) if "omega" in s or "ω" in s]
        if thetas and omegas:
            return (thetas[-1], omegas[-1])
        n = len(system.angle_indices) or nx // 2
        return (n - 1, 2 * n - 1) if 2 * n <= nx else (0, 1)
    for a, b in (("theta", "omega"), ("θ", "ω"), ("d_e", "theta_e"), ("q", "dq")):
        if a in names and b in names:
            return (names.index(a), names.index(b))
    if base.startswith("VehiclePath"):
        return (0, 1)
    if system.angle_indices:
        i = system.angle_indices[0]
        cand = f"omega{names[i][5:]}" if names[i].startswith("theta") else None
        if cand and cand in names:
            return (i, names.index(cand))
    return (0, 1)


def response_start(system: Any, sl: tuple[int, int] | None) -> np.ndarray:
    """The common start of the closed-loop response figure: x_eq moved 60% of the way to the edge
    of the training region in the slice's first coordinate (its second at x_eq)."""
    x0 = np.array(system.x_eq, dtype=np.float64).copy()
    i = sl[0] if sl is not None else int(system.error_indices[0])
    x0[i] = system.x_eq[i] + 0.6 * (system.train_region[1, i] - system.x_eq[i])
    return x0


# ----------------------------------------------------------------------------- evaluations
def _roa_summary(res: Any) -> dict[str, Any]:
    """The numbers of an `estimate_roa` result that go into the tables (the estimator's own)."""
    vals, counts = np.unique(np.asarray(res.fail_reason).astype(str), return_counts=True)
    reasons = {(str(v) or "success"): int(c) for v, c in zip(vals, counts, strict=True)}
    return {
        "fraction": float(res.fraction),
        "ci95": [float(c) for c in res.ci95],
        "n": int(res.n),
        "successes": int(res.n_success),
        "fraction_inside_train": float(res.fraction_inside_train),
        "ci95_inside_train": [float(c) for c in res.ci95_inside_train],
        "n_inside_train": int(res.n_inside_train),
        "fraction_outside_train": float(res.fraction_outside_train),
        "ci95_outside_train": [float(c) for c in res.ci95_outside_train],
        "n_outside_train": int(res.n_outside_train),
        "fail_reasons": reasons,
        "estimator": res.to_dict(),
    }


def _grid_from_slice(res: Any, sl: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arrange a slice evaluation on its grid: axes ``xi``, ``xj`` and a ``(len(xj), len(xi))``
    success map (rows along x_j, as `matplotlib.pyplot.imshow` wants)."""
    x0 = np.asarray(res.x0, dtype=np.float64)
    succ = np.asarray(res.success, dtype=bool)
    shape = getattr(res, "grid_shape", None)
    if shape is not None and int(np.prod(shape)) == succ.size:
        gi, gj = int(shape[0]), int(shape[1])  # meshgrid(indexing="ij") order
        xi = x0[:, sl[0]].reshape(gi, gj)[:, 0]
        xj = x0[:, sl[1]].reshape(gi, gj)[0, :]
        return xi, xj, succ.reshape(gi, gj).T.astype(np.float64)
    xi = np.unique(x0[:, sl[0]])
    xj = np.unique(x0[:, sl[1]])
    grid = np.full((xj.size, xi.size), np.nan)
    grid[np.searchsorted(xj, x0[:, sl[1]]), np.searchsorted(xi, x0[:, sl[0]])] = succ
    return xi, xj, grid


def simulate(system: Any, policy: Callable[[np.ndarray], np.ndarray], x0: np.ndarray,
             steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Closed loop from one start ``x0`` with the project's simulator `ni4c_learn.rollout.rollout`.

    Returns states ``(steps + 1, nx)`` and clipped actions ``(steps, nu)``; after the state
    leaves X (or becomes non-finite) the rest is NaN.
    """
    from ni4c_learn.rollout import rollout, wrap_starts

    res = rollout(system, policy, wrap_starts(system, x0), int(steps), record=True)
    return res.states[:, 0, :], res.actions[:, 0, :]


def closed_loop_field(system: Any, policy: Callable[[np.ndarray], np.ndarray],
                      sl: tuple[int, int], n: int = 25) -> dict[str, np.ndarray]:
    """True closed-loop vector field ``f(x, π(x))`` on an ``n x n`` grid of the slice (ROA box),
    other coordinates at x_eq (one evaluation of f, no simulation)."""
    box = system.roa_region
    gi = np.linspace(box[0, sl[0]], box[1, sl[0]], n)
    gj = np.linspace(box[0, sl[1]], box[1, sl[1]], n)
    mi, mj = np.meshgrid(gi, gj)
    x = np.tile(system.x_eq, (mi.size, 1))
    x[:, sl[0]] = mi.ravel()
    x[:, sl[1]] = mj.ravel()
    u = system.clip_action(np.asarray(policy(x), dtype=np.float64).reshape(x.shape[0], -1))
    with np.errstate(all="ignore"):
        f = system.f(x, u)
    return {"field_xi": gi, "field_xj": gj, "field_ui": f[:, sl[0]].reshape(mi.shape),
            "field_uj": f[:, sl[1]].reshape(mi.shape)}


# ------------------------------------------------------------------------------------ the cell
def _resolve_factory(task: Task) -> Any:
    if task.factory_pickle is not None:  # pickled by reference by this run's driver
        return pickle.loads(task.factory_pickle)
    from baselines.registry import get_method

    return get_method(task.method)


def _error_record(exc: BaseException, phase: str) -> dict[str, Any]:
    return {
        "type": type(exc).__name__,
        "message": str(exc),
        "phase": phase,
        "traceback": "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)),
    }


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
            policy = policy_obj.policy

            phase = "eval"
            arrays = _evaluate(env, system, policy, task.eval, rec)
            rec["status"] = "ok"
            env.close()
        except Exception as exc:  # noqa: BLE001 - a failing cell must not stop the others
            rec["status"] = "error"
            rec["error"] = _error_record(exc, phase)
            arrays = {}
    rec["cell_seconds"] = time.time() - t_start
    return CellOutput(record=to_jsonable(rec), arrays=arrays, model_files=model_files,
                      tb_files=tb_files)


def _evaluate(env: Any, system: Any, policy: Callable, ev: EvalSettings,
              rec: dict[str, Any]) -> dict[str, np.ndarray]:
    from ni4c_learn.roa import estimate_roa

    t0 = time.perf_counter()
    res = estimate_roa(env, policy, n=ev.n, seed=ev.seed, horizon=ev.horizon)
    rec["roa"] = _roa_summary(res)
    rec["eval_seconds"] = time.perf_counter() - t0
    arrays: dict[str, np.ndarray] = {
        "x0": np.asarray(res.x0, dtype=np.float64),
        "success": np.asarray(res.success, dtype=bool),
    }
    if ev.slice is not None:
        sl = (int(ev.slice[0]), int(ev.slice[1]))
        res_map = estimate_roa(env, policy, seed=ev.seed, horizon=ev.horizon, slice=sl,
                               grid=ev.grid)
        xi, xj, grid = _grid_from_slice(res_map, sl)
        arrays.update(map_xi=xi, map_xj=xj, map_success=grid)
        rec["roa_slice"] = {"slice": list(sl), "grid": ev.grid,
                            "fraction": float(res_map.fraction)}
        arrays.update(closed_loop_field(system, policy, sl))
    steps = max(1, int(round(ev.response_seconds / system.dt)))
    xs, us = simulate(system, policy, np.asarray(ev.response_x0), steps)
    arrays.update(resp_t=np.arange(steps + 1) * system.dt, resp_x=xs, resp_u=us)
    return arrays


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
