"""Fit and evaluation budgets of `ni4c-bench`, per method, per env and per level.

Three levels:

``"paper"``
    The paper's budget (the default of `ni4c-bench`): NI4C 10K train / 5K validation samples and
    300 epochs per stage (batch 32, lr 1e-3 x 0.99 per epoch); PPO up to 3000 episodes x 200 steps
    (600K env steps); LQR over the full R grid; ROA on 10,000 starts, maps on a 101 x 101 grid.
``"quick"`` (``--quick``)
    Small enough that all three methods finish one env in a few minutes on 2 cores: NI4C 2K/1K
    samples and 30 epochs, PPO 30K steps, LQR on a 5-point R grid, ROA on 1,000 starts, 41 x 41
    maps.
``"tiny"``
    For the test suite only (hidden ``--budget tiny``): seconds per cell, the numbers mean nothing.

A budget is ``{"init": {...}, "fit": {...}}``: the bench calls the method through
`ni4c_learn.judge.methods.Method`, ``get_method(name)(env, seed=seed, **init).fit(log_dir=...,
quiet=..., **fit)``. ``init`` keys are constructor options, checked against the method's
``option_names()`` before anything runs (a usage error otherwise); ``fit`` keys are passed as they
are (a method that does not take one fails its cell with the ``TypeError``). Methods unknown here
(a user's method registered under a new name) get ``{"init": {}, "fit": {}}``. Both parts are in
every cell's key, so changing a budget here invalidates the cells run with the old one.
"""

from __future__ import annotations

import copy
from typing import Any

__all__ = ["LEVELS", "get_budget", "eval_budget", "cost_hint"]

LEVELS = ("paper", "quick", "tiny")

# ROA grids for the LQR baseline's choice of R (log grid of scalar multiples of I).
_R_GRID_PAPER = [10.0**k for k in range(-5, 3)]  # 1e-5 ... 1e2, 8 points
_R_GRID_QUICK = [1e-4, 1e-3, 1e-2, 1e-1, 1.0]
_R_GRID_TINY = [1e-3, 1e-1]

_METHOD_BUDGETS: dict[str, dict[str, dict[str, dict[str, Any]]]] = {
    # NI4C's default learner: the paper's data budget, its preset's own training options
    "ni4c": {
        "paper": {"init": {}, "fit": {"n_train": 10_000, "n_val": 5_000}},
        "quick": {"init": {}, "fit": {"n_train": 2_000, "n_val": 1_000, "epochs": 30}},
        "tiny": {"init": {}, "fit": {"n_train": 300, "n_val": 150, "epochs": 2,
                                    "select_horizon": 2.0}},
    },
    # the paper's method exactly (preset "paper"): data and training as in sec. IV-A
    "ni4c-paper": {
        "paper": {
            "init": {},
            "fit": {
                "n_train": 10_000,
                "n_val": 5_000,
                "epochs": 300,
                "batch_size": 32,
                "lr": 1e-3,
                "lr_decay": 0.99,
            },
        },
        "quick": {"init": {}, "fit": {"n_train": 2_000, "n_val": 1_000, "epochs": 30}},
        "tiny": {"init": {}, "fit": {"n_train": 300, "n_val": 150, "epochs": 2}},
    },
    "ppo": {
        # 3000 episodes of <= 200 steps: the paper's cap, in env steps.
        "paper": {"init": {}, "fit": {"total_timesteps": 3000 * 200}},
        "quick": {"init": {}, "fit": {"total_timesteps": 30_000}},
        # tiny: one short rollout buffer and a small checkpoint check (seconds, not tens)
        "tiny": {"init": {"n_steps": 256, "batch_size": 64, "n_select": 20,
                          "select_horizon": 2.0},
                 "fit": {"total_timesteps": 512}},
    },
    "lqr": {
        "paper": {"init": {}, "fit": {"r_grid": _R_GRID_PAPER, "n_select": 2_000}},
        "quick": {"init": {}, "fit": {"r_grid": _R_GRID_QUICK, "n_select": 300}},
        "tiny": {"init": {}, "fit": {"r_grid": _R_GRID_TINY, "n_select": 50}},
    },
}

# Per-env overrides (merged over the method's level budget): env id -> method -> level -> budget.
# Bigger plants need more samples / steps to reach a comparable fit.
_ENV_OVERRIDES: dict[str, dict[str, dict[str, dict[str, dict[str, Any]]]]] = {}

_EVAL = {
    # n: ROA starts; grid: map resolution per axis; horizon: seconds simulated per start;
    # response_seconds: length of the closed-loop response figure.
    "paper": {"n": 10_000, "grid": 101, "horizon": 20.0, "response_seconds": 5.0},
    "quick": {"n": 1_000, "grid": 41, "horizon": 20.0, "response_seconds": 5.0},
    "tiny": {"n": 100, "grid": 11, "horizon": 10.0, "response_seconds": 2.0},
}


def _check_level(level: str) -> None:
    if level not in LEVELS:
        raise ValueError(f"budget level must be one of {LEVELS}, got {level!r}")


def get_budget(method: str, env_id: str, level: str = "paper") -> dict[str, dict[str, Any]]:
    """The constructor and fit keyword arguments of ``method`` on ``env_id`` at ``level``.

    Parameters
    ----------
    method : str
        Registry name, e.g. ``"ni4c"``; unknown names get an empty budget.
    env_id : str
        Gymnasium id, for per-env overrides.
    level : {"paper", "quick", "tiny"}

    Returns
    -------
    dict
        ``{"init": {...}, "fit": {...}}`` (a fresh copy, safe to modify).
    """
    _check_level(level)
    base = copy.deepcopy(_METHOD_BUDGETS.get(method.lower(), {}).get(level, {}))
    out = {"init": dict(base.get("init", {})), "fit": dict(base.get("fit", {}))}
    over = _ENV_OVERRIDES.get(env_id, {}).get(method.lower(), {}).get(level, {})
    for part in ("init", "fit"):
        out[part].update(copy.deepcopy(over.get(part, {})))
    return out


def eval_budget(level: str = "paper") -> dict[str, Any]:
    """ROA evaluation settings at ``level``: ``n``, ``grid``, ``horizon``, ``response_seconds``."""
    _check_level(level)
    return dict(_EVAL[level])


# Rough relative cost of a cell, only to start the longest cells first (shorter makespan).
_COST = {"ppo": 3.0, "ni4c": 2.0, "lqr": 1.0}


def cost_hint(method: str) -> float:
    """Relative expected wall time of a ``method`` cell (unknown methods: 1.5)."""
    return _COST.get(method.lower(), 1.5)
