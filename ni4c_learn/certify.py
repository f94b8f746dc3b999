"""Certified regions of attraction: the largest sublevel set ``{V <= c}`` on which a Lyapunov
function provably (grid) or with stated confidence (sampled) decreases along the true plant.

``certify_roa(env, method_or_policy, V=None)`` picks V (LQR: its Riccati ``e^T S e``; an object
with ``lyapunov_function()``: that; NI4C without one: ``e^T Q e``; any other policy: a quadratic
fitted to its closed loop's linearisation), then

1. **Containment**: ``c <= c_box``, the largest level whose sublevel set lies in X (exact for a
   quadratic; sampled on the faces of X otherwise). Angle coordinates are bounded by ±π.
2. **Local argument** (inner ball): with ``J`` the Jacobian of the one-step map ``x -> step(x,
   clip(pi(x)))`` (or of the vector field, continuous condition) at ``x_eq`` and ``W = e^T P e``
   (``P = S`` when V's own quadratic decreases under J, else the Lyapunov equation of J with
   ``Q``), the W-ball of radius ``r`` is invariant and contracting when ``|F(0)|_P + sqrt(1 - mu)
   r + M r^2 <= sqrt(1 - gamma dt) r`` (continuous: ``|f(0)|_P + M r^2 <= (mu - gamma) r / 2``).
   **Assumed**: ``|F(e) - F(0) - J e|_P <= M |e|_P^2`` in the ball, with M twice the largest
   ratio seen on sampled shells. ``rho_in``/``rho_out`` are the V-levels inscribed in / containing
   that ball; a certificate needs ``c >= rho_out`` (else it certifies nothing, ``c = 0``).
3. **Decrease on the annulus** ``{rho_in <= V <= c}``: ``g(x) = V(x+) - (1 - gamma dt) V(x) <= 0``
   with ``x+`` one RK4 step of ``system.dt`` with the clipped action held (continuous condition:
   ``g = grad V . f(x, clip(pi(x))) + gamma V``). ``x+`` leaving X is a violation.
4. **Counterexample search** (random pool, projected finite-difference gradient ascent of g
   inside the level set, random restarts around the worst rays); each violator is bisected along
   its ray from ``x_eq`` and c shrinks to the first violating level (bisection on the level).
5. **Final check**: ``"sampled"``: N fresh i.i.d. uniform points of the annulus, zero violations
   give the scenario bound ``P(violation) <= ln(1/beta)/N`` with confidence ``1 - beta`` (a
   violator sends c back to step 4's ray bisection and a fresh sample is drawn); ``"grid"``:
   cells of spacing delta, a cell certified when ``-g(centre) > L delta sqrt(n) / 2`` with the
   user's Lipschitz constant L of g.

Every true-plant evaluation (``system.f`` calls, 4 per RK4 step) is counted in
``Certificate.plant_queries``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import linalg

from ni4c_learn.roa import get_system, wilson_interval

__all__ = ["Certificate", "certify_roa", "classify", "certified_summary", "lqr_riccati"]

BIG = 1e30  # violation of a step that leaves X or is non-finite


@dataclass
class Certificate:
    """Outcome of `certify_roa`. The certified set is ``{x in X : V(x) <= c}`` (empty if c = 0)."""

    c: float
    mode: str
    condition: str
    statement: str
    confidence: float | None
    violation_bound: float | None
    n_checked: int
    fraction: float
    fraction_ci95: tuple[float, float]
    n_volume: int
    counterexamples: np.ndarray
    counterexample_levels: np.ndarray
    plant_queries: int
    v_source: str
    rho_in: float
    rho_out: float
    c_box: float
    gamma: float
    notes: list[str] = field(default_factory=list)
    local: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    seconds: float = 0.0
    V: Callable = field(default=None, repr=False)
    system: Any = field(default=None, repr=False)
    level: Any = field(default=None, repr=False)

    def sample(self, n: int, seed: int = 0) -> np.ndarray:
        """``n`` states uniform in the certified set (rejection from X for a non-quadratic V)."""
        if self.c <= 0:
            return np.zeros((0, self.system.state_dim))
        saved, self.level.rng = self.level.rng, np.random.default_rng(seed)
        try:
            return self.level.sample(int(n), 0.0, self.c)
        finally:
            self.level.rng = saved

    def recheck(self, n: int, seed: int = 0) -> tuple[int, int]:
        """Independent check: (points, violations) of the decrease at ``n`` fresh uniform points
        of ``{rho_in <= V <= c}`` (queries added to ``plant_queries``)."""
        if self.c <= 0:
            return 0, 0
        saved, self.level.rng = self.level.rng, np.random.default_rng(seed)
        q0 = self.level.ck.queries
        try:
            x = self.level.sample(int(n), self.rho_in, self.c)
            bad = int((self.level.ck.violation(x, self.V) > 0).sum())
        finally:
            self.level.rng = saved
        self.plant_queries += self.level.ck.queries - q0
        return len(x), bad

    @property
    def certified(self) -> bool:
        return self.c > 0

    def contains(self, x: Any) -> np.ndarray:
        """Boolean (B,): ``x`` in the certified set (batched; a single state gives (1,))."""
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        if self.c <= 0:
            return np.zeros(x.shape[0], dtype=bool)
        return (self.V(x) <= self.c) & self.system.in_bounds(x)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary (counterexamples as lists)."""
        def num(v):
            return None if v is None or not math.isfinite(float(v)) else float(v)
        return {
            "c": num(self.c), "certified": self.certified, "mode": self.mode,
            "condition": self.condition, "statement": self.statement,
            "confidence": num(self.confidence), "violation_bound": num(self.violation_bound),
            "n_checked": int(self.n_checked), "fraction": num(self.fraction),
            "fraction_ci95": [num(v) for v in self.fraction_ci95], "n_volume": int(self.n_volume),
            "n_counterexamples": int(len(self.counterexamples)),
            "counterexamples": self.counterexamples[:20].tolist(),
            "counterexample_levels": [float(v) for v in self.counterexample_levels[:20]],
            "plant_queries": int(self.plant_queries), "v_source": self.v_source,
            "rho_in": num(self.rho_in), "rho_out": num(self.rho_out), "c_box": num(self.c_box),
            "gamma": float(self.gamma), "notes": list(self.notes),
            "local": {k: (num(v) if isinstance(v, float) else v) for k, v in self.local.items()},
            "settings": self.settings, "seconds": float(self.seconds),
        }


