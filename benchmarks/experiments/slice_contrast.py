"""Which 2-D ROA-map slice separates two saved controllers most (``python -m
benchmarks.experiments.slice_contrast``)?

Every coordinate pair of the plant is mapped on a ``--grid`` x ``--grid`` slice grid (other
coordinates at x_eq, `ni4c_learn.judge.roa.estimate_roa`, the paper's rule) for each saved model
of a bench cells folder (``<method>_seed<k>_model/model``); a slice's score is the fraction of grid
points on which the methods' verdicts disagree. The result (the basis of
`benchmarks.cell_eval.CONTRAST_SLICES`) is written to ``--out`` as JSON.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parents[1] / "results" / "slices_2link.json"
CELLS = "benchmarks/results/paper_budget/NLinkPendulum-v0_n=2/cells"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="NLinkPendulum-v0")
    p.add_argument("--env-kwargs", default='{"n": 2}', help="JSON")
    p.add_argument("--cells", default=CELLS, help="a bench env's cells folder")
    p.add_argument("--methods", default="lqr,ni4c")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--grid", type=int, default=15)
    p.add_argument("--horizon", type=float, default=20.0)
    p.add_argument("--out", default=str(OUT))
    a = p.parse_args(argv)
    import gymnasium as gym

    import ni4c_envs  # noqa: F401
    from ni4c_learn.io import atomic_write_json
    from ni4c_learn.judge.methods import get_method
    from ni4c_learn.judge.roa import estimate_roa

    kw = json.loads(a.env_kwargs)
    env = gym.make(a.env, **kw)
    s = env.unwrapped.system
    methods = a.methods.split(",")
    models = {m: get_method(m).load(f"{a.cells}/{m}_seed{a.seed}_model/model", env)
              for m in methods}
    slices = {}
    t0 = time.perf_counter()
    for i, j in itertools.combinations(range(s.state_dim), 2):
        succ = {m: estimate_roa(env, obj.policy, slice=(i, j), grid=a.grid,
                                horizon=a.horizon).success for m, obj in models.items()}
        stack = np.stack(list(succ.values()))
        name = f"{s.state_names[i]},{s.state_names[j]}"
        slices[name] = {**{m: float(v.mean()) for m, v in succ.items()},
                        "disagree": float(np.mean(stack.any(0) & ~stack.all(0)))}
        print(name, slices[name], flush=True)
    best = max(slices, key=lambda k: slices[k]["disagree"])
    atomic_write_json(Path(a.out), {
        "env": a.env, "env_kwargs": kw, "cells": a.cells, "methods": methods, "seed": a.seed,
        "grid": a.grid, "horizon": a.horizon, "slices": slices, "most_different": best,
        "seconds": time.perf_counter() - t0,
    })
    print(f"most different: {best}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
