"""`benchmarks.experiments.vehicle_limit`: the starts of VehiclePath-v0 that no steering keeps
inside X."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

import ni4c_envs  # noqa: F401  (registers the ids)
from benchmarks.experiments import vehicle_limit as vl
from ni4c_envs.vehicle import make_vehicle_path_system
from ni4c_learn.judge.rollout import rollout

SMAX = np.pi / 6
KAPPAS = (0.0, 0.1, -0.1)


def _system(kappa: float):
    return make_vehicle_path_system(curvature=kappa)


def _first_exit(system, x0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """Step on which each row leaves X under its input sequence (``inputs`` (K, B)); K+1: never."""
    x, first = x0.copy(), np.full(len(x0), inputs.shape[0] + 1)
    for k, u in enumerate(inputs, start=1):
        x = system.step(x, u[:, None])
        out = ~system.in_bounds(x) & (first > k)
        first[out] = k
    return first


def test_sin_range_is_exact():
    rng = np.random.default_rng(0)
    lo = rng.uniform(-10, 10, 300)
    hi = lo + np.r_[rng.uniform(0, 7, 299), 0.0]
    s_lo, s_hi = vl._sin((lo, hi))
    t = np.linspace(0, 1, 20001)[:, None]
    vals = np.sin(lo + (hi - lo) * t)
    assert np.all(s_lo <= vals.min(axis=0) + 1e-15) and np.all(s_hi >= vals.max(axis=0) - 1e-15)
    assert np.allclose(s_lo, vals.min(axis=0), atol=1e-6)
    assert np.allclose(s_hi, vals.max(axis=0), atol=1e-6)


@pytest.mark.parametrize("kappa", KAPPAS)
def test_box_step_of_a_point_is_the_plants_rk4_step(kappa):
    system, rng = _system(kappa), np.random.default_rng(1)
    x = rng.uniform([-3, -np.pi / 2], [3, np.pi / 2], (500, 2))
    u = rng.uniform(-SMAX, SMAX, (500, 1))
    d, th = vl.box_step(system.params, system.dt, (x[:, 0], x[:, 0]), (x[:, 1], x[:, 1]),
                        (u[:, 0], u[:, 0]))
    ref = system.step(x, u)
    for lo, hi, col in ((*d, 0), (*th, 1)):
        assert np.allclose(lo, ref[:, col], rtol=0, atol=1e-13)
        assert np.allclose(hi, ref[:, col], rtol=0, atol=1e-13)


@pytest.mark.parametrize("kappa", KAPPAS)
def test_box_step_encloses_the_plant_on_random_boxes(kappa):
    system, rng = _system(kappa), np.random.default_rng(2)
    n, m = 200, 400
    lo = rng.uniform([-3, -np.pi / 2], [2.5, 1.0], (n, 2))
    hi = np.minimum(lo + rng.uniform(0, 0.5, (n, 2)), [3, np.pi / 2])
    u_lo = rng.uniform(-SMAX, SMAX, n)
    u_hi = np.minimum(u_lo + rng.uniform(0, 0.6, n), SMAX)
    d, th = vl.box_step(system.params, system.dt, (lo[:, 0], hi[:, 0]), (lo[:, 1], hi[:, 1]),
                        (u_lo, u_hi))
    t = rng.uniform(size=(m, n, 3))
    x = (lo + (hi - lo) * t[..., :2]).reshape(-1, 2)
    u = (u_lo + (u_hi - u_lo) * t[..., 2]).reshape(-1, 1)
    nxt = system.step(x, u).reshape(m, n, 2)
    assert np.all(nxt[..., 0] >= d[0] - 1e-14) and np.all(nxt[..., 0] <= d[1] + 1e-14)
    assert np.all(nxt[..., 1] >= th[0] - 1e-14) and np.all(nxt[..., 1] <= th[1] + 1e-14)


@pytest.mark.parametrize("kappa", KAPPAS)
def test_boundary_starts_heading_out_are_lost_and_inward_ones_are_not(kappa):
    system = _system(kappa)
    out = np.array([[3.0, np.pi / 2], [2.95, 1.3], [-3.0, -np.pi / 2], [-2.95, -1.3], [3.0, 0.8]])
    safe = np.array([system.x_eq, [2.0, -0.5], [-2.0, 0.5], [3.0, -0.5], [-3.0, 0.5],
                     [2.9, 0.3], [-2.9, -0.3], [0.0, np.pi / 2], [0.0, -np.pi / 2]])
    lost, step, gap = vl.limit(system, np.r_[out, safe])
    assert lost.tolist() == [True] * len(out) + [False] * len(safe)
    assert np.all(step[: len(out)] >= 1) and np.all(step[len(out):] == -1)
    assert np.all(gap[: len(out)] < 0) and np.all(gap[len(out):] > 0)
    lost, step, _ = vl.provably_lost(system, np.array([[3.5, 0.0], [0.0, 2.0]]))
    assert lost.all() and np.all(step == 0)  # starts outside X


@pytest.mark.parametrize("kappa", KAPPAS)
def test_lost_starts_leave_under_every_sampled_admissible_input(kappa):
    system, rng = _system(kappa), np.random.default_rng(3)
    sgn = rng.choice([-1.0, 1.0], 300)
    x0 = np.c_[sgn * rng.uniform(2.0, 3.0, 300), sgn * rng.uniform(0.5, np.pi / 2, 300)]
    lost, step, _ = vl.limit(system, x0)
    assert 20 < lost.sum() < 280  # the sample straddles the boundary of the lost set
    x0, step = x0[lost], step[lost]
    K, B = int(step.max()), len(x0)
    seqs = [np.full((K, B), -SMAX), np.full((K, B), SMAX), np.full((K, B), system.u_eq[0])]
    seqs += [np.repeat(rng.uniform(-SMAX, SMAX, (1, B)), K, axis=0) for _ in range(8)]
    seqs += [rng.uniform(-SMAX, SMAX, (K, B)) for _ in range(8)]  # white noise
    seqs += [np.repeat(rng.choice([-SMAX, SMAX], (K // 10 + 1, B)), 10, axis=0)[:K]
             for _ in range(8)]  # random bang-bang
    seqs.append(np.where(np.arange(K)[:, None] < 5, SMAX, -SMAX) * -np.sign(x0[:, 0]))
    for inputs in seqs:  # every sequence fails by the step of the proof
        assert np.all(_first_exit(system, x0, inputs) <= step)


@pytest.mark.parametrize("kappa", (0.1, -0.1))
def test_starts_a_feedback_keeps_in_X_are_not_lost(kappa):
    env = gym.make("VehiclePath-v0", curvature=kappa)
    system, rng = env.unwrapped.system, np.random.default_rng(4)
    x0 = rng.uniform([-3, -np.pi / 2], [3, np.pi / 2], (1500, 2))
    x0[:500, 0] = np.sign(x0[:500, 1]) * rng.uniform(2.3, 3.0, 500)  # heading out, near |d| = 3
    kept = np.zeros(len(x0), dtype=bool)
    for k_d, k_th in ((0.3, 1.0), (1.0, 2.0), (3.0, 6.0)):
        def policy(x, k_d=k_d, k_th=k_th):
            return system.u_eq[0] - k_d * x[:, 0] - k_th * (x[:, 1] - system.x_eq[1])

        kept |= rollout(system, policy, x0, 300).reason != 1  # did not leave X in 3 s
    lost, _, _ = vl.limit(system, x0)
    assert kept[:500].sum() > 100 and not np.any(lost & kept)


def test_straight_path_matches_the_minimum_turning_radius():
    system, rng = _system(0.0), np.random.default_rng(5)
    x0 = rng.uniform([-3, -np.pi / 2], [3, np.pi / 2], (4000, 2))
    d, th = x0[:, 0] * np.sign(x0[:, 1]), np.abs(x0[:, 1])
    radius = system.params["wheelbase"] / np.sin(SMAX)
    excess = np.where(th > SMAX, d + radius * (1 - np.cos(th - SMAX)) - 3.0, -np.inf)
    lost, _, _ = vl.provably_lost(system, x0)
    clear = np.abs(excess) > 1e-3
    assert np.array_equal(lost[clear], excess[clear] > 0) and lost.sum() > 50


def _record(root, tag, x0, success):
    cells = root / tag / "cells"
    cells.mkdir(parents=True)
    np.savez(cells / "lqr_seed0.npz", x0=x0, success=np.asarray(success, dtype=bool))
    np.savez(cells / "ppo@x=1_seed0.npz", x0=x0, success=np.ones(len(x0), dtype=bool))  # swept


def test_main_writes_the_bound_for_both_paths(tmp_path):
    x0 = np.array([[3.0, 1.4], [-2.9, -1.2], [2.9, 1.0], [0.0, 0.0], [1.0, -0.5], [-2.5, 0.5]])
    for tag in vl.PATHS:
        _record(tmp_path / "rec", tag, x0, [0, 0, 0, 1, 1, 0])
    out = tmp_path / "res" / "vehicle_limit.json"
    vl.main(["--record", str(tmp_path / "rec"), "--out", str(out)])
    res = json.loads(out.read_text())
    assert set(res["paths"]) == set(vl.PATHS) and list(out.parent.iterdir()) == [out]
    for row in res["paths"].values():
        assert row["n_starts"] == 6 and row["provably_lost"] == 3
        assert row["upper_bound"] == 0.5 and row["union_of_recorded"] == pytest.approx(2 / 6)
        assert row["union_misses"] == 4 and row["union_misses_provably_lost"] == 3
        assert row["union_misses_undecided"] == 1 and len(row["undecided_starts"]) == 1
        assert row["undecided_starts"][0][:2] == [-2.5, 0.5]
        assert row["method"]["n_steps"] == vl.N_STEPS and row["seconds"] >= 0


def test_a_recorded_success_on_a_lost_start_is_an_error(tmp_path):
    x0 = np.array([[3.0, 1.4], [0.0, 0.0]])
    for tag in vl.PATHS:
        _record(tmp_path, tag, x0, [1, 1])
    with pytest.raises(RuntimeError, match="provably lost"):
        vl.main(["--record", str(tmp_path), "--out", str(tmp_path / "o.json")])