# ---------------------------------------------------------------------------- V candidates
class _VFun:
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


def lqr_riccati(lqr: Any) -> np.ndarray:
    """The Riccati matrix S of a fitted `baselines.LQR` on its error block (``e^T S e``)."""
    S = getattr(lqr, "S", None)
    if S is not None:
        return np.asarray(S, dtype=np.float64)
    sysm = lqr.system
    e = list(sysm.error_indices)
    Ae, Be = lqr.A[np.ix_(e, e)], lqr.B[e]
    return linalg.solve_continuous_are(Ae, Be, sysm.Q, np.asarray(lqr.R, dtype=np.float64))


class _Counted:
    """A bare `ControlSystem` seen as an env whose ``f`` counts queries."""

    def __init__(self, system):
        self.system, self.query_count = system, 0

    def f(self, x, u):
        self.query_count += len(x)
        return self.system.f(np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64))


def _policy_of(obj: Any) -> Callable:
    pol = getattr(obj, "policy", None)
    if callable(pol):
        return pol
    if callable(obj):
        return obj
    raise ValueError("method_or_policy must be a fitted method (with .policy) or a callable")


# ---------------------------------------------------------------------------- the checker
class _Checker:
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
        from ni4c_envs.system import wrap_angles
        return wrap_angles(x, self.sys.angle_indices)

    def exo_sample(self, rng, n):
        box = self.sys.roa_region
        return rng.uniform(box[0, self.exo], box[1, self.exo], size=(n, len(self.exo)))


def _domain(s) -> np.ndarray:
    """Half-box of error coordinates about x_eq that V's level set must stay in: (2, ne)."""
    err = list(s.error_indices)
    low, high = s.state_bounds[0, err].copy(), s.state_bounds[1, err].copy()
    for k, i in enumerate(err):
        if i in s.angle_indices:
            low[k], high[k] = -np.pi + s.x_eq[i], np.pi + s.x_eq[i]
        elif not (np.isfinite(low[k]) and np.isfinite(high[k])):
            low[k], high[k] = s.roa_region[0, i], s.roa_region[1, i]
    return np.stack([low - s.x_eq[err], high - s.x_eq[err]])


