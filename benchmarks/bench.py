"""`ni4c-bench`: train every (env, method, seed) cell, judge all on the same ROA starts, tabulate.

Usage::

    ni4c-bench --env NLinkPendulum-v0 [--env-kwargs n=2] --method ni4c,ppo,lqr [--seeds 0,1,2]
               [--quick] [--jobs N] [--n-eval N] [--rerun] --out results/

``--env`` may be given several times; ``--env-kwargs KEY=VALUE ...`` applies to the ``--env``
before it (values are Python literals, anything else is a string).

Modules: this one is the command line and the driver; `benchmarks.cells` holds the typed `Task`
and the pure `run_cell` (train, save, reload, evaluate; returns a `CellOutput`);
`benchmarks.backends` runs cells (`LocalBackend`: spawned worker processes that die with the
driver); `benchmarks.store` writes cells atomically, keys them and holds the run lock;
`benchmarks.tables` and `benchmarks.figures` write the reports; `benchmarks.budgets` the budgets.

Every cell calls its method through `baselines.registry.Method`: ``factory(env, seed=seed,
**options).fit(log_dir=..., quiet=..., **budget)`` (budgets in `benchmarks.budgets`), saves,
reloads and evaluates the reloaded policy with `ni4c_learn.roa.estimate_roa` on starts drawn
with one evaluation seed (the same starts for every method and seed), on the paper's 2-D slice
and from a common start for the closed-loop response. The driver writes each cell to
``OUT/<env-tag>/cells/<method>_seed<k>.json`` (with ``.npz`` arrays and the saved model) as soon
as it ends.

Cells are keyed by their configuration (env and kwargs, method, seed, budget level and the
resolved budget, evaluation settings, method options, and the ni4c / torch / numpy / gymnasium /
stable-baselines3 versions). A re-run on the same ``--out`` skips finished cells of the same key;
it refuses (exit 2) to overwrite a cell or a table of another key unless ``--rerun`` is given,
and a table is built only from cells of its own key (cells of earlier runs with the same
configuration are included). One bench per ``--out``: ``OUT/.ni4c-bench.lock`` names the holder;
a stale lock (its pid dead) is taken over. A cell that raises is recorded with its error and the
others go on. Ctrl-C cancels the queued cells, stops the workers, keeps the finished cells and
exits with 130; the same command then resumes. At the end the tables (``table.md``,
``table.csv``, ``summary.csv``), ``results.json``, ``config.json`` and the figures are written
and the table is printed.

Exit status: 0 when the run completed (even if some cells failed), 2 on usage errors (a held
lock and cells of another key included), 130 when interrupted.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import math
import os
import pickle
import platform
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from benchmarks import budgets as _budgets
from benchmarks import scale, store
from benchmarks.backends import Backend
from benchmarks.cells import (
    CellOutput,
    EvalSettings,
    Task,
    env_tag,
    key_versions,
    make_env,
    paper_slice,
    response_start,
    run_cell,
    simulate,
)
from benchmarks.tables import write_env_report
from ni4c_learn.io import atomic_write_json

__all__ = ["main", "run_bench", "run_cell", "parse_args", "env_tag", "paper_slice", "make_tasks",
           "simulate", "Task", "CellOutput", "DEFAULT_EVAL_SEED"]

DEFAULT_EVAL_SEED = 12345
INTERRUPTED = "interrupted — rerun the same command to resume"


class Refused(Exception):
    """The run would overwrite another configuration's results (exit 2)."""


# ---------------------------------------------------------------------------------------- helpers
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


