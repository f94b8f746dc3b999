"""How the design search's budget moves the true ROA of the design it chooses.

On saved default fits (the ``ni4c`` cells of a bench folder; their learned model ``f̂₀ + ĝ`` is
the one the fit's search ran on: stage 2 trains neither net),
`ni4c_learn.design_search.choose_design` is run again for every budget of ``--budgets``
(designs drawn besides the r grid) and ``--draws`` draws of its own randomness. Draw k reseeds
what the search draws and the model starts it scores designs on (the fit's seed + 1000 k); draw
0 is what a fit at that budget does. The chosen design's saturated LQR law is then simulated on
the *true* plant from ``--n-eval`` starts of the ROA box (20 s, the ROA rule of
`ni4c_learn.judge.roa`). The search spends no plant samples; the evaluation is this script's.
Draw 0 at a cell's own budget must choose the design the cell saved (checked, reported as
``"reproduces_saved"``).

Writes ``benchmarks/results/search_budget.json`` (atomic)::

    python -m benchmarks.experiments.search_budget --env NLinkPendulum-v0:n=3 \\
        --cells benchmarks/results/paper/NLinkPendulum-v0_n=3/cells --budgets 192,376 --draws 5

``--out`` names the JSON file (several plants: one file each, or the default for one).
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parents[1] / "results" / "search_budget.json"


def main(argv: list[str] | None = None) -> dict:
    import gymnasium as gym
    import torch

    import ni4c_envs  # noqa: F401
    from benchmarks.cli_args import parse_kwargs
    from ni4c_learn import NI4C
    from ni4c_learn.design import design_weight, linear_design, redesign
    from ni4c_learn.design_search import choose_design
    from ni4c_learn.io import atomic_write_json
    from ni4c_learn.judge.roa import estimate_roa
    from ni4c_learn.learned_plant import LearnedPlant
    from ni4c_learn.policy import PolicyFunction

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", required=True, help="Id[:key=value...], e.g. NLinkPendulum-v0:n=3")
    p.add_argument("--cells", required=True, help="folder with ni4c_seed<k>_model/model")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--budgets", default="192,376")
    p.add_argument("--draws", type=int, default=5)
    p.add_argument("--n-eval", type=int, default=2000)
    p.add_argument("--eval-seed", type=int, default=5)
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args(argv)
    env_id, *pairs = args.env.split(":")
    kwargs = parse_kwargs(pairs, "--env")
    budgets = [int(b) for b in args.budgets.split(",")]
    torch.set_num_threads(1)
    env = gym.make(env_id, **kwargs)
    system = env.unwrapped.system
    rows = []
    for seed in (int(s) for s in args.seeds.split(",")):
        path = Path(args.cells) / f"ni4c_seed{seed}_model" / "model"
        agent = NI4C.load(path, env)
        cfg = agent.config
        saved = agent.design_choice or {}
        agent.design = linear_design(env, region=cfg.data.region, source=cfg.data.data,
                                     feedforward=cfg.design.feedforward
                                     and cfg.design.policy == "lqr")
        starts, horizon = int(saved.get("starts", 300)), float(saved.get("horizon", 10.0))
        plant = LearnedPlant(agent.model, system)
        variants = PolicyFunction(agent.model.pi, system)
        for budget, draw in itertools.product(budgets, range(int(args.draws))):
            t0 = time.process_time()
            r, q, _ = choose_design(agent.design, plant, variants, seed + 1000 * draw, starts,
                                    horizon, budget)
            cpu = time.process_time() - t0
            K = redesign(agent.design, system, r, Q=design_weight(system, q)).K
            gain = torch.as_tensor(K[None], dtype=torch.float32)
            roa = estimate_roa(env, _seed_law(variants, gain), n=args.n_eval, horizon=20.0,
                               seed=args.eval_seed).fraction
            row = {"seed": seed, "budget": budget, "draw": draw, "r": r,
                   "q": q, "true_roa": roa, "search_cpu_seconds": cpu}
            if draw == 0 and budget == len(saved.get("search", [])):
                same_q = (q is None) == (saved.get("q") is None) and (
                    q is None or np.allclose(q, saved["q"], rtol=1e-9))
                row["reproduces_saved"] = bool(np.isclose(r, saved.get("r")) and same_q)
            rows.append(row)
            print(json.dumps(row), flush=True)
    summary = {}
    for budget in budgets:
        mine = [row for row in rows if row["budget"] == budget]
        vals = np.array([row["true_roa"] for row in mine])
        cpu = np.array([row["search_cpu_seconds"] for row in mine])
        key = str(budget)
        summary[key] = {"mean": float(vals.mean()), "std": float(vals.std(ddof=1))
                        if len(vals) > 1 else 0.0, "min": float(vals.min()),
                        "n": int(len(vals)), "search_cpu_seconds": float(cpu.mean())}
        print(f"{key}: true ROA {vals.mean():.3f} ± {summary[key]['std']:.3f}"
              f" (min {vals.min():.3f}, {len(vals)} searches), {cpu.mean():.0f} CPU s each")
    record = {"args": vars(args), "env": {"id": env_id, "kwargs": kwargs}, "rows": rows,
              "summary": summary}
    atomic_write_json(args.out, record)
    return record


def _seed_law(variants, gain):
    """The seeded π with gain ``gain`` (1, nu, ne) and its learned part off."""
    off = gain.new_zeros(1)
    return lambda x: variants(x, gain=gain.expand(len(x), -1, -1), learned=off)


if __name__ == "__main__":
    main()
