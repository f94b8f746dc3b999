"""Sublevel sets ``{V <= c}`` of `ni4c_learn.judge.certify`: steps 1 to 4 of its docstring.

`error_domain` is the half-box of error coordinates V's level set must stay in; `Level` samples,
projects and casts rays in the level sets (and bisects each ray to its first violation);
`containment_level` is step 1 (``c_box``), `local_ball` step 2 (the inner ball of the
linearisation), `Search` steps 3 and 4 (the counterexamples that lower c).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import linalg

from ni4c_learn.judge.certify_checks import BIG, Checker, VFun, fd_jacobian
from ni4c_learn.judge.linearize import central_difference, central_points

__all__ = ["error_domain", "Level", "containment_level", "local_ball", "Search", "grid_check"]


def error_domain(s) -> np.ndarray:
    """Half-box of error coordinates about x_eq that V's level set must stay in: (2, ne)."""
    err = list(s.error_indices)
    low, high = s.state_bounds[0, err].copy(), s.state_bounds[1, err].copy()
    for k, i in enumerate(err):
        if i in s.angle_indices:
            low[k], high[k] = -np.pi + s.x_eq[i], np.pi + s.x_eq[i]
        elif not (np.isfinite(low[k]) and np.isfinite(high[k])):
            low[k], high[k] = s.roa_region[0, i], s.roa_region[1, i]
    return np.stack([low - s.x_eq[err], high - s.x_eq[err]])


class Level:
    """Sampling, projection and rays for the sublevel sets of V."""

    def __init__(self, ck: Checker, V: VFun, rng):
        self.ck, self.V, self.rng = ck, V, rng
        self.dom = error_domain(ck.sys)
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
def containment_level(lv: Level, notes: list, n_face: int = 2000) -> float:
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


def local_ball(lv: Level, n_shell: int, n_exo: int, notes: list) -> dict:
    """Step 2: the inner-ball argument on the closed loop's linearisation
    (`ni4c_learn.judge.certify`)."""
    ck, V, s = lv.ck, lv.V, lv.ck.sys
    ne, disc = lv.ne, ck.condition == "discrete"
    exo = ck.exo_sample(lv.rng, n_exo if ck.exo else 1)
    x0 = ck.embed(np.zeros((len(exo), ne)), exo)
    F = ck.loop  # the error part of the map (discrete) or field (continuous)
    F0 = F(x0)
    Js = [fd_jacobian(F, x0[j], ck.err) for j in range(len(exo))]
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
        if not rad > 1e-100:  # shrunk to nothing (or e_box was 0): no ball is admitted
            break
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
class Search:
    """Counterexamples: each found violator lowers c to the first violating level on its ray."""

    def __init__(self, lv: Level, rho_in: float, c: float):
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
            pts = central_points(x, ck.err, hs)
            gp = ck.violation(pts.reshape(-1, x.shape[1]), V).reshape(len(x), 2 * ne)
            grad = np.clip(central_difference(gp[..., None], hs)[:, 0, :], -BIG, BIG)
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
