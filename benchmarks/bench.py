"""`ni4c-bench`: train every (env, method, seed) cell, judge all on the same ROA starts, tabulate.

Usage::

    ni4c-bench --env NLinkPendulum-v0 [--env-kwargs n=2] --method ni4c,ppo,lqr [--seeds 0,1,2]
               [--quick] [--jobs N] [--n-eval N] --out results/

``--env`` may be given several times; ``--env-kwargs KEY=VALUE ...`` applies to the ``--env``
before it (values are Python literals, anything else is a string).

For every cell the worker builds the env, calls
``get_method(name)(env, seed=seed, **budget["init"]).fit(**budget["fit"])`` (budgets in
`benchmarks.budgets`), saves the model, reloads it and evaluates the reloaded policy with
`ni4c_learn.roa.estimate_roa` on starts drawn with one fixed evaluation seed (the same starts for
every method and seed), on the paper's 2-D slice, and from a common start for the closed-loop
response. The cell is written atomically to ``OUT/<env-tag>/cells/<method>_seed<k>.json`` (with
``.npz`` arrays and the saved model) as soon as it ends; a re-run with the same ``--out`` skips
cells already finished with the same settings. A cell that raises is recorded with its error and
the others go on. At the end the tables (``table.md``, ``table.csv``, ``summary.csv``),
``results.json``, ``config.json`` and the figures are (re)written from the cell files and the table
is printed.

Exit status: 0 when the run completed (even if some cells failed), 2 on usage errors.
"""

from __future__ import annotations

import argparse
import ast
import concurrent.futures as cf
import csv
import hashlib
import inspect
import io
import json
import math
import multiprocessing as mp
import os
import pickle
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import budgets as _budgets
from ni4c_learn.io import atomic_write_bytes, atomic_write_json, atomic_write_text, to_jsonable

__all__ = ["main", "run_bench", "run_cell", "parse_args", "env_tag", "paper_slice"]

SCHEMA = 1
DEFAULT_EVAL_SEED = 12345
TB_ARG_NAMES = ("tensorboard_log", "log_dir", "logdir", "tb_log_dir", "tensorboard_dir")
# Fitted attributes worth keeping in a cell's JSON when a method has them (LQR: R, K, ...).
EXTRA_ATTRS = ("tuning_steps", "R", "K", "eigenvalues", "hyperparameters")
QUIET_ARGS = {"progress": False, "progress_bar": False, "verbose": 0}


# ---------------------------------------------------------------------------------------- helpers
def env_tag(env_id: str, env_kwargs: dict[str, Any]) -> str:
    """File-system-safe folder name for an env and its kwargs, e.g. ``NLinkPendulum-v0_n=3``."""
    parts = [env_id] + [f"{k}={env_kwargs[k]!r}".replace("'", "") for k in sorted(env_kwargs)]
    tag = "_".join(parts)
    return re.sub(r"[^A-Za-z0-9._=+-]+", "-", tag).strip("-") or "env"


