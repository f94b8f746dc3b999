"""The one finite-difference linearisation: of the black box (LQR, NI4C) and of a closed loop.

Central differences in one batched query. `linearize` gives ``A = ∂f/∂x`` and ``B = ∂f/∂u`` of a
batched vector field at ``(x, u)``; `closed_loop_jacobian` the Jacobian of ``x ↦ f(x, π(x))``
over the error coordinates. Queries through ``env.unwrapped.f`` count in its ``query_count``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["linearize", "closed_loop_jacobian"]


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
    pts = np.repeat(z[None, :], 2 * (nx + nu), axis=0)
    for i in range(nx + nu):
        pts[2 * i, i] += h[i]
        pts[2 * i + 1, i] -= h[i]
    out = np.asarray(f(pts[:, :nx], pts[:, nx:]), dtype=np.float64)
    if out.shape != (2 * (nx + nu), nx):
        raise ValueError(f"f returned shape {out.shape}, expected {(2 * (nx + nu), nx)}")
    jac = ((out[0::2] - out[1::2]) / (2.0 * h[:, None])).T  # (nx, nx + nu)
    return jac[:, :nx].copy(), jac[:, nx:].copy(), pts.shape[0]


def closed_loop_jacobian(env: Any, policy: Callable, x: Any = None, h: float = 1e-3) -> np.ndarray:
    """Central finite-difference Jacobian of the *true* closed loop ``x ↦ f(x, π(x))`` at ``x``
    (default x_eq), over the error coordinates' rows and columns (exogenous coordinates held).

    ``h = 1e-3``: a float32 policy resolves inputs to ~1e-7, so ``h = 1e-5`` puts ~0.1 of
    rounding noise on the gains (enough to flip the sign of a small eigenvalue)."""
    base = getattr(env, "unwrapped", env)
    system = getattr(base, "system", None)
    if system is None or not hasattr(base, "f"):
        raise ValueError("env must be an ni4c ControlEnv (env.unwrapped.system and .f)")
    x = system.x_eq.copy() if x is None else np.asarray(x, dtype=np.float64).reshape(-1)
    err = list(system.error_indices)
    pts = np.repeat(x[None, :], 2 * len(err), axis=0)
    for k, i in enumerate(err):
        pts[2 * k, i] += h
        pts[2 * k + 1, i] -= h
    u = system.clip_action(np.asarray(policy(pts), dtype=np.float64).reshape(len(pts), -1))
    out = np.asarray(base.f(pts, u), dtype=np.float64)[:, err]
    return ((out[0::2] - out[1::2]) / (2.0 * h)).T
