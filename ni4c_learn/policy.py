"""The policy: the bounded policy network π, and π as a numpy function of physical states.

`BoundedPolicy` is NI4C's π (the paper's bounded MLP, or an LQR-seeded law plus a learned
part). `PolicyFunction` validates and clamps the states, runs π (and, where the fit kept it,
the safety filter of `ni4c_learn.shield` on the learned plant), clips the action to the bound
and makes ``π(x_eq) = u_eq`` exact. `NI4C.policy` is one; so are the variants the fit compares
(a seeded π's gain and learned-part scale per row, never filtered).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import nn

from ni4c_learn.nets import MLP
from ni4c_learn.shield import filter_actions

__all__ = ["BoundedPolicy", "PolicyFunction", "INPUT_CLAMP"]

# Policy inputs are clamped to this many training-box half-widths from its centre: far outside
# every plant's X, and small enough that float32 activations stay finite (a bounded policy).
INPUT_CLAMP = 1e3


class BoundedPolicy(nn.Module):
    """``π(x) = u_eq + (u_high − u_low) ⊙ (σ(z(x) + b) − σ(b))``, ``z(x) = m(x̃) − m(x̃_eq)``.

    σ is the logistic function (a shifted tanh, ``σ(y) = (1 + tanh(y/2))/2``) and
    ``b = logit((u_eq − u_low)/(u_high − u_low))``. So π is smooth, its range is exactly the open
    box (u_low, u_high) — asymmetric bounds and ``u_eq`` off-centre included — and
    ``π(x_eq) = u_eq`` (``z`` is set to exactly 0 where ``x == x_eq``).

    With ``seeded=True`` the linear part is fixed to a given gain K (buffer ``gain``, (nu, ne)):
    ``z(x) = −K e / (span σ'(b)) + (m(x̃) − m(x̃_eq)) · ρ²/(ρ₀² + ρ²) · w(x̃)``,
    ρ = ‖x̃ − x̃_eq‖, so ``∂π/∂x(x_eq) = −K`` exactly (the learned part vanishes to third order
    at x_eq); ``w = exp(−Σ_i (max(|x̃_i − x̃_eq,i| − reach_i, 0)/ρ₀)²)`` fades the learned part
    out beyond the data's reach (buffer ``reach``); the output layer of m starts at zero, so
    training starts from the saturated linear law.

    With a reference phase (``phase_index``, seeded only) ``u_eq`` becomes the feed-forward
    ``u_ff(φ)`` of a table (buffer ``ff_table``, `ni4c_learn.judge.linearize.feedforward_table`)
    and x_eq the reference point ``x_ref(x)`` (x_eq with x's phase): b, σ'(b), ρ and
    ``m(x̃_ref)`` are taken there, so π holds the error at zero along the whole reference.
    """

    def __init__(self, emap, nx, nu, u_low, u_high, u_eq, hidden=64, depth=3, dropout=0.0,
                 seeded: bool = False, ne: int | None = None, gate: float = 0.3,
                 phase_index: int | None = None, n_phase: int = 128):
        super().__init__()
        self.emap = emap
        u_low = torch.as_tensor(u_low, dtype=torch.float64)
        u_high = torch.as_tensor(u_high, dtype=torch.float64)
        u_eq = torch.as_tensor(u_eq, dtype=torch.float64)
        span = u_high - u_low
        r = ((u_eq - u_low) / span).clamp(1e-6, 1 - 1e-6)
        self.register_buffer("u_eq", u_eq.float())
        self.register_buffer("span", span.float())
        self.register_buffer("bias", torch.log(r / (1 - r)).float())
        self.m = MLP(nx, nu, hidden, depth, dropout)
        self.seeded = bool(seeded)
        self.gate = float(gate)
        self.phase_index = None if not self.seeded else phase_index
        if self.seeded:
            self.register_buffer("gain", torch.zeros(nu, int(ne or nx)))
            # per-coordinate reach of the data in normalised units: the learned part fades
            # out beyond it, so far from the data π is the saturated linear law, not an
            # untrained extrapolation (set by `NI4C.fit` from its training data)
            self.register_buffer("reach", torch.full((nx,), float("inf")))
            self.register_buffer("slope", (span * r * (1 - r)).float())  # dπ/dz at z = 0
            nn.init.zeros_(self.m.out.weight)
            nn.init.zeros_(self.m.out.bias)
            if self.phase_index is not None:
                self.register_buffer("ff_table", u_eq.float().repeat(int(n_phase), 1))

    def reference(self, xn: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(u_ref, b, σ'-slope)`` at each normalised state's reference point: the constants
        ``u_eq``, ``b``, ``slope`` or, with a phase feed-forward, their values at ``u_ff(φ)``."""
        if self.phase_index is None:
            return self.u_eq, self.bias, self.slope
        j, n = self.phase_index, self.ff_table.shape[0]
        phi = xn[..., j] * self.emap.x_scale[j] + self.emap.x_center[j]
        pos = (phi + math.pi) / (2.0 * math.pi) * n
        lo = torch.floor(pos)
        w = (pos - lo).unsqueeze(-1)
        i0 = torch.remainder(lo.long(), n)
        u_ref = (1.0 - w) * self.ff_table[i0] + w * self.ff_table[torch.remainder(i0 + 1, n)]
        u_low = self.u_eq - self.span * torch.sigmoid(self.bias)
        r = ((u_ref - u_low) / self.span).clamp(1e-6, 1 - 1e-6)
        return u_ref, torch.log(r / (1 - r)), self.span * r * (1 - r)

    def _reference_inputs(self, xn: torch.Tensor) -> torch.Tensor:
        """Normalised reference points: x̃_eq, with the state's own phase where there is one."""
        xn_eq = self.emap.normalise(self.emap.x_eq).expand_as(xn)
        if self.phase_index is None:
            return xn_eq
        j = self.phase_index
        return torch.cat([xn_eq[..., :j], xn[..., j : j + 1], xn_eq[..., j + 1 :]], -1)

    def logits(self, xn: torch.Tensor, e: torch.Tensor, masks=None, gain=None,
               learned=None) -> torch.Tensor:
        """``z`` for normalised states ``xn`` and their error coordinates ``e`` (see above).

        Seeded only: ``gain`` (B, nu, ne) replaces K row by row and ``learned`` (B, 1) scales
        the learned part row by row (0: the seed), so variants of π share one batch."""
        if self.seeded and learned is not None and not bool(learned.any()):
            # the seed law on every row (m's part would be scaled by zero): m is not evaluated
            return -self._linear(e, gain) / self.reference(xn)[2]
        xn_ref = self._reference_inputs(xn)
        if masks is not None:
            z = self.m(xn, masks) - self.m(xn_ref, masks)
        elif self.phase_index is not None:
            flat = xn.reshape(-1, xn.shape[-1])
            out = self.m(torch.cat([flat, xn_ref.reshape(-1, xn.shape[-1])]))
            z = (out[: len(flat)] - out[len(flat) :]).reshape(*xn.shape[:-1], -1)
        else:
            # one pass over the batch plus a single x_eq row (not a copy of x_eq per state)
            flat = xn.reshape(-1, xn.shape[-1])
            out = self.m(torch.cat([flat, xn_ref.reshape(-1, xn.shape[-1])[:1]]))
            z = (out[:-1] - out[-1:]).reshape(*xn.shape[:-1], -1)
        if self.seeded:
            d = xn - xn_ref
            rho2 = (d * d).sum(-1, keepdim=True)
            beyond = torch.relu(d.abs() - self.reach) / self.gate
            window = torch.exp(-(beyond * beyond).sum(-1, keepdim=True))
            slope = self.reference(xn)[2]
            if learned is not None:
                window = window * learned
            z = z * (window * rho2 / (self.gate**2 + rho2)) - self._linear(e, gain) / slope
        elif gain is not None or learned is not None:
            raise ValueError("gain and learned apply to a seeded policy only")
        return z

    def _linear(self, e: torch.Tensor, gain: torch.Tensor | None) -> torch.Tensor:
        """``K e`` with the policy's gain, or row by row with ``gain`` (B, nu, ne)."""
        return e @ self.gain.T if gain is None else torch.einsum("bij,bj->bi", gain, e)

    def action(self, z: torch.Tensor, xn: torch.Tensor | None = None) -> torch.Tensor:
        """The bounded input for logits ``z`` (at the states ``xn``'s reference points when the
        policy has a phase feed-forward)."""
        if self.phase_index is None:
            return self.u_eq + self.span * (torch.sigmoid(z + self.bias) - torch.sigmoid(self.bias))
        u_ref, b, _ = self.reference(xn)
        return u_ref + self.span * (torch.sigmoid(z + b) - torch.sigmoid(b))

    def forward(self, x: torch.Tensor, masks=None, gain=None, learned=None) -> torch.Tensor:
        xn = self.emap.normalise(x)
        z = self.logits(xn, self.emap.error(x), masks, gain, learned)
        at_eq = (x == self.emap.x_eq).all(-1, keepdim=True)
        z = torch.where(at_eq, torch.zeros_like(z), z)
        return self.action(z, xn)


class PolicyFunction:
    """``π(x)`` in physical units: (B, nx) -> (B, nu) (or (nx,) -> (nu,)), inside the bound.

    Parameters
    ----------
    pi : BoundedPolicy
        The policy network (`ni4c_learn.policy.BoundedPolicy`).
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
        (`ni4c_learn.policy.BoundedPolicy.logits`), never filtered; ``safety=False``: π without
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
