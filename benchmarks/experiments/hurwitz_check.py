"""Is the true closed loop of every saved bench model Hurwitz at x_eq? (a record, not a test)

For every finished cell of ``--results`` (a `ni4c-bench` output folder) whose method saved a model
that its registry entry can reload, the central-difference Jacobian of the *true* closed loop
``x ↦ f(x, π(x))`` at x_eq over the error coordinates
(`ni4c_learn.judge.linearize.closed_loop_jacobian`, ``4·ne`` black-box queries, not part of any
method's budget) and its largest real eigenvalue.
Writes ``<results>/hurwitz.json`` and prints one line per cell.

    python -m benchmarks.experiments.hurwitz_check [--results benchmarks/results/paper] \
        [--method ni4c]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def check(results: Path, methods: list[str]) -> list[dict]:
    from benchmarks.cells import make_env
    from ni4c_learn.judge.linearize import closed_loop_jacobian
    from ni4c_learn.judge.methods import get_method

    rows = []
    for cell in sorted(results.glob("*/cells/*.json")):
        rec = json.loads(cell.read_text())
        model = cell.with_name(f"{cell.stem}_model") / "model"
        if rec.get("status") != "ok" or rec.get("method") not in methods or not model.exists():
            continue
        env = make_env(rec["env_id"], rec.get("env_kwargs") or {})
        agent = get_method(rec["method"]).load(str(model), env)
        eig = np.linalg.eigvals(closed_loop_jacobian(env, agent.policy))
        rows.append({"plant": cell.parent.parent.name, "method": rec["method"],
                     "seed": int(rec["seed"]), "max_real_eigenvalue": float(eig.real.max()),
                     "hurwitz": bool(eig.real.max() < 0)})
        print(f"{rows[-1]['plant']:32s} {rec['method']:10s} seed {rec['seed']}: "
              f"max Re λ = {eig.real.max():+.4f}")
    return rows


def main(argv=None) -> int:
    from ni4c_learn.io import atomic_write_json

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--results", default="benchmarks/results/paper")
    p.add_argument("--method", default="ni4c", help="comma-separated methods")
    args = p.parse_args(argv)
    results = Path(args.results)
    rows = check(results, [m.strip() for m in args.method.split(",") if m.strip()])
    atomic_write_json(results / "hurwitz.json", {
        "command": "python -m benchmarks.experiments.hurwitz_check " + " ".join(argv or []),
        "rows": rows, "all_hurwitz": all(r["hurwitz"] for r in rows), "cells": len(rows)})
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
