"""`ni4c-bench`: train every (env, method, seed) cell, judge all on the same ROA starts, tabulate.

Usage::

    ni4c-bench --env NLinkPendulum-v0 [--env-kwargs n=2] --method ni4c,ppo,lqr [--seeds 0,1,2]
               [--quick] [--jobs N] [--n-eval N] [--rerun] --out results/
    ni4c-bench --suite paper [--budget quick] [--seeds 0,1,2] [--jobs N] [--out DIR]

``--suite paper`` replaces ``--env``/``--method`` (combining them is a usage error): the
head-to-head of `benchmarks.suite_def` plus the paper's studies (`benchmarks.suite`); the study
cells run in the same backend run as the head-to-head ones.

``--env`` may be given several times; ``--env-kwargs KEY=VALUE ...`` applies to the ``--env``
before it (values are Python literals, anything else is a string).

Modules: this one is the command line; `benchmarks.driver` turns the resolved arguments into
cells, runs them and writes the tables (`benchmarks.suite` adds the studies to a suite run);
`benchmarks.cells` holds the typed `Task` and the pure `run_cell` (train, save, reload,
evaluate; returns a `CellOutput`); `benchmarks.backends` runs cells (`LocalBackend`: spawned
worker processes that die with the driver); `benchmarks.store` writes cells atomically, keys
them and holds the run lock;
`benchmarks.tables` and `benchmarks.figures` write the reports; `benchmarks.budgets` the budgets;
`benchmarks.cli_args` the argument parser.

Every cell calls its method through `ni4c_learn.judge.methods.Method`: ``factory(env, seed=seed,
**options).fit(log_dir=..., quiet=..., **budget)`` (budgets in `benchmarks.budgets`), saves,
reloads and evaluates the reloaded policy with `ni4c_learn.judge.roa.estimate_roa` on starts drawn
with one evaluation seed (the same starts for every method and seed), on the paper's 2-D slice
and from a common start for the closed-loop response. The driver writes each cell to
``OUT/<env-tag>/cells/<method>_seed<k>.json`` (with ``.npz`` arrays and the saved model) as soon
as it ends.

Cells are keyed by their configuration (env and kwargs, method, seed, budget level and the
resolved budget, evaluation settings, method options, and the ni4c / torch / numpy / gymnasium /
stable-baselines3 versions), by every option of the method as its constructor resolves them
(`benchmarks.cells.resolve_options`: NI4C's ``config.flat()``, defaults included) and by the code
that made them (`benchmarks.cells.code_fingerprint`: the ni4c version and a hash of the
ni4c_envs, ni4c_learn and baselines sources; the tables name each cell's code). A re-run on the
same ``--out`` skips finished cells of the same key and recomputes those that differ only in
code or resolved options (a changed default); it refuses (exit 2) to overwrite a cell or a table
of another key unless ``--rerun`` is given,
and a table is built only from cells of its own key (cells of earlier runs with the same
configuration are included). One bench per ``--out``: ``OUT/.ni4c-bench.lock`` names the holder;
a stale lock (its pid dead) is taken over. A cell that raises is recorded with its error and the
others go on. Ctrl-C cancels the queued cells, stops the workers, keeps the finished cells and
exits with 130; the same command then resumes. At the end the tables (``table.md``,
``table.csv``, ``summary.csv``), ``results.json``, ``config.json`` and the figures are written
and the table is printed.

Pickles: a user's method or env entry point (objects passed in this run) is pickled only to hand
it, in memory, to this run's spawned workers (`benchmarks.cells.Task`); cells are JSON and npz
files, and no pickle is ever read from a file.

Nothing is written outside ``--out``: a symbolic link in it that leads outside (e.g. a planted
``OUT/tb``) is refused before the run writes anything (`benchmarks.store.check_inside`).

Exit status: 0 when the run completed (even if some cells failed), 1 when a file could not be
written (a full disk: one line names the file and the error; every file is written atomically,
so what was written stays whole and the same command resumes), 2 on usage errors (a held lock,
cells of another key and a symbolic link out of ``--out`` included), 130 when interrupted.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from benchmarks import scale, store, suite
from benchmarks.backends import Backend
from benchmarks.cells import CellOutput, Task, env_tag, make_env, paper_slice, run_cell, simulate
from benchmarks.cli_args import DEFAULT_EVAL_SEED, build_parser, default_jobs, parse_args
from benchmarks.driver import Refused, make_tasks, run_cells

__all__ = ["cli", "main", "run_bench", "run_cell", "parse_args", "build_parser", "env_tag",
           "paper_slice", "make_tasks", "simulate", "Task", "CellOutput", "DEFAULT_EVAL_SEED",
           "default_jobs", "make_env", "Refused"]

INTERRUPTED = "interrupted — rerun the same command to resume"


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
        backend = backend or scale.make_backend(args)
        if getattr(args, "suite", None):
            return suite.run_suite(args, out, backend)
        return run_cells(args, out, backend)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ni4c-bench`` console script; returns the exit status."""
    try:
        args = parse_args(argv)
        args.argv = list(sys.argv[1:] if argv is None else argv)
        try:
            run_bench(args)
        except (store.LockHeld, Refused, store.UnsafePath) as exc:
            print(f"ni4c-bench: error: {exc}", file=sys.stderr)
            return 2
        except OSError as exc:  # a full disk, a folder that went away: one line, no traceback
            where = f"{exc.filename}: " if exc.filename is not None else ""
            print(f"ni4c-bench: error: {where}{exc.strerror or exc}", file=sys.stderr)
            return 1
    except KeyboardInterrupt:
        print(f"\n{INTERRUPTED}", file=sys.stderr)
        return 130
    return 0


def cli() -> None:
    """The ``ni4c-bench`` console script: exit with `main`'s status
    (`ni4c_learn.cli.exit_with`: an interrupted run leaves with 130 once its lock and workers
    are released and its output is flushed)."""
    from ni4c_learn.cli import exit_with

    exit_with(main())


if __name__ == "__main__":  # pragma: no cover
    cli()
