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

import dataclasses
import hashlib
import importlib.util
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
    "key_versions", "SCHEMA", "code_fingerprint", "resolve_options", "clear_resolutions",
    "CODE_PACKAGES",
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


# Packages whose source files make a cell's code fingerprint (`code_fingerprint`).
CODE_PACKAGES = ("ni4c_envs", "ni4c_learn", "baselines")
_CODE: dict[str, str] = {}


def code_fingerprint() -> str:
    """``<ni4c version>+<12 hex digits>``: the ni4c version and a sha256 of every ``.py`` file
    (relative path and bytes) of the installed `CODE_PACKAGES`, computed once per process.

    Part of every cell's key (`Task.code`): a cell made by other code of the learner, the plants
    or the baselines is recomputed, and the tables name the code of each cell."""
    if "fp" not in _CODE:
        h = hashlib.sha256()
        for pkg in CODE_PACKAGES:
            spec = importlib.util.find_spec(pkg)
            for root in sorted((spec.submodule_search_locations or []) if spec else []):
                for path in sorted(Path(root).rglob("*.py")):
                    h.update(f"{pkg}/{path.relative_to(root).as_posix()}\0".encode())
                    h.update(path.read_bytes())
                    h.update(b"\0")
        _CODE["fp"] = f"{key_versions().get('ni4c')}+{h.hexdigest()[:12]}"
    return _CODE["fp"]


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
    ``options`` (constructor options), ``budget`` (fit budget), ``eval``, ``versions`` and
    ``code`` (`code_fingerprint`; empty: this process's), and ``resolved_options``: every option
    of the method as its constructor resolves them (`resolve_options`), so that a changed default
    changes the key. ``resolution`` carries those, computed once by the driver, to the worker
    (it is used only while the task's method, env, seed and options are those it was computed
    for; a `dataclasses.replace` that changes them resolves again). The others say where
    (``out_dir``, driver-side only) and how (``quiet``, ``entry_point``, ``factory_pickle``,
    ``in_process``) the cell runs. Mapping fields make a `Task` unhashable:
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
    code: str = ""
    tmp_root: str = ""
    resolution: tuple[str, Mapping[str, Any]] | None = field(default=None, repr=False,
                                                             compare=False)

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
                "options": dict(self.options), "budget": dict(self.budget),
                "resolved": self.resolved_options, "code": self.code or code_fingerprint()}

    def _resolution_sig(self) -> str:
        fp = self.factory_pickle
        return _digest({"env_id": self.env_id, "env_kwargs": dict(self.env_kwargs),
                        "method": self.method, "seed": int(self.seed),
                        "options": dict(self.options),
                        "factory": None if fp is None else hashlib.sha256(fp).hexdigest()})

    @property
    def resolved_options(self) -> dict[str, Any]:
        """Every option of the cell's method as its constructor resolves them
        (`resolve_options`; from ``resolution`` when it was computed for this task)."""
        sig = self._resolution_sig()
        if self.resolution is not None and self.resolution[0] == sig:
            return dict(self.resolution[1])
        if sig not in _RESOLVED:
            _RESOLVED[sig] = resolve_options(self)
        return dict(_RESOLVED[sig])

    def resolved(self) -> Task:
        """This task with its `resolved_options` attached (a worker need not resolve them)."""
        return dataclasses.replace(self, resolution=(self._resolution_sig(),
                                                     self.resolved_options))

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
        "code": task.code or code_fingerprint(),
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


_RESOLVED: dict[str, dict[str, Any]] = {}
_ENVS: dict[str, Any] = {}


def _plain(v: Any) -> Any:
    """``v`` as JSON (`to_jsonable`) when it is data; ``<TypeName>`` for any other object (its
    repr could name a memory address, which would change the key from run to run)."""
    if v is None or isinstance(v, (bool, int, float, str, np.generic, np.ndarray)):
        return to_jsonable(v)
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, type):
        return f"<class {v.__module__}.{v.__qualname__}>"
    return f"<{type(v).__qualname__}>"


def clear_resolutions() -> None:
    """Forget the resolved options (and envs) cached in this process: a run starts afresh, so
    a default changed since the previous run in the same process is seen."""
    _RESOLVED.clear()
    for env in _ENVS.values():
        try:
            env.close()
        except Exception:  # noqa: BLE001 - closing is a courtesy
            pass
    _ENVS.clear()


def resolve_options(task: Task) -> dict[str, Any]:
    """Every option of ``task``'s method as its constructor resolves them, without fitting.

    The method is built as the cell builds it (``factory(env, seed=seed, **options)``) and asked,
    in this order:

    1. ``resolved_options()``, when the instance has it: its mapping;
    2. ``config.flat()``, when its ``config`` has ``flat`` (`ni4c_learn.NI4C`: the
       `ni4c_learn.config.NI4CConfig` by flat name, presets and defaults resolved), plus any given
       option it does not hold (``preset``);
    3. otherwise the given options plus, for every name of ``option_names()`` not given, the
       instance's attribute of that name where it has one (LQR: ``horizon``, ``n_select``, ...),
       and the items of a ``hyperparameters`` mapping (PPO's resolved settings).

    Values that are not data (classes, functions, objects) are recorded by their type name. A
    method whose construction raises gives ``{"unresolved": "<type>: <message>"}`` (its cell
    fails at ``init`` and says why).
    """
    try:
        _ensure_registered(task)
        ekey = _digest({"id": task.env_id, "kwargs": dict(task.env_kwargs)})
        if ekey not in _ENVS:
            _ENVS[ekey] = make_env(task.env_id, task.env_kwargs)
        factory = _resolve_factory(task)
        inst = factory(_ENVS[ekey], seed=int(task.seed), **dict(task.options))
    except Exception as exc:  # noqa: BLE001 - the cell itself reports the failure
        return {"unresolved": f"{type(exc).__name__}: {exc}"}
    given = dict(task.options)
    fn = getattr(inst, "resolved_options", None)
    flat = getattr(getattr(inst, "config", None), "flat", None)
    if callable(fn):
        out = dict(fn())
    elif callable(flat):
        out = {**given, **dict(flat())}
    else:
        out = dict(given)
        names = factory.option_names() if callable(getattr(factory, "option_names", None)) else ()
        for name in sorted(names):
            if name not in out and hasattr(inst, name):
                out[name] = getattr(inst, name)
        hyper = getattr(inst, "hyperparameters", None)
        if isinstance(hyper, Mapping):
            for k, v in hyper.items():
                out.setdefault(str(k), v)
    return {str(k): _plain(out[k]) for k in sorted(out, key=str)}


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
    tmp_root = task.tmp_root if task.tmp_root and os.path.isdir(task.tmp_root) else None
    with tempfile.TemporaryDirectory(prefix="ni4c-cell-", dir=tmp_root) as tmp:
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
