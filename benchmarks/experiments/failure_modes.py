"""How a method that wins on a plant gets there where another fails (issue 8).

For two methods' saved cells of one plant (``<cells>/<method>_seed<k>_model/model``, the
bench's layout) the script simulates both closed loops on the true plant from the same
``--n`` starts of the ROA box (20 s, the ROA rule of `ni4c_learn.judge.rollout`) and, on the starts
that ``--loser`` fails and ``--winner`` brings to x_eq, reports per method the largest
excursion of every state coordinate from x_eq (angles wrapped: an angle coordinate near π has
swung through the opposite position), the share of steps at the input bound (within 1% of
its range), the failure reasons and the median time to failure. It reads the cells' own
models and spends only simulation; nothing it measures is a plant sample of either method.

Writes ``benchmarks/results/failure_modes.json`` (atomic)::

    python -m benchmarks.experiments.failure_modes --env CartPole-NI4C-v0 \\
        --cells benchmarks/results/paper/CartPole-NI4C-v0/cells --winner ppo --loser ni4c
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ni4c_envs.system import wrap_to_pi

RESULTS = Path(__file__).resolve().parents[1] / "results" / "failure_modes.json"
SWUNG_THROUGH = 2.8  # rad: an angle error this large has passed the position opposite x_eq
AT_BOUND = 0.01  # an input within 1% of the input range of a bound counts as at the bound


def excursions(system, policy: Callable, x0: np.ndarray, n_steps: int) -> dict[str, Any]:
    """Largest excursion per coordinate, input-bound share and failures of ``policy`` from
    ``x0`` on ``system`` (one recorded rollout)."""
    from ni4c_learn.judge.rollout import FAIL_REASONS, rollout

    res = rollout(system, policy, x0, n_steps, record=True)
    # the recorded states stop before the state that left X: add it (x_final) to each row
    last = res.x_final.copy()
    last[~np.isfinite(last).all(axis=1)] = np.nan
    d = np.concatenate([res.states, last[None]], axis=0) - system.x_eq
    for i in system.angle_indices:
        d[..., i] = wrap_to_pi(d[..., i])
    seen = np.isfinite(d).all(axis=2).any(axis=0)  # rows with at least one finite state
    peak = np.nanmax(np.abs(d[:, seen]), axis=0)  # (rows seen, nx)
    near = AT_BOUND * (system.u_high - system.u_low)  # a smooth saturation never reaches it
    at_bound = (res.actions <= system.u_low + near) | (res.actions >= system.u_high - near)
    live = np.isfinite(res.actions)
    failed = res.steps_to_fail[res.steps_to_fail >= 0]
    out = {
        "converged": float(res.success.mean()),
        "reasons": {(FAIL_REASONS[k] or "success"): int(c) for k, c in enumerate(np.bincount(
            res.reason, minlength=len(FAIL_REASONS))) if c},
        "peak_median": np.median(peak, axis=0).tolist() if len(peak) else None,
        "peak_max": peak.max(axis=0).tolist() if len(peak) else None,
        "at_input_bound": float(at_bound[live].mean()) if live.any() else None,
        "median_seconds_to_fail": (float(np.median(failed)) * system.dt if failed.size else None),
    }
    if system.angle_indices and len(peak):
        swung = peak[:, list(system.angle_indices)] > SWUNG_THROUGH
        out["swung_through"] = swung.mean(axis=0).tolist()
    return out


def main(argv: list[str] | None = None) -> dict:
    import gymnasium as gym
    import torch

    import ni4c_envs  # noqa: F401
    from benchmarks.cli_args import parse_kwargs
    from ni4c_learn.io import atomic_write_json
    from ni4c_learn.judge.methods import get_method
    from ni4c_learn.judge.rollout import rollout, wrap_starts

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", required=True, help="Id[:key=value...], e.g. CartPole-NI4C-v0")
    p.add_argument("--cells", required=True, help="folder with <method>_seed<k>_model/model")
    p.add_argument("--winner", default="ppo")
    p.add_argument("--loser", default="ni4c")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--n", type=int, default=2000, help="shared starts per seed")
    p.add_argument("--horizon", type=float, default=20.0)
    p.add_argument("--start-seed", type=int, default=3)
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args(argv)
    if args.n < 1 or args.horizon <= 0:
        p.error(f"--n must be >= 1 and --horizon > 0, got {args.n} and {args.horizon}")
    env_id, *pairs = args.env.split(":")
    env = gym.make(env_id, **parse_kwargs(pairs, "--env"))
    system = env.unwrapped.system
    torch.set_num_threads(1)
    steps = int(round(args.horizon / system.dt))
    box = system.region("roa")
    x0 = wrap_starts(system, np.random.default_rng(args.start_seed).uniform(
        box[0], box[1], size=(args.n, system.state_dim)))
    rows = []
    for seed in (int(s) for s in args.seeds.split(",")):
        policies = {}
        for m in (args.winner, args.loser):
            path = Path(args.cells) / f"{m}_seed{seed}_model" / "model"
            if not path.is_dir():
                p.error(f"no saved model for {m} seed {seed}: expected the folder {path}")
            policies[m] = get_method(m).load(str(path), env).policy
        ok = {m: rollout(system, pol, x0, steps).success for m, pol in policies.items()}
        split = ok[args.winner] & ~ok[args.loser]
        row = {"seed": seed, "n": args.n, **{f"roa_{m}": float(v.mean()) for m, v in ok.items()},
               "winner_only": int(split.sum())}
        if split.any():
            row["on_winner_only"] = {m: excursions(system, pol, x0[split], steps)
                                     for m, pol in policies.items()}
        rows.append(row)
        print(json.dumps(row), flush=True)
    out = {"env": args.env, "winner": args.winner, "loser": args.loser, "horizon": args.horizon,
           "start_seed": args.start_seed, "state_names": list(system.state_names or []),
           "rows": rows}
    existing = json.loads(Path(args.out).read_text()) if Path(args.out).is_file() else {}
    existing[f"{args.env} {args.winner} vs {args.loser}"] = out
    atomic_write_json(Path(args.out), existing)
    return out


if __name__ == "__main__":
    main()