def _parse_value(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _parse_kwargs(tokens: Sequence[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for tok in tokens:
        for piece in _split_top_level(tok):
            if "=" not in piece:
                raise ValueError(f"--env-kwargs expects KEY=VALUE, got {piece!r}")
            key, value = piece.split("=", 1)
            key = key.strip()
            if not key.isidentifier():
                raise ValueError(f"--env-kwargs key must be an identifier, got {key!r}")
            out[key] = _parse_value(value.strip())
    return out


def _split_top_level(text: str) -> list[str]:
    """Split ``a=1,b=(1, 2)`` on commas outside brackets/quotes."""
    parts, depth, cur, quote = [], 0, [], None
    for ch in text:
        if quote:
            cur.append(ch)
            if ch == quote:
                quote = None
            continue
        if ch in "'\"":
            quote = ch
        elif ch in "([{":
            depth += 1
        elif ch in ")]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    if cur:
        parts.append("".join(cur))
    return [p for p in (s.strip() for s in parts) if p]


def _write_json(path: Path, obj: Any) -> None:
    atomic_write_json(path, obj, sort_keys=False)


def versions() -> dict[str, Any]:
    """Versions of python and the numeric stack, and the ni4c git commit when available."""
    from importlib import metadata

    out: dict[str, Any] = {"python": platform.python_version(), "platform": platform.platform(),
                           "cpus": default_jobs()}
    for dist in ("numpy", "torch", "gymnasium", "stable-baselines3", "control", "scipy", "ni4c"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True, text=True, timeout=10, check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=10, check=True,
        ).stdout.strip()
        out["ni4c_git_commit"] = commit or None
        out["ni4c_git_dirty"] = bool(dirty)
    except (OSError, subprocess.SubprocessError):
        out["ni4c_git_commit"] = None
    return out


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
        for cand in (f"omega{names[i][5:]}" if names[i].startswith("theta") else None,):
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


def _accepts(fn: Callable[..., Any]) -> tuple[set[str], bool]:
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        return set(), True
    names = {p.name for p in sig.parameters.values()
             if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    var_kw = any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values())
    return names, var_kw


def _filter_kwargs(fn: Callable[..., Any], kwargs: dict[str, Any]) -> tuple[dict, list[str]]:
    names, var_kw = _accepts(fn)
    if var_kw:
        return dict(kwargs), []
    kept = {k: v for k, v in kwargs.items() if k in names}
    return kept, sorted(set(kwargs) - set(kept))


def _init_target(factory: Callable[..., Any]) -> Callable[..., Any]:
    return factory.__init__ if inspect.isclass(factory) else factory  # type: ignore[misc]


# ----------------------------------------------------------------------------------- env helpers
def _entry_point(entry: Any) -> Any:
    """An env's entry point in a form a spawned worker can re-register (str or pickled bytes)."""
    if entry is None or isinstance(entry, str):
        return entry
    try:
        return pickle.dumps(entry)
    except Exception:  # noqa: BLE001 - a local class: the worker cannot rebuild it
        return None


def _ensure_registered(env_id: str, entry_point: Any, max_episode_steps: int | None) -> None:
    import gymnasium as gym

    import ni4c_envs  # noqa: F401  (registers the shipped ids)

    if env_id in gym.registry or entry_point is None:
        return
    if isinstance(entry_point, bytes):
        entry_point = pickle.loads(entry_point)
    gym.register(id=env_id, entry_point=entry_point, max_episode_steps=max_episode_steps)


def make_env(env_id: str, env_kwargs: dict[str, Any]) -> Any:
    """``gym.make(env_id, **env_kwargs)`` after importing ``ni4c_envs``."""
    import gymnasium as gym

    import ni4c_envs  # noqa: F401

    return gym.make(env_id, **env_kwargs)


# ------------------------------------------------------------------------------------- the cell
def _cell_key(task: dict[str, Any]) -> str:
    payload = {k: task[k] for k in ("env_id", "env_kwargs", "method", "seed", "budget", "eval")}
    text = json.dumps(to_jsonable(payload), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _roa_summary(res: Any, system: Any) -> dict[str, Any]:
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
    """Closed loop from ``x0`` with ``system.step`` (RK4, action clipped and held over dt).

    Returns states ``(steps + 1, nx)`` and actions ``(steps, nu)``; after the state leaves X the
    rest is NaN.
    """
    xs = np.full((steps + 1, system.state_dim), np.nan)
    us = np.full((steps, system.action_dim), np.nan)
    x = np.asarray(x0, dtype=np.float64).reshape(1, -1).copy()
    xs[0] = x[0]
    with np.errstate(all="ignore"):
        for t in range(steps):
            u = system.clip_action(np.asarray(policy(x), dtype=np.float64).reshape(1, -1))
            x = system.step(x, u)
            us[t] = u[0]
            if not system.in_bounds(x)[0]:
                break
            xs[t + 1] = x[0]
    return xs, us


def closed_loop_field(system: Any, policy: Callable[[np.ndarray], np.ndarray],
                      sl: tuple[int, int], n: int = 25) -> dict[str, np.ndarray]:
    """True closed-loop vector field ``f(x, π(x))`` on an ``n x n`` grid of the slice (ROA box),
    other coordinates at x_eq."""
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


def _set_worker_threads() -> None:
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass


def _worker_init() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")
    _set_worker_threads()
    warnings.filterwarnings("ignore", category=DeprecationWarning)


def _resolve_factory(task: dict[str, Any]) -> Callable[..., Any]:
    if task.get("factory_pickle") is not None:
        return pickle.loads(task["factory_pickle"])
    from baselines.registry import get_method

    return get_method(task["method"])


def _error_record(exc: BaseException, phase: str) -> dict[str, Any]:
    return {
        "type": type(exc).__name__,
        "message": str(exc),
        "phase": phase,
        "traceback": "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)),
    }


def run_cell(task: dict[str, Any]) -> dict[str, Any]:
    """Train, save, reload and evaluate one (env, method, seed) cell; write its files atomically.

    Never raises for a method's failure: the error (type, message, traceback, phase) goes into
    the returned record and the cell's JSON. Runs in a worker process (or in-process with
    ``--jobs 1``).
    """
    t_start = time.time()
    cell_json = Path(task["cell_json"])
    rec: dict[str, Any] = {
        "schema": SCHEMA,
        "env_id": task["env_id"],
        "env_kwargs": task["env_kwargs"],
        "method": task["method"],
        "seed": task["seed"],
        "cell_key": task["cell_key"],
        "budget": task["budget"],
        "eval": task["eval"],
        "status": "running",
        "pid": os.getpid(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t_start)),
    }
    phase = "setup"
    try:
        _ensure_registered(task["env_id"], task.get("entry_point"), task.get("max_episode_steps"))
        env = make_env(task["env_id"], task["env_kwargs"])
        system = env.unwrapped.system
        factory = _resolve_factory(task)

        phase = "init"
        init_kw, dropped_init = _filter_kwargs(_init_target(factory), task["budget"]["init"])
        init_names, init_var = _accepts(_init_target(factory))
        tb_dir = task.get("tb_dir")
        tb_hint = task.get("tb_hint")
        if tb_hint and tb_hint[0] == "init" and not (init_var or tb_hint[1] in init_names):
            tb_hint = None
        tb_used = None
        if tb_dir and tb_hint and tb_hint[0] == "init":
            init_kw.setdefault(tb_hint[1], tb_dir)
            tb_used = f"init:{tb_hint[1]}"
        elif tb_dir and not tb_hint:
            for name in TB_ARG_NAMES:
                if name in init_names and name not in init_kw:
                    init_kw[name] = tb_dir
                    tb_used = f"init:{name}"
                    break
        quiet = task.get("quiet_args") or {}
        if task.get("quiet"):
            for k, v in (quiet.get("init") or {}).items():
                init_kw.setdefault(k, v)
        method = factory(env, seed=task["seed"], **init_kw)

        phase = "fit"
        fit_kw, dropped_fit = _filter_kwargs(method.fit, task["budget"]["fit"])
        fit_names, fit_var = _accepts(method.fit)
        if tb_hint and tb_hint[0] == "fit" and not (fit_var or tb_hint[1] in fit_names):
            tb_hint = None
        if tb_dir and tb_hint and tb_hint[0] == "fit":
            fit_kw.setdefault(tb_hint[1], tb_dir)
            tb_used = f"fit:{tb_hint[1]}"
        elif tb_dir and tb_used is None and not tb_hint:
            for name in TB_ARG_NAMES:
                if name in fit_names and name not in fit_kw:
                    fit_kw[name] = tb_dir
                    tb_used = f"fit:{name}"
                    break
        if task.get("quiet"):
            for k, v in (quiet.get("fit") or {}).items():
                fit_kw.setdefault(k, v)
            if not quiet:
                for name, value in QUIET_ARGS.items():
                    if name in fit_names and name not in fit_kw:
                        fit_kw[name] = value
        rec["budget_dropped"] = {"init": dropped_init, "fit": dropped_fit}
        rec["fit_kwargs"] = fit_kw
        rec["init_kwargs"] = init_kw
        t0 = time.perf_counter()
        method.fit(**fit_kw)
        wall = time.perf_counter() - t0
        rec["fit_wall_seconds"] = wall
        fs = getattr(method, "fit_seconds", None)
        rec["fit_seconds"] = float(fs) if fs is not None else wall
        su = getattr(method, "samples_used", None)
        rec["samples_used"] = None if su is None else int(su)
        curves = getattr(method, "learning_curves", None) or {}
        rec["learning_curves"] = {
            str(k): [None if v is None else float(v) for v in vals] for k, vals in curves.items()
        }
        rec["tensorboard"] = {"dir": tb_dir, "passed_as": tb_used}
        rec["extras"] = {k: to_jsonable(getattr(method, k)) for k in EXTRA_ATTRS
                         if getattr(method, k, None) is not None}

        phase = "save"
        model_dir = Path(task["model_dir"])
        tmp_dir = model_dir.parent / f".{model_dir.name}.tmp{os.getpid()}"
        shutil.rmtree(tmp_dir, ignore_errors=True)
        tmp_dir.mkdir(parents=True)
        method.save(str(tmp_dir / "model"))
        shutil.rmtree(model_dir, ignore_errors=True)
        os.replace(tmp_dir, model_dir)
        rec["model_path"] = str(model_dir / "model")
        rec["model_files"] = sorted(p.name for p in model_dir.iterdir())

        phase = "load"
        policy_obj = method
        try:
            policy_obj = type(method).load(str(model_dir / "model"), env)
            rec["evaluated"] = "reloaded model"
        except Exception as exc:  # noqa: BLE001 - record and evaluate the in-memory policy
            rec["load_error"] = _error_record(exc, "load")
            rec["evaluated"] = "in-memory model (reload failed)"
        policy = policy_obj.policy

        phase = "eval"
        from ni4c_learn.roa import estimate_roa

        ev = task["eval"]
        t0 = time.perf_counter()
        res = estimate_roa(env, policy, n=ev["n"], seed=ev["seed"], horizon=ev["horizon"])
        rec["roa"] = _roa_summary(res, system)
        rec["eval_seconds"] = time.perf_counter() - t0
        arrays: dict[str, np.ndarray] = {
            "x0": np.asarray(res.x0, dtype=np.float64),
            "success": np.asarray(res.success, dtype=bool),
        }
        sl = ev.get("slice")
        if sl is not None:
            sl = (int(sl[0]), int(sl[1]))
            phase = "eval-map"
            res_map = estimate_roa(env, policy, seed=ev["seed"], horizon=ev["horizon"],
                                   slice=sl, grid=ev["grid"])
            xi, xj, grid = _grid_from_slice(res_map, sl)
            arrays.update(map_xi=xi, map_xj=xj, map_success=grid)
            rec["roa_slice"] = {"slice": list(sl), "grid": ev["grid"],
                                "fraction": float(res_map.fraction)}
            arrays.update(closed_loop_field(system, policy, sl))
        phase = "response"
        steps = max(1, int(round(ev["response_seconds"] / system.dt)))
        xs, us = simulate(system, policy, np.asarray(ev["response_x0"]), steps)
        arrays.update(resp_t=np.arange(steps + 1) * system.dt, resp_x=xs, resp_u=us)
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        atomic_write_bytes(Path(task["cell_npz"]), buf.getvalue())
        rec["arrays"] = Path(task["cell_npz"]).name
        rec["status"] = "ok"
        env.close()
    except Exception as exc:  # noqa: BLE001 - a failing cell must not stop the others
        rec["status"] = "error"
        rec["error"] = _error_record(exc, phase)
    rec["cell_seconds"] = time.time() - t_start
    _write_json(cell_json, rec)
    return to_jsonable(rec)


# ------------------------------------------------------------------------------------ arguments
class _EnvAction(argparse.Action):
    def __call__(self, parser, namespace, values, option_string=None):  # noqa: D102
        envs = list(getattr(namespace, "envs", None) or [])
        envs.append({"id": values, "kwargs": {}})
        namespace.envs = envs


class _EnvKwargsAction(argparse.Action):
    def __call__(self, parser, namespace, values, option_string=None):  # noqa: D102
        envs = getattr(namespace, "envs", None) or []
        if not envs:
            parser.error("--env-kwargs must follow the --env it applies to")
        try:
            envs[-1]["kwargs"].update(_parse_kwargs(values))
        except ValueError as exc:
            parser.error(str(exc))


def _int_list(text: str) -> list[int]:
    try:
        out = [int(s) for s in text.replace(" ", "").split(",") if s]
    except ValueError:
        msg = f"expected comma-separated integers, got {text!r}"
        raise argparse.ArgumentTypeError(msg) from None
    if not out:
        raise argparse.ArgumentTypeError("expected at least one integer")
    return out


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def default_jobs() -> int:
    """Usable CPU cores."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def build_parser() -> argparse.ArgumentParser:
    """The `ni4c-bench` argument parser."""
    p = argparse.ArgumentParser(
        prog="ni4c-bench",
        description="Train NI4C, PPO, LQR (or any registered method) on ni4c envs, judge every "
        "controller with the same ROA estimator on the same starts, and write tables and figures.",
    )
    p.add_argument("--env", action=_EnvAction, dest="envs", metavar="ID", required=True,
                   help="Gymnasium id (repeatable), e.g. NLinkPendulum-v0")
    p.add_argument("--env-kwargs", action=_EnvKwargsAction, nargs="+", metavar="KEY=VALUE",
                   help="keyword arguments of the preceding --env (Python literals), e.g. n=3")
    p.add_argument("--method", action="append", metavar="NAMES", required=True,
                   help="comma-separated method names from the registry, e.g. ni4c,ppo,lqr")
    p.add_argument("--seeds", type=_int_list, default=None,
                   help="comma-separated training seeds (default 0,1,2; with --quick: 0)")
    p.add_argument("--quick", action="store_true",
                   help="small budgets (minutes on 2 cores) instead of the paper's")
    p.add_argument("--budget", choices=_budgets.LEVELS, default=None, help=argparse.SUPPRESS)
    p.add_argument("--jobs", type=_positive_int, default=None,
                   help="parallel worker processes (default: number of cores); 1 runs in-process")
    p.add_argument("--n-eval", type=_positive_int, default=None,
                   help="ROA starts per cell (default 10000; --quick 1000)")
    p.add_argument("--grid", type=_positive_int, default=None,
                   help="ROA map points per axis (default 101; --quick 41)")
    p.add_argument("--horizon", type=_positive_float, default=None,
                   help="seconds simulated per ROA start (default 20)")
    p.add_argument("--eval-seed", type=int, default=DEFAULT_EVAL_SEED,
                   help="seed of the ROA starts, shared by every cell "
                   f"(default {DEFAULT_EVAL_SEED})")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--rerun", action="store_true", help="ignore finished cells and run them again")
    p.add_argument("--out", default="results", help="output folder (default: results)")
    return p


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parse and resolve `ni4c-bench` arguments (usage errors exit with status 2)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    methods: list[str] = []
    for chunk in args.method:
        for name in chunk.split(","):
            name = name.strip().lower()
            if name and name not in methods:
                methods.append(name)
    if not methods:
        parser.error("--method needs at least one name")
    args.methods = methods
    if args.budget is None:
        args.budget = "quick" if args.quick else "paper"
    elif args.quick and args.budget == "paper":
        parser.error("--quick conflicts with --budget paper")
    if args.seeds is None:
        args.seeds = [0] if args.budget != "paper" else [0, 1, 2]
    args.seeds = list(dict.fromkeys(args.seeds))
    if args.jobs is None:
        args.jobs = default_jobs()
    ev = _budgets.eval_budget(args.budget)
    args.n_eval = args.n_eval or ev["n"]
    args.grid = args.grid or ev["grid"]
    args.horizon = args.horizon or ev["horizon"]
    args.response_seconds = ev["response_seconds"]
    # Validate envs and methods now: these are usage errors.
    import gymnasium as gym

    import ni4c_envs  # noqa: F401
    from baselines.registry import get_method

    for spec in args.envs:
        try:
            gym.spec(spec["id"])
        except Exception as exc:  # noqa: BLE001 - gymnasium raises several types
            parser.error(f"unknown env {spec['id']!r}: {exc}")
    for name in methods:
        try:
            get_method(name)
        except ValueError as exc:
            parser.error(str(exc))
        except ImportError as exc:
            parser.error(f"method {name!r} could not be imported: {exc}")
    try:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=args.out, prefix=".probe", delete=True)
        probe.close()
    except OSError as exc:
        parser.error(f"--out {args.out!r} is not a writable folder: {exc}")
    seen: set[str] = set()
    for spec in args.envs:
        tag = env_tag(spec["id"], spec["kwargs"])
        if tag in seen:
            parser.error(f"--env {spec['id']} with kwargs {spec['kwargs']} given twice")
        seen.add(tag)
        spec["tag"] = tag
        try:
            env = make_env(spec["id"], spec["kwargs"])
        except Exception as exc:  # noqa: BLE001
            parser.error(f"cannot build --env {spec['id']} with {spec['kwargs']}: "
                         f"{type(exc).__name__}: {exc}")
        spec["system"] = env.unwrapped.system
        env.close()
    return args


# ------------------------------------------------------------------------------------ the bench
def _picklable_factory(name: str) -> bytes | None:
    """The registered factory pickled by reference, or None for built-ins / unpicklable ones."""
    from baselines import registry

    if name in getattr(registry, "_BUILTIN", {}):
        return None
    factory = registry.get_method(name)
    try:
        data = pickle.dumps(factory)
        pickle.loads(data)
        return data
    except Exception:  # noqa: BLE001 - lambdas, local classes
        return b""


def _resolved_config(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "argv": list(getattr(args, "argv", []) or []),
        "envs": [{"id": s["id"], "kwargs": s["kwargs"], "tag": s["tag"]} for s in args.envs],
        "methods": args.methods,
        "seeds": args.seeds,
        "budget_level": args.budget,
        "jobs": args.jobs,
        "n_eval": args.n_eval,
        "grid": args.grid,
        "horizon": args.horizon,
        "eval_seed": args.eval_seed,
        "response_seconds": args.response_seconds,
        "figures": not args.no_figures,
        "out": str(Path(args.out).resolve()),
        "budgets": {
            s["tag"]: {m: _budgets.get_budget(m, s["id"], args.budget) for m in args.methods}
            for s in args.envs
        },
    }


def _make_tasks(args: argparse.Namespace, out: Path) -> list[dict[str, Any]]:
    import gymnasium as gym

    tasks = []
    factories = {m: _picklable_factory(m) for m in args.methods}
    quiet = args.jobs > 1 or not sys.stderr.isatty()
    for spec in args.envs:
        system = spec["system"]
        gspec = gym.spec(spec["id"])
        entry = gspec.entry_point
        sl = paper_slice(spec["id"], system)
        ev = {
            "n": args.n_eval,
            "seed": args.eval_seed,
            "horizon": args.horizon,
            "grid": args.grid,
            "slice": None if sl is None else list(sl),
            "response_seconds": args.response_seconds,
            "response_x0": response_start(system, sl).tolist(),
        }
        env_dir = out / spec["tag"]
        for method in args.methods:
            for seed in args.seeds:
                stem = f"{method}_seed{seed}"
                task = {
                    "env_id": spec["id"],
                    "env_kwargs": spec["kwargs"],
                    "env_tag": spec["tag"],
                    "entry_point": _entry_point(entry),
                    "max_episode_steps": gspec.max_episode_steps,
                    "method": method,
                    "seed": seed,
                    "budget": _budgets.get_budget(method, spec["id"], args.budget),
                    "eval": ev,
                    "cell_json": str(env_dir / "cells" / f"{stem}.json"),
                    "cell_npz": str(env_dir / "cells" / f"{stem}.npz"),
                    "model_dir": str(env_dir / "cells" / f"{stem}_model"),
                    "tb_dir": str(out / "tb" / spec["tag"] / stem),
                    "quiet": quiet,
                    "tb_hint": _budgets.tensorboard_arg(method),
                    "quiet_args": _budgets.quiet_args(method),
                    "factory_pickle": factories[method] or None,
                    "in_process": factories[method] == b"",
                }
                task["cell_key"] = _cell_key(task)
                tasks.append(task)
    return tasks


def _finished(task: dict[str, Any]) -> bool:
    path = Path(task["cell_json"])
    if not path.is_file():
        return False
    try:
        rec = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return rec.get("status") == "ok" and rec.get("cell_key") == task["cell_key"]


def _log_tensorboard(rec: dict[str, Any], tb_dir: str) -> None:
    """Write the cell's eval numbers (and its curves, if the method had no TB logging) to TB."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # pragma: no cover
        return
    writer = SummaryWriter(log_dir=str(Path(tb_dir) / "bench"))
    try:
        if not (rec.get("tensorboard") or {}).get("passed_as"):
            for key, vals in (rec.get("learning_curves") or {}).items():
                for step, v in enumerate(vals):
                    if v is not None:
                        writer.add_scalar(key, v, step)
        roa = rec.get("roa") or {}
        for key in ("fraction", "fraction_inside_train", "fraction_outside_train"):
            if roa.get(key) is not None:
                writer.add_scalar(f"eval/roa_{key}", roa[key], 0)
        if rec.get("samples_used") is not None:
            writer.add_scalar("eval/samples_used", rec["samples_used"], 0)
        if rec.get("fit_seconds") is not None:
            writer.add_scalar("eval/fit_seconds", rec["fit_seconds"], 0)
    finally:
        writer.close()


def _run_isolated(task: dict[str, Any]) -> dict[str, Any]:
    """Run one cell in a fresh single-worker pool (a crash then takes down only this cell)."""
    ctx = mp.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=_worker_init) as pool:
        return pool.submit(run_cell, task).result()


def _run_tasks(tasks: list[dict[str, Any]], jobs: int, progress: Any) -> None:
    """Run cells: in spawned workers (longest first), or in-process for ``jobs == 1`` and for
    methods whose factory cannot be pickled. A worker that dies (segfault, out of memory,
    ``os._exit``) breaks the pool: its cells are retried once, each in its own worker, and a cell
    that kills its worker again is recorded as an error."""
    in_proc = [t for t in tasks if t["in_process"] or jobs == 1]
    pooled = sorted((t for t in tasks if not (t["in_process"] or jobs == 1)),
                    key=lambda t: -_budgets.cost_hint(t["method"]))
    broken: list[dict[str, Any]] = []
    if pooled:
        ctx = mp.get_context("spawn")
        with cf.ProcessPoolExecutor(max_workers=min(jobs, len(pooled)), mp_context=ctx,
                                    initializer=_worker_init) as pool:
            futs = {pool.submit(run_cell, t): t for t in pooled}
            for fut in cf.as_completed(futs):
                task = futs[fut]
                try:
                    rec = fut.result()
                except cf.process.BrokenProcessPool:
                    broken.append(task)
                    continue
                except Exception as exc:  # noqa: BLE001 - pickling and the like
                    rec = _crash_record(task, exc)
                _after_cell(task, rec, progress)
    if broken:
        with cf.ThreadPoolExecutor(max_workers=min(jobs, len(broken))) as threads:
            futs = {threads.submit(_run_isolated, t): t for t in broken}
            for fut in cf.as_completed(futs):
                task = futs[fut]
                try:
                    rec = fut.result()
                except Exception as exc:  # noqa: BLE001 - the worker died again
                    rec = _crash_record(task, exc)
                _after_cell(task, rec, progress)
    for task in in_proc:
        rec = run_cell(task)
        _after_cell(task, rec, progress)


def _crash_record(task: dict[str, Any], exc: BaseException) -> dict[str, Any]:
    rec = {
        "schema": SCHEMA, "env_id": task["env_id"], "env_kwargs": task["env_kwargs"],
        "method": task["method"], "seed": task["seed"], "cell_key": task["cell_key"],
        "budget": task["budget"], "eval": task["eval"], "status": "error",
        "error": _error_record(exc, "worker"),
    }
    _write_json(Path(task["cell_json"]), rec)
    return rec


def _after_cell(task: dict[str, Any], rec: dict[str, Any], progress: Any) -> None:
    if rec.get("status") == "ok":
        try:
            _log_tensorboard(rec, task["tb_dir"])
        except Exception as exc:  # noqa: BLE001 - TB is a convenience
            warnings.warn(f"TensorBoard logging failed: {exc}", stacklevel=2)
        frac = (rec.get("roa") or {}).get("fraction")
        msg = f"{task['env_tag']} {task['method']} seed {task['seed']}: ROA {frac:.3f}"
    else:
        err = rec.get("error") or {}
        msg = (f"{task['env_tag']} {task['method']} seed {task['seed']}: "
               f"ERROR {err.get('type')}: {err.get('message')}")
    progress.update(1)
    progress.write(msg, file=sys.stderr)


# ------------------------------------------------------------------------------------- reports
CSV_FIELDS = [
    "env", "env_kwargs", "method", "seed", "status", "roa_fraction", "roa_ci_lo", "roa_ci_hi",
    "roa_inside_train", "inside_ci_lo", "inside_ci_hi", "roa_outside_train", "outside_ci_lo",
    "outside_ci_hi", "n_eval", "n_inside_train", "n_outside_train", "samples_used",
    "fit_seconds", "eval_seconds", "error",
]
SUMMARY_FIELDS = ["env", "env_kwargs", "method", "seeds", "seeds_ok", "metric", "mean", "std"]
_METRICS = (
    ("roa_fraction", "ROA"),
    ("roa_inside_train", "inside train"),
    ("roa_outside_train", "outside train"),
    ("samples_used", "samples used"),
    ("fit_seconds", "fit time [s]"),
)


def load_cell(task: dict[str, Any]) -> dict[str, Any]:
    """The cell's JSON record, or a ``missing`` record if it was never written."""
    path = Path(task["cell_json"])
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        return {"method": task["method"], "seed": task["seed"], "status": "missing",
                "error": {"type": type(exc).__name__, "message": str(exc)}}


def _row(env_id: str, kwargs: dict, rec: dict[str, Any]) -> dict[str, Any]:
    roa = rec.get("roa") or {}
    ci = roa.get("ci95") or [None, None]
    ci_in = roa.get("ci95_inside_train") or [None, None]
    ci_out = roa.get("ci95_outside_train") or [None, None]
    err = rec.get("error") or {}
    row = {
        "env": env_id, "env_kwargs": json.dumps(kwargs, sort_keys=True),
        "method": rec.get("method"), "seed": rec.get("seed"), "status": rec.get("status"),
        "roa_fraction": roa.get("fraction"), "roa_ci_lo": ci[0], "roa_ci_hi": ci[1],
        "roa_inside_train": roa.get("fraction_inside_train"),
        "inside_ci_lo": ci_in[0], "inside_ci_hi": ci_in[1],
        "roa_outside_train": roa.get("fraction_outside_train"),
        "outside_ci_lo": ci_out[0], "outside_ci_hi": ci_out[1],
        "n_eval": roa.get("n"), "n_inside_train": roa.get("n_inside_train"),
        "n_outside_train": roa.get("n_outside_train"),
        "samples_used": rec.get("samples_used"), "fit_seconds": rec.get("fit_seconds"),
        "eval_seconds": rec.get("eval_seconds"),
        "error": f"{err.get('type')}: {err.get('message')}" if rec.get("status") != "ok" else "",
    }
    if rec.get("status") == "ok" and rec.get("load_error"):
        le = rec["load_error"]
        row["error"] = (f"saved model did not reload ({le.get('type')}: {le.get('message')}); "
                        "the in-memory policy was evaluated")
    return row


def summarise(rows: list[dict[str, Any]], methods: Sequence[str]) -> dict[str, Any]:
    """Mean and (sample, ddof=1; 0 for one seed) std over the finished seeds of each method."""
    out: dict[str, Any] = {}
    for m in methods:
        mine = [r for r in rows if r["method"] == m]
        ok = [r for r in mine if r["status"] == "ok"]
        entry: dict[str, Any] = {"seeds": [r["seed"] for r in mine],
                                 "seeds_ok": [r["seed"] for r in ok]}
        for key, _ in _METRICS:
            vals = np.array([r[key] for r in ok if r[key] is not None], dtype=np.float64)
            if vals.size:
                std = float(vals.std(ddof=1)) if vals.size > 1 else 0.0
                entry[key] = {"mean": float(vals.mean()), "std": std, "n": int(vals.size)}
            else:
                entry[key] = {"mean": None, "std": None, "n": 0}
        out[m] = entry
    return out


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return f"{v:.{digits}f}"


def _fmt_ci(v: Any, lo: Any, hi: Any) -> str:
    if v is None:
        return "–"
    return f"{_fmt(v)} [{_fmt(lo)}, {_fmt(hi)}]"


def _fmt_ms(stat: dict[str, Any], digits: int = 3) -> str:
    if stat["mean"] is None:
        return "–"
    if digits == 0:
        return f"{stat['mean']:.0f} ± {stat['std']:.0f}"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def format_table(spec: dict[str, Any], rows: list[dict[str, Any]], summary: dict[str, Any],
                 cfg: dict[str, Any], notes: Sequence[str] = ()) -> str:
    """The Markdown table of one env: per-method mean ± std, then every cell with its CI."""
    kw = ", ".join(f"{k}={v!r}" for k, v in sorted(spec["kwargs"].items()))
    title = f"{spec['id']}" + (f" ({kw})" if kw else "")
    n_eval = cfg["n_eval"]
    lines = [
        f"## {title}",
        "",
        f"ROA fraction of {n_eval} starts uniform in the ROA box (eval seed {cfg['eval_seed']}, "
        f"horizon {cfg['horizon']:g} s, the same starts for every cell); budget "
        f"`{cfg['budget_level']}`; 95% Wilson intervals. Mean ± std over seeds:",
        "",
        "| method | seeds ok | ROA | inside train | outside train | samples used | fit time [s] |",
        "|---|---|---|---|---|---|---|",
    ]
    for m, s in summary.items():
        lines.append(
            f"| {m} | {len(s['seeds_ok'])}/{len(s['seeds'])} | {_fmt_ms(s['roa_fraction'])} | "
            f"{_fmt_ms(s['roa_inside_train'])} | {_fmt_ms(s['roa_outside_train'])} | "
            f"{_fmt_ms(s['samples_used'], 0)} | {_fmt_ms(s['fit_seconds'], 1)} |"
        )
    lines += [
        "",
        "| method | seed | status | ROA [95% CI] | inside train [95% CI] | outside train [95% CI] "
        "| samples used | fit [s] | eval [s] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        status = "ok" if r["status"] == "ok" else f"**{r['status']}**: {r['error']}"
        if r["status"] == "ok" and r["error"]:
            status = f"ok ({r['error']})"
        status = status.replace("|", "\\|").replace("\n", " ")
        if len(status) > 160:
            status = status[:157] + "..."
        lines.append(
            f"| {r['method']} | {r['seed']} | {status} | "
            f"{_fmt_ci(r['roa_fraction'], r['roa_ci_lo'], r['roa_ci_hi'])} | "
            f"{_fmt_ci(r['roa_inside_train'], r['inside_ci_lo'], r['inside_ci_hi'])} | "
            f"{_fmt_ci(r['roa_outside_train'], r['outside_ci_lo'], r['outside_ci_hi'])} | "
            f"{_fmt(r['samples_used'])} | {_fmt(r['fit_seconds'], 1)} | "
            f"{_fmt(r['eval_seconds'], 1)} |"
        )
    if notes:
        lines += [""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


def _csv_text(fields: Sequence[str], rows: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(fields), lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in fields})
    return buf.getvalue()


def write_env_report(env_dir: Path, spec: dict[str, Any], tasks: list[dict[str, Any]],
                     cfg: dict[str, Any]) -> str:
    """Write ``table.md``, ``table.csv``, ``summary.csv`` and ``results.json``; return the table."""
    recs = [load_cell(t) for t in tasks]
    rows = [_row(spec["id"], spec["kwargs"], r) for r in recs]
    methods = list(dict.fromkeys(t["method"] for t in tasks))
    summary = summarise(rows, methods)
    notes = []
    for m in methods:
        steps = [r.get("extras", {}).get("tuning_steps") for r in recs
                 if r.get("method") == m and r.get("status") == "ok"]
        steps = [int(v) for v in steps if v is not None]
        if steps:
            notes.append(f"{m}: besides `samples used`, its tuning simulated "
                         f"{int(np.mean(steps))} closed-loop plant steps per seed (mean).")
    table = format_table(spec, rows, summary, cfg, notes)
    atomic_write_text(env_dir / "table.md", table)
    atomic_write_text(env_dir / "table.csv", _csv_text(CSV_FIELDS, rows))
    srows = []
    for m, s in summary.items():
        for key, _ in _METRICS:
            srows.append({"env": spec["id"],
                          "env_kwargs": json.dumps(spec["kwargs"], sort_keys=True),
                          "method": m, "seeds": " ".join(map(str, s["seeds"])),
                          "seeds_ok": " ".join(map(str, s["seeds_ok"])), "metric": key,
                          "mean": s[key]["mean"], "std": s[key]["std"]})
    atomic_write_text(env_dir / "summary.csv", _csv_text(SUMMARY_FIELDS, srows))
    results = {
        "schema": SCHEMA,
        "env": {"id": spec["id"], "kwargs": spec["kwargs"], "tag": spec["tag"]},
        "config": {k: v for k, v in cfg.items() if k != "versions"},
        "versions": cfg.get("versions"),
        "summary": summary,
        "cells": recs,
    }
    _write_json(env_dir / "results.json", results)
    return table


def run_bench(args: argparse.Namespace) -> dict[str, Path]:
    """Run (or resume) every cell of the resolved ``args`` and write tables and figures.

    Returns
    -------
    dict
        ``{env_tag: path of that env's folder}``.
    """
    from tqdm.auto import tqdm

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    config = _resolved_config(args)
    config["versions"] = versions()
    _write_json(out / "config.json", config)
    tasks = _make_tasks(args, out)
    todo = [t for t in tasks if args.rerun or not _finished(t)]
    skipped = len(tasks) - len(todo)
    with tqdm(total=len(tasks), initial=skipped, desc="ni4c-bench cells", unit="cell",
              disable=None, file=sys.stderr) as progress:
        if skipped:
            progress.write(f"resuming: {skipped} finished cell(s) skipped", file=sys.stderr)
        _run_tasks(todo, args.jobs, progress)

    dirs = {}
    for spec in args.envs:
        env_dir = out / spec["tag"]
        env_cfg = {**config,
                   "env": {"id": spec["id"], "kwargs": spec["kwargs"], "tag": spec["tag"]}}
        _write_json(env_dir / "config.json", env_cfg)
        env_tasks = [t for t in tasks if t["env_tag"] == spec["tag"]]
        table = write_env_report(env_dir, spec, env_tasks, env_cfg)
        if not args.no_figures:
            try:
                from benchmarks import figures

                figures.make_figures(env_dir, spec, env_tasks)
            except Exception as exc:  # noqa: BLE001 - figures must not lose the tables
                print(f"warning: figures for {spec['tag']} failed: {type(exc).__name__}: {exc}",
                      file=sys.stderr)
        print(table)
        dirs[spec["tag"]] = env_dir
    return dirs


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ni4c-bench`` console script; returns the exit status."""
    args = parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    run_bench(args)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
