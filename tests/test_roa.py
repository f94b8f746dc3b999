"""The batched ROA estimator on plants whose region of attraction is known in closed form."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ni4c_envs import ControlEnv, ControlSystem
from ni4c_envs.env import control_env
from ni4c_learn.judge.roa import estimate_roa, wilson_interval


def _linear_system(a: float, nx: int = 2, **kw) -> ControlSystem:
    """dx/dt = a x + u, X = [-10, 10]^nx."""
    defaults = dict(
        name=f"linear a={a}",
        state_dim=nx,
        action_dim=nx,
        dt=0.01,
        f=lambda x, u: a * x + u,
        state_bounds=[[-10.0] * nx, [10.0] * nx],
        train_region=[[-0.5] * nx, [0.5] * nx],
        roa_region=[[-5.0] * nx, [5.0] * nx],
        Q=np.ones(nx),
        alpha=0.5,
        u_low=[-1.0] * nx,
        u_high=[1.0] * nx,
    )
    defaults.update(kw)
    return ControlSystem(**defaults)


def _cubic_system(bound: float = 100.0) -> ControlSystem:
    """dx_i/dt = -x_i + x_i^3 (+ u_i), decoupled: ROA of 0 with u = 0 is exactly max|x_i| < 1."""
    return ControlSystem(
        name="cubic",
        state_dim=2,
        action_dim=2,
        dt=0.01,
        f=lambda x, u: -x + x**3 + u,
        state_bounds=[[-bound, -bound], [bound, bound]],
        train_region=[[-0.5, -0.5], [0.5, 0.5]],
        roa_region=[[-1.5, -1.5], [1.5, 1.5]],
        Q=[1.0, 1.0],
        alpha=0.5,
        u_low=[-1.0, -1.0],
        u_high=[1.0, 1.0],
    )


def zero_policy(x: np.ndarray) -> np.ndarray:
    return np.zeros((x.shape[0], 2))


def test_stable_linear_plant_all_succeed():
    env = ControlEnv(_linear_system(-1.0))
    res = estimate_roa(env, zero_policy, n=300, seed=0, horizon=15.0)
    assert res.n == 300 and res.x0.shape == (300, 2)
    assert res.fraction == 1.0 and res.success.all()
    assert set(res.fail_reason) == {""}
    assert (res.steps_to_fail == -1).all()
    assert res.n_steps == 1500 and res.horizon == pytest.approx(15.0)
    # starts were drawn in roa_region
    assert (np.abs(res.x0) <= 5.0).all() and (np.abs(res.x0) > 0.5).any()
    # Vbar = 0.9^k * 100 + small terms: far below 1e-3 at the end
    assert (res.v_bar < 1e-6).all()


def test_unstable_plant_zero_input_none_succeed_and_exit_step():
    sysm = _linear_system(1.0, roa_region=[[-1.0, -1.0], [1.0, 1.0]])
    env = ControlEnv(sysm)
    res = estimate_roa(env, zero_policy, n=200, seed=3, horizon=20.0)
    assert res.fraction == 0.0 and not res.success.any()
    assert set(res.fail_reason) == {"left_X"}
    # x(t) = x0 e^t leaves |x| <= 10 at t = ln(10 / max|x0|): the exit step matches (RK4 is exact
    # to ~1e-10 per step here, so only the discretisation to whole steps differs).
    t_exit = np.log(10.0 / np.abs(res.x0).max(axis=1))
    expected = np.ceil(t_exit / sysm.dt - 1e-6).astype(int)
    assert np.abs(res.steps_to_fail - expected).max() <= 1


def test_cubic_plant_roa_is_unit_square_on_slice_grid():
    sysm = _cubic_system()
    env = ControlEnv(sysm)
    res = estimate_roa(env, zero_policy, slice=(0, 1), grid=41, horizon=20.0)
    assert res.grid_shape == (41, 41) and res.n == 41 * 41
    # grid covers roa_region in (x0, x1) in meshgrid "ij" order
    grid = res.x0.reshape(41, 41, 2)
    np.testing.assert_allclose(grid[:, 0, 0], np.linspace(-1.5, 1.5, 41))
    np.testing.assert_allclose(grid[0, :, 1], np.linspace(-1.5, 1.5, 41))
    r = np.abs(res.x0).max(axis=1)
    assert res.success[r < 0.95].all()
    assert not res.success[r > 1.05].any()
    assert (res.fail_reason[r > 1.05] == "left_X").all()  # finite-time blow-up leaves X first
    # and the map has both outcomes (so the test can fail)
    assert 0 < res.fraction < 1


def test_cubic_plant_uniform_matches_exact_fraction():
    # ROA = [-1, 1]^2 inside roa_region = [-1.5, 1.5]^2: area fraction 4/9
    res = estimate_roa(_cubic_system(), zero_policy, n=4000, seed=1, horizon=20.0)
    r = np.abs(res.x0).max(axis=1)
    undecided = np.abs(r - 1.0) < 0.02  # the boundary itself converges slowly / blows up slowly
    np.testing.assert_array_equal(res.success[~undecided], (r < 1.0)[~undecided])
    lo, hi = res.ci95
    assert lo <= 4 / 9 <= hi


def test_wilson_interval_against_hand_computation():
    # Wilson bounds are the roots of (phat - p)^2 = z^2 p (1 - p) / n.
    z, k, n = 1.959963984540054, 8, 10
    phat = k / n
    a = 1 + z**2 / n
    b = -(2 * phat + z**2 / n)
    c = phat**2
    roots = sorted(np.roots([a, b, c]).real)
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(roots[0], abs=1e-12) and hi == pytest.approx(roots[1], abs=1e-12)
    assert (round(lo, 4), round(hi, 4)) == (0.4902, 0.9433)  # tabulated value for 8/10
    assert wilson_interval(0, 20)[0] == 0.0 and wilson_interval(20, 20)[1] == pytest.approx(1.0)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))
    with pytest.raises(ValueError):
        wilson_interval(5, 3)


def test_result_ci_and_inside_outside_split():
    sysm = _cubic_system()
    res = estimate_roa(ControlEnv(sysm), zero_policy, n=1000, seed=2, horizon=10.0)
    inside = (np.abs(res.x0) <= 0.5).all(axis=1)
    np.testing.assert_array_equal(res.inside_train, inside)
    assert res.n_inside_train == inside.sum() and res.n_outside_train == (~inside).sum()
    assert res.fraction_inside_train == 1.0  # train region lies inside the ROA
    k_out = res.success[~inside].sum()
    assert res.fraction_outside_train == pytest.approx(k_out / (~inside).sum())
    assert res.ci95 == wilson_interval(int(res.success.sum()), 1000)
    assert res.ci95_outside_train == wilson_interval(int(k_out), int((~inside).sum()))
    assert res.fraction == pytest.approx(res.success.mean())
    d = res.to_dict()
    json.dumps(d, allow_nan=False)
    assert d["n"] == 1000 and d["n_success"] == int(res.success.sum())
    assert d["fail_counts"]["success"] == int(res.success.sum())
    assert "success" not in d or not isinstance(d["success"], list)


def test_seeded_reproducibility_and_env_equals_system():
    sysm = _cubic_system()
    a = estimate_roa(ControlEnv(sysm), zero_policy, n=300, seed=7, horizon=5.0)
    b = estimate_roa(sysm, zero_policy, n=300, seed=7, horizon=5.0)
    c = estimate_roa(sysm, zero_policy, n=300, seed=8, horizon=5.0)
    np.testing.assert_array_equal(a.x0, b.x0)
    np.testing.assert_array_equal(a.success, b.success)
    np.testing.assert_array_equal(a.steps_to_fail, b.steps_to_fail)
    assert not np.array_equal(a.x0, c.x0)
    assert control_env(ControlEnv(sysm), need_f=False)[1] is sysm


def test_batched_equals_one_start_at_a_time():
    """Dropping failed rows from the batch must not change anybody else's outcome."""
    sysm = _cubic_system(bound=3.0)
    rng = np.random.default_rng(0)
    x0 = rng.uniform(-1.4, 1.4, size=(40, 2))

    def policy(x):  # state-dependent, so a row mix-up would show
        return np.clip(-0.3 * x[:, ::-1], -1, 1)

    batch = estimate_roa(sysm, policy, x0=x0, horizon=3.0, v_threshold=1e-2)
    assert 0 < batch.fraction < 1 and (batch.steps_to_fail > 0).any()
    for i in range(len(x0)):
        one = estimate_roa(sysm, policy, x0=x0[i : i + 1], horizon=3.0, v_threshold=1e-2)
        assert one.success[0] == batch.success[i]
        assert one.fail_reason[0] == batch.fail_reason[i]
        assert one.steps_to_fail[0] == batch.steps_to_fail[i]
        np.testing.assert_equal(one.v_bar[0], batch.v_bar[i])


