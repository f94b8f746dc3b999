"""NI4C's preset choice as a search: each named preset (`ni4c_learn.config.PRESETS`) fitted on one
env and judged by the ROA on held-out starts (seed 1234, not the bench's evaluation seed).

The counterpart of `benchmarks.experiments.ppo_search` for NI4C, on the same runner
(`benchmarks.experiments.tune_search`): ``--backend local`` (default, no Ray) fits the presets
one after the other; ``--backend ray`` runs them as a Ray Tune grid (held-out ROA as the metric,
``--jobs`` trials at a time, a private local Ray instance or ``--address`` a cluster). Every
record — preset, its resolved options, seed, budget, plant samples, fit time, the ROA summary —
is appended to ``benchmarks/results/ni4c_search.json`` by this process alone.

    python -m benchmarks.experiments.ni4c_search --env CartPole-NI4C-v0 \\
        --presets paper,near-eq,seeded --n-train 10000 --n-val 5000 --backend ray --jobs 2
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

from ni4c_learn.io import atomic_write_json

OUT = Path(__file__).resolve().parents[1] / "results" / "ni4c_search.json"


def trial(preset: str, *, env_id: str, env_kwargs: dict[str, Any], seed: int, n_train: int,
          n_val: int, epochs: int | None, n_eval: int) -> dict[str, Any]:
    """Fit NI4C with ``preset`` and return its record (held-out ROA, counts, options)."""
    import gymnasium as gym
    import torch

    import ni4c_envs  # noqa: F401
    from ni4c_learn import NI4C
    from ni4c_learn.judge.roa import estimate_roa

    torch.set_num_threads(1)
    env = gym.make(env_id, **env_kwargs)
    agent = NI4C(env, seed=seed, preset=preset)
    agent.fit(n_train=n_train, n_val=n_val, epochs=epochs, quiet=True)
    res = estimate_roa(env, agent.policy, n=n_eval, seed=1234, horizon=20.0)
    return {
        "env_id": env_id, "env_kwargs": env_kwargs, "preset": preset, "seed": seed,
        "options": agent.config.flat(), "fitted": dataclasses.asdict(agent.fitted_),
        "n_train": n_train, "n_val": n_val,
        "plant_samples": agent.plant_samples, "fit_seconds": agent.fit_seconds,
        "roa": res.to_dict(),
    }


def _append(out: Path, rec: dict[str, Any]) -> None:
    data = json.loads(out.read_text()) if out.exists() else []
    data.append(rec)
    atomic_write_json(out, data)
    print(f"{rec['env_id']} {rec['preset']}: ROA {rec['roa']['fraction']:.3f} "
          f"({rec['wall_seconds']:.0f} s)", flush=True)


def main(argv: list[str] | None = None) -> int:
    from benchmarks.cli_args import parse_kwargs
    from ni4c_learn.config import PRESETS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="NLinkPendulum-v0")
    ap.add_argument("--env-kwargs", nargs="*", default=[], metavar="KEY=VALUE")
    ap.add_argument("--presets", default=",".join(PRESETS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-train", type=int, default=10_000)
    ap.add_argument("--n-val", type=int, default=5_000)
    ap.add_argument("--epochs", type=int, default=None, help="default: each preset's own")
    ap.add_argument("--n-eval", type=int, default=2_000)
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--backend", choices=("local", "ray"), default="local")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--address", default=None)
    args = ap.parse_args(argv)
    names = list(dict.fromkeys(n for n in args.presets.split(",") if n))
    for name in names:
        if name not in PRESETS:
            ap.error(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
    if args.address and args.backend != "ray":
        ap.error("--address needs --backend ray")
    try:
        env_kwargs = parse_kwargs(args.env_kwargs, "--env-kwargs")
    except ValueError as exc:
        ap.error(str(exc))
    out = Path(args.out).resolve()
    from benchmarks.experiments import ni4c_search as mod  # by reference even when run as __main__
    from benchmarks.experiments.tune_search import search

    static = dict(env_id=args.env, env_kwargs=env_kwargs, seed=args.seed, n_train=args.n_train,
                  n_val=args.n_val, epochs=args.epochs, n_eval=args.n_eval)
    if args.backend == "ray":
        import importlib.util

        from benchmarks.ray_backend import RAY_MISSING

        if importlib.util.find_spec("ray") is None:
            ap.error(RAY_MISSING)
    return search(mod.trial, names, static, lambda rec: _append(out, rec), backend=args.backend,
                  name="ni4c_search", jobs=args.jobs, address=args.address)


if __name__ == "__main__":
    raise SystemExit(main())
