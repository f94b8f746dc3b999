"""The decrease condition of `ni4c_learn.judge.certify`, evaluated point by point (internal).

`VFun` is V over the full state (a quadratic ``e^T S e`` or a callable, with its gradient);
`Checker` is the closed loop as the certificate sees it (the policy's clipped action held over one
`ControlSystem.step`, or the vector field) and its violation ``g(x) > 0`` of the decrease, with
every true-plant evaluation counted; `fd_jacobian` the central-difference Jacobian of its error
map at one state; `grid_check` the grid mode's deterministic cell check.
"""

from __future__ import annotations

import numpy as np

from ni4c_envs.env import control_env
from ni4c_envs.system import wrap_angles
from ni4c_learn.judge.linearize import central_difference, central_points
from ni4c_learn.judge.rollout import read_only

__all__ = ["BIG", "VFun", "CountedPlant", "Checker", "fd_jacobian"]

BIG = 1e30  # violation of a step that leaves X or is non-finite


# ---------------------------------------------------------------------------- V
class VFun:
    """V over the full state: quadratic ``e^T S e`` (S known) or a user callable."""

    def __init__(self, system, fn=None, S=None, grad=None, source=""):
        self.sys, self.fn, self.S, self._grad, self.source = system, fn, S, grad, source
        self.err = list(system.error_indices)
        if S is not None:
            self.S = 0.5 * (np.asarray(S, dtype=np.float64) + np.asarray(S, dtype=np.float64).T)
            self.L = np.linalg.cholesky(self.S)
            self.Sinv = np.linalg.inv(self.S)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if self.S is not None:
            e = self.sys.error(x)
            return np.einsum("bi,ij,bj->b", e, self.S, e)
        try:
            out = self.fn(x)
        except Exception:  # a torch-only callable
            import torch
            out = self.fn(torch.as_tensor(x))
        if hasattr(out, "detach"):
            out = out.detach().cpu().numpy()
        return np.asarray(out, dtype=np.float64).reshape(x.shape[0])

    def grad(self, x: np.ndarray) -> np.ndarray:
        if self.S is not None:
            g = np.zeros_like(x)
            g[:, self.err] = 2.0 * self.sys.error(x) @ self.S
            return g
        if self._grad is not None:
            return np.asarray(self._grad(x), dtype=np.float64).reshape(x.shape)
        try:  # torch autograd
            import torch
            xt = torch.tensor(x, requires_grad=True)
            self.fn(xt).sum().backward()
            return xt.grad.detach().numpy().astype(np.float64)
        except Exception:  # central differences
            n = x.shape[1]
            h = 1e-6 * np.maximum(1.0, np.abs(x).max(axis=0))
            out = self(central_points(x, range(n), h).reshape(-1, n)).reshape(len(x), 2 * n, 1)
            return central_difference(out, h)[:, 0, :]


# ---------------------------------------------------------------------------- the closed loop
class CountedPlant:
    """A bare `ControlSystem` seen as an env whose ``f`` counts queries."""

    def __init__(self, system):
        self.system, self.query_count = system, 0

    def f(self, x, u):
        self.query_count += len(x)
        return self.system.f(np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64))


class Checker:
    """The closed loop seen by the certificate: ``pi``'s action clipped and held over one
    `ControlSystem.step` (or the vector field), true-plant evaluations counted in ``queries``."""

    def __init__(self, env, policy, condition, gamma, avoid_saturation):
        self.env, self.sys = env, control_env(env, need_f=False)[1]
        self.base = getattr(env, "unwrapped", env)
        self.policy, self.condition, self.gamma = policy, condition, float(gamma)
        self.avoid_sat = bool(avoid_saturation)
        self.queries = 0
        s = self.sys
        self.err = list(s.error_indices)
        self.exo = [i for i in range(s.state_dim) if i not in s.error_indices]
        self.ubar = 0.5 * (s.u_high - s.u_low)

    def act(self, x):
        u = self.policy(read_only(x))
        if hasattr(u, "detach"):
            u = u.detach().cpu().numpy()
        return np.asarray(u, dtype=np.float64).reshape(x.shape[0], self.sys.action_dim)

    def step(self, x):
        u = self.act(x)
        uc = self.sys.clip_action(u)
        self.queries += 4 * x.shape[0]
        return self.sys.step(x, uc), u, uc

    def field(self, x):
        u = self.act(x)
        uc = self.sys.clip_action(u)
        self.queries += x.shape[0]
        return self.sys.f(x, uc), u, uc

    def loop(self, x):
        """The error part of the closed loop's one-step map (discrete) or vector field
        (continuous) at x (B, nx): (B, ne)."""
        if self.condition == "discrete":
            return self.sys.error(self.step(x)[0])
        return self.field(x)[0][:, self.err]

    def violation(self, x, V):
        """g(x) > 0 means the decrease condition fails at x."""
        s = self.sys
        with np.errstate(all="ignore"):
            if self.condition == "discrete":
                xn, u, uc = self.step(x)
                ok = s.in_bounds(xn)
                g = np.full(x.shape[0], BIG)
                if ok.any():
                    g[ok] = V(xn[ok]) - (1.0 - self.gamma * s.dt) * V(x[ok])
            else:
                fx, u, uc = self.field(x)
                g = np.einsum("bi,bi->b", V.grad(x), fx) + self.gamma * V(x)
            g = np.where(np.isfinite(g), g, BIG)
            if self.avoid_sat:  # at (or beyond) the bound counts as a violation
                sat = np.max(np.abs(u - s.clip_action(u)) / self.ubar, axis=1)
                edge = np.max(np.abs(np.abs(uc - 0.5 * (s.u_high + s.u_low)) / self.ubar), axis=1)
                sat = np.maximum(sat, edge - (1.0 - 1e-9))
                g = np.where(sat > 0, np.maximum(g, sat), g)
        return g

    # ---- points: error coordinates e (B, ne) plus exogenous coordinates
    def embed(self, e, exo):
        x = np.repeat(self.sys.x_eq[None, :], e.shape[0], axis=0)
        x[:, self.err] += e
        if self.exo:
            x[:, self.exo] = exo
        return wrap_angles(x, self.sys.angle_indices)

    def exo_sample(self, rng, n):
        box = self.sys.roa_region
        return rng.uniform(box[0, self.exo], box[1, self.exo], size=(n, len(self.exo)))


# ---------------------------------------------------------------------------- differences
def fd_jacobian(F, x: np.ndarray, cols: list, h: float = 1e-4) -> np.ndarray:
    """Central-difference Jacobian (m, k) of a batched map ``F: (B, nx) -> (B, m)`` at the state
    x (nx,) over the columns ``cols`` (absolute step h: float32 policies resolve ~1e-7)."""
    hs = np.full(len(cols), h)
    return central_difference(F(central_points(x[None, :], cols, hs)[0]), hs)