def _seed_list(text: str) -> list[int]:
    out = _int_list(text)
    bad = [s for s in out if s < 0]
    if bad:
        raise argparse.ArgumentTypeError(f"seeds must be >= 0, got {bad} in {text!r}")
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
    p.add_argument("--seeds", type=_seed_list, default=None,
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
    scale.add_arguments(p)  # --backend, --address, --sweep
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
            factory = get_method(name)
        except ValueError as exc:
            parser.error(str(exc))
        except ImportError as exc:
            parser.error(f"method {name!r} could not be imported: {exc}")
        allowed = set(factory.option_names())
        for spec in args.envs:
            opts = _budgets.get_budget(name, spec["id"], args.budget)["init"]
            unknown = sorted(set(opts) - allowed)
            if unknown:
                parser.error(f"budget options {unknown} of {name!r} on {spec['id']} are not "
                             f"among its option_names(): {sorted(allowed)}")
    scale.resolve_arguments(parser, args)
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
def _pickled(obj: Any) -> bytes | None:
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


def _resolved_config(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "argv": list(getattr(args, "argv", []) or []),
        "envs": [{"id": s["id"], "kwargs": s["kwargs"], "tag": s["tag"]} for s in args.envs],
        "methods": args.methods,
        "sweep": getattr(args, "sweep", None) or {},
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


def make_tasks(args: argparse.Namespace, out: Path) -> list[Task]:
    """The run's cells (env-major, then method, then seed)."""
    import gymnasium as gym

    from baselines import registry

    vers = key_versions()
    quiet = args.jobs > 1 or not sys.stderr.isatty()
    factories: dict[str, tuple[bytes | None, bool]] = {}
    for m in args.methods:
        if registry.is_builtin(m):
            factories[m] = (None, False)  # a worker imports it by name
        else:
            data = _pickled(registry.get_method(m))
            factories[m] = (data, data is None)
    tasks = []
    for spec in args.envs:
        system = spec["system"]
        gspec = gym.spec(spec["id"])
        entry: str | bytes | None = gspec.entry_point
        env_in_proc = False
        if entry is not None and not isinstance(entry, str):
            entry = _pickled(entry)
            env_in_proc = entry is None
        sl = paper_slice(spec["id"], system)
        ev = EvalSettings(
            n=int(args.n_eval), seed=int(args.eval_seed), horizon=float(args.horizon),
            grid=int(args.grid), slice=sl, response_seconds=float(args.response_seconds),
            response_x0=tuple(float(v) for v in response_start(system, sl)),
        )
        for method in args.methods:
            budget = _budgets.get_budget(method, spec["id"], args.budget)
            fpickle, m_in_proc = factories[method]
            for seed in args.seeds:
                tasks.append(Task(
                    env_id=spec["id"], env_kwargs=dict(spec["kwargs"]), env_tag=spec["tag"],
                    method=method, seed=int(seed), budget_level=args.budget,
                    options=budget["init"], budget=budget["fit"], eval=ev, versions=vers,
                    out_dir=str(out), quiet=quiet, entry_point=entry,
                    max_episode_steps=gspec.max_episode_steps, factory_pickle=fpickle,
                    in_process=m_in_proc or env_in_proc,
                ))
    return scale.expand_tasks(tasks, getattr(args, "sweep", None))


def _expected_key(like: Task) -> Callable[[str, int], str | None]:
    """The key a cell of ``method`` and ``seed`` has in ``like``'s configuration (None for a
    method that is not registered in this process)."""
    from baselines import registry

    def key(method: str, seed: int) -> str | None:
        try:
            registry.get_method(method)
        except (ValueError, ImportError):
            return None
        budget = _budgets.get_budget(method, like.env_id, like.budget_level)
        return dataclasses.replace(like, method=method, seed=int(seed), options=budget["init"],
                                   budget=budget["fit"]).cell_key

    return key


def _refusal(conflicts: Sequence[str]) -> str:
    shown = "\n".join(f"  {c}" for c in conflicts[:10])
    more = f"\n  ... and {len(conflicts) - 10} more" if len(conflicts) > 10 else ""
    return ("this --out holds results of another configuration that this run would overwrite:\n"
            f"{shown}{more}\npass --rerun to replace them, or use another --out")


def run_bench(args: argparse.Namespace, backend: Backend | None = None) -> dict[str, Path]:
    """Run (or resume) every cell of the resolved ``args`` and write tables and figures.

    Raises `store.LockHeld` when another bench writes to ``args.out``, `Refused` when cells or
    tables of another key would be overwritten (without ``--rerun``), and `KeyboardInterrupt`
    after stopping the backend.

    Returns
    -------
    dict
        ``{env_tag: path of that env's folder}``.
    """
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with store.RunLock(out):
        return _run_locked(args, out, backend or scale.make_backend(args))


def _run_locked(args: argparse.Namespace, out: Path, backend: Backend) -> dict[str, Path]:
    from tqdm.auto import tqdm

    tasks = make_tasks(args, out)
    if not args.rerun:
        conflicts = store.key_conflicts(tasks)
        if conflicts:
            raise Refused(_refusal(conflicts))
    config = _resolved_config(args)
    config["versions"] = versions()
    atomic_write_json(out / "config.json", config, sort_keys=False)
    env_cfgs = {}
    for spec in args.envs:
        env_tasks = [t for t in tasks if t.env_tag == spec["tag"]]
        env_cfgs[spec["tag"]] = {
            **config, "env": {"id": spec["id"], "kwargs": spec["kwargs"], "tag": spec["tag"]},
            "table_key": env_tasks[0].table_key, "table": env_tasks[0].table_payload(),
        }
        atomic_write_json(out / spec["tag"] / "config.json", env_cfgs[spec["tag"]],
                          sort_keys=False)
    store.clean_stale_tmp({t.cell_json.parent for t in tasks})
    todo = [t for t in tasks if args.rerun or not store.finished(t)]
    todo.sort(key=lambda t: -_budgets.cost_hint(t.method))  # longest first (stable)
    skipped = len(tasks) - len(todo)
    with tqdm(total=len(tasks), initial=skipped, desc="ni4c-bench cells", unit="cell",
              disable=None, file=sys.stderr) as progress:
        if skipped:
            progress.write(f"resuming: {skipped} finished cell(s) skipped", file=sys.stderr)

        def on_result(task: Task, output: CellOutput) -> None:
            rec = store.write_cell(task, output)
            if rec.get("status") == "ok":
                frac = (rec.get("roa") or {}).get("fraction")
                msg = f"{task.env_tag} {task.method} seed {task.seed}: ROA {frac:.3f}"
            else:
                err = rec.get("error") or {}
                msg = (f"{task.env_tag} {task.method} seed {task.seed}: "
                       f"ERROR {err.get('type')}: {err.get('message')}")
            progress.update(1)
            progress.write(msg, file=sys.stderr)

        backend.run(todo, on_result)

    dirs = {}
    for spec in args.envs:
        env_dir = out / spec["tag"]
        env_tasks = [t for t in tasks if t.env_tag == spec["tag"]]
        recs = store.table_records(env_tasks, env_dir, _expected_key(env_tasks[0]))
        table = write_env_report(env_dir, spec, recs, env_cfgs[spec["tag"]])
        if not args.no_figures:
            try:
                from benchmarks import figures

                figures.make_figures(env_dir, spec, recs)
            except Exception as exc:  # noqa: BLE001 - figures must not lose the tables
                print(f"warning: figures for {spec['tag']} failed: {type(exc).__name__}: {exc}",
                      file=sys.stderr)
        print(table)
        dirs[spec["tag"]] = env_dir
    return dirs


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ni4c-bench`` console script; returns the exit status."""
    try:
        args = parse_args(argv)
        args.argv = list(sys.argv[1:] if argv is None else argv)
        try:
            run_bench(args)
        except (store.LockHeld, Refused) as exc:
            print(f"ni4c-bench: error: {exc}", file=sys.stderr)
            return 2
    except KeyboardInterrupt:
        print(f"\n{INTERRUPTED}", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
