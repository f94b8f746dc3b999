"""Batched region-of-attraction (ROA) estimator: one rule for every method, on the true plant.

``estimate_roa(env, policy)`` simulates the closed loop ``dx/dt = f(x, policy(x))`` from many
starts at once (one ``(B, nx)`` array, no per-trajectory loop, no per-trajectory ODE solver) and
classifies each start as inside or outside the ROA of ``policy``.

The rule (paper sec. IV-A, "Verification of the learned controller"; the original code's check):

1. Every step the policy is queried on the current states (coordinates below 1e-30 in magnitude
   passed as 0, see `estimate_roa`); its action is clipped to the actuator bound
   ``[u_low, u_high]`` and held over the step (zero-order hold).
2. The state is advanced by one classical RK4 step of length ``system.dt`` (`ControlSystem.step`,
   which also wraps the angle coordinates to [-pi, pi)).
3. A start **fails** on the step its state leaves X (``system.in_bounds``; angle coordinates are
   exempt) -- reason ``"left_X"`` -- or becomes NaN/inf -- ``"non_finite"`` -- or the policy returns
   a NaN/inf action for it -- ``"non_finite_action"``. A failed start is frozen (its row is dropped
   from the integrated batch, so the cost shrinks as starts fail).
4. For the others a running average of the Lyapunov energy ``V(x) = e^T Q e``
   (`ControlSystem.lyapunov`, error coordinates) is kept: ``Vbar <- s * Vbar + (1 - s) * V(x_k)``
   after every step ``k``, with ``Vbar`` started at ``v_init`` (100) and ``s = smoothing`` (0.9).
   A start **succeeds** if after ``round(horizon / dt)`` steps ``Vbar <= v_threshold`` (1e-3);
   otherwise it fails with reason ``"not_converged"``.

The fraction of successes is reported with its Wilson 95% interval, and split into starts
inside / outside the system's ``train_region``.

Variants of step 4 (documented rule options, the same trajectories): ``exempt`` leaves state
coordinates out of V (their error counts as 0; a name looks the set up in the plant's
``ControlSystem.roa_exempt``, e.g. the cart-pole's ``"pole_only"`` = cart position and velocity);
the failure tests of step 3 are unchanged. ``also_exempt`` keeps the V̄ of further exempt sets on
the same run, and `ROAResult.judge` re-judges the trajectories under another threshold or exempt
set without simulating again (V̄ does not depend on the threshold).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ni4c_envs.env import control_env
from ni4c_envs.system import ControlSystem, wrap_angles
from ni4c_learn.judge.roa_result import ROAResult, wilson_interval
from ni4c_learn.judge.rollout import FAIL_REASONS, rollout

__all__ = ["ROAResult", "estimate_roa", "wilson_interval", "slice_grid"]

Policy = Callable[[np.ndarray], Any]


def slice_grid(
    system: ControlSystem,
    slice: Sequence[int],
    grid: int | Sequence[int] = 101,
    region: str = "roa",
) -> tuple[np.ndarray, tuple[int, int]]:
    """Starts on a 2-D grid over coordinates ``slice = (i, j)`` of ``system.region(region)``.

    The other coordinates sit at ``x_eq``. Points are ordered as ``np.meshgrid(..., indexing="ij")``
    so ``success.reshape(shape)[a, b]`` is the point (``grid_i[a]``, ``grid_j[b]``).

    Returns
    -------
    x0 : numpy.ndarray, shape (gi * gj, nx)
    shape : tuple of int
        ``(gi, gj)``.
    """
    if len(slice) != 2:
        raise ValueError(f"slice must be a pair of coordinate indices (i, j), got {slice!r}")
    i, j = (int(s) for s in slice)
    nx = system.state_dim
    if not (0 <= i < nx and 0 <= j < nx) or i == j:
        raise ValueError(f"slice must be two different indices in [0, {nx}), got {slice!r}")
    gi, gj = (int(grid), int(grid)) if np.ndim(grid) == 0 else (int(grid[0]), int(grid[1]))
    if gi < 1 or gj < 1:
        raise ValueError(f"grid must be >= 1 points per axis, got {grid!r}")
    box = system.region(region)
    ai = np.linspace(box[0, i], box[1, i], gi)
    aj = np.linspace(box[0, j], box[1, j], gj)
    mi, mj = np.meshgrid(ai, aj, indexing="ij")
    x0 = np.repeat(system.x_eq[None, :], gi * gj, axis=0)
    x0[:, i] = mi.ravel()
    x0[:, j] = mj.ravel()
    return x0, (gi, gj)



def estimate_roa(
    env: Any,
    policy: Policy,
    n: int = 10_000,
    seed: int = 0,
    horizon: float = 20.0,
    slice: Sequence[int] | None = None,
    grid: int | Sequence[int] = 101,
    v_threshold: float = 1e-3,
    v_init: float = 100.0,
    smoothing: float = 0.9,
    region: str = "roa",
    x0: Any = None,
    exempt: str | Sequence[int] = (),
    also_exempt: Any = (),
) -> ROAResult:
    """Estimate the region of attraction of ``policy`` on the true plant, all starts at once.

    Rule: batched RK4 with step ``system.dt`` (`ControlSystem.step`), the policy's action clipped
    to ``[u_low, u_high]`` and held over each step, angles wrapped after each step. A start fails
    the step its state leaves X (``"left_X"``) or becomes non-finite (``"non_finite"``), or when
    the policy returns NaN/inf for it (``"non_finite_action"``); failed starts stop being
    integrated. For the rest, ``Vbar <- smoothing * Vbar + (1 - smoothing) * V(x)`` after every
    step (``Vbar`` starts at ``v_init``, ``V = system.lyapunov``, i.e. ``e^T Q e`` over the error
    coordinates, so tracking tasks are judged on their error). A start succeeds if
    ``Vbar <= v_threshold`` after ``round(horizon / dt)`` steps, else ``"not_converged"``.

    Parameters
    ----------
    env : gymnasium.Env or ControlSystem
        The plant; a gym env is used only through ``env.unwrapped.system`` (the simulation calls
        the true vector field directly and does not count black-box queries).
    policy : callable
        ``policy(x) -> u`` with ``x`` a read-only float64 ``(B, nx)`` copy of the states and ``u`` a
        ``(B, nu)`` array (or ``(B,)`` when ``nu == 1``; torch tensors are accepted) in physical
        units. Coordinates with ``|x_i| < 1e-30`` reach the policy as exact zeros: converged
        states decay to ~1e-40, float32 networks would compute on denormals (two orders of
        magnitude slower), and no policy can tell the difference. The integrated state is exact.
    n : int
        Number of uniform starts in ``system.region(region)`` (ignored with ``slice`` or ``x0``).
    seed : int
        Seed of the start sample (``numpy.random.default_rng(seed)``).
    horizon : float
        Simulated time in seconds.
    slice : pair of int, optional
        Use a 2-D grid over these two coordinates of the region instead (others at ``x_eq``).
    grid : int or pair of int
        Points per axis of the slice grid.
    v_threshold, v_init, smoothing : float
        The energy test (see above).
    region : {"roa", "train", "X"}
        Box the uniform sample or the slice grid covers.
    x0 : array_like, shape (N, nx), optional
        Explicit starts (angle coordinates are wrapped).
    exempt : str or sequence of int
        Coordinates left out of the convergence test (their error counts as 0 in V; a proper
        subset of the error coordinates), or a name of ``system.roa_exempt``. Default: none
        (the paper's rule). Leaving X still fails.
    also_exempt : sequence of str or mapping of str to sequence of int
        Further exempt sets (names of ``system.roa_exempt``, or ``{name: indices}``; ``"full"``
        is the whole V) whose V̄ is kept on the same trajectories for `ROAResult.judge`.

    Returns
    -------
    ROAResult

    Raises
    ------
    ValueError
        Bad arguments, non-finite ``x0``, or a policy output of the wrong shape.
    """
    t_start = time.perf_counter()
    _, system = control_env(env, need_f=False)
    nx = system.state_dim
    if not (math.isfinite(horizon) and horizon > 0):
        raise ValueError(f"horizon must be a positive number of seconds, got {horizon}")
    if not 0.0 <= smoothing < 1.0:
        raise ValueError(f"smoothing must lie in [0, 1), got {smoothing}")
    if not (math.isfinite(v_threshold) and v_threshold > 0):
        raise ValueError(f"v_threshold must be > 0, got {v_threshold}")
    if not callable(policy):
        raise ValueError("policy must be callable as policy(x: (B, nx)) -> (B, nu)")
    system.region(region)  # validates the name

    grid_shape = None
    if x0 is not None:
        if slice is not None:
            raise ValueError("pass either x0 or slice, not both")
        starts = np.array(x0, dtype=np.float64)
        if starts.ndim == 1 and nx == 1:
            starts = starts[:, None]
        if starts.ndim != 2 or starts.shape[1] != nx or starts.shape[0] < 1:
            raise ValueError(f"x0 must have shape (N, {nx}) with N >= 1, got {np.shape(x0)}")
        if not np.isfinite(starts).all():
            raise ValueError("x0 contains NaN or inf")
        wrap_angles(starts, system.angle_indices)  # like every state of the rollout
        source = "x0"
    elif slice is not None:
        starts, grid_shape = slice_grid(system, slice, grid, region)
        source = "slice"
    else:
        if int(n) < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        starts = system.sample(np.random.default_rng(seed), int(n), region)
        source = "uniform"

    ex = _exempt_set(system, exempt)
    also = _also_sets(system, also_exempt)
    N = starts.shape[0]
    n_steps = max(1, int(round(horizon / system.dt)))
    run = rollout(system, policy, starts, n_steps, v_threshold=v_threshold, v_init=v_init,
                  smoothing=smoothing, exempt=ex, also_exempt=list(also.values()))
    reason, success = run.reason, run.success

    inside_train = _in_box(starts, system.train_region, system.angle_indices)
    k_all = int(success.sum())
    k_in, n_in = int(success[inside_train].sum()), int(inside_train.sum())
    k_out, n_out = k_all - k_in, N - n_in
    settings = {
        "source": source,
        "seed": int(seed) if source == "uniform" else None,
        "region": region,
        "slice": None if slice is None else [int(v) for v in slice],
        "dt": system.dt,
        "v_threshold": float(v_threshold),
        "v_init": float(v_init),
        "smoothing": float(smoothing),
        "integrator": "rk4",
        "system": system.name,
        "exempt": list(ex),
    }
    return ROAResult(
        fraction=k_all / N,
        ci95=wilson_interval(k_all, N),
        success=success,
        x0=starts,
        fail_reason=np.array(FAIL_REASONS, dtype=object)[reason].astype(str),
        steps_to_fail=run.steps_to_fail,
        v_bar=run.v_bar,
        inside_train=inside_train,
        fraction_inside_train=k_in / n_in if n_in else math.nan,
        ci95_inside_train=wilson_interval(k_in, n_in),
        n_inside_train=n_in,
        fraction_outside_train=k_out / n_out if n_out else math.nan,
        ci95_outside_train=wilson_interval(k_out, n_out),
        n_outside_train=n_out,
        n=N,
        n_success=k_all,
        horizon=n_steps * system.dt,
        n_steps=n_steps,
        settings=settings,
        seconds=time.perf_counter() - t_start,
        grid_shape=grid_shape,
        v_bar_exempt=dict(zip(also, run.v_bar_also, strict=True)),
        exempt_sets=also,
    )


def _exempt_set(system: ControlSystem, exempt: Any) -> tuple[int, ...]:
    """An ``exempt`` argument as sorted state indices (a name is looked up in ``roa_exempt``)."""
    if isinstance(exempt, str):
        if exempt == "full":
            return ()
        if exempt not in system.roa_exempt:
            raise ValueError(f"{system.name} names no ROA rule variant {exempt!r} (its "
                             f"roa_exempt: {sorted(system.roa_exempt)})")
        return tuple(system.roa_exempt[exempt])
    ids = tuple(sorted({int(i) for i in exempt}))
    err = set(system.error_indices)
    if any(i not in err for i in ids) or (ids and set(ids) >= err):
        raise ValueError(f"exempt must be a proper subset of the error coordinates "
                         f"{system.error_indices}, got {exempt!r}")
    return ids


def _also_sets(system: ControlSystem, also: Any) -> dict[str, tuple[int, ...]]:
    if isinstance(also, str):
        raise ValueError("also_exempt must be a sequence of names or a mapping, not a str")
    if hasattr(also, "items"):
        return {str(k): _exempt_set(system, v) for k, v in also.items()}
    return {str(k): _exempt_set(system, k) for k in also}


def _in_box(x: np.ndarray, box: np.ndarray, angle_indices: Sequence[int]) -> np.ndarray:
    """Boolean (N,): ``x`` inside ``box`` (closed)."""
    del angle_indices  # boxes are already clipped to [-pi, pi] in angle coordinates
    return ((x >= box[0]) & (x <= box[1])).all(axis=1)
