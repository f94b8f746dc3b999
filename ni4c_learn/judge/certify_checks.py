"""The decrease condition of `ni4c_learn.judge.certify`, evaluated point by point (internal).

`VFun` is V over the full state (a quadratic ``e^T S e`` or a callable, with its gradient);
`Checker` is the closed loop as the certificate sees it (the policy's clipped action held over one
`ControlSystem.step`, or the vector field) and its violation ``g(x) > 0`` of the decrease, with
every true-plant evaluation counted; `fd_jacobian` the central-difference Jacobian of its error
map at one state; `grid_check` the grid mode's deterministic cell check.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from ni4c_envs.system import wrap_angles
from ni4c_learn.judge.roa import get_system

if TYPE_CHECKING:
    from ni4c_learn.judge.certify_levels import Level

__all__ = ["BIG", "VFun", "CountedPlant", "Checker", "central_points", "fd_jacobian",
           "grid_check"]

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
            n, g = x.shape[1], np.empty_like(x)
            for i in range(n):
                h = 1e-6 * max(1.0, float(np.abs(x[:, i]).max()))
                xp, xm = x.copy(), x.copy()
                xp[:, i] += h
                xm[:, i] -= h
                g[:, i] = (self(xp) - self(xm)) / (2 * h)
            return g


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
        self.env, self.sys = env, get_system(env)
        self.base = getattr(env, "unwrapped", env)
        self.policy, self.condition, self.gamma = policy, condition, float(gamma)
        self.avoid_sat = bool(avoid_saturation)
        self.queries = 0
        s = self.sys
        self.err = list(s.error_indices)
        self.exo = [i for i in range(s.state_dim) if i not in s.error_indices]
        self.ubar = 0.5 * (s.u_high - s.u_low)

    def act(self, x):
        u = self.policy(x)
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
def central_points(x: np.ndarray, cols: list, h: np.ndarray) -> np.ndarray:
    """The central-difference stencil of every row of x (B, nx): (B, 2k, nx), rows ``2j`` and
    ``2j + 1`` of a block are ``x + h_j e_i`` and ``x - h_j e_i`` for ``i = cols[j]``."""
    pts = np.repeat(x[:, None, :], 2 * len(cols), axis=1)
    for k, i in enumerate(cols):
        pts[:, 2 * k, i] += h[k]
        pts[:, 2 * k + 1, i] -= h[k]
    return pts


def fd_jacobian(F, x: np.ndarray, cols: list, h: float = 1e-4) -> np.ndarray:
    """Central-difference Jacobian (m, k) of a batched map ``F: (B, nx) -> (B, m)`` at the state
    x (nx,) over the columns ``cols`` (absolute step h: float32 policies resolve ~1e-7)."""
    hs = np.full(len(cols), h)
    out = F(central_points(x[None, :], cols, hs)[0])
    return ((out[0::2] - out[1::2]) / (2 * hs[:, None])).T


# ---------------------------------------------------------------------------- step 5, grid mode
def grid_check(lv: Level, rho_in: float, c_hi: float, L: float, spacing: float,
                max_cells: int) -> tuple[float, int, np.ndarray]:
    """Deterministic cell check: returns (c, cells checked, failing centres)."""
    ck, V, s = lv.ck, lv.V, lv.ck.sys
    if V.S is not None:
        half = np.minimum(lv.scale(c_hi), np.minimum(-lv.dom[0], lv.dom[1]))
        lo_e, hi_e = -half, half
    else:
        lo_e, hi_e = lv.dom
    lo = np.concatenate([lo_e, s.roa_region[0, ck.exo]])
    hi = np.concatenate([hi_e, s.roa_region[1, ck.exo]])
    n = len(lo)
    counts = np.maximum(1, np.ceil((hi - lo) / spacing).astype(np.int64))
    if float(np.prod(counts.astype(float))) > max_cells:
        raise ValueError(f"grid of {counts.tolist()} cells exceeds max_cells={max_cells}: "
                         "use a coarser spacing or mode='sampled'")
    axes = [lo[k] + spacing * (np.arange(counts[k]) + 0.5) for k in range(n)]
    hrad = spacing * math.sqrt(n) / 2.0
    lam = float(np.linalg.eigvalsh(V.S).max()) if V.S is not None else 0.0
    c, checked, fails = c_hi, 0, []
    total = int(np.prod(counts))
    for start in range(0, total, 200_000):
        flat = np.arange(start, min(total, start + 200_000))
        idx = np.unravel_index(flat, tuple(counts))
        pts = np.stack([axes[k][idx[k]] for k in range(n)], axis=1)
        x = ck.embed(pts[:, : lv.ne], pts[:, lv.ne:])
        v = V(x)
        gn = np.linalg.norm(V.grad(x)[:, ck.err], axis=1)
        vmin, vmax = v - gn * hrad, v + gn * hrad + lam * hrad**2
        rel = (vmin <= c_hi) & (vmax >= rho_in)
        if not rel.any():
            continue
        checked += int(rel.sum())
        g = ck.violation(x[rel], V)
        bad = -g <= L * hrad
        if bad.any():
            fails.append(x[rel][bad])
            c = min(c, float(vmin[rel][bad].min()) * (1.0 - 1e-9))
    return max(c, 0.0), checked, (np.concatenate(fails) if fails else np.zeros((0, s.state_dim)))
