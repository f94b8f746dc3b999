"""The one batched closed-loop simulator: every ROA estimate, MC-dropout study and response uses it.

``rollout(system, policy, x0, n_steps)`` advances all starts at once with `ControlSystem.step`
(classical RK4 over ``system.dt``, the policy's action clipped to the bound and held over the
step, angles wrapped) and applies the ROA rule's bookkeeping (`ni4c_learn.judge.roa` documents
the rule):

* a row **fails** the step its state leaves X (``"left_X"``) or becomes NaN/inf
  (``"non_finite"``), or when the policy returns a NaN/inf action for it
  (``"non_finite_action"``); a failed row is frozen and dropped from the integrated batch;
* for the others ``V̄ ← s·V̄ + (1 − s)·V(x)`` after every step (``V̄`` starts at ``v_init``);
  after ``n_steps`` a row with ``V̄ > v_threshold`` fails as ``"not_converged"``.

``exempt`` leaves coordinates out of V (their error counted as 0) for the verdict; each entry of
``also_exempt`` keeps one more V̄ on the same trajectories (``Rollout.v_bar_also``), so another
convergence rule (a looser threshold, a pole-only test) is a re-judgement, not a second run.

The policy is called as ``policy(x)`` on the active rows, or as ``policy(x, rows)`` with
``rows_arg=True`` (``rows`` = the original indices of those rows), which is how a policy with one
dropout mask per row (`ni4c_learn.studies.failure_probability`) knows which mask each row uses.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ni4c_envs.system import ControlSystem

__all__ = ["Rollout", "rollout", "closed_loop", "read_only", "FAIL_REASONS", "TINY"]

TINY = 1e-30  # policy inputs below this magnitude are passed as exact zeros

FAIL_REASONS = ("", "left_X", "non_finite", "non_finite_action", "not_converged")


@dataclass
class Rollout:
    """Outcome of `rollout`, one entry per start.

    Attributes
    ----------
    reason : numpy.ndarray of int8, shape (N,)
        Index into `FAIL_REASONS` (0: success).
    steps_to_fail : numpy.ndarray of int, shape (N,)
        Step on which a row failed mid-run (1-based; 0: the start was outside X or its first
        action was non-finite); -1 if it never failed mid-run.
    v_bar : numpy.ndarray, shape (N,)
        Final running-average energy (NaN for rows that failed mid-run).
    x_final : numpy.ndarray, shape (N, nx)
        Last state integrated (the state that left X for ``"left_X"`` rows).
    n_steps : int
    plant_steps : int
        Closed-loop steps integrated over all rows (simulated true-plant samples).
    states, actions : numpy.ndarray or None
        With ``record=True``: ``(n_steps + 1, N, nx)`` states (NaN once a row has failed, its
        failing state excluded) and ``(n_steps, N, nu)`` clipped actions (NaN after failure).
    v_bar_also : list of numpy.ndarray
        One final V̄ (N,) per ``also_exempt`` set, averaged like ``v_bar`` (NaN where it is).
    """

    reason: np.ndarray
    steps_to_fail: np.ndarray
    v_bar: np.ndarray
    x_final: np.ndarray
    n_steps: int
    plant_steps: int
    states: np.ndarray | None = None
    actions: np.ndarray | None = None
    v_bar_also: list = field(default_factory=list)

    @property
    def success(self) -> np.ndarray:
        return self.reason == 0


def read_only(x: np.ndarray) -> np.ndarray:
    """A read-only float64 copy of ``x``: what a policy is handed, so that no policy can change
    the state the judge integrates (writing to it raises)."""
    seen = np.array(x, dtype=np.float64)
    seen.flags.writeable = False
    return seen


def _actions(policy: Callable, x: np.ndarray, rows: np.ndarray | None, nu: int) -> np.ndarray:
    """Query the policy on a (B, nx) batch and validate its output as (B, nu) float64."""
    u = policy(x) if rows is None else policy(x, rows)
    if hasattr(u, "detach"):  # a torch tensor
        u = u.detach().cpu().numpy()
    u = np.asarray(u, dtype=np.float64)
    b = x.shape[0]
    if u.shape != (b, nu):
        if nu == 1 and u.shape == (b,):
            u = u[:, None]
        else:
            raise ValueError(
                f"policy must return actions of shape ({b}, {nu}) for states of shape {x.shape}, "
                f"got {u.shape}"
            )
    return u


def closed_loop(x: Any, n_steps: int, act: Callable, step: Callable,
                after: Callable | None = None) -> Any:
    """The one fixed-step closed-loop loop (numpy or torch): for k = 1 … ``n_steps``,
    ``x, u = act(k, x)`` (the policy, and whatever a use does before the step: validation,
    dropping rows, truncating gradients), ``x = step(x, u)`` (one step of a plant), then
    ``x = after(k, x, u)`` (a use's bookkeeping: the X check, V̄, costs; it may drop rows).
    Stops early once no row is left; returns the last ``x``."""
    for k in range(1, int(n_steps) + 1):
        if len(x) == 0:
            break
        x, u = act(k, x)
        if len(x) == 0:
            break
        x = step(x, u)
        if after is not None:
            x = after(k, x, u)
    return x


def rollout(
    system: ControlSystem,
    policy: Callable,
    x0: np.ndarray,
    n_steps: int,
    v_threshold: float = 1e-3,
    v_init: float = 100.0,
    smoothing: float = 0.9,
    rows_arg: bool = False,
    record: bool = False,
    exempt: Sequence[int] = (),
    also_exempt: Sequence[Sequence[int]] = (),
    settle: float | None = None,
) -> Rollout:
    """Simulate ``dx/dt = f(x, policy(x))`` from every row of ``x0`` for ``n_steps`` steps.

    Parameters
    ----------
    system : ControlSystem
        The true plant (``system.step`` is called directly: no black-box queries are counted;
        the returned ``plant_steps`` says how many closed-loop steps were simulated).
    policy : callable
        ``policy(x) -> u`` (or ``policy(x, rows)`` with ``rows_arg``) on float64 ``(B, nx)``
        states, ``(B, nu)`` (or ``(B,)`` for ``nu == 1``) actions in physical units; states
        with ``|x_i| < 1e-30`` are passed as exact zeros (see `ni4c_learn.judge.roa.estimate_roa`).
    x0 : numpy.ndarray, shape (N, nx)
        Finite starts (angles already wrapped).
    n_steps : int
    v_threshold, v_init, smoothing : float
        The energy test.
    rows_arg : bool
        Pass the original row indices of the active rows as the policy's second argument.
    record : bool
        Keep every state and action (memory ``N·n_steps·(nx + nu)`` floats: for a few starts).
    exempt : sequence of int
        Coordinates left out of the energy of the verdict (see `energy_function`).
    also_exempt : sequence of sequences of int
        Further exempt sets whose V̄ is kept too (``Rollout.v_bar_also``; ``()`` = full V).
    settle : float, optional
        Judge a row converged once both V̄ and V(x) are at most ``settle · v_threshold`` and stop
        integrating it (its ``v_bar`` is the V̄ of that step). An approximate verdict that saves
        the steps spent at rest, for comparisons on a learned model; None (the ROA rule) runs
        every row to the end. Not with ``also_exempt`` or ``record``.

    Returns
    -------
    Rollout
    """
    nx, nu = system.state_dim, system.action_dim
    if settle is not None and (also_exempt or record or not 0.0 < float(settle) <= 1.0):
        raise ValueError("settle must be in (0, 1] and cannot be combined with also_exempt "
                         f"or record, got settle={settle}")
    starts = np.asarray(x0, dtype=np.float64)
    N = starts.shape[0]
    reason = np.zeros(N, dtype=np.int8)
    steps_to_fail = np.full(N, -1, dtype=np.int64)
    v_bar_out = np.full(N, np.nan)
    x_final = starts.copy()
    states = actions = None
    if record:
        states = np.full((n_steps + 1, N, nx), np.nan)
        actions = np.full((n_steps, N, nu), np.nan)

    inside0 = system.in_bounds(starts) if N else np.zeros(0, dtype=bool)
    reason[~inside0] = 1
    steps_to_fail[~inside0] = 0
    idx = np.flatnonzero(inside0)
    x = starts[idx].copy()
    if record:
        states[0, idx] = x
    v_bar = np.full(idx.size, float(v_init))
    s, one_minus_s = float(smoothing), 1.0 - float(smoothing)
    in_x = bounds_checker(system)
    energy = energy_function(system, exempt)
    extra = [energy_function(system, ex) for ex in also_exempt]
    v_also = [v_bar.copy() for _ in extra]
    ones_x, ones_u = np.ones(nx), np.ones(nu)
    live = {"idx": idx, "v_bar": v_bar, "v_also": v_also, "plant_steps": 0}

    def keep_rows(keep: np.ndarray, x: np.ndarray, *more: np.ndarray) -> tuple:
        live["idx"], live["v_bar"] = live["idx"][keep], live["v_bar"][keep]
        live["v_also"] = [v[keep] for v in live["v_also"]]
        return (x[keep], *(m[keep] for m in more))

    def act(k: int, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        idx = live["idx"]
        tiny = np.abs(x) < TINY  # float32 nets slow ~100x on denormals
        seen = read_only(np.where(tiny, 0.0, x)) if tiny.any() else read_only(x)
        u = _actions(policy, seen, idx if rows_arg else None, nu)
        if not np.isfinite(u @ ones_u).all():
            bad_u = ~np.isfinite(u).all(axis=1)
            reason[idx[bad_u]] = 3
            steps_to_fail[idx[bad_u]] = k - 1
            x_final[idx[bad_u]] = x[bad_u]
            x, u = keep_rows(~bad_u, x, u)
        np.clip(u, system.u_low, system.u_high, out=u)
        return x, u

    def after(k: int, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        idx = live["idx"]
        live["plant_steps"] += idx.size
        if record:
            actions[k - 1, idx] = u
        ok = in_x(x)
        maybe_inf = ~np.isfinite(x @ ones_x)  # cheap filter; exact test on flagged rows only
        if maybe_inf.any():
            flagged = np.flatnonzero(maybe_inf)
            nonfinite = flagged[~np.isfinite(x[flagged]).all(axis=1)]
            ok[nonfinite] = False
        else:
            nonfinite = np.empty(0, dtype=np.int64)
        if not ok.all():
            failed = ~ok
            reason[idx[failed]] = 1
            reason[idx[nonfinite]] = 2
            steps_to_fail[idx[failed]] = k
            x_final[idx[failed]] = x[failed]
            (x,) = keep_rows(ok, x)
            idx = live["idx"]
        if record:
            states[k, idx] = x
        v_bar = live["v_bar"]
        v_bar *= s
        v_now = energy(x)
        v_bar += one_minus_s * v_now
        if settle is not None:
            rest = (v_bar <= settle * v_threshold) & (v_now <= settle * v_threshold)
            if rest.any():
                x_final[idx[rest]], v_bar_out[idx[rest]] = x[rest], v_bar[rest]
                (x,) = keep_rows(~rest, x)
        for v, en in zip(live["v_also"], extra, strict=True):
            v *= s
            v += one_minus_s * en(x)
        return x

    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        x = closed_loop(x, int(n_steps), act, system.step, after)
    idx, v_bar, v_also, plant_steps = (live[k] for k in ("idx", "v_bar", "v_also",
                                                          "plant_steps"))
    x_final[idx] = x
    v_bar_out[idx] = v_bar
    reason[idx[~(v_bar <= v_threshold)]] = 4
    also_out = []
    for v in v_also:
        full = np.full(N, np.nan)
        full[idx] = v
        also_out.append(full)
    return Rollout(reason, steps_to_fail, v_bar_out, x_final, int(n_steps), plant_steps,
                   states, actions, also_out)


def bounds_checker(system: ControlSystem) -> Callable[[np.ndarray], np.ndarray]:
    """A fast ``x in X`` test on finite values: per bounded column, angle columns exempt.

    Same verdict as ``system.in_bounds`` for finite rows (NaN rows also fail; infinities are
    caught separately by the caller).
    """
    low, high = system.state_bounds
    cols = [
        (j, low[j], high[j])
        for j in range(system.state_dim)
        if j not in system.angle_indices and (np.isfinite(low[j]) or np.isfinite(high[j]))
    ]

    def check(x: np.ndarray) -> np.ndarray:
        ok = np.ones(x.shape[0], dtype=bool)
        for j, lo, hi in cols:
            col = x[:, j]
            ok &= col >= lo
            ok &= col <= hi
        return ok

    return check


def energy_function(system: ControlSystem,
                    exempt: Sequence[int] = ()) -> Callable[[np.ndarray], np.ndarray]:
    """``system.lyapunov`` for wrapped states, with the copies skipped where they are no-ops.

    ``exempt`` (state indices): those coordinates' errors count as 0, i.e. ``e_S^T Q_SS e_S``
    over the kept error coordinates S (the rule variants of ``ControlSystem.roa_exempt``).
    """
    ex = sorted({int(i) for i in exempt})
    err = list(system.error_indices)
    if any(i not in err for i in ex) or set(ex) >= set(err):
        raise ValueError(f"exempt must be a proper subset of the error coordinates {err}, "
                         f"got {list(exempt)}")
    ang = set(system.angle_indices) & set(err)
    if any(system.x_eq[i] != 0.0 for i in ang):  # angle errors need re-wrapping
        if not ex:
            return system.lyapunov
        x_eq_ex = system.x_eq[ex]

        def energy_wrapped(x: np.ndarray) -> np.ndarray:
            xx = x.copy()
            xx[:, ex] = x_eq_ex  # zero error on the exempt coordinates
            return system.lyapunov(xx)

        return energy_wrapped
    keep = [k for k, i in enumerate(err) if i not in ex]
    err = [err[k] for k in keep]
    full = err == list(range(system.state_dim))
    x_eq = system.x_eq[err]
    Q = system.Q[np.ix_(keep, keep)]
    shift = bool(np.any(x_eq != 0.0))
    diag = np.diag(Q).copy() if np.allclose(Q, np.diag(np.diag(Q))) else None

    def energy(x: np.ndarray) -> np.ndarray:
        e = x if full else x[:, err]
        if shift:
            e = e - x_eq
        if diag is not None:
            return (e * e) @ diag
        return np.einsum("ij,ij->i", e @ Q, e)

    return energy


def wrap_starts(system: ControlSystem, x0: Sequence) -> np.ndarray:
    """``x0`` as a float64 (N, nx) copy with the angle coordinates wrapped to [-pi, pi)."""
    from ni4c_envs.system import wrap_angles

    return wrap_angles(np.array(x0, dtype=np.float64, ndmin=2), system.angle_indices)
