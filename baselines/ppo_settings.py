"""PPO's settings: the paper's budget, the fixed network, the per-plant hyper-parameters and
the search records behind them (`baselines.ppo.PPO` uses them; re-exported there).

The per-plant values (`PPO_DEFAULTS`) are the outcome of ``python -m benchmarks.ppo_search``,
whose records `ppo_search_records` reads from ``benchmarks/results/ppo_search.json``: the file
is the evidence, never copied into the code. The default file is this module's
`SEARCH_FILE` (`baselines.ppo` re-exports the name; point this module's at another file).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

__all__ = ["PAPER_EPISODES", "PAPER_EPISODE_STEPS", "PAPER_TIMESTEPS", "SEARCH_FILE",
           "PPO_COMMON", "PPO_BASE", "PPO_DEFAULTS", "ppo_settings", "ppo_search_records"]

PAPER_EPISODES = 3000
PAPER_EPISODE_STEPS = 200
PAPER_TIMESTEPS = PAPER_EPISODES * PAPER_EPISODE_STEPS
SEARCH_FILE = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "ppo_search.json"

# Fixed by the paper for every system.
PPO_COMMON: dict[str, Any] = {
    "n_steps": 1000,
    "net_arch": {"pi": [64, 64, 64], "vf": [64, 64, 64]},
    "activation_fn": "relu",
}

# Per-system hyper-parameters (SB3 PPO keyword arguments), chosen by the one-seed search of
# ``python -m benchmarks.ppo_search`` whose records are benchmarks/results/ppo_search.json
# (`ppo_search_records`). In short: on the 2-link only gamma 0.995 / gae 0.98 ever passed the
# strict energy test, and only with the checkpoint choice by ROA; CartPole passes with gamma 0.99 /
# gae 0.95 (the 2-link values drive the cart out of X); the vehicle is best with a narrower initial
# policy (log_std_init -0.5); on the track nothing passes below the paper budget and gamma 0.99 /
# gae 0.95 gets closest on the loose test.
PPO_BASE: dict[str, Any] = {
    "learning_rate": 3e-4,
    "batch_size": 100,
    "n_epochs": 10,
    "gamma": 0.995,
    "gae_lambda": 0.98,
    "clip_range": 0.2,
    "ent_coef": 0.0,
    "vf_coef": 0.5,
    "max_grad_norm": 0.5,
    "log_std_init": 0.0,
}
PPO_DEFAULTS: dict[str, dict[str, Any]] = {
    "NLinkPendulum-v0": dict(PPO_BASE),
    "NLinkPendulumTrack-v0": {**PPO_BASE, "gamma": 0.99, "gae_lambda": 0.95},
    "CartPole-NI4C-v0": {**PPO_BASE, "gamma": 0.99, "gae_lambda": 0.95},
    "VehiclePath-v0": {**PPO_BASE, "log_std_init": -0.5},
}


def ppo_settings(env_id: str | None, **overrides: Any) -> dict[str, Any]:
    """The hyper-parameters PPO uses on ``env_id``: common + per-env defaults + ``overrides``."""
    out = dict(PPO_COMMON)
    out.update(PPO_DEFAULTS.get(env_id or "", PPO_BASE))
    out.update(overrides)
    return out


def ppo_search_records(
    env_id: str | None = None, path: str | os.PathLike | None = None
) -> list[dict[str, Any]]:
    """The records of the PPO hyper-parameter search (one per run), read from its JSON file.

    Parameters
    ----------
    env_id : str, optional
        Only the records of this env id.
    path : path-like, optional
        The search file (default ``benchmarks/results/ppo_search.json`` of this checkout).

    Returns
    -------
    list of dict
        As written by ``python -m benchmarks.ppo_search`` (``config``, ``overrides``,
        ``timesteps``, ``roa``, ...).

    Raises
    ------
    ValueError
        The file is missing or is not a JSON list of records.
    """
    p = Path(SEARCH_FILE if path is None else path)
    try:
        records = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"cannot read the PPO search records {p}: {exc}") from exc
    if not isinstance(records, list) or not all(isinstance(r, dict) for r in records):
        raise ValueError(f"{p}: expected a JSON list of search records")
    return [r for r in records if env_id is None or r.get("env_id") == env_id]
