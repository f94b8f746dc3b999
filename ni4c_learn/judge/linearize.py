"""The one finite-difference linearisation, the one Riccati solver and the phase feed-forward.

Central differences in one batched query. `linearize` gives ``A = ∂f/∂x`` and ``B = ∂f/∂u`` of a
batched vector field at ``(x, u)``; `closed_loop_jacobian` the Jacobian of ``x ↦ f(x, π(x))``
over the error coordinates. `lqr` is python-control's LQR (the project's one Riccati solver);
`feedforward_table` solves a tracking task's reference inputs from the black box. NI4C's design
and the LQR baseline both use them. Queries through ``env.unwrapped.f`` count in its
``query_count``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ni4c_envs.env import control_env
from ni4c_learn.judge.rollout import read_only

__all__ = ["linearize", "closed_loop_jacobian", "central_points", "central_difference", "lqr",
           "phase_coordinate", "feedforward_table", "phase_lookup"]


def central_points(x: np.ndarray, cols: Sequence[int], h: np.ndarray) -> np.ndarray:
    """The central-difference stencil of every row of ``x`` (B, n): (B, 2k, n), rows ``2j`` and
    ``2j + 1`` of a block are ``x + h_j e_i`` and ``x − h_j e_i`` for ``i = cols[j]``."""
    pts = np.repeat(np.asarray(x, dtype=np.float64)[:, None, :], 2 * len(cols), axis=1)
    for k, i in enumerate(cols):
        pts[:, 2 * k, i] += h[k]
        pts[:, 2 * k + 1, i] -= h[k]
    return pts


def central_difference(out: np.ndarray, h: np.ndarray) -> np.ndarray:
    """The Jacobian from a map's outputs on a `central_points` stencil: ``out`` (…, 2k, m) gives
    (…, m, k), ``(out(x + h_j e_j) − out(x − h_j e_j)) / (2 h_j)`` (the one finite-difference
    kernel of the project)."""
    h = np.asarray(h, dtype=np.float64)
    return np.swapaxes((out[..., 0::2, :] - out[..., 1::2, :]) / (2.0 * h[:, None]), -1, -2)


def linearize(
    f: Callable[[np.ndarray, np.ndarray], np.ndarray],
    x_eq: Any,
    u_eq: Any,
    fd_step: float = 1e-5,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Central finite-difference Jacobians of ``f`` at ``(x_eq, u_eq)`` in one batched query.

    Parameters
    ----------
    f : callable
        Batched vector field ``f(x (B, nx), u (B, nu)) -> (B, nx)``.
    x_eq, u_eq : array_like
        The linearisation point.
    fd_step : float
        Relative step; coordinate ``i`` uses ``fd_step * max(1, |z_i|)``.

    Returns
    -------
    A : (nx, nx), B : (nx, nu), n_queries : int
    """
    x_eq = np.asarray(x_eq, dtype=np.float64).reshape(-1)
    u_eq = np.asarray(u_eq, dtype=np.float64).reshape(-1)
    nx, nu = x_eq.size, u_eq.size
    z = np.concatenate([x_eq, u_eq])
    h = float(fd_step) * np.maximum(1.0, np.abs(z))
    pts = central_points(z[None, :], range(nx + nu), h)[0]
    out = np.asarray(f(pts[:, :nx], pts[:, nx:]), dtype=np.float64)
    if out.shape != (2 * (nx + nu), nx):
        raise ValueError(f"f returned shape {out.shape}, expected {(2 * (nx + nu), nx)}")
    jac = central_difference(out, h)  # (nx, nx + nu)
    return jac[:, :nx].copy(), jac[:, nx:].copy(), pts.shape[0]


