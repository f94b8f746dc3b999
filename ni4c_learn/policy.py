"""The deployed policy: π of a fitted `NI4CModel` as a numpy function of physical states.

`PolicyFunction` validates and clamps the states, runs π (and, where the fit kept it, the safety
filter of `ni4c_learn.shield` on the learned plant), clips the action to the bound and makes
``π(x_eq) = u_eq`` exact. `NI4C.policy` is one; so are the variants the fit compares (a seeded
π's gain and learned-part scale per row, never filtered).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ni4c_learn.shield import filter_actions

__all__ = ["PolicyFunction", "INPUT_CLAMP"]

# Policy inputs are clamped to this many training-box half-widths from its centre: far outside
# every plant's X, and small enough that float32 activations stay finite (a bounded policy).
INPUT_CLAMP = 1e3


class PolicyFunction:
    """``π(x)`` in physical units: (B, nx) -> (B, nu) (or (nx,) -> (nu,)), inside the bound.

    Parameters
    ----------
    pi : BoundedPolicy
        The policy network (`ni4c_learn.nets.BoundedPolicy`).
    system : ControlSystem
        The plant's facts (dims, bounds, x_eq, u_eq).
    safety_filter : float
        Seconds of the learned plant the filter looks ahead (0: no filter).
    plant : LearnedPlant, optional
        The learned plant the filter predicts with (needed where ``safety_filter`` > 0).
    """

    def __init__(self, pi, system, safety_filter: float = 0.0, plant=None):
        self.pi, self.system = pi, system
        self.safety_filter = float(safety_filter)
        self.plant = plant
        if self.safety_filter > 0 and plant is None:
            raise ValueError("a safety filter needs the learned plant to predict with")

    def as_tensor(self, x: Any) -> tuple[np.ndarray, torch.Tensor, bool]:
        """``(x as (B, nx) float64, its float32 tensor clamped to INPUT_CLAMP half-widths,
        whether x was one state)``; raises ValueError for a wrong shape or NaN/inf."""
        nx = self.system.state_dim
        arr = np.array(x, dtype=np.float64)  # a copy: the caller's array is never touched
        single = arr.ndim == 1
        if single:
            arr = arr[None]
        if arr.ndim != 2 or arr.shape[1] != nx:
            raise ValueError(f"x must have shape ({nx},) or (B, {nx}), got {np.shape(x)}")
        if not np.isfinite(arr).all():
            raise ValueError("x contains NaN or inf")
        emap = self.pi.emap
        center, scale = (t.double().numpy() for t in (emap.x_center, emap.x_scale))
        far = INPUT_CLAMP * scale
        clamped = np.clip(arr, center - far, center + far)
        return arr, torch.as_tensor(clamped, dtype=torch.float32), single

    def __call__(self, x: Any, gain=None, learned=None, safety: bool = True) -> np.ndarray:
        """π at ``x``. ``gain``/``learned``: per-row variants of a seeded π
        (`ni4c_learn.nets.BoundedPolicy.logits`), never filtered; ``safety=False``: π without
        the filter."""
        arr, xt, single = self.as_tensor(x)
        pi = self.pi
        if pi.training:  # eval() walks every submodule: not once per rollout step
            pi.eval()
        with torch.inference_mode():
            u = pi(xt, gain=gain, learned=learned)
            if safety and self.safety_filter > 0 and gain is None and learned is None:
                u = filter_actions(self.plant, pi, xt, u, self.safety_filter)
            u = u.double().numpy()
        u = self.system.clip_action(u)
        if pi.phase_index is None:  # else x_eq's input is the feed-forward's
            u[(arr == self.system.x_eq).all(axis=1)] = self.system.u_eq
        return u[0] if single else u

    def with_masks(self, xt: torch.Tensor, masks: list[torch.Tensor]) -> np.ndarray:
        """π with the given dropout masks (each broadcastable to its layer's output), clipped."""
        with torch.no_grad():
            u = self.pi(xt, masks).double().numpy()
        return np.clip(u, self.system.u_low, self.system.u_high)