class _Level:
    """Sampling, projection and rays for the sublevel sets of V."""

    def __init__(self, ck: _Checker, V: _VFun, rng):
        self.ck, self.V, self.rng = ck, V, rng
        self.dom = _domain(ck.sys)
        self.ne = len(ck.err)

    def scale(self, c):
        if self.V.S is not None:
            return np.sqrt(max(c, 1e-300) * np.diag(self.V.Sinv))
        return 0.5 * (self.dom[1] - self.dom[0])

    def sample(self, n, lo, hi):
        ck, rng = self.ck, self.rng
        if self.V.S is not None:
            z = rng.standard_normal((n, self.ne))
            z /= np.linalg.norm(z, axis=1, keepdims=True)
            a = (max(lo, 0.0) / hi) ** (self.ne / 2.0)
            r = np.sqrt(hi) * (a + (1 - a) * rng.uniform(size=(n, 1))) ** (1.0 / self.ne)
            e = linalg.solve_triangular(self.V.L.T, (z * r).T, lower=False).T
            return ck.embed(e, ck.exo_sample(rng, n))
        out, tries = [], 0
        while sum(len(o) for o in out) < n and tries < 50:
            m = max(4 * n, 1000)
            x = ck.embed(rng.uniform(self.dom[0], self.dom[1], size=(m, self.ne)),
                         ck.exo_sample(rng, m))
            v = self.V(x)
            out.append(x[(v >= lo) & (v <= hi)])
            tries += 1
        x = np.concatenate(out)[:n]
        return x

    def rays(self, x, t):
        """Points x_eq + t_k (x_k - x_eq) on error coordinates, exogenous kept: t (m, K)."""
        e, exo = self.ck.sys.error(x), x[:, self.ck.exo]
        m, k = t.shape
        pts = self.ck.embed((t[:, :, None] * e[:, None, :]).reshape(m * k, -1),
                            np.repeat(exo, k, axis=0))
        return pts.reshape(m, k, -1)

    def first_violations(self, x, lo, hi, n=24, iters=14):
        """Per row of x: the smallest level on its ray from x_eq, within [lo, hi], at which g > 0
        (bracketed on n points, then bisected); (levels (m,), points (m, nx)); inf if none."""
        V, ck, m = self.V, self.ck, len(x)
        if V.S is not None:
            vx = np.maximum(V(x), 1e-300)[:, None]
            t = np.sqrt(lo / vx) + (np.sqrt(hi / vx) - np.sqrt(lo / vx)) * np.linspace(0, 1, n)
        else:
            t = np.repeat(np.linspace(0.0, 1.0, 4 * n + 1)[None, 1:], m, axis=0)
        pts = self.rays(x, t)
        flat = pts.reshape(-1, x.shape[1])
        v = V(flat).reshape(t.shape)
        ok = (v >= lo * (1 - 1e-12)) & (v <= hi * (1 + 1e-12))
        bad = np.zeros(t.shape, dtype=bool)
        if ok.any():
            bad[ok] = ck.violation(flat[ok.ravel()], V) > 0
        has = bad.any(axis=1)
        levels, out = np.full(m, math.inf), np.full(x.shape, np.nan)
        if not has.any():
            return levels, out
        rows = np.flatnonzero(has)
        k = np.argmax(bad[rows], axis=1)
        b_t = t[rows, k]
        a_t = np.where(k > 0, t[rows, np.maximum(k - 1, 0)], t[rows, 0] * (V.S is None))
        xr = x[rows]
        for _ in range(iters if V.S is None or (k > 0).any() else 0):
            mid = 0.5 * (a_t + b_t)
            p = self.rays(xr, mid[:, None])[:, 0]
            vm = V(p)
            viol = (vm >= lo) & (ck.violation(p, V) > 0)
            b_t, a_t = np.where(viol, mid, b_t), np.where(viol, a_t, mid)
        p = self.rays(xr, b_t[:, None])[:, 0]
        levels[rows], out[rows] = V(p), p
        return levels, out

    def project(self, x, lo, hi):
        v = self.V(x)
        if self.V.S is not None:
            tgt = np.clip(v, lo, hi)
            e = self.ck.sys.error(x) * np.sqrt(tgt / np.maximum(v, 1e-300))[:, None]
            return self.ck.embed(e, x[:, self.ck.exo])
        out, i = x.copy(), np.flatnonzero(v > hi)
        if i.size:  # bisect back along the rays, all at once
            e, exo = self.ck.sys.error(x[i]), x[i][:, self.ck.exo]
            a, b = np.zeros(i.size), np.ones(i.size)
            for _ in range(30):
                m = 0.5 * (a + b)
                over = self.V(self.ck.embed(m[:, None] * e, exo)) > hi
                b, a = np.where(over, m, b), np.where(over, a, m)
            out[i] = self.ck.embed(a[:, None] * e, exo)
        return out


# ---------------------------------------------------------------------------- steps 1 and 2
def _c_box(lv: _Level, notes: list, n_face: int = 2000) -> float:
    """Largest level whose sublevel set stays inside X (error coordinates)."""
    V, dom = lv.V, lv.dom
    if V.S is not None:  # max of e_i over {e^T S e <= c} is sqrt(c Sinv_ii)
        d = np.minimum(-dom[0], dom[1])
        return float(np.min(d**2 / np.diag(V.Sinv)))
    notes.append("containment in X estimated by sampling the faces of X (V not quadratic)")
    best = math.inf
    for k in range(lv.ne):
        for side in (0, 1):
            e = lv.rng.uniform(dom[0], dom[1], size=(n_face, lv.ne))
            e[:, k] = dom[side, k]
            x = lv.ck.embed(e, lv.ck.exo_sample(lv.rng, n_face))
            for _ in range(10):  # projected descent of V on the face
                g = V.grad(x)[:, lv.ck.err]
                g[:, k] = 0.0
                e = np.clip(e - 0.02 * (dom[1] - dom[0]) * g / (np.abs(g).max(1, keepdims=True)
                                                               + 1e-300), dom[0], dom[1])
                e[:, k] = dom[side, k]
                x = lv.ck.embed(e, x[:, lv.ck.exo])
            best = min(best, float(V(x).min()))
    return best * (1.0 - 1e-6)


