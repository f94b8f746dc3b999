"""`ni4c-bench`'s scale-out options: ``--backend``, ``--address`` and ``--sweep``.

``--backend local`` (the default) runs cells in worker processes on this machine
(`benchmarks.backends.LocalBackend`); ``--backend ray [--address ADDR]`` runs every cell as a Ray
task (`benchmarks.ray_backend.RayBackend`): without ``--address`` on a private local instance of
``--jobs`` CPUs, with ``--address auto`` (or ``HOST:6379``, or ``ray://HOST:10001``) on a running
cluster. Ray is needed only then (``pip install -e ".[ray]"``).

``--sweep FIELD=V1,V2,...`` (repeatable; values are Python literals, anything else a string)
runs every combination of the swept values (the cartesian product over the fields) for each
method that takes them: each field must be among the ``option_names()`` of at least one
``--method`` (a usage error otherwise), and applies to the methods that take it (the others run
once, unswept). A swept cell is a method of its own in the tables, labelled
``<method>@<field>=<value>,...`` (its files are ``<label>_seed<k>.*``); its ``options`` (in its
key) carry the swept values, which ``table.csv`` also shows, one column per field.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import importlib.util
import itertools
import pickle
import re
from collections.abc import Mapping, Sequence
from typing import Any

from benchmarks.cells import Task, pickled
from ni4c_learn.cli import parse_value, split_top_level

__all__ = ["add_arguments", "resolve_arguments", "parse_sweep", "expand_tasks", "sweep_label",
           "make_backend", "BACKENDS"]

BACKENDS = ("local", "ray")
_SAFE = re.compile(r"[A-Za-z0-9._+-]+")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add ``--backend``, ``--address`` and ``--sweep`` to the `ni4c-bench` parser."""
    p.add_argument("--backend", choices=BACKENDS, default="local",
                   help="where cells run: local worker processes (default) or Ray tasks "
                   '(needs pip install -e ".[ray]")')
    p.add_argument("--address", default=None, metavar="ADDR",
                   help="with --backend ray: join this Ray cluster (auto, HOST:6379 or "
                   "ray://HOST:10001) instead of starting a local instance of --jobs CPUs")
    p.add_argument("--sweep", action="append", default=None, metavar="FIELD=V1,V2,...",
                   help="run every combination of these method-option values (repeatable; "
                   "Python literals), e.g. --sweep n_select=20,50")


def resolve_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Check ``--backend``/``--address`` and parse ``--sweep`` into ``args.sweep``
    (``{field: [values]}``); usage errors go through ``parser.error`` (exit 2)."""
    backend = getattr(args, "backend", "local") or "local"
    address = getattr(args, "address", None)
    if address and backend != "ray":
        parser.error("--address needs --backend ray")
    if backend == "ray" and not ray_installed():
        from benchmarks.ray_backend import RAY_MISSING

        parser.error(RAY_MISSING)
    try:
        args.sweep = parse_sweep(getattr(args, "sweep", None) or [], args.methods)
    except ValueError as exc:
        parser.error(str(exc))


def ray_installed() -> bool:
    """Whether ``import ray`` would find Ray (without importing it)."""
    try:
        return importlib.util.find_spec("ray") is not None
    except (ImportError, ValueError):
        return False


def _option_names(method: str) -> set[str]:
    from ni4c_learn.judge.methods import get_method

    return set(get_method(method).option_names())


def parse_sweep(tokens: Sequence[str], methods: Sequence[str]) -> dict[str, list[Any]]:
    """``["alpha=0.1,0.5", "depth=2,3"]`` -> ``{"alpha": [0.1, 0.5], "depth": [2, 3]}``.

    Raises `ValueError` for a malformed token, a field given twice, no values, or a field that
    is no option of any of ``methods``.
    """
    from ni4c_learn.judge import methods as registry

    sweep: dict[str, list[Any]] = {}
    for tok in tokens:
        if "=" not in tok:
            raise ValueError(f"--sweep expects FIELD=V1,V2,..., got {tok!r}")
        name, text = (s.strip() for s in tok.split("=", 1))
        if not name.isidentifier():
            raise ValueError(f"--sweep field must be an identifier, got {name!r}")
        if name in sweep:
            raise ValueError(f"--sweep {name} given twice")
        values: list[Any] = []
        for piece in split_top_level(text):
            v = parse_value(piece)
            if all(repr(v) != repr(w) for w in values):
                values.append(v)
        if not values:
            raise ValueError(f"--sweep {name} needs at least one value")
        sweep[name] = values
    for name in sweep:
        takers = [m for m in methods if name in _option_names(m)]
        if not takers:
            known = "; ".join(f"{m}: {sorted(_option_names(m))}" for m in methods)
            raise ValueError(f"--sweep field {name!r} is not an option of any --method "
                             f"({known})")
    for m in methods:
        if (any(name in _option_names(m) for name in sweep) and not registry.is_builtin(m)
                and pickled(registry.get_method(m)) is None):
            raise ValueError(f"--sweep on method {m!r} needs a picklable (module-level) method")
    return sweep


def _value_text(v: Any) -> str:
    text = str(v) if isinstance(v, str) else repr(v)
    if _SAFE.fullmatch(text):
        return text
    safe = re.sub(r"[^A-Za-z0-9._+-]+", "-", text).strip("-")
    return f"{safe}~{hashlib.sha256(repr(v).encode()).hexdigest()[:6]}"


def sweep_label(method: str, combo: Mapping[str, Any]) -> str:
    """``lqr@n_select=20,horizon=5.0``: the method name of a swept cell (file-name safe)."""
    return f"{method}@" + ",".join(f"{k}={_value_text(v)}" for k, v in combo.items())


def expand_tasks(tasks: Sequence[Task], sweep: Mapping[str, Sequence[Any]] | None) -> list[Task]:
    """Each task of a method that takes swept fields becomes one task per combination of their
    values (in the order given), labelled `sweep_label`, with the values in its ``options``."""
    if not sweep:
        return list(tasks)
    from ni4c_learn.judge.methods import get_method

    out: list[Task] = []
    for t in tasks:
        fields = [f for f in sweep if f in _option_names(t.method)]
        if not fields:
            out.append(t)
            continue
        fpickle = t.factory_pickle
        if fpickle is None:  # a built-in: its label is no registry name, so ship the class
            fpickle = pickle.dumps(get_method(t.method))
        for values in itertools.product(*(sweep[f] for f in fields)):
            combo = dict(zip(fields, values, strict=True))
            out.append(dataclasses.replace(
                t, method=sweep_label(t.method, combo), options={**dict(t.options), **combo},
                factory_pickle=fpickle))
    return out


def make_backend(args: argparse.Namespace) -> Any:
    """The backend ``args`` ask for: `LocalBackend` or `RayBackend`."""
    if (getattr(args, "backend", "local") or "local") == "ray":
        from benchmarks.ray_backend import RayBackend

        return RayBackend(args.jobs, address=getattr(args, "address", None))
    from benchmarks.backends import LocalBackend

    return LocalBackend(args.jobs)
