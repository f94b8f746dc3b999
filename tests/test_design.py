"""The black-box linear design: linearisation, LQR gain, Riccati V, decay rate and α choice."""

from __future__ import annotations

import control
import numpy as np
import pytest
from scipy.linalg import eigvalsh

from ni4c_envs import ControlEnv, ControlSystem
from ni4c_learn.design import decay_alpha, linear_design

A_TRUE = np.array([[0.0, 1.0], [2.0, -0.5]])  # an unstable linear plant
B_TRUE = np.array([[0.0], [1.0]])


def _linear_env(u_max: float, Q=(1.0, 0.1)) -> ControlEnv:
    system = ControlSystem(
        name="linear", state_dim=2, action_dim=1, dt=0.01,
        f=lambda x, u: x @ A_TRUE.T + u @ B_TRUE.T,
        u_low=[-u_max], u_high=[u_max], state_bounds=[[-5, -5], [5, 5]],
        train_region=[[-1, -1], [1, 1]], Q=np.diag(Q),
    )
    return ControlEnv(system)


def test_design_is_the_lqr_of_the_exact_linearisation_and_counts_its_queries():
    env = _linear_env(u_max=10.0)
    d = linear_design(env)
    np.testing.assert_allclose(d.A, A_TRUE, atol=1e-8)
    np.testing.assert_allclose(d.B, B_TRUE, atol=1e-8)
    assert d.queries == 2 * (2 + 1) == env.unwrapped.query_count
    R = d.r * np.diag(1.0 / np.array([10.0]) ** 2)
    K, S, _ = control.lqr(A_TRUE, B_TRUE, np.diag([1.0, 0.1]), R)
    np.testing.assert_allclose(d.K, K, rtol=1e-6)
    np.testing.assert_allclose(d.S, S, rtol=1e-6)
    # V_S decays at exactly decay_rate along the linear loop: V̇ = -eᵀ(Q + KᵀRK)e >= ... V
    acl = A_TRUE - B_TRUE @ d.K
    lam = eigvalsh(-(acl.T @ d.S + d.S @ acl), d.S).min()
    assert d.decay_rate == pytest.approx(lam, rel=1e-6)
    assert np.all(d.closed_loop_eigenvalues.real < 0)


def test_input_weight_maximises_the_saturation_free_ellipsoid_inside_the_region():
    from scipy.linalg import solve_continuous_are

    from ni4c_learn.design import R_SCALES, linear_region_level

    env = _linear_env(2.0)
    sys_ = env.unwrapped.system
    d = linear_design(env)

    def log_volume(r):
        R = r * np.diag(1.0 / np.array([2.0]) ** 2)
        S = solve_continuous_are(A_TRUE, B_TRUE, sys_.Q, R)
        K = np.linalg.solve(R, B_TRUE.T @ S)
        return np.log(linear_region_level(sys_, S, K, "train")) - 0.5 * np.linalg.slogdet(S)[1]

    assert d.r in R_SCALES and log_volume(d.r) >= max(log_volume(r) for r in R_SCALES) - 1e-9
    # that ellipsoid is saturation-free and inside the training box: check on its boundary
    c = linear_region_level(sys_, d.S, d.K, "train")
    t = np.linspace(0, 2 * np.pi, 721)
    L = np.linalg.cholesky(np.linalg.inv(d.S))
    e = np.sqrt(c) * (L @ np.stack([np.cos(t), np.sin(t)])).T
    assert np.all(np.abs(e @ d.K.T) <= 2.0 + 1e-9) and np.all(np.abs(e) <= 1.0 + 1e-9)
    # a smaller bound gives a gentler gain
    assert np.abs(linear_design(_linear_env(0.2)).K).max() < np.abs(d.K).max()


def test_decay_alpha_is_met_by_the_linear_loop_or_falls_back_to_its_eigenvalues():
    env = _linear_env(10.0)
    d = linear_design(env)
    acl = A_TRUE - B_TRUE @ d.K
    e = np.random.default_rng(1).standard_normal((1000, 2))
    # V = V_S is a Lyapunov function of the loop: alpha is half its decay rate along it
    alpha = decay_alpha(d, d.S)
    assert alpha == pytest.approx(0.5 * d.decay_rate, rel=1e-6)
    vdot = np.einsum("bi,ij,bj->b", e, acl.T @ d.S + d.S @ acl, e)
    v = np.einsum("bi,ij,bj->b", e, d.S, e)
    assert np.all(vdot <= -2 * alpha * v * (1 - 1e-9))
    # a V the loop does not decrease everywhere: the loop's slowest eigenvalue rate
    Q_bad = np.diag([1.0, 1e-4])
    lam = eigvalsh(-(acl.T @ Q_bad + Q_bad @ acl), Q_bad).min()
    assert lam <= 0
    assert decay_alpha(d, Q_bad) == pytest.approx(-np.linalg.eigvals(acl).real.max())


def test_lqr_seeded_policy_has_the_design_gain_as_its_linear_part_after_training():
    import torch

    from ni4c_learn import NI4C
    from ni4c_learn.judge.linearize import closed_loop_jacobian

    torch.set_num_threads(1)
    env = _linear_env(10.0)
    agent = NI4C(env, seed=0, policy="lqr", lyapunov="riccati", gain_choice="region")
    agent.fit(n_train=400, n_val=100, epochs=3, quiet=True)
    d = agent.design
    # ∂π/∂x(x_eq) = −K exactly (up to float32 and the FD step), whatever the MLP learned
    J = closed_loop_jacobian(env, agent.policy, h=1e-3)
    np.testing.assert_allclose(J, A_TRUE - B_TRUE @ d.K, rtol=2e-3, atol=2e-3)
    assert np.linalg.eigvals(J).real.max() < 0
    # the MLP did learn something away from x_eq (the policy is not the linear law there)
    x = np.array([[0.9, -0.8]])
    assert not np.allclose(agent.policy(x), np.clip(-x @ d.K.T, -10, 10), atol=1e-6)
    # V is the Riccati solution scaled to the system Q's trace; alpha half its LQR decay rate
    Q = np.asarray(agent.fitted_.Q)
    sysQ = env.unwrapped.system.Q
    np.testing.assert_allclose(Q, d.S * np.trace(sysQ) / np.trace(d.S), rtol=1e-9)
    assert agent.fitted_.alpha == pytest.approx(0.5 * d.decay_rate, rel=1e-6)
    assert agent.samples_used == 2 * (400 + 100) + d.queries
