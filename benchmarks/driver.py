"""The bench's driver: the cells of resolved arguments, one backend run, the head-to-head tables.

`make_tasks` turns the resolved `ni4c-bench` arguments (`benchmarks.cli_args.parse_args`) into
the run's `benchmarks.cells.Task` list; `run_cells` runs the unfinished ones on a backend, writes
each result as it ends (`benchmarks.store.write_cell`), then each env's tables
(`benchmarks.tables`) and figures (`benchmarks.figures`). Both the plain bench
(`benchmarks.bench.run_bench`) and the suite (`benchmarks.suite.run_suite`) run their cells here.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import subprocess
import sys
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
    key_versions,
    paper_slice,
    pickled,
    response_start,
)
from benchmarks.cli_args import default_jobs
from benchmarks.tables import write_env_report

__all__ = ["make_tasks", "run_cells", "versions", "Refused"]


class Refused(Exception):
    """The run would overwrite another configuration's results (exit 2)."""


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


# ------------------------------------------------------------------------------------ the bench
def _resolved_config(args: argparse.Namespace) -> dict[str, Any]:
    """The run's settings as ``config.json`` records them (paths relative to ``--out``)."""
    return {
        "argv": store.portable_argv(getattr(args, "argv", []) or [], args.out),
        "suite": getattr(args, "suite", None),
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
        "budgets": {
            s["tag"]: {m: _budgets.get_budget(m, s["id"], args.budget) for m in args.methods}
            for s in args.envs
        },
    }


def make_tasks(args: argparse.Namespace, out: Path) -> list[Task]:
    """The run's cells (env-major, then method, then seed)."""
    import gymnasium as gym

    from benchmarks import cells
    from ni4c_learn.judge import methods as registry

    cells.clear_resolutions()
    vers = key_versions()
    code = cells.code_fingerprint()
    quiet = args.jobs > 1 or not sys.stderr.isatty()
    factories: dict[str, tuple[bytes | None, bool]] = {}
    for m in args.methods:
        if registry.is_builtin(m):
            factories[m] = (None, False)  # a worker imports it by name
        else:
            data = pickled(registry.get_method(m))
            factories[m] = (data, data is None)
    tasks = []
    for spec in args.envs:
        system = spec["system"]
        gspec = gym.spec(spec["id"])
        entry: str | bytes | None = gspec.entry_point
        env_in_proc = False
        if entry is not None and not isinstance(entry, str):
            entry = pickled(entry)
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
                    in_process=m_in_proc or env_in_proc, code=code,
                ))
    return [t.resolved() for t in scale.expand_tasks(tasks, getattr(args, "sweep", None))]


def _expected_key(like: Task) -> Callable[[str, int], str | None]:
    """The key a cell of ``method`` and ``seed`` has in ``like``'s configuration (None for a
    method that is not registered in this process)."""
    from ni4c_learn.judge import methods as registry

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


def run_cells(args: argparse.Namespace, out: Path, backend: Backend,
                extra_tasks: Sequence[Task] = (),
                run_only: set[str] | None = None) -> dict[str, Path]:
    """Run (or resume) the cells of ``args`` plus ``extra_tasks`` (a suite's study cells,
    written under their own ``out_dir``) in one backend run; write the head-to-head tables and
    figures. ``run_only``: cell keys of the head-to-head cells to run (None: all of them).

    The caller holds ``out``'s `store.RunLock`. Raises `Refused` when cells or tables of another
    key would be overwritten (without ``--rerun``), and `store.UnsafePath` (before anything is
    written) when a symbolic link would lead a path it writes out of ``out``.

    Returns
    -------
    dict
        ``{env_tag: path of that env's folder}``.
    """
    from tqdm.auto import tqdm

    head = make_tasks(args, out)
    tasks = [t for t in head if run_only is None or t.cell_key in run_only] + list(extra_tasks)
    if not args.rerun:
        conflicts = store.key_conflicts(tasks)
        if conflicts:
            raise Refused(_refusal(conflicts))
    for path in [out / "config.json", out / "studies", out / store.TMP_NAME] + [
            out / spec["tag"] / name for spec in args.envs
            for name in ("config.json", "table.md", "table.csv", "summary.csv", "results.json",
                         "cells")]:
        store.check_inside(path, out)
    for t in tasks:
        for path in store.task_paths(t):
            store.check_inside(path, out)
    config = _resolved_config(args)
    config["versions"] = versions()
    store.write_json(out / "config.json", config, sort_keys=False)
    env_cfgs = {}
    for spec in args.envs:
        env_tasks = [t for t in head if t.env_tag == spec["tag"]]
        env_cfgs[spec["tag"]] = {
            **config, "env": {"id": spec["id"], "kwargs": spec["kwargs"], "tag": spec["tag"]},
            "table_key": env_tasks[0].table_key, "table": env_tasks[0].table_payload(),
        }
        store.write_json(out / spec["tag"] / "config.json", env_cfgs[spec["tag"]],
                         sort_keys=False)
    store.clean_stale_tmp({t.cell_json.parent for t in tasks})
    stale = [] if args.rerun else store.stale_cells(tasks)
    tmp_root = str(store.reset_tmp(out))
    todo = [dataclasses.replace(t.resolved(), tmp_root=tmp_root)
            for t in tasks if args.rerun or not store.finished(t)]
    todo.sort(key=lambda t: -_budgets.cost_hint(t.method))  # longest first (stable)
    skipped = len(tasks) - len(todo)
    with tqdm(total=len(tasks), initial=skipped, desc="ni4c-bench cells", unit="cell",
              disable=None, file=sys.stderr) as progress:
        if skipped:
            progress.write(f"resuming: {skipped} finished cell(s) skipped", file=sys.stderr)
        if stale:
            shown = "".join(f"\n  {s}" for s in stale[:5])
            more = f"\n  ... and {len(stale) - 5} more" if len(stale) > 5 else ""
            progress.write(f"recomputing {len(stale)} cell(s) made by other code or under other "
                           f"option defaults:{shown}{more}", file=sys.stderr)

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

        try:
            backend.run(todo, on_result)
        finally:  # the workers are done or stopped: what a killed one left goes too
            store.reset_tmp(out, keep=False)

    dirs = {}
    for spec in args.envs:
        env_dir = out / spec["tag"]
        env_tasks = [t for t in head if t.env_tag == spec["tag"]]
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
