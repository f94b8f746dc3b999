"""What the Hurwitz fix of NI4C does (issue 3): paper loss vs the default, on every shipped env.

For each env and seed, NI4C is fitted twice on the same budget:

* ``paper``: ``preset="paper"`` (plain eq. 11 MSE, uniform samples, no P preconditioning);
* ``default``: ``preset="near-eq"``, this package's default (Lyapunov-weighted residuals,
  V-balanced near-x_eq samples, balanced P preconditioner; Theorem 1 holds for both).

Reported per fit: max real part of the true closed loop's Jacobian eigenvalues at x_eq (finite
differences of f(x, π(x)), `ni4c_learn.judge.linearize.closed_loop_jacobian`), and the ROA fraction
from `ni4c_learn.judge.roa.estimate_roa`. Writes ``benchmarks/results/ni4c_fix.json`` (atomic).

Usage::

    python -m benchmarks.experiments.bench_ni4c_fix [--n-train 2000] [--epochs 20] [--seeds 0 1] \
        [--roa-n 2000]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

RESULTS = Path(__file__).resolve().parents[1] / "results" / "ni4c_fix.json"
ENVS = [
    ("NLinkPendulum-v0", {"n": 2}),
    ("NLinkPendulum-v0", {"n": 3}),
    ("CartPole-NI4C-v0", {}),
    ("VehiclePath-v0", {}),
    ("NLinkPendulumTrack-v0", {}),
]
# variant name in the record -> NI4C preset
VARIANTS = {
    "paper": "paper",
    "default": "near-eq",
}


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--n-train", type=int, default=2000)
    p.add_argument("--n-val", type=int, default=500)
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--roa-n", type=int, default=2000)
    p.add_argument("--horizon", type=float, default=10.0)
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args(argv)

    import gymnasium as gym

    import ni4c_envs  # noqa: F401
    from ni4c_learn import NI4C
    from ni4c_learn.io import atomic_write_json
    from ni4c_learn.judge.linearize import closed_loop_jacobian
    from ni4c_learn.judge.roa import estimate_roa

    torch.set_num_threads(1)
    rows = []
    for env_id, kw in ENVS:
        env = gym.make(env_id, **kw)
        for seed in args.seeds:
            for name, preset in VARIANTS.items():
                t0 = time.perf_counter()
                agent = NI4C(env, seed=seed, preset=preset)
                agent.fit(n_train=args.n_train, n_val=args.n_val, epochs=args.epochs, quiet=True)
                eig = np.linalg.eigvals(closed_loop_jacobian(env, agent.policy))
                roa = estimate_roa(
                    env, agent.policy, n=args.roa_n, seed=100 + seed, horizon=args.horizon
                )
                row = {
                    "env": env_id,
                    "kwargs": kw,
                    "seed": seed,
                    "variant": name,
                    "max_real_eig": float(eig.real.max()),
                    "hurwitz": bool(eig.real.max() < 0),
                    "roa_fraction": float(roa.fraction),
                    "roa_ci95": list(roa.ci95),
                    "seconds": time.perf_counter() - t0,
                }
                rows.append(row)
                print(json.dumps(row), flush=True)
                atomic_write_json(args.out, {"args": vars(args), "rows": rows})
    print(f"wrote {args.out}")
    return rows


if __name__ == "__main__":
    main()
