"""How much of the vehicle's ROA box ANY steering can keep inside X: a certified upper bound.

``VehiclePath-v0`` (`ni4c_envs.vehicle`) is judged by the ROA rule: a start fails on the step
its state leaves ``X = {|d_e| <= 3, |theta_e| <= pi/2}``. Near ``|d_e| = 3`` with the vehicle
heading outward, the bounded steering (``|delta| <= steer_max``, a minimum turning radius) cannot
always turn it back in time: such a start leaves X under *every* admissible input sequence, so
no controller (state feedback or not) can count it as a success. This script proves that start
by start, on the plant's own discrete-time map, and so bounds every controller's ROA fraction.

The argument (interval reachability)
    Let ``B_0 = {x0}``. If every state reachable in ``k`` steps that is still inside X lies in
    the box ``B_k``, every state reachable in ``k + 1`` steps lies in ``F(B_k, U)``, with ``F``
    one RK4 step of length dt with the input held (`ni4c_envs.system.rk4_step`, what
    `ControlSystem.step` computes) and ``U = [-steer_max, steer_max]`` (the rule clips every
    action to it). We cut ``B_k`` into sub-boxes and ``U`` into pieces, enclose the image of
    each pair by the RK4 formula in interval arithmetic (each stage may even take its own input:
    a relaxation), pad the hull outward by ``pad`` and intersect it with X: that is ``B_{k+1}``.
    If some ``B_k`` clears X by more than ``margin`` (e.g. ``lower(d_e) > 3 + margin``), every
    trajectory has failed by step ``k``: the start is **provably lost**. A start still undecided
    after ``n_steps`` steps counts as a possible success, so the bound stays valid whatever
    ``n_steps`` is (3 s, well inside the rule's horizon; every proof of the record ends by ~1.1 s).

Why it is conservative
    * Interval arithmetic encloses the exact range of every operation (``sin``/``cos`` ranges
      are exact, division only by ``1 - kappa d_e > 0``), so ``B_k`` over-approximates the set.
    * Floating point: the interval bounds and the plant's own float step round at ~1e-15 per
      step; ``pad = 1e-12`` per step and ``margin = 1e-9`` cover that by orders of magnitude.
    * It can only err towards "undecided". On the straight path the lower corner of ``B_k`` is
      the trajectory under full steer towards the path (the stage angles and rates all increase
      with the input), so the proof is tight there and agrees with the minimum turning radius
      ``R = L / sin(steer_max)``: in continuous time a start is lost iff ``|theta_e| >
      steer_max`` and ``sign(theta_e) d_e + R (1 - cos(|theta_e| - steer_max)) > 3``. On the
      curved path a box cannot tie the path term ``1/(1 - kappa d_e)`` to the heading, so a few
      starts that full steer does not save stay undecided.

A first pass with few splits runs on every start, a finer one on the undecided starts whose box
came close to clearing X. The record is read only to report on its union's misses (a recorded
success on a "provably lost" start is an error). Writes, per path, ``n_starts``,
``provably_lost``, ``upper_bound = 1 - provably_lost / n``, ``union_of_recorded``,
``union_misses`` (and how many are lost / undecided), the parameters and the seconds, to
``benchmarks/results/paper/vehicle_limit.json`` (atomic)::

    python -m benchmarks.experiments.vehicle_limit [--record benchmarks/results/paper] [--out FILE]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from benchmarks.experiments.union_bound import RESULTS, cell_successes

PATHS = {"VehiclePath-v0": {}, "VehiclePath-v0_curvature=0.1": {"curvature": 0.1}}
N_STEPS = 300  # 3 s: every provably lost start of the record is decided within ~1.1 s
PAD = 1e-12  # outward padding of every box bound per step (float rounding, ~1e-15 per step)
MARGIN = 1e-9  # a box counts as outside X only if it clears X's bound by more than this
COARSE, FINE = (1, 1, 4), (1, 8, 16)  # (n_d, n_theta, n_u) splits of the two passes of `limit`
NEAR = 0.1  # the fine pass retries the undecided starts whose coarse box came this close

Interval = tuple[np.ndarray, np.ndarray]


def _add(a: Interval, b: Interval) -> Interval:
    return a[0] + b[0], a[1] + b[1]


def _scale(c: float, a: Interval) -> Interval:
    return (c * a[0], c * a[1]) if c >= 0 else (c * a[1], c * a[0])


def _mul(a: Interval, b: Interval) -> Interval:
    p = np.stack([a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1]])
    return p.min(axis=0), p.max(axis=0)


def _sin(a: Interval) -> Interval:
    """Exact range of ``sin`` over ``[lo, hi]`` (elementwise)."""
    lo, hi = a
    s_lo, s_hi = np.minimum(np.sin(lo), np.sin(hi)), np.maximum(np.sin(lo), np.sin(hi))
    two_pi = 2.0 * np.pi
    peak = np.pi / 2 + two_pi * np.ceil((lo - np.pi / 2) / two_pi)  # first max of sin >= lo
    trough = -np.pi / 2 + two_pi * np.ceil((lo + np.pi / 2) / two_pi)  # first min of sin >= lo
    wide = hi - lo >= two_pi
    return np.where(wide | (trough <= hi), -1.0, s_lo), np.where(wide | (peak <= hi), 1.0, s_hi)


def _field(p: dict, d: Interval, th: Interval, u: Interval) -> tuple[Interval, Interval]:
    """Interval enclosure of ``f`` (`make_vehicle_path_system`) over a box of states and inputs."""
    v, L, kappa = p["speed"], p["wheelbase"], p["curvature"]
    a = _add(th, u)  # theta_e + delta
    d_dot = _scale(v, _sin(a))
    turn = _scale(v / L, (np.sin(u[0]), np.sin(u[1])))  # sin is increasing on |delta| < pi/2
    if kappa == 0.0:
        return d_dot, turn
    den = _add((1.0, 1.0), _scale(-kappa, d))  # 1 - kappa d_e
    if not np.all(den[0] > 0):
        raise ValueError("1 - curvature * d_e must stay positive on the box")
    cos_a = _sin(_add(a, (np.pi / 2, np.pi / 2)))
    drift = _scale(-v * kappa, _mul(cos_a, (1.0 / den[1], 1.0 / den[0])))
    return d_dot, _add(turn, drift)


def box_step(p: dict, dt: float, d: Interval, th: Interval,
             u: Interval) -> tuple[Interval, Interval]:
    """Interval RK4 step (`ni4c_envs.system.rk4_step`) of the box ``d x th`` under inputs ``u``."""
    k1 = _field(p, d, th, u)
    k2 = _field(p, _add(d, _scale(dt / 2, k1[0])), _add(th, _scale(dt / 2, k1[1])), u)
    k3 = _field(p, _add(d, _scale(dt / 2, k2[0])), _add(th, _scale(dt / 2, k2[1])), u)
    k4 = _field(p, _add(d, _scale(dt, k3[0])), _add(th, _scale(dt, k3[1])), u)
    inc = [_add(_add(k1[i], _scale(2.0, _add(k2[i], k3[i]))), k4[i]) for i in (0, 1)]
    return _add(d, _scale(dt / 6, inc[0])), _add(th, _scale(dt / 6, inc[1]))


def _pieces(lo: np.ndarray, hi: np.ndarray, n: int) -> Interval:
    """``[lo, hi]`` (shape (N,)) cut into ``n`` pieces that share their edges: shape (N, n)."""
    edges = lo[:, None] + (hi - lo)[:, None] * (np.arange(n + 1) / n)
    edges[:, 0], edges[:, -1] = lo, hi
    return edges[:, :-1], edges[:, 1:]


def provably_lost(system, x0: np.ndarray, n_steps: int = N_STEPS, splits: tuple = (1, 1, 1),
                  pad: float = PAD, margin: float = MARGIN) -> tuple[np.ndarray, ...]:
    """Which starts leave X under every admissible input sequence within ``n_steps`` steps.

    Parameters
    ----------
    system : ControlSystem
        A `make_vehicle_path_system` plant (``params``, ``dt``, ``u_low``/``u_high``, X).
    x0 : numpy.ndarray, shape (N, 2)
        Starts ``[d_e, theta_e]``.
    n_steps, pad, margin
        Horizon of the proof; outward padding per step; clearance from X for a verdict.
    splits : (int, int, int)
        Each step the box is cut into ``n_d x n_theta`` sub-boxes and the input range into
        ``n_u`` pieces; the next box is the hull of their images (tighter, costlier).

    Returns
    -------
    lost : numpy.ndarray of bool, shape (N,)
        True where every trajectory has left X by step ``step[i]`` (a start outside X: step 0).
    step : numpy.ndarray of int, shape (N,)
        The step of the proof (-1 where undecided).
    gap : numpy.ndarray, shape (N,)
        The least distance by which a box missed clearing X (negative where lost): how close an
        undecided start came to a proof.
    """
    x0 = np.asarray(x0, dtype=np.float64).reshape(-1, 2)
    (lo_d, lo_t), (hi_d, hi_t) = system.state_bounds
    n_d, n_t, n_u = (int(n) for n in splits)
    u_cut = _pieces(system.u_low, system.u_high, n_u)
    u = (u_cut[0][:, None, None, :], u_cut[1][:, None, None, :])
    lost = ~system.in_bounds(x0)
    step, gap = np.where(lost, 0, -1), np.where(lost, -np.inf, np.inf)
    box = np.repeat(x0[:, :, None], 2, axis=2)  # (N, [d, theta], [lo, hi])
    for k in range(1, int(n_steps) + 1):
        rows = np.flatnonzero(~lost)
        if rows.size == 0:
            break
        shape = (rows.size, n_d, n_t, n_u)
        d = [np.broadcast_to(e[:, :, None, None], shape) for e in _pieces(*box[rows, 0].T, n_d)]
        th = [np.broadcast_to(e[:, None, :, None], shape) for e in _pieces(*box[rows, 1].T, n_t)]
        nd, nth = box_step(system.params, system.dt, tuple(d), tuple(th), u)
        new = np.stack([[nd[0].min(axis=(1, 2, 3)) - pad, nd[1].max(axis=(1, 2, 3)) + pad],
                        [nth[0].min(axis=(1, 2, 3)) - pad, nth[1].max(axis=(1, 2, 3)) + pad]])
        new = new.transpose(2, 0, 1)  # (rows, [d, theta], [lo, hi])
        clear = np.stack([hi_d + margin - new[:, 0, 0], new[:, 0, 1] - lo_d + margin,
                          hi_t + margin - new[:, 1, 0], new[:, 1, 1] - lo_t + margin]).min(axis=0)
        gap[rows] = np.minimum(gap[rows], clear)
        out = clear < 0
        lost[rows[out]], step[rows[out]] = True, k
        box[rows, 0] = np.clip(new[:, 0], lo_d, hi_d)  # what is still inside X
        box[rows, 1] = np.clip(new[:, 1], lo_t, hi_t)
    return lost, step, gap


def recorded_union(cells: Path) -> tuple[np.ndarray, np.ndarray]:
    """The shared starts and the union of the head-to-head cells' successes (as union_bound)."""
    starts, success = cell_successes(cells)
    every = np.zeros(len(starts), dtype=bool)
    for seeds in success.values():
        for ok in seeds.values():
            every |= ok
    return starts, every


