"""The `ni4c-bench` command line: the parser and the resolution of its arguments.

`parse_args` resolves budgets and evaluation settings, and checks envs, methods, budget options
(against the method's ``option_names()``), seeds and ``--eval-seed`` (>= 0) and ``--out``: every
problem is a usage error (exit status 2).

`parse_kwargs` (``KEY=VALUE`` tokens to a dict of Python literals, `ni4c_learn.cli`'s) is handed
on from here to every module of `benchmarks` that parses such options.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

from benchmarks import budgets as _budgets
from benchmarks import scale
from benchmarks.cells import env_tag, make_env
from benchmarks.suite_def import (
    PAPER_SEEDS,
    STUDY_NAMES,
    SUITE_NAMES,
    suite_default_out,
    suite_plants_methods,
)
from ni4c_learn.cli import parse_kwargs

__all__ = ["build_parser", "parse_args", "parse_kwargs", "default_jobs", "DEFAULT_EVAL_SEED"]

DEFAULT_EVAL_SEED = 12345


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
            envs[-1]["kwargs"].update(parse_kwargs(values, "--env-kwargs"))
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


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"the seed must be >= 0, got {text!r}")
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
    p.add_argument("--suite", choices=SUITE_NAMES, default=None,
                   help="run a named suite instead of --env/--method: 'paper' is the paper's "
                   "head-to-head on six plants plus its studies (benchmarks.suite)")
    p.add_argument("--study", default=None, metavar="NAMES",
                   help="with --suite: run only these studies (comma-separated: "
                   f"{','.join(STUDY_NAMES)}) and the cells they read, not the rest of the "
                   "head-to-head (its tables are still written from the cells on disk)")
    p.add_argument("--env", action=_EnvAction, dest="envs", metavar="ID", default=None,
                   help="Gymnasium id (repeatable), e.g. NLinkPendulum-v0")
    p.add_argument("--env-kwargs", action=_EnvKwargsAction, nargs="+", metavar="KEY=VALUE",
                   help="keyword arguments of the preceding --env (Python literals), e.g. n=3")
    p.add_argument("--method", action="append", metavar="NAMES", default=None,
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
    p.add_argument("--eval-seed", type=_seed, default=DEFAULT_EVAL_SEED,
                   help="seed of the ROA starts, shared by every cell "
                   f"(default {DEFAULT_EVAL_SEED})")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--rerun", action="store_true", help="ignore finished cells and run them again")
    p.add_argument("--out", default=None,
                   help="output folder (default: results; with --suite paper: "
                   "benchmarks/results/paper at the paper budget, results/paper-<budget> "
                   "otherwise)")
    scale.add_arguments(p)  # --backend, --address, --sweep
    return p


def _resolve_suite(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """``--suite`` fills ``--env``/``--method`` from the suite; without it both are required.
    A suite given together with --env, --env-kwargs, --method or --sweep is a usage error."""
    if args.suite is None:
        if args.study is not None:
            parser.error("--study needs --suite (the studies belong to a suite)")
        if not args.envs:
            parser.error("the following arguments are required: --env (or --suite)")
        if not args.method:
            parser.error("the following arguments are required: --method (or --suite)")
        return
    given = [flag for flag, v in (("--env", args.envs), ("--method", args.method),
                                  ("--sweep", args.sweep)) if v]
    if given:
        parser.error(f"--suite {args.suite} fixes its plants, methods and studies; "
                     f"it cannot be combined with {', '.join(given)}")
    envs, methods = suite_plants_methods(args.suite)
    args.envs = [{"id": i, "kwargs": dict(k)} for i, k in envs]
    args.method = [",".join(methods)]
    if args.study is not None:
        names = list(dict.fromkeys(n.strip() for n in args.study.split(",") if n.strip()))
        unknown = [n for n in names if n not in STUDY_NAMES]
        if unknown or not names:
            parser.error(f"--study expects comma-separated names from {list(STUDY_NAMES)}, "
                         f"got {args.study!r}")
        args.study = names


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parse and resolve `ni4c-bench` arguments (usage errors exit with status 2)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _resolve_suite(parser, args)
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
        args.seeds = [0] if args.budget != "paper" else list(PAPER_SEEDS)
    args.seeds = list(dict.fromkeys(args.seeds))
    if args.jobs is None:
        args.jobs = default_jobs()
    if args.out is None:
        args.out = (suite_default_out(args.suite, args.budget) if args.suite else "results")
    ev = _budgets.eval_budget(args.budget)
    args.n_eval = args.n_eval or ev["n"]
    args.grid = args.grid or ev["grid"]
    args.horizon = args.horizon or ev["horizon"]
    args.response_seconds = ev["response_seconds"]
    # Validate envs and methods now: these are usage errors.
    import gymnasium as gym

    import ni4c_envs  # noqa: F401
    from ni4c_learn.judge.methods import get_method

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