def test_non_finite_state_and_action_reasons():
    blow = ControlSystem(
        name="blow-up",
        state_dim=1,
        action_dim=1,
        dt=0.01,
        f=lambda x, u: x**4 + u,  # x0 = 1 reaches inf at t = 1/3; X unbounded
        state_bounds=[[-np.inf], [np.inf]],
        train_region=[[-1.0], [1.0]],
        roa_region=[[-1.0], [1.0]],
        Q=[1.0],
        alpha=0.5,
        u_low=[-1.0],
        u_high=[1.0],
    )
    res = estimate_roa(blow, lambda x: np.zeros(len(x)), x0=[[2.0], [-0.5]], horizon=2.0)
    assert list(res.fail_reason) == ["non_finite", "not_converged"]
    assert 0 < res.steps_to_fail[0] < 200 and res.steps_to_fail[1] == -1

    def nan_right(x):
        u = np.zeros((len(x), 2))
        u[x[:, 0] > 0] = np.nan
        return u

    x0 = np.array([[0.2, 0.0], [-0.2, 0.0], [0.0, 0.3]])
    res = estimate_roa(_cubic_system(), nan_right, x0=x0, horizon=5.0)
    assert list(res.fail_reason) == ["non_finite_action", "", ""]
    assert res.steps_to_fail[0] == 0