def limit(system, x0: np.ndarray, n_steps: int = N_STEPS) -> tuple[np.ndarray, ...]:
    """`provably_lost` in two passes: ``COARSE`` splits on every start, then ``FINE`` splits on
    the undecided starts whose coarse box came within ``NEAR`` of clearing X (skipping a start
    only leaves it undecided, so the verdicts stay sound). Returns ``(lost, step, gap)``."""
    lost, step, gap = provably_lost(system, x0, n_steps, COARSE)
    again = np.flatnonzero(~lost & (gap < NEAR))
    lost_f, step_f, gap_f = provably_lost(system, x0[again], n_steps, FINE)
    lost[again], step[again], gap[again] = lost_f, step_f, np.minimum(gap[again], gap_f)
    return lost, step, gap


def path_limit(tag: str, kwargs: dict, record: Path, n_steps: int = N_STEPS) -> dict:
    """The bound of one path on the record's starts (see the module docstring)."""
    import gymnasium

    import ni4c_envs  # noqa: F401  (registers the plants)

    system = gymnasium.make("VehiclePath-v0", **kwargs).unwrapped.system
    x0, union = recorded_union(record / tag / "cells")
    t0 = time.perf_counter()
    lost, step, gap = limit(system, x0, n_steps)
    seconds = time.perf_counter() - t0
    if np.any(lost & union):
        raise RuntimeError(f"{tag}: a recorded controller succeeded on a 'provably lost' start")
    n, open_ = len(x0), ~union & ~lost
    return {"n_starts": n, "provably_lost": int(lost.sum()),
            "upper_bound": 1.0 - float(lost.sum()) / n, "union_of_recorded": float(union.mean()),
            "union_misses": int((~union).sum()),
            "union_misses_provably_lost": int((~union & lost).sum()),
            "union_misses_undecided": int(open_.sum()),
            "latest_proof_step": int(step.max()),
            "undecided_starts": np.c_[x0[open_], gap[open_]].tolist(),  # [d_e, theta_e, gap]
            "method": {"kind": "interval reachability of the RK4 map", "n_steps": n_steps,
                       "coarse_splits": COARSE, "fine_splits": FINE, "near": NEAR,
                       "pad_per_step": PAD, "margin": MARGIN, "dt": system.dt,
                       "plant": dict(system.params)},
            "seconds": round(seconds, 2)}


def main(argv: list[str] | None = None) -> dict:
    from ni4c_learn.io import atomic_write_json

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--record", default=str(RESULTS / "paper"), help="a bench --out folder")
    p.add_argument("--out", default=str(RESULTS / "paper" / "vehicle_limit.json"))
    p.add_argument("--n-steps", type=int, default=N_STEPS)
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    paths = {tag: path_limit(tag, kw, Path(args.record), args.n_steps) for tag, kw in PATHS.items()}
    for tag, r in paths.items():
        print(f"{tag}: {r['provably_lost']} of {r['n_starts']} starts provably lost: any "
              f"controller <= {r['upper_bound']:.4f} (recorded union {r['union_of_recorded']:.4f}"
              f"); of the {r['union_misses']} starts the union misses "
              f"{r['union_misses_provably_lost']} are lost, {r['union_misses_undecided']} "
              f"undecided ({r['seconds']:.1f} s)")
    result = {"record": str(args.record), "paths": paths,
              "seconds": round(time.perf_counter() - t0, 3)}
    atomic_write_json(Path(args.out), result)  # temp file in the same folder + os.replace
    return result


if __name__ == "__main__":
    main()