def _local(lv: _Level, n_shell: int, n_exo: int, notes: list) -> dict:
    """The inner-ball argument on the closed loop's linearisation (see the module docstring)."""
    ck, V, s = lv.ck, lv.V, lv.ck.sys
    ne, disc = lv.ne, ck.condition == "discrete"
    exo = ck.exo_sample(lv.rng, n_exo if ck.exo else 1)
    x0 = ck.embed(np.zeros((len(exo), ne)), exo)

    def F(x):  # the error part of the map (discrete) or field (continuous)
        if disc:
            return s.error(ck.step(x)[0])
        return ck.field(x)[0][:, ck.err]

    F0 = F(x0)
    h = np.full(ne, 1e-4)  # absolute step on error coordinates (float32 policies resolve ~1e-7)
    Js = []
    for j in range(len(exo)):
        pts = np.repeat(x0[j:j + 1], 2 * ne, axis=0)
        for k, i in enumerate(ck.err):
            pts[2 * k, i] += h[k]
            pts[2 * k + 1, i] -= h[k]
        out = F(pts)
        Js.append(((out[0::2] - out[1::2]) / (2 * h[:, None])).T)
    eig = np.concatenate([np.linalg.eigvals(J) for J in Js])
    stable = bool(np.all(np.abs(eig) < 1.0)) if disc else bool(np.all(eig.real < 0.0))
    info = {"stable": stable, "spectral_radius" if disc else "max_real_eig":
            float(np.abs(eig).max() if disc else eig.real.max()), "ok": False}
    if not stable:
        notes.append("the closed loop's linearisation at x_eq is not "
                     + ("Schur" if disc else "Hurwitz") + " stable ("
                     + ("spectral radius " if disc else "max real part ")
                     + f"{list(info.values())[1]:.4g}"
                     + (f", frozen at {len(exo)} sampled exogenous states: no quadratic of the"
                        " error decreases in one step at all of them" if ck.exo else "")
                     + "): certifies nothing")
        return info

    def margin(P):
        Pi = linalg.inv(linalg.sqrtm(P).real)
        if disc:
            return min(1.0 - float(np.linalg.eigvalsh(Pi @ J.T @ P @ J @ Pi).max()) for J in Js)
        return min(float(np.linalg.eigvalsh(-Pi @ (J.T @ P + P @ J) @ Pi).min()) for J in Js)

    def eta(mu):
        if disc:
            return math.sqrt(1 - ck.gamma * s.dt) - math.sqrt(max(1 - mu, 0.0))
        return 0.5 * (mu - ck.gamma)

    P, mu = None, -1.0
    if V.S is not None:
        P, mu = V.S, margin(V.S)
        info["P"] = "V's own matrix"
    if P is None or eta(mu) <= 0:
        Q = s.Q * (s.dt if disc else 1.0)
        J = Js[0]
        P = (linalg.solve_discrete_lyapunov(J.T, Q) if disc
             else linalg.solve_continuous_lyapunov(J.T, -s.Q))
        P = 0.5 * (P + P.T)
        mu = margin(P)
        info["P"] = "Lyapunov equation of the linearisation"
    et = eta(mu)
    info.update(mu=float(mu), eta=float(et))
    if et <= 0 or np.linalg.eigvalsh(P).min() <= 0:
        notes.append("no quadratic decreases under the linearisation with this gamma")
        return info
    Lp = np.linalg.cholesky(P)

    def pnorm(e):
        return np.linalg.norm(e @ Lp, axis=1)

    r0 = float(pnorm(F0).max())  # fixed-point residual
    info["residual"] = r0
    # radius: start at the box's scale, shrink until the measured M is consistent
    e_box = np.min(np.minimum(-lv.dom[0], lv.dom[1]) ** 2 / np.diag(np.linalg.inv(P)))
    rad = 0.5 * math.sqrt(e_box)  # leave an annulus for the decrease check
    M, ok, lo = 0.0, False, 0.0
    for _ in range(40):  # shrink the ball until the M measured inside it admits it
        ratios = []
        for q in (1.0, 0.5, 0.25, 0.125):
            z = lv.rng.standard_normal((n_shell, ne))
            z *= (q * rad) / np.linalg.norm(z, axis=1, keepdims=True)
            e = linalg.solve_triangular(Lp.T, z.T, lower=False).T
            idx = lv.rng.integers(len(exo), size=n_shell)
            lin = np.einsum("bij,bj->bi", np.array(Js)[idx], e)
            rem = F(ck.embed(e, exo[idx])) - lin - F0[idx]
            ratios.append(float(pnorm(rem).max()) / (q * rad) ** 2)
        M = max(2.0 * max(ratios), 1e-300)
        disc_ = et * et - 4.0 * M * r0
        if disc_ > 0:  # balls with lo <= radius <= hi are invariant and contracting to lo
            lo = 2.0 * r0 / (et + math.sqrt(disc_))
            hi = (et + math.sqrt(disc_)) / (2 * M)
            if rad < lo:
                break
            if rad <= hi:
                ok = True
                break
            rad = max(hi, lo * 1.0001)
        else:
            rad *= 0.25
    if not ok:
        notes.append("the linearisation's error bound leaves no invariant ball")
        return info
    info.update(M=float(M), radius=float(rad), ultimate_radius=float(lo), ok=True,
                P_matrix=P.tolist())
    if ck.exo:
        notes.append(f"the local argument uses {len(exo)} sampled values of the exogenous "
                     "coordinates (Jacobians, residuals and remainder shells)")
    if r0 > 1e-12:
        notes.append(f"x_eq is not a fixed point of the closed loop (residual {r0:.2e} in the "
                     f"P-norm): trajectories are only shown to enter and stay in "
                     f"{{e^T P e <= {lo * lo:.3g}}}, not to converge to x_eq")
    W_r = rad * rad
    if V.S is not None:
        lam = linalg.eigh(V.S, P, eigvals_only=True)
        info.update(rho_in=float(lam.min() * W_r), rho_out=float(lam.max() * W_r))
    else:
        z = lv.rng.standard_normal((4 * n_shell, ne))
        z *= rad / np.linalg.norm(z, axis=1, keepdims=True)
        e = linalg.solve_triangular(Lp.T, z.T, lower=False).T
        v = V(ck.embed(e, ck.exo_sample(lv.rng, len(e))))
        info.update(rho_in=float(v.min()) * 0.99, rho_out=float(v.max()) * 1.01)
        notes.append("rho_in/rho_out of a non-quadratic V are sampled on the local ball's shell")
    return info


