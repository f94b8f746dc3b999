"""A predictive safety filter: π's action is replaced where the learned model predicts it leaves X.

Most failures of a fitted NI4C policy that are not far outside the data leave X within a few
steps of the start (the 2-link's ROA box *is* X: |ω| ≤ 10): the state is already near a bound
and heading out. Over such short horizons the learned model ``f̂₀ + ĝ`` predicts well, so it can
check an action before it is applied (a predictive safety filter, in the spirit of
Wabersich & Zeilinger's model predictive safety certification), for no plant samples:

1. States whose bounded coordinates (X's finite bounds, angles exempt) are all within `SCREEN`
   of their half-widths pass unchecked: ``horizon`` seconds can not take them near a bound.
2. For the others the model predicts the closed loop under π for ``horizon`` seconds (the
   project's RK4 at the plant's dt). If the prediction reaches `LIMIT` of a half-width, every
   candidate input (`candidate_inputs`: the corners and centres of the input box) is held for
   one step and π takes over after it; the candidate whose predicted excess over `LIMIT`
   (``max over steps of Σ_i relu(|x_i − c_i| / h_i − LIMIT)²``) is least replaces π's action,
   unless π's own prediction is as good.

Near x_eq the filter never acts, so π's Jacobian there (the LQR loop's) is unchanged. It acts
only through `NI4C.policy` on the fitted policy (not on the variants the fit compares), and the
fit keeps it only if the learned model's ROA with it is strictly larger than without
(`choose_filter`), as it does for every other part of π.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import torch

from ni4c_learn.judge.rollout import closed_loop

__all__ = ["filter_actions", "candidate_inputs", "SafetyFilter", "LIMIT", "SCREEN",
           "MAX_GRID_INPUTS"]

LIMIT = 0.95  # the predicted state must stay within 95% of each bounded half-width
SCREEN = 0.6  # states within 60% of every half-width are not checked
MAX_GRID_INPUTS = 3  # up to 3 inputs: all 3^nu low/centre/high combinations are candidates


def candidate_inputs(system) -> torch.Tensor:
    """(C, nu) inputs the filter may choose: with at most `MAX_GRID_INPUTS` inputs every
    combination of each input's low end, centre and high end (3^nu); with more, the centre and
    each input alone at its low or high end, the others at the centre (2·nu + 1)."""
    low, high = np.asarray(system.u_low, float), np.asarray(system.u_high, float)
    mid = 0.5 * (low + high)
    nu = len(low)
    if nu <= MAX_GRID_INPUTS:
        rows = list(itertools.product(*zip(low, mid, high, strict=True)))
    else:
        rows = [mid.copy()]
        for j in range(nu):
            for end in (low, high):
                r = mid.copy()
                r[j] = end[j]
                rows.append(r)
    return torch.as_tensor(np.array(rows), dtype=torch.float32)


def filter_actions(plant, pi, x: torch.Tensor, u: torch.Tensor,
                   horizon: float) -> torch.Tensor:
    """π's actions ``u`` (B, nu) at float32 states ``x`` (B, nx), with the filter's
    replacements (see the module docstring) predicted on ``plant`` (a `LearnedPlant`) under
    ``pi``; call under ``torch.inference_mode()``."""
    system = plant.system
    idx, centre, half = system.bounded_box()
    if not idx:
        return u
    centre = torch.as_tensor(centre, dtype=torch.float32)
    half = torch.as_tensor(half, dtype=torch.float32)
    n_steps = max(1, int(round(float(horizon) / system.dt)))

    def reach(s: torch.Tensor) -> torch.Tensor:
        return ((s[:, idx] - centre).abs() / half)

    checked = (reach(x).amax(-1) > SCREEN).nonzero().squeeze(-1)
    if not len(checked):
        return u
    own, peak = _predict(plant, pi, x[checked], None, n_steps, reach)
    out = peak > LIMIT
    if not out.any():
        return u
    rows = checked[out]
    cands = candidate_inputs(system)
    n_c = len(cands)
    x_rep = x[rows].repeat_interleave(n_c, 0)
    cost, _ = _predict(plant, pi, x_rep, cands.repeat(len(rows), 1), n_steps, reach)
    best = cost.reshape(len(rows), n_c).min(1)
    replace = best.values < own[out]
    u = u.clone()
    u[rows[replace]] = cands[best.indices[replace]]
    return u


def _predict(plant, pi, x: torch.Tensor, first: torch.Tensor | None, n_steps: int,
             reach) -> tuple[torch.Tensor, torch.Tensor]:
    """The excess over `LIMIT` and the peak reach of the plant's prediction from ``x``: the
    first step under ``first`` (None: π), then π."""
    cost = torch.zeros(len(x))
    peak = torch.zeros(len(x))
    dt = plant.system.dt

    def act(k: int, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return s, first if (k == 1 and first is not None) else pi(s)

    def after(k: int, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        nonlocal cost, peak
        r = reach(s)
        cost = torch.maximum(cost, (torch.relu(r - LIMIT) ** 2).sum(-1))
        peak = torch.maximum(peak, r.amax(-1))
        return s

    closed_loop(x, n_steps, act, lambda s, a: plant.step(s, a, dt), after)
    return cost, peak


class SafetyFilter:
    """The filter as a refinement (`ni4c_learn.refine`): its candidate is the π before it with
    the filter of ``horizon`` seconds switched on, judged against that π alone on the learned
    plant by the keep rule (kept only where the model ROA is strictly larger)."""

    name = "safety_filter"
    judge_seed = 19  # the comparison's starts: seed + 19

    def __init__(self, horizon: float):
        self.horizon = float(horizon)

    def propose(self, plant, pi, seed: int, log: Any = None) -> dict[str, Any]:
        """The filter's setting: ``{"safety_filter": horizon}`` (nothing is trained)."""
        return {"safety_filter": self.horizon}
