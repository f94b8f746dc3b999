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
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ni4c_envs.system import rk4_step

if TYPE_CHECKING:
    from ni4c_learn.trainer import NI4C

__all__ = ["filter_actions", "candidate_inputs", "bounded_box", "choose_filter", "LIMIT",
           "SCREEN", "MAX_GRID_INPUTS"]

LIMIT = 0.95  # the predicted state must stay within 95% of each bounded half-width
SCREEN = 0.6  # states within 60% of every half-width are not checked
MAX_GRID_INPUTS = 3  # up to 3 inputs: all 3^nu low/centre/high combinations are candidates


def bounded_box(system) -> tuple[list[int], torch.Tensor, torch.Tensor]:
    """Indices, centres and half-widths of X's bounded, non-angle coordinates."""
    X = np.asarray(system.region("X"), dtype=np.float64)
    idx = [i for i in range(system.state_dim)
           if i not in set(system.angle_indices) and np.all(np.isfinite(X[:, i]))]
    centre = torch.as_tensor(0.5 * (X[0] + X[1])[idx], dtype=torch.float32)
    half = torch.as_tensor(0.5 * (X[1] - X[0])[idx], dtype=torch.float32)
    return idx, centre, half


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


def filter_actions(agent: NI4C, x: torch.Tensor, u: torch.Tensor,
                   horizon: float) -> torch.Tensor:
    """π's actions ``u`` (B, nu) at float32 states ``x`` (B, nx), with the filter's
    replacements (see the module docstring); call under ``torch.inference_mode()``."""
    m, system = agent.model, agent.system
    idx, centre, half = bounded_box(system)
    n_steps = max(1, int(round(float(horizon) / system.dt)))
    if not idx:
        return u

    def reach(s: torch.Tensor) -> torch.Tensor:
        return ((s[:, idx] - centre).abs() / half)

    checked = (reach(x).amax(-1) > SCREEN).nonzero().squeeze(-1)
    if not len(checked):
        return u
    own, peak = _predict(m, x[checked], None, n_steps, system.dt, reach)
    out = peak > LIMIT
    if not out.any():
        return u
    rows = checked[out]
    cands = candidate_inputs(system)
    n_c = len(cands)
    x_rep = x[rows].repeat_interleave(n_c, 0)
    cost, _ = _predict(m, x_rep, cands.repeat(len(rows), 1), n_steps, system.dt, reach)
    best = cost.reshape(len(rows), n_c).min(1)
    replace = best.values < own[out]
    u = u.clone()
    u[rows[replace]] = cands[best.indices[replace]]
    return u


def _predict(m, x: torch.Tensor, first: torch.Tensor | None, n_steps: int, dt: float,
             reach) -> tuple[torch.Tensor, torch.Tensor]:
    """The excess over `LIMIT` and the peak reach of the model's prediction from ``x``: the
    first step under ``first`` (None: π), then π."""
    cost = torch.zeros(len(x))
    peak = torch.zeros(len(x))
    for k in range(n_steps):
        u = first if (k == 0 and first is not None) else m.pi(x)
        x = rk4_step(lambda s, a: m.f0(s) + m.g(s, a), x, u, dt)
        r = reach(x)
        cost = torch.maximum(cost, (torch.relu(r - LIMIT) ** 2).sum(-1))
        peak = torch.maximum(peak, r.amax(-1))
    return cost, peak


def choose_filter(agent: NI4C, n: int, horizon: float) -> dict[str, Any]:
    """Keep the filter (``agent.model_config.safety_filter`` seconds) only if the learned
    model's ROA of the filtered π (``n`` starts, ``horizon`` seconds, `NI4C.policy`) is
    strictly larger than of π alone on the same starts; else set it to 0 (off, saved so).
    Returns both scores and whether it was kept."""
    from ni4c_learn.surrogate import SETTLE, learned_plant, model_roa

    seconds = float(agent.model_config.safety_filter)
    plant = learned_plant(agent.model, agent.system)
    seed = agent.seed + 19
    without = model_roa(plant, lambda x: agent.policy(x, safety=False), n, horizon, seed,
                        settle=SETTLE)
    with_filter = model_roa(plant, agent.policy, n, horizon, seed, settle=SETTLE)
    kept = with_filter > without
    if not kept:
        agent.model_config.safety_filter = 0.0
    return {"horizon": seconds, "with": with_filter, "without": without, "kept": bool(kept),
            "starts": int(n)}
