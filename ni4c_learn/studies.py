"""Studies of a trained NI4C agent on the true plant: MC-dropout failure probability (paper
sec. IV-C) and the closed loop's Jacobian at x_eq."""

from __future__ import annotations

import numpy as np
import torch

from ni4c_envs.env import control_env
from ni4c_learn.judge.linearize import closed_loop_jacobian
from ni4c_learn.judge.rollout import rollout

__all__ = ["failure_probability", "closed_loop_jacobian"]


def failure_probability(
    agent,
    x0: np.ndarray,
    n_mc: int = 50,
    horizon: float = 20.0,
    seed: int | None = None,
    env=None,
    v_threshold: float = 1e-3,
) -> np.ndarray:
    """Per-start failure probability over ``n_mc`` MC-dropout closed-loop simulations.

    Each of the ``n_mc`` sampled policies (one fixed dropout mask each, see
    `NI4C.policy_samples`) is simulated from every start on the true plant with the ROA rule
    (`ni4c_learn.judge.rollout.rollout`: one batch of ``n_mc · N`` rows, row ``j·N + i`` is start
    ``i`` under mask ``j``); the result is the fraction of failed runs per start.

    Returns
    -------
    numpy.ndarray, shape (N,)
    """
    _, system = control_env(env if env is not None else agent.env)
    x0 = np.array(x0, dtype=np.float64, ndmin=2)
    n, k = len(x0), int(n_mc)
    masks = agent.sample_policy_masks(k, seed)  # each (k, 1, H)

    def policy(x: np.ndarray, rows: np.ndarray) -> np.ndarray:
        which = torch.as_tensor(rows // n)
        per_row = [m[which, 0] for m in masks]  # (B, H): the mask of each row's sample
        return agent.policy_with_masks(torch.as_tensor(x, dtype=torch.float32), per_row)

    res = rollout(system, policy, np.tile(x0, (k, 1)), int(round(horizon / system.dt)),
                  v_threshold=v_threshold, rows_arg=True)
    return (~res.success).reshape(k, n).mean(axis=0)
