"""NI4C's defaults on plants it was never developed on, brought in through `ControlEnv`.

Three made-up plants, each a `ControlSystem` with no α (NI4C must choose one): the README's
pendulum (|u| ≤ 5 against 9.81·sin θ), a damped Duffing oscillator with a cubic softening
spring (|u| ≤ 2; unstable at the origin without control) and a ball on a tilting beam with
quadratic drag (4 states, |u| ≤ 4 on the beam; ``--plants ball-beam``). For each:
`NI4C(env, seed)` with its default preset at the paper's data budget (10K + 5K samples), and the
`LQR` baseline, over ``--seeds`` (default 0, 1, 2), judged by `estimate_roa` on the same 10,000
starts (seed 12345). Plant samples are counted as in the bench. Writes
``benchmarks/results/unseen_plants.json``.

    python -m benchmarks.experiments.unseen_plants [--seeds 0,1,2] [--plants duffing-saddle]
        [--n-eval 10000] [--options swing_steps=0 ...] [--jobs 2]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parents[1] / "results" / "unseen_plants.json"


def readme_pendulum():
    from ni4c_envs import ControlEnv, ControlSystem

    def f(x, u):
        return np.stack([x[:, 1], 9.81 * np.sin(x[:, 0]) - 0.1 * x[:, 1] + u[:, 0]], axis=1)

    return ControlEnv(ControlSystem(
        name="readme-pendulum", state_dim=2, action_dim=1, dt=0.01, f=f, u_low=[-5.0],
        u_high=[5.0], state_bounds=[[-np.pi, -8.0], [np.pi, 8.0]], angle_indices=(0,),
        train_region=[[-1.0, -2.0], [1.0, 2.0]], roa_region=[[-2.0, -4.0], [2.0, 4.0]],
        Q=np.diag([1.0, 0.1])))


def duffing():
    from ni4c_envs import ControlEnv, ControlSystem

    def f(x, u):  # x'' = x - 0.3 x' - 0.5 x^3 + (1 + 0.2 x^2) u: an unstable saddle at 0
        p, v = x[:, 0], x[:, 1]
        return np.stack([v, p - 0.3 * v - 0.5 * p**3 + (1.0 + 0.2 * p**2) * u[:, 0]], axis=1)

    return ControlEnv(ControlSystem(
        name="duffing-saddle", state_dim=2, action_dim=1, dt=0.01, f=f, u_low=[-2.0],
        u_high=[2.0], state_bounds=[[-4.0, -4.0], [4.0, 4.0]],
        train_region=[[-1.0, -1.0], [1.0, 1.0]], roa_region=[[-3.0, -3.0], [3.0, 3.0]],
        Q=np.diag([1.0, 0.5])))


def ball_beam():
    from ni4c_envs import ControlEnv, ControlSystem

    def f(x, u):  # ball position p and speed v on a beam at angle a, rate w; u: beam torque
        p, v, a, w = x.T
        return np.stack([v, 0.7 * (p * w**2 - 9.81 * np.sin(a)) - 0.2 * v * np.abs(v),
                         w, u[:, 0] - 0.5 * w], axis=1)

    return ControlEnv(ControlSystem(
        name="ball-beam", state_dim=4, action_dim=1, dt=0.01, f=f, u_low=[-4.0], u_high=[4.0],
        state_bounds=[[-2, -3, -0.8, -4], [2, 3, 0.8, 4]],
        train_region=[[-0.5, -0.5, -0.2, -0.5], [0.5, 0.5, 0.2, 0.5]],
        roa_region=[[-1.5, -1.5, -0.5, -2], [1.5, 1.5, 0.5, 2]],
        Q=np.diag([1.0, 0.1, 0.5, 0.05])))


PLANTS = {"readme-pendulum": readme_pendulum, "duffing-saddle": duffing, "ball-beam": ball_beam}


def run_plant_seed(name: str, seed: int, options: dict, n_eval: int) -> list[dict]:
    """The NI4C and LQR rows of one plant and seed (fit, then `estimate_roa` on the shared
    starts)."""
    import torch

    from baselines.lqr import LQR
    from ni4c_learn import NI4C
    from ni4c_learn.judge.roa import estimate_roa

    torch.set_num_threads(1)
    rows = []
    for method in ("ni4c", "lqr"):
        env = PLANTS[name]()
        t0 = time.perf_counter()
        m = (NI4C(env, seed=seed, **options).fit(n_train=10_000, n_val=5_000, quiet=True)
             if method == "ni4c" else LQR(env, seed=seed).fit(quiet=True))
        fit = time.perf_counter() - t0
        res = estimate_roa(env, m.policy, n=n_eval, seed=12345)
        row = {"plant": name, "method": method, "seed": seed, "roa": res.fraction,
               "ci95": list(res.ci95), "inside_train": res.fraction_inside_train,
               "plant_samples": int(m.plant_samples), "fit_seconds": fit}
        if method == "ni4c":
            row["alpha_chosen"] = m.fitted_.alpha
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def main(argv=None) -> int:
    from concurrent.futures import ProcessPoolExecutor

    from benchmarks.cli_args import parse_kwargs
    from ni4c_learn import NI4C
    from ni4c_learn.io import atomic_write_json

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--plants", default=",".join(PLANTS), help=f"comma-separated, of {list(PLANTS)}")
    p.add_argument("--n-eval", type=int, default=10_000)
    p.add_argument("--out", default=str(RESULTS))
    p.add_argument("--jobs", type=int, default=1, help="processes, one (plant, seed) each")
    p.add_argument("--options", nargs="*", default=[], metavar="KEY=VALUE",
                   help="NI4C options for every fit (e.g. swing_steps=0); default none")
    args = p.parse_args(argv)
    names = args.plants.split(",")
    unknown = sorted(set(names) - set(PLANTS))
    if unknown:
        p.error(f"unknown plants {unknown}; expected some of {list(PLANTS)}")
    try:  # NI4C checks its options (names and values) when it is made: before any fit
        options = parse_kwargs(args.options, "--options")
        NI4C(PLANTS[names[0]](), **options)
    except ValueError as exc:
        p.error(str(exc))
    if args.jobs < 1:
        p.error(f"--jobs must be >= 1, got {args.jobs}")
    tasks = [(name, int(s)) for name in names for s in args.seeds.split(",")]
    if args.jobs == 1:
        done = [run_plant_seed(name, seed, options, args.n_eval) for name, seed in tasks]
    else:
        with ProcessPoolExecutor(args.jobs) as pool:
            done = list(pool.map(run_plant_seed, *zip(*tasks, strict=True),
                                 [options] * len(tasks), [args.n_eval] * len(tasks)))
    rows = [row for pair in done for row in pair]
    atomic_write_json(Path(args.out), {"seeds": args.seeds, "n_eval": args.n_eval,
                                       "options": options, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