def test_bad_input():
    sysm = _cubic_system()
    with pytest.raises(ValueError, match="shape"):
        estimate_roa(sysm, lambda x: np.zeros((len(x), 3)), n=10, horizon=1.0)
    with pytest.raises(ValueError, match="shape"):
        estimate_roa(sysm, lambda x: np.zeros(len(x)), n=10, horizon=1.0)  # nu = 2
    with pytest.raises(ValueError, match="x0"):
        estimate_roa(sysm, zero_policy, x0=np.zeros((4, 3)))
    with pytest.raises(ValueError, match="x0"):
        estimate_roa(sysm, zero_policy, x0=[[np.nan, 0.0]])
    with pytest.raises(ValueError, match="slice"):
        estimate_roa(sysm, zero_policy, slice=(0, 0))
    with pytest.raises(ValueError, match="region"):
        estimate_roa(sysm, zero_policy, region="nowhere")
    with pytest.raises(ValueError, match="ControlSystem"):
        estimate_roa(object(), zero_policy)
    with pytest.raises(ValueError, match="horizon"):
        estimate_roa(sysm, zero_policy, horizon=-1.0)


def test_action_clipped_to_bound_and_start_outside_x():
    # dx/dt = u with policy -100 x: unclipped the Euler-like step would overshoot; clipped to
    # |u| <= 1 the state moves at most dt per step.
    sysm = _linear_system(0.0, nx=1)
    res = estimate_roa(sysm, lambda x: -100.0 * x, x0=[[3.0], [12.0]], horizon=2.0)
    # from 3.0 at speed <= 1 for 2 s the state cannot reach 0: not converged; 12 starts outside X
    assert list(res.fail_reason) == ["not_converged", "left_X"]
    assert res.steps_to_fail[1] == 0


def test_fast_energy_and_bounds_match_system_methods():
    import gymnasium as gym

    import ni4c_envs  # noqa: F401
    from ni4c_learn.judge.rollout import bounds_checker as _bounds_checker
    from ni4c_learn.judge.rollout import energy_function as _energy

    rng = np.random.default_rng(0)
    track = gym.make("NLinkPendulumTrack-v0").unwrapped.system
    shifted = _linear_system(
        -1.0, nx=3, x_eq=[0.5, -1.0, 0.2], Q=[[2.0, 0.3], [0.3, 0.5]],
        error_indices=(0, 2), angle_indices=(1,),
    )
    angled = _linear_system(-1.0, nx=2, x_eq=[1.0, 0.0], u_eq=[1.0, 0.0], angle_indices=(0,))
    for sysm in (track, shifted, angled, _cubic_system()):
        x = rng.uniform(-12, 12, size=(500, sysm.state_dim))
        if sysm.angle_indices:
            idx = list(sysm.angle_indices)
            x[:, idx] = (x[:, idx] + np.pi) % (2 * np.pi) - np.pi
        np.testing.assert_allclose(_energy(sysm)(x), sysm.lyapunov(x), rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(_bounds_checker(sysm)(x), sysm.in_bounds(x))


def test_settle_keeps_the_verdicts_in_fewer_steps():
    from ni4c_learn.judge.rollout import rollout

    sysm = _cubic_system()
    x0 = np.random.default_rng(4).uniform(-1.5, 1.5, size=(500, 2))
    full = rollout(sysm, zero_policy, x0, 2000)
    fast = rollout(sysm, zero_policy, x0, 2000, settle=0.1)
    r = np.abs(x0).max(axis=1)
    decided = np.abs(r - 1.0) > 0.02
    np.testing.assert_array_equal(fast.success[decided], full.success[decided])
    assert 0 < fast.success.mean() < 1
    # the converged rows stop once V̄ and V are at a tenth of the threshold
    assert fast.plant_steps < 0.5 * full.plant_steps
    assert (fast.v_bar[fast.success] <= 1e-4).all()
    with pytest.raises(ValueError, match="settle"):
        rollout(sysm, zero_policy, x0, 10, settle=0.1, record=True)
    with pytest.raises(ValueError, match="settle"):
        rollout(sysm, zero_policy, x0, 10, settle=2.0)
