"""What the LQR and PPO baselines share: the choice by ROA and the check of keyword options.

Both baselines choose a setting by the ROA estimator (LQR its input weight R, PPO its
checkpoint): each candidate policy is judged by `ni4c_learn.judge.roa.estimate_roa` on a seeded
sample of starts separate from the evaluation's (seed ``seed + SELECT_SEED_OFFSET``), and the
closed-loop plant steps simulated for it are counted as ``tuning_steps`` (`selection_roa`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

__all__ = ["SELECT_SEED_OFFSET", "selection_roa", "simulated_steps", "reject_unknown"]

# Offset from a method's seed to the seed of its selection sample (the evaluation draws seed 0).
SELECT_SEED_OFFSET = 10_007


def simulated_steps(res: Any) -> int:
    """Closed-loop plant steps an ROA estimate simulated.

    Parameters
    ----------
    res : ni4c_learn.judge.roa.ROAResult

    Returns
    -------
    int
        ``n_steps`` per start that ran the whole horizon, plus the steps until failure of each
        start that failed mid-run (``steps_to_fail >= 0``).
    """
    return int(np.where(res.steps_to_fail >= 0, res.steps_to_fail, res.n_steps).sum())


def selection_roa(
    env: Any, policy: Callable[[np.ndarray], Any], n: int, seed: int, horizon: float
) -> tuple[Any, int]:
    """Judge a candidate policy on the selection sample.

    Parameters
    ----------
    env : gymnasium.Env or ControlSystem
        The plant (`ni4c_learn.judge.roa.estimate_roa` uses only its ``system``).
    policy : callable
        ``policy(x (B, nx)) -> u (B, nu)`` in physical units.
    n : int
        Uniform starts in ``roa_region``.
    seed : int
        Seed of the start sample (a method passes its ``seed + SELECT_SEED_OFFSET``).
    horizon : float
        Seconds simulated per start.

    Returns
    -------
    result : ni4c_learn.judge.roa.ROAResult
        The estimate under the default rule.
    steps : int
        The closed-loop plant steps it simulated (`simulated_steps`).
    """
    from ni4c_learn.judge.roa import estimate_roa

    res = estimate_roa(env, policy, n=n, seed=seed, horizon=horizon)
    return res, simulated_steps(res)


def reject_unknown(given: Iterable[str], allowed: Iterable[str], what: str) -> None:
    """Raise ValueError naming the keys of ``given`` outside ``allowed``.

    Parameters
    ----------
    given, allowed : iterable of str
        The keys passed and the keys accepted.
    what : str
        What the keys are, e.g. ``"LQR option(s)"``: the message reads
        ``unknown <what> [...]; expected some of [...]``.
    """
    allowed = set(allowed)
    unknown = sorted(set(given) - allowed)
    if unknown:
        raise ValueError(f"unknown {what} {unknown}; expected some of {sorted(allowed)}")