# ---------------------------------------------------------------------------- steps 3 and 4
class _Search:
    """Counterexamples: each found violator lowers c to the first violating level on its ray."""

    def __init__(self, lv: _Level, rho_in: float, c: float):
        self.lv, self.rho_in, self.c = lv, rho_in, c
        self.cex: list[np.ndarray] = []
        self.levels: list[float] = []

    def add(self, xs: np.ndarray) -> None:
        levels, pts = self.lv.first_violations(xs[:64], self.rho_in, self.c)
        for lev, p in zip(levels, pts, strict=True):
            if lev < self.c:
                self.cex.append(p)
                self.levels.append(float(lev))
        if np.isfinite(levels).any():
            self.c = min(self.c, float(levels.min()) * (1.0 - 1e-6))

    def pool(self, n: int) -> None:
        lv = self.lv
        x = lv.sample(n, self.rho_in, self.c)
        g = lv.ck.violation(x, lv.V)
        bad = g > 0
        if bad.any():  # lowest-level violators first
            xb = x[bad][np.argsort(lv.V(x[bad]))]
            self.add(xb)
        self._worst = x[np.argsort(-g)[:64]]

    def ascent(self, restarts: int, steps: int) -> bool:
        lv, ck, V = self.lv, self.lv.ck, self.lv.V
        ne, found = lv.ne, False
        n_rand = max(restarts - len(self._worst) // 2, restarts // 2)
        x = np.concatenate([self._worst[: restarts - n_rand],
                            lv.sample(n_rand, self.rho_in, self.c)])
        for it in range(steps):
            sc = lv.scale(self.c)
            g0 = ck.violation(x, V)
            if (g0 > 0).any():
                self.add(x[g0 > 0][np.argsort(V(x[g0 > 0]))])
                found = True
                x = lv.project(x, self.rho_in, self.c)
                continue
            hs = 1e-4 * sc
            pts = np.repeat(x, 2 * ne, axis=0).reshape(len(x), 2 * ne, -1)
            for k, i in enumerate(ck.err):
                pts[:, 2 * k, i] += hs[k]
                pts[:, 2 * k + 1, i] -= hs[k]
            gp = ck.violation(pts.reshape(-1, x.shape[1]), V).reshape(len(x), 2 * ne)
            grad = np.clip((gp[:, 0::2] - gp[:, 1::2]) / (2 * hs), -BIG, BIG)
            d = grad * sc
            d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-300
            step = 0.1 * (1.0 - it / steps) + 0.01
            e = ck.sys.error(x) + step * d * sc
            x = lv.project(ck.embed(e, x[:, ck.exo]), self.rho_in, self.c)
        return found

    def refine(self, rounds: int = 6, keep: int = 4, per: int = 8) -> None:
        """Random restarts around the lowest violating rays (lowering their level)."""
        lv = self.lv
        for r in range(rounds):
            if not self.cex:
                return
            best = np.array(self.cex)[np.argsort(self.levels)[:keep]]
            sig = 0.2 * 0.5**r
            sc = lv.scale(self.c)
            e = np.repeat(lv.ck.sys.error(best), per, axis=0)
            e = e + sig * sc * lv.rng.standard_normal(e.shape)
            x = lv.ck.embed(e, np.repeat(best[:, lv.ck.exo], per, axis=0))
            self.add(lv.project(x, self.rho_in, self.c))


def _grid_check(lv: _Level, rho_in: float, c_hi: float, L: float, spacing: float,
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


# ---------------------------------------------------------------------------- entry points
def _choose_V(env, obj, V, grad_V, ck: _Checker, notes: list):
    s = ck.sys
    if V is not None:
        arr = None if callable(V) else np.asarray(V, dtype=np.float64)
        if arr is not None:
            return _VFun(s, S=arr, source="user quadratic e^T S e")
        return _VFun(s, fn=V, grad=grad_V, source="user callable")
    lf = getattr(obj, "lyapunov_function", None)
    if lf is not None:
        try:  # a method returning V, or V itself as an attribute
            fn = lf()
        except TypeError:
            fn = lf
        S = getattr(fn, "S", None)
        if S is not None:
            return _VFun(s, S=S, source="method's lyapunov_function() (quadratic)")
        return _VFun(s, fn=fn, source="method's lyapunov_function()")
    if all(hasattr(obj, a) for a in ("A", "B", "K", "R")) and getattr(obj, "K", None) is not None:
        return _VFun(s, S=lqr_riccati(obj), source="LQR Riccati e^T S e")
    if type(obj).__name__ == "NI4C":
        notes.append("NI4C exposes no lyapunov_function(): V falls back to the system's e^T Q e")
        return _VFun(s, S=s.Q, source="system e^T Q e (NI4C fallback)")
    # any other policy: a quadratic fitted to its closed loop
    from ni4c_learn.linearize import closed_loop_jacobian
    if ck.condition == "continuous":
        base = ck.base
        if not hasattr(base, "system"):  # a bare ControlSystem
            base = _Counted(s)
        q0 = int(getattr(base, "query_count", 0))
        A = closed_loop_jacobian(base, ck.policy)
        ck.queries += int(getattr(base, "query_count", q0)) - q0
        eig, fit = np.linalg.eigvals(A), "continuous"
        ok = bool(np.all(eig.real < 0))
        P = linalg.solve_continuous_lyapunov(A.T, -s.Q) if ok else None
    else:
        x0 = s.x_eq[None, :]
        ne, h = len(ck.err), 1e-4
        pts = np.repeat(x0, 2 * ne, axis=0)
        for k, i in enumerate(ck.err):
            pts[2 * k, i] += h
            pts[2 * k + 1, i] -= h
        out = s.error(ck.step(pts)[0])
        J = ((out[0::2] - out[1::2]) / (2 * h)).T
        eig, fit = np.linalg.eigvals(J), "discrete"
        ok = bool(np.all(np.abs(eig) < 1))
        P = linalg.solve_discrete_lyapunov(J.T, s.Q * s.dt) if ok else None
    if not ok or np.linalg.eigvalsh(0.5 * (P + P.T)).min() <= 0:
        notes.append(f"closed-loop linearisation not stable ({fit}, eigenvalues "
                     f"{np.round(eig, 4).tolist()}): certifies nothing")
        return _VFun(s, S=s.Q, source=f"fitted quadratic ({fit} Lyapunov): unstable, none")
    return _VFun(s, S=P, source=f"quadratic fitted to the closed loop ({fit} Lyapunov eq.)")


def certify_roa(
    env: Any,
    method_or_policy: Any,
    V: Any = None,
    *,
    mode: str = "sampled",
    condition: str = "discrete",
    n: int = 20_000,
    beta: float = 1e-3,
    gamma: float = 0.01,
    lipschitz: float | None = None,
    grid_spacing: float | None = None,
    max_cells: int = 4_000_000,
    grad_V: Callable | None = None,
    avoid_saturation: bool = False,
    c_max: float | None = None,
    n_search: int = 20_000,
    restarts: int = 32,
    search_steps: int = 25,
    n_local: int = 256,
    n_volume: int = 20_000,
    seed: int = 0,
) -> Certificate:
    """Certify a sublevel set ``{V <= c}`` of the closed loop as a region of attraction.

    Parameters
    ----------
    env : gymnasium.Env or ControlSystem
        The plant (its ``system`` is simulated; queries are counted in the result).
    method_or_policy : object or callable
        A fitted method (``.policy``; LQR, PPO, NI4C, ...) or a policy ``(B, nx) -> (B, nu)``.
    V : callable, array or None
        ``V(x) -> (B,)`` over the full state (numpy or torch), or a PD matrix S over the error
        coordinates (``e^T S e``). None: the method's own (see the module docstring).
    mode : {"sampled", "grid"}
    condition : {"discrete", "continuous"}
        One-step decrease of the sampled-data plant, or ``grad V . f <= -gamma V``.
    n, beta : the sampled mode's final check (N points, confidence ``1 - beta``).
    gamma : float
        Decrease margin per second (``V(x+) <= (1 - gamma dt) V(x)``).
    lipschitz, grid_spacing : float
        The grid mode's Lipschitz constant of g and cell spacing delta (both required there).
    grad_V : callable, optional
        ``grad_V(x) -> (B, nx)`` (else torch autograd, else central differences).
    avoid_saturation : bool
        Also require the policy's action to stay strictly inside the bound on the set.
    c_max : float, optional
        Cap on the level.
    n_search, restarts, search_steps : the counterexample search's pool and ascent sizes.
    n_local : points per shell of the local argument.
    n_volume : uniform ROA-box samples of the volume fraction.
    seed : int

    Returns
    -------
    Certificate
    """
    t0 = time.perf_counter()
    if mode not in ("sampled", "grid"):
        raise ValueError(f"mode must be 'sampled' or 'grid', got {mode!r}")
    if condition not in ("discrete", "continuous"):
        raise ValueError(f"condition must be 'discrete' or 'continuous', got {condition!r}")
    if mode == "grid" and (lipschitz is None or grid_spacing is None):
        raise ValueError("mode='grid' needs lipschitz (of the decrease) and grid_spacing")
    if not 0 < beta < 1:
        raise ValueError(f"beta must lie in (0, 1), got {beta}")
    s = get_system(env)
    rng = np.random.default_rng(seed)
    notes: list[str] = []
    ck = _Checker(env, _policy_of(method_or_policy), condition, gamma, avoid_saturation)
    Vf = _choose_V(env, method_or_policy, V, grad_V, ck, notes)
    lv = _Level(ck, Vf, rng)
    settings = {"n": int(n), "beta": float(beta), "gamma": float(gamma), "seed": int(seed),
                "lipschitz": lipschitz, "grid_spacing": grid_spacing, "n_search": int(n_search),
                "restarts": int(restarts), "search_steps": int(search_steps),
                "avoid_saturation": bool(avoid_saturation), "system": s.name, "dt": s.dt}
    c_box = _c_box(lv, notes)
    if c_max is not None:
        c_box = min(c_box, float(c_max))
    local = {} if "none" in Vf.source else _local(lv, n_local, 8, notes)
    rho_in, rho_out = local.get("rho_in", 0.0), local.get("rho_out", math.inf)
    search = _Search(lv, rho_in, c_box)
    n_checked, conf, bound = 0, None, None
    xe = s.x_eq[None, :]
    pd_ok = True
    if local.get("ok") and rho_out < c_box:
        probe = lv.sample(2000, 0.0, c_box) if Vf.S is None else None
        if probe is not None and len(probe) and Vf(probe).min() <= Vf(xe)[0]:
            pd_ok = False
            notes.append("V is not positive definite on the sampled states: certifies nothing")
    viable = local.get("ok", False) and pd_ok and rho_out < c_box
    if local.get("ok") and rho_out >= c_box:
        notes.append("the local ball does not fit inside X's sublevel set: certifies nothing")
    if viable:
        search.pool(n_search)
        for _ in range(6):
            if search.c < rho_out:
                break
            found = search.ascent(restarts, search_steps)
            search.refine()
            if not found:
                break
        if mode == "sampled":
            for _ in range(4):
                if search.c < rho_out:
                    break
                x = lv.sample(int(n), rho_in, search.c)
                g = ck.violation(x, Vf)
                n_checked = len(x)
                if not (g > 0).any():
                    break
                search.add(x[g > 0][np.argsort(Vf(x[g > 0]))])
                search.refine()
            else:
                notes.append("violations persisted through 4 fresh samples")
                search.c = 0.0
            bound = math.log(1.0 / beta) / max(n_checked, 1)
            conf = 1.0 - beta
        else:
            c_grid, n_checked, fails = _grid_check(lv, rho_in, search.c, float(lipschitz),
                                                   float(grid_spacing), int(max_cells))
            if len(fails):
                search.cex.extend(fails[:20])
                search.levels.extend(Vf(fails[:20]).tolist())
            search.c = c_grid
            conf, bound = 1.0, 0.0
    c = search.c if viable and search.c >= rho_out else 0.0
    if viable and c == 0.0:
        notes.append(f"counterexamples at level {search.c:.4g} lie inside the local ball's "
                     f"outer level {rho_out:.4g}: certifies nothing")
    cert = Certificate(
        c=float(c), mode=mode, condition=condition, statement="", confidence=conf,
        violation_bound=bound, n_checked=int(n_checked), fraction=0.0,
        fraction_ci95=(0.0, 0.0), n_volume=int(n_volume),
        counterexamples=np.array(search.cex).reshape(-1, s.state_dim),
        counterexample_levels=np.array(search.levels), plant_queries=0, v_source=Vf.source,
        rho_in=float(rho_in), rho_out=float(rho_out), c_box=float(c_box), gamma=float(gamma),
        notes=notes, local={k: v for k, v in local.items() if k != "P_matrix"},
        settings=settings, V=Vf, system=s, level=lv)
    xs = s.sample(np.random.default_rng(seed + 1), int(n_volume), "roa")
    k = int(cert.contains(xs).sum())
    cert.fraction, cert.fraction_ci95 = k / max(int(n_volume), 1), wilson_interval(k, n_volume)
    cert.statement = _statement(cert, local)
    cert.plant_queries = int(ck.queries)
    cert.seconds = time.perf_counter() - t0
    return cert


def _statement(cert: Certificate, local: dict) -> str:
    if cert.c <= 0:
        return "certifies nothing (c = 0): " + ("; ".join(cert.notes) or "no valid level")
    dec = ("V(x+) <= (1 - gamma dt) V(x) for one RK4 step of the clipped, held action"
           if cert.condition == "discrete"
           else "grad V . f(x, clip(pi(x))) <= -gamma V (continuous-time loop, not the "
           "sampled-data plant)")
    ann = f"on {{{cert.rho_in:.4g} <= V <= {cert.c:.4g}}}"
    if cert.mode == "sampled":
        core = (f"{dec} {ann}: {cert.n_checked} i.i.d. uniform points, 0 violations, so the "
                f"violating fraction of that set is <= ln(1/beta)/N = {cert.violation_bound:.3g} "
                f"with confidence {cert.confidence:.6g} (a probability statement, not a proof)")
    else:
        core = (f"{dec} {ann}: every grid cell of spacing {cert.settings['grid_spacing']} "
                f"meeting it has margin > L delta sqrt(n)/2 with L = "
                f"{cert.settings['lipschitz']} (deterministic if L bounds g's Lipschitz "
                f"constant there)")
    ult = local.get("ultimate_radius", 0.0)
    tail = (f", contracting to e^T P e <= {ult * ult:.3g} (x_eq is not a fixed point)"
            if ult > 0 else "")
    loc = (f"; V < {cert.rho_in:.4g} lies in an invariant contracting ball of the linearisation"
           f"{tail}"
           f" (assumes |F(e) - F(0) - J e|_P <= M |e|_P^2 there, M = {local.get('M', 0):.3g} "
           f"from sampled shells)")
    return core + loc


def classify(cert: Certificate, roa_result: Any) -> dict[str, Any]:
    """Score ``{V <= c}`` as a classifier of the simulated outcomes of shared starts.

    ``roa_result`` is an `ni4c_learn.roa.ROAResult` (its ``x0`` and ``success``). A sound
    certificate contains no start that fails in simulation (``contained_failed == 0``).
    """
    x0, ok = np.asarray(roa_result.x0), np.asarray(roa_result.success, dtype=bool)
    inside = cert.contains(x0)
    n = len(x0)
    tp, fp = int((inside & ok).sum()), int((inside & ~ok).sum())
    tn = int((~inside & ~ok).sum())
    return {
        "n_starts": n, "contained": int(inside.sum()), "contained_failed": fp,
        "sound": fp == 0, "accuracy": (tp + tn) / n if n else None,
        "recall": tp / int(ok.sum()) if ok.any() else None,
        "contained_fraction": float(inside.mean()) if n else None,
        "simulated_fraction": float(ok.mean()) if n else None,
    }


def certified_summary(env: Any, method: Any, roa_result: Any, **kw: Any) -> dict[str, Any]:
    """`certify_roa` plus `classify` on the bench's shared starts, as one JSON-able dict (the
    bench's ``certified`` column: ``summary["fraction"]`` with ``summary["statement"]``)."""
    cert = certify_roa(env, method, **kw)
    out = cert.to_dict()
    out.pop("counterexamples", None)
    out["classifier"] = classify(cert, roa_result)
    return out
