"""Which V a certificate checks (`ni4c_learn.judge.certify.certify_roa`), and whose policy."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from scipy import linalg

from ni4c_learn.judge.certify_checks import Checker, CountedPlant, VFun, fd_jacobian
from ni4c_learn.judge.linearize import closed_loop_jacobian
from ni4c_learn.judge.linearize import lqr as lqr_solve

__all__ = ["choose_V", "policy_of", "lqr_riccati"]


def lqr_riccati(lqr: Any) -> np.ndarray:
    """The Riccati matrix S of a fitted `baselines.LQR` on its error block (``e^T S e``)."""
    S = getattr(lqr, "S", None)
    if S is not None:
        return np.asarray(S, dtype=np.float64)
    sysm = lqr.system
    e = list(sysm.error_indices)
    return lqr_solve(lqr.A[np.ix_(e, e)], lqr.B[e], sysm.Q, np.asarray(lqr.R, dtype=np.float64))[1]


def policy_of(obj: Any) -> Callable:
    """The policy of a fitted method (its ``policy``) or a bare callable."""
    pol = getattr(obj, "policy", None)
    if callable(pol):
        return pol
    if callable(obj):
        return obj
    raise ValueError("method_or_policy must be a fitted method (with .policy) or a callable")


def choose_V(env, obj, V, grad_V, ck: Checker, notes: list) -> VFun:
    """The V a certificate checks: the user's (a matrix S or a callable), the method's own
    ``lyapunov_function()``, an LQR's Riccati quadratic, else a quadratic fitted to the closed
    loop's linearisation (its Lyapunov equation); ``notes`` gains why where V certifies nothing."""
    s = ck.sys
    if V is not None:
        arr = None if callable(V) else np.asarray(V, dtype=np.float64)
        if arr is not None:
            return VFun(s, S=arr, source="user quadratic e^T S e")
        return VFun(s, fn=V, grad=grad_V, source="user callable")
    lf = getattr(obj, "lyapunov_function", None)
    if lf is not None:
        try:  # a method returning V, or V itself as an attribute
            fn = lf()
        except TypeError:
            fn = lf
        S = getattr(fn, "S", None)
        if S is not None:
            return VFun(s, S=S, source="method's lyapunov_function() (quadratic)")
        return VFun(s, fn=fn, source="method's lyapunov_function()")
    if all(hasattr(obj, a) for a in ("A", "B", "K", "R")) and getattr(obj, "K", None) is not None:
        return VFun(s, S=lqr_riccati(obj), source="LQR Riccati e^T S e")
    if type(obj).__name__ == "NI4C":
        notes.append("NI4C exposes no lyapunov_function(): V falls back to the system's e^T Q e")
        return VFun(s, S=s.Q, source="system e^T Q e (NI4C fallback)")
    # any other policy: a quadratic fitted to its closed loop
    if ck.condition == "continuous":
        base = ck.base
        if not hasattr(base, "system"):  # a bare ControlSystem
            base = CountedPlant(s)
        q0 = int(getattr(base, "query_count", 0))
        A = closed_loop_jacobian(base, ck.policy)
        ck.queries += int(getattr(base, "query_count", q0)) - q0
        eig, fit = np.linalg.eigvals(A), "continuous"
        ok = bool(np.all(eig.real < 0))
        P = linalg.solve_continuous_lyapunov(A.T, -s.Q) if ok else None
    else:
        J = fd_jacobian(ck.loop, s.x_eq, ck.err)  # of the one-step map x -> step(x, pi(x))
        eig, fit = np.linalg.eigvals(J), "discrete"
        ok = bool(np.all(np.abs(eig) < 1))
        P = linalg.solve_discrete_lyapunov(J.T, s.Q * s.dt) if ok else None
    if not ok or np.linalg.eigvalsh(0.5 * (P + P.T)).min() <= 0:
        notes.append(f"closed-loop linearisation not stable ({fit}, eigenvalues "
                     f"{np.round(eig, 4).tolist()}): certifies nothing")
        return VFun(s, S=s.Q, source=f"fitted quadratic ({fit} Lyapunov): unstable, none")
    return VFun(s, S=P, source=f"quadratic fitted to the closed loop ({fit} Lyapunov eq.)")