def closed_loop_jacobian(env: Any, policy: Callable, x: Any = None, h: float = 1e-3) -> np.ndarray:
    """Central finite-difference Jacobian of the *true* closed loop ``x ↦ f(x, π(x))`` at ``x``
    (default x_eq), over the error coordinates' rows and columns (exogenous coordinates held).

    ``h = 1e-3``: a float32 policy resolves inputs to ~1e-7, so ``h = 1e-5`` puts ~0.1 of
    rounding noise on the gains (enough to flip the sign of a small eigenvalue)."""
    base, system = control_env(env)
    x = system.x_eq.copy() if x is None else np.asarray(x, dtype=np.float64).reshape(-1)
    err = list(system.error_indices)
    hs = np.full(len(err), float(h))
    pts = central_points(x[None, :], err, hs)[0]
    u = system.clip_action(np.asarray(policy(read_only(pts)), dtype=np.float64)
                           .reshape(len(pts), -1))
    out = np.asarray(base.f(pts, u), dtype=np.float64)[:, err]
    return central_difference(out, hs)


def lqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray,
        R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(K, S)`` of the continuous LQR problem (``control.lqr``): ``u = −K x`` minimises
    ``∫ xᵀQx + uᵀRu``, ``S`` the Riccati solution. Raises what python-control raises where the
    problem has no stabilising solution."""
    import control

    K, S, _ = control.lqr(A, B, Q, R)
    return np.asarray(K, dtype=np.float64), np.asarray(S, dtype=np.float64)


def phase_coordinate(system) -> int | None:
    """The exogenous coordinate when it is the only one and an angle (a tracking task's
    reference phase), else None: where holding the error at zero needs a phase feed-forward."""
    exo = [i for i in range(system.state_dim) if i not in system.error_indices]
    return exo[0] if len(exo) == 1 and exo[0] in system.angle_indices else None


def feedforward_table(f, system, n_phase: int = 128, fd_step: float = 1e-5
                      ) -> tuple[int | None, np.ndarray | None, int]:
    """Newton solve of ``f_e(x_eq with phase φ, u) = 0`` on ``n_phase`` phases.

    ``f`` is the black box (every evaluation of a phase batch counts ``n_phase`` queries; the
    input Jacobian is a central difference). Used by NI4C's design and the LQR baseline alike.

    Returns
    -------
    index : int or None
        The phase coordinate (`phase_coordinate`); None (and no queries) when there is none.
    table : numpy.ndarray or None
        ``(n_phase, nu)`` inputs on ``linspace(-π, π, n_phase, endpoint=False)``, clipped to
        the bound (read with `phase_lookup`).
    queries : int
    """
    j = phase_coordinate(system)
    if j is None:
        return None, None, 0
    e, nu = list(system.error_indices), system.action_dim
    phases = np.linspace(-np.pi, np.pi, int(n_phase), endpoint=False)
    X = np.repeat(system.x_eq[None, :], len(phases), axis=0)
    X[:, j] = phases
    u = np.repeat(system.u_eq[None, :], len(phases), axis=0)
    h = fd_step * np.maximum(1.0, np.abs(system.u_eq))
    n_q = 0
    for _ in range(6):
        F = np.asarray(f(X, u), dtype=np.float64)[:, e]
        n_q += len(phases)
        if not np.isfinite(F).all():
            raise ValueError(
                f"{system.name}: f is not finite on the reference at some phases of coordinate "
                f"{j}; a feed-forward table needs f along the whole circle (feedforward=False "
                "turns it off)")
        if np.abs(F).max() < 1e-9:
            break
        pts = central_points(u, range(nu), h)  # (P, 2 nu, nu)
        out = np.asarray(f(np.repeat(X, 2 * nu, axis=0), pts.reshape(-1, nu)))
        Bk = central_difference(out[:, e].reshape(len(phases), 2 * nu, len(e)), h)
        n_q += 2 * nu * len(phases)
        u = u - np.einsum("pij,pj->pi", np.linalg.pinv(Bk), F)
    return j, np.clip(u, system.u_low, system.u_high), n_q


def phase_lookup(table: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """``table`` (n_phase, nu) of `feedforward_table` at phases ``phase`` (B,): periodic
    linear interpolation, (B, nu)."""
    n = table.shape[0]
    pos = (np.asarray(phase, dtype=np.float64) + np.pi) / (2.0 * np.pi) * n
    lo = np.floor(pos)
    w = (pos - lo)[:, None]
    i0 = lo.astype(np.int64) % n
    return (1.0 - w) * table[i0] + w * table[(i0 + 1) % n]
