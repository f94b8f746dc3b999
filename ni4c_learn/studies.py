"""Studies of a trained policy on the true plant: MC-dropout failure probability (paper
sec. IV-C) and the closed loop's Jacobian at x_eq."""

from __future__ import annotations

import numpy as np
import torch

from ni4c_learn.judge.linearize import closed_loop_jacobian
from ni4c_learn.judge.rollout import rollout

__all__ = ["failure_probability", "closed_loop_jacobian"]


def failure_probability(policy, masks: list[torch.Tensor], system, x0: np.ndarray,
                        horizon: float = 20.0, v_threshold: float = 1e-3) -> np.ndarray:
    """Per-start failure probability over MC-dropout closed-loop simulations.

    Each of the sampled policies (``policy.with_masks`` with one fixed dropout mask each,
    ``masks`` from `ni4c_learn.nets.MLP.sample_masks`, one entry per hidden layer of shape
    (n_mc, 1, H)) is simulated from every start on ``system`` with the ROA rule
    (`ni4c_learn.judge.rollout.rollout`: one batch of ``n_mc · N`` rows, row ``j·N + i`` is start
    ``i`` under mask ``j``); the result is the fraction of failed runs per start.
    `NI4C.failure_probability` is the same study of a fitted agent.

    Returns
    -------
    numpy.ndarray, shape (N,)
    """
    x0 = np.array(x0, dtype=np.float64, ndmin=2)
    n, k = len(x0), int(masks[0].shape[0])

    def sampled(x: np.ndarray, rows: np.ndarray) -> np.ndarray:
        which = torch.as_tensor(rows // n)
        per_row = [m[which, 0] for m in masks]  # (B, H): the mask of each row's sample
        return policy.with_masks(torch.tensor(x, dtype=torch.float32), per_row)

    res = rollout(system, sampled, np.tile(x0, (k, 1)), int(round(horizon / system.dt)),
                  v_threshold=v_threshold, rows_arg=True)
    return (~res.success).reshape(k, n).mean(axis=0)
