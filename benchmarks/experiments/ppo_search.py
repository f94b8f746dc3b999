"""Small PPO hyper-parameter search (the evidence behind `baselines.ppo.PPO_DEFAULTS`).

Each configuration is trained on one env with one seed for ``--timesteps`` env steps (less than the
paper's 600K, for time), then judged by `ni4c_learn.judge.roa.estimate_roa` on ``--n-eval``
uniform starts in ``roa_region`` drawn with seed 1234 (not the bench's evaluation seed 0). Results
are appended to
``benchmarks/results/ppo_search.json`` (atomic rewrite after every configuration).

    python -m benchmarks.experiments.ppo_search --env NLinkPendulum-v0 --timesteps 150000 \
        --configs base,lr1e-3
    python -m benchmarks.experiments.ppo_search --env CartPole-NI4C-v0 --timesteps 100000 \
        --select-every 10000 \
        --configs base,gamma99

``--select-every N`` turns PPO's checkpoint choice by ROA on (every N env steps; 0 turns it off);
without it the old rule applies (on only for configurations named ``*_select`` / ``*_linlr``).

Backends. ``--backend local`` (the default, no Ray needed) trains the configurations one after
the other in this process. ``--backend ray`` runs the search on Ray Tune: the declared space
(a ``tune.grid_search`` over the chosen configurations, `benchmarks.experiments.tune_search`) is
searched with the held-out ROA fraction as the metric (``mode="max"``), ``--jobs`` trials at a time
(``max_concurrent_trials``, one CPU each), on a private local Ray instance or, with
``--address auto`` / ``ray://HOST:10001``, on a running cluster. Each finished trial's record
comes back to this process, which alone appends it to the JSON file (the same record format,
read by `baselines.ppo.ppo_search_records`); a failed trial is reported and leaves no record.

    python -m benchmarks.experiments.ppo_search --backend ray --jobs 4 --env VehiclePath-v0 \
        --timesteps 100000 --select-every 10000 --configs base,std-0.5,std0.5,gamma995
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from ni4c_learn.io import atomic_write_json

CONFIGS: dict[str, dict[str, Any]] = {
    "base": {},
    "lr1e-3": {"learning_rate": 1e-3},
    "gamma995": {"gamma": 0.995, "gae_lambda": 0.98},
    "std-1": {"log_std_init": -1.0},
    "bs250ep20": {"batch_size": 250, "n_epochs": 20},
    "gamma995_std-1": {"gamma": 0.995, "gae_lambda": 0.98, "log_std_init": -1.0},
    "lr1e-4": {"learning_rate": 1e-4},
    "clip0.1": {"clip_range": 0.1},
    "gamma999": {"gamma": 0.999, "gae_lambda": 0.98},
    "gamma995_bs50": {"gamma": 0.995, "gae_lambda": 0.98, "batch_size": 50},
    "gamma995_select": {"gamma": 0.995, "gae_lambda": 0.98},
    "gamma995_select_linlr": {"gamma": 0.995, "gae_lambda": 0.98, "lr_schedule": "linear"},
    "gamma999_std-1": {"gamma": 0.999, "gae_lambda": 0.98, "log_std_init": -1.0},
    "gamma995_std-1_lr1e-4": {
        "gamma": 0.995, "gae_lambda": 0.98, "log_std_init": -1.0, "learning_rate": 1e-4,
    },
    # "base" is whatever PPO_DEFAULTS holds for the env when the search runs (each record keeps
    # the full "hyperparameters"); the per-env searches (CartPole, vehicle, track) began with the
    # 2-link values (gamma 0.995, gae 0.98) as the base, and their later 2-link-value runs name
    # them explicitly ("gamma995").
    "gamma99": {"gamma": 0.99, "gae_lambda": 0.95},
    "std-0.5": {"log_std_init": -0.5},
    "std0.5": {"log_std_init": 0.5},
    "gamma99_lr1e-3": {"gamma": 0.99, "gae_lambda": 0.95, "learning_rate": 1e-3},
    "gamma99_std-0.5": {"gamma": 0.99, "gae_lambda": 0.95, "log_std_init": -0.5},
}

OUT = Path(__file__).resolve().parents[1] / "results" / "ppo_search.json"


def _write(path: Path, data: Any) -> None:
    atomic_write_json(path, data)  # atomic, and the file mode respects the umask


def run(
    env_id: str,
    name: str,
    timesteps: int,
    seed: int,
    n_eval: int,
    save_dir: str | None = None,
    select_every: int | None = -1,
) -> dict[str, Any]:
    """Train one configuration and return its record."""
    import gymnasium as gym
    import numpy as np
    import torch

    import ni4c_envs  # noqa: F401
    from baselines.ppo import PPO
    from ni4c_learn.judge.roa import estimate_roa

    torch.set_num_threads(1)
    env = gym.make(env_id)
    if select_every is not None and select_every < 0:  # legacy rule: by configuration name
        select = {} if name.endswith(("_select", "_linlr")) else {"select_every": None}
    else:
        select = {"select_every": select_every or None}
    m = PPO(env, seed=seed, total_timesteps=timesteps, **select, **CONFIGS[name])
    m.fit()
    res = estimate_roa(env, m.policy, n=n_eval, seed=1234, horizon=20.0)
    # diagnostics: how close to the strict energy test the non-failing starts get
    loose = estimate_roa(env, m.policy, x0=res.x0, horizon=20.0, v_threshold=5e-2)
    finite_v = res.v_bar[np.isfinite(res.v_bar)]
    if save_dir:
        m.save(Path(save_dir) / f"{env_id}_{name}_{timesteps}")
    curve = m.learning_curves.get("rollout/ep_rew_mean", [])
    return {
        "env_id": env_id,
        "config": name,
        "overrides": CONFIGS[name],
        "hyperparameters": m.hyperparameters,
        "seed": seed,
        "timesteps": m.samples_used,
        "select_every": m.select_every,
        "selected_timesteps": m.selected_timesteps,
        "select_curve": m.learning_curves.get("select/roa"),
        "episodes": m.episodes,
        "fit_seconds": m.fit_seconds,
        "final_ep_rew_mean": curve[-1] if curve else None,
        "best_ep_rew_mean": max(curve) if curve else None,
        "roa": res.to_dict(),
        "roa_v_threshold_5e-2": loose.to_dict()["fraction"],
        "median_final_v_bar": float(np.median(finite_v)) if finite_v.size else None,
    }


def _append(out: Path, rec: dict[str, Any]) -> None:
    """Append one record to the search file (atomic rewrite) and print its line."""
    data = json.loads(out.read_text()) if out.exists() else []
    data.append(rec)
    _write(out, data)
    print(f"{rec['env_id']} {rec['config']}: ROA {rec['roa']['fraction']:.3f} "
          f"rew {rec['final_ep_rew_mean']} ({rec['wall_seconds']:.0f} s)", flush=True)


def trial(name: str, *, env_id: str, timesteps: int, seed: int, n_eval: int,
          save_dir: str | None, select_every: int | None) -> dict[str, Any]:
    """One configuration of the search (`benchmarks.experiments.tune_search` calls it, here or on
    Ray)."""
    return run(env_id, name, timesteps, seed, n_eval, save_dir, select_every)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="NLinkPendulum-v0")
    ap.add_argument("--configs", default=",".join(CONFIGS))
    ap.add_argument("--timesteps", type=int, default=150_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-eval", type=int, default=2000)
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--save-dir", default=None, help="save each trained model here")
    ap.add_argument("--select-every", type=int, default=-1,
                    help="checkpoint choice by ROA every N env steps (0: off; default: by name)")
    ap.add_argument("--backend", choices=("local", "ray"), default="local",
                    help="local: one configuration after the other here (default); ray: Ray Tune")
    ap.add_argument("--jobs", type=int, default=None,
                    help="with --backend ray: trials at a time (default: number of cores)")
    ap.add_argument("--address", default=None,
                    help="with --backend ray: join this Ray cluster (auto, HOST:6379, ray://...)")
    args = ap.parse_args(argv)
    out = Path(args.out).resolve()
    names = list(dict.fromkeys(n for n in args.configs.split(",") if n))
    for name in names:
        if name not in CONFIGS:
            ap.error(f"unknown configuration {name!r}; expected one of {sorted(CONFIGS)}")
    if args.address and args.backend != "ray":
        ap.error("--address needs --backend ray")
    if args.save_dir:
        args.save_dir = str(Path(args.save_dir).resolve())  # Tune trials run in their own cwd
    if args.backend == "ray":
        import importlib.util

        from benchmarks.ray_backend import RAY_MISSING

        if importlib.util.find_spec("ray") is None:
            ap.error(RAY_MISSING)
        if args.jobs is None:
            from benchmarks.cli_args import default_jobs

            args.jobs = default_jobs()
        if args.jobs < 1:
            ap.error("--jobs must be >= 1")
    from benchmarks.experiments import ppo_search as mod  # by reference even when run as __main__
    from benchmarks.experiments.tune_search import search

    static = dict(env_id=args.env, timesteps=args.timesteps, seed=args.seed, n_eval=args.n_eval,
                  save_dir=args.save_dir, select_every=args.select_every)
    return search(mod.trial, names, static, lambda rec: _append(out, rec), backend=args.backend,
                  name="ppo_search", jobs=args.jobs, address=args.address)


if __name__ == "__main__":
    raise SystemExit(main())
