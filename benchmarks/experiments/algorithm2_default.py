"""NI4C's default learner with Algorithm 2 against its one-shot fit, at the paper's data budget.

`NI4C(env, seed).fit_iterative(rounds=3, n_per_round=3334, n_val=1667, epochs=100,
initial_scale=1.0, roa_fn="model", roa_n=1000)`: the default's 10K + 5K samples split over three
rounds, round 1 on the training box, each round's ROA judged on the learned model
(`ni4c_learn.algorithm2.model_check`, no plant samples), the next round's data drawn around the
starts it catches (beyond the training box, never outside X). Judged like the record
(`estimate_roa`, its 10,000 starts of seed 12345, 20 s) beside the record's own default cell of
the same seed (``benchmarks/results/paper/<plant>/cells/ni4c_seed<k>.json``, a one-shot
``fit(10_000, 5_000)`` with 30% of the data in the ROA box and 30% over X). Writes
``benchmarks/results/algorithm2_default.json`` (atomic, after every row; a rerun keeps the rows
it holds for the same settings and runs only the missing plants and seeds)::

    python -m benchmarks.experiments.algorithm2_default [--plants NLinkPendulum-v0:n=2,...]
        [--seeds 0] [--jobs 2]
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Iterator
from pathlib import Path

RESULTS = Path(__file__).resolve().parents[1] / "results"
PLANTS = "NLinkPendulum-v0:n=2,NLinkPendulum-v0:n=3"
ROUNDS, PER_ROUND, VAL_PER_ROUND = 3, 3334, 1667


def parse_plant(spec: str) -> tuple[str, dict]:
    """``"Id:key=value:..."`` -> ``(Id, kwargs)``, values as ``ni4c-train --env-kwargs`` reads
    them. Raises ValueError naming the spec."""
    from benchmarks.cli_args import parse_kwargs

    env_id, *pairs = spec.split(":")
    try:
        return env_id, parse_kwargs(pairs, "--plants")
    except ValueError as err:
        raise ValueError(f"--plants: expected Id[:key=value...], got {spec!r}") from err


def run(spec: str, seed: int, record: Path) -> dict:
    """One plant and seed: Algorithm 2's fit and ROA, beside the record's default cell."""
    import gymnasium as gym
    import torch

    import ni4c_envs  # noqa: F401  (registers the plants)
    from benchmarks.cells import env_tag
    from ni4c_learn import NI4C
    from ni4c_learn.judge.roa import estimate_roa

    torch.set_num_threads(1)
    env_id, kwargs = parse_plant(spec)
    env = gym.make(env_id, **kwargs)
    agent = NI4C(env, seed=seed)
    t0 = time.perf_counter()
    history = agent.fit_iterative(rounds=ROUNDS, n_per_round=PER_ROUND, n_val=VAL_PER_ROUND,
                                  epochs=100, initial_scale=1.0, roa_fn="model", roa_n=1000,
                                  quiet=True)
    fit_seconds = time.perf_counter() - t0
    res = estimate_roa(env, agent.policy, n=10_000, seed=12345, horizon=20.0)
    cell = record / env_tag(env_id, kwargs) / "cells" / f"ni4c_seed{seed}.json"
    one_shot = json.loads(cell.read_text()) if cell.exists() else None
    row = {"plant": spec, "seed": seed, "roa": res.fraction, "ci95": list(res.ci95),
           "inside_train": res.fraction_inside_train, "plant_samples": int(agent.plant_samples),
           "rounds": [{k: h[k] for k in ("round", "n_samples", "roa_fraction", "roa_steps")}
                      for h in history],
           "fit_seconds": fit_seconds,
           "one_shot": None if one_shot is None else {
               "cell": str(cell), "roa": one_shot["roa"]["fraction"],
               "plant_samples": one_shot["plant_samples"]}}
    print(json.dumps(row), flush=True)
    return row


def main(argv=None) -> int:
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from ni4c_learn.io import atomic_write_json

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--plants", default=PLANTS, help="Id[:key=value...], comma-separated")
    p.add_argument("--seeds", default="0")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--record", default=str(RESULTS / "paper"))
    p.add_argument("--out", default=str(RESULTS / "algorithm2_default.json"))
    args = p.parse_args(argv)
    if args.jobs < 1:
        p.error(f"--jobs must be >= 1, got {args.jobs}")
    try:
        specs = [(spec, *parse_plant(spec)) for spec in args.plants.split(",")]
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError as exc:
        p.error(str(exc))
    tasks = [(spec, seed) for spec, *_ in specs for seed in seeds]
    out, settings = Path(args.out), {"rounds": ROUNDS, "n_per_round": PER_ROUND,
                                     "n_val_per_round": VAL_PER_ROUND}
    done = {}  # resume: rows of an earlier run with the same settings are kept, not rerun
    if out.exists():
        earlier = json.loads(out.read_text())
        if {k: earlier.get(k) for k in settings} == settings:
            done = {(r["plant"], r["seed"]): r for r in earlier.get("rows", [])}

    def save() -> None:
        order = {task: k for k, task in enumerate(tasks)}
        rows = sorted(done.values(), key=lambda r: order.get((r["plant"], r["seed"]), len(order)))
        atomic_write_json(out, {**settings, "rows": rows})

    def rows(todo: list) -> Iterator[dict]:
        if args.jobs == 1:
            yield from (run(spec, seed, Path(args.record)) for spec, seed in todo)
            return
        with ProcessPoolExecutor(args.jobs) as pool:
            futures = [pool.submit(run, spec, seed, Path(args.record)) for spec, seed in todo]
            yield from (f.result() for f in as_completed(futures))

    for row in rows([task for task in tasks if task not in done]):  # each saved as it arrives
        done[(row["plant"], row["seed"])] = row
        save()
    save()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
