"""NLinkPendulum-v0: Kane-derived equations against hand-written closed forms, energy, API."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ni4c_envs  # noqa: F401  (registers the ids)
from ni4c_envs.n_link_pendulum import (
    MAX_LINKS,
    NLinkPendulumEnv,
    default_Q,
    make_n_link_pendulum_system,
)

# ---------------------------------------------------------------- hand-written references


def closed_form_1link(x, u, m, ell, g, b):
    """m l^2 q'' = u - b q' - m g l sin q, q = theta + pi (from the downward vertical)."""
    q, w = x[:, 0] + np.pi, x[:, 1]
    acc = (u[:, 0] - b * w - m * g * ell * np.sin(q)) / (m * ell**2)
    return np.stack([w, acc], axis=1)


def closed_form_2link(x, u, m, lengths, g, b):
    """The 2-link equations of the original code (settings.md), plus damping -b q'_i:

    (m1+m2) l1^2 q0'' + m2 l1 l2 c q1'' + m2 l1 l2 s q1'^2 + (m1+m2) g l1 sin q0 = u0 - b q0'
    m2 l2^2 q1'' + m2 l1 l2 c q0'' - m2 l1 l2 s q0'^2 + m2 g l2 sin q1 = u1 - b q1'
    with c = cos(q0 - q1), s = sin(q0 - q1).
    """
    m1, m2 = m
    l1, l2 = lengths
    q0, q1 = x[:, 0] + np.pi, x[:, 1] + np.pi
    w0, w1 = x[:, 2], x[:, 3]
    c, s = np.cos(q0 - q1), np.sin(q0 - q1)
    out = np.empty_like(x)
    for k in range(x.shape[0]):
        M = np.array(
            [
                [(m1 + m2) * l1**2, m2 * l1 * l2 * c[k]],
                [m2 * l1 * l2 * c[k], m2 * l2**2],
            ]
        )
        rhs = np.array(
            [
                u[k, 0]
                - b * w0[k]
                - m2 * l1 * l2 * s[k] * w1[k] ** 2
                - (m1 + m2) * g * l1 * np.sin(q0[k]),
                u[k, 1]
                - b * w1[k]
                + m2 * l1 * l2 * s[k] * w0[k] ** 2
                - m2 * g * l2 * np.sin(q1[k]),
            ]
        )
        out[k, :2] = x[k, 2:]
        out[k, 2:] = np.linalg.solve(M, rhs)
    return out


def lagrange_nlink(x, u, m, lengths, g, b):
    """Textbook n-link chain with absolute angles (Lagrange), written out independently:

    M_ij = mu_ij l_i l_j cos(q_i - q_j), mu_ij = sum_{k >= max(i, j)} m_k,
    sum_j M_ij q_j'' = u_i - b q_i' - sum_j mu_ij l_i l_j sin(q_i - q_j) q_j'^2
                       - (sum_{k >= i} m_k) g l_i sin q_i.
    """
    n = len(m)
    m, lengths = np.asarray(m), np.asarray(lengths)
    out = np.empty_like(x)
    for k in range(x.shape[0]):
        q, w = x[k, :n] + np.pi, x[k, n:]
        mu = np.array([[m[max(i, j) :].sum() for j in range(n)] for i in range(n)])
        d = q[:, None] - q[None, :]
        L = np.outer(lengths, lengths)
        M = mu * L * np.cos(d)
        rhs = u[k] - b * w - (mu * L * np.sin(d)) @ (w**2)
        rhs -= np.array([m[i:].sum() for i in range(n)]) * g * lengths * np.sin(q)
        out[k, :n] = w
        out[k, n:] = np.linalg.solve(M, rhs)
    return out


def energy(x, m, lengths, g):
    """Kinetic + potential energy from the world-frame positions and velocities of the masses.

    Mass i sits at p_i = sum_{k<=i} l_k (sin q_k, -cos q_k) (y up), v_i its time derivative.
    """
    n = len(m)
    q, w = x[:, :n] + np.pi, x[:, n:]
    lengths = np.asarray(lengths)
    px = np.cumsum(lengths * np.sin(q), axis=1)
    py = np.cumsum(-lengths * np.cos(q), axis=1)
    vx = np.cumsum(lengths * np.cos(q) * w, axis=1)
    vy = np.cumsum(lengths * np.sin(q) * w, axis=1)
    m = np.asarray(m)
    assert px.shape == py.shape
    return (0.5 * m * (vx**2 + vy**2)).sum(axis=1) + (m * g * py).sum(axis=1)


def random_states(rng, n, B, theta=np.pi, omega=5.0):
    return np.hstack([rng.uniform(-theta, theta, (B, n)), rng.uniform(-omega, omega, (B, n))])


# ---------------------------------------------------------------- equations


@pytest.mark.parametrize("params", [(1.0, 1.0, 9.81, 0.0), (0.7, 0.4, 3.0, 0.3)])
def test_one_link_matches_closed_form(params):
    m, ell, g, b = params
    sys = make_n_link_pendulum_system(n=1, masses=[m], lengths=[ell], g=g, damping=b)
    rng = np.random.default_rng(0)
    x, u = random_states(rng, 1, 64), rng.uniform(-10, 10, (64, 1))
    np.testing.assert_allclose(
        sys.f(x, u), closed_form_1link(x, u, m, ell, g, b), rtol=1e-11, atol=1e-11
    )


@pytest.mark.parametrize(
    "m,lengths,g,b", [((1.0, 1.0), (0.5, 0.5), 9.81, 0.0), ((0.5, 2.0), (0.3, 0.8), 7.0, 0.2)]
)
def test_two_link_matches_closed_form(m, lengths, g, b):
    sys = make_n_link_pendulum_system(n=2, masses=m, lengths=lengths, g=g, damping=b)
    rng = np.random.default_rng(1)
    x, u = random_states(rng, 2, 200), rng.uniform(-10, 10, (200, 2))
    expected = closed_form_2link(x, u, m, lengths, g, b)
    np.testing.assert_allclose(sys.f(x, u), expected, rtol=1e-10, atol=1e-10)
    # the single-state (float) path too
    for k in range(5):
        np.testing.assert_allclose(sys.dynamics(x[k], u[k]), expected[k], rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("n", [3, 4])
def test_n_link_matches_lagrange(n):
    rng = np.random.default_rng(n)
    m, lengths = rng.uniform(0.5, 2.0, n), rng.uniform(0.2, 1.0, n)
    sys = make_n_link_pendulum_system(n=n, masses=m, lengths=lengths, g=9.81, damping=0.1)
    x, u = random_states(rng, n, 50), rng.uniform(-10, 10, (50, n))
    np.testing.assert_allclose(
        sys.f(x, u), lagrange_nlink(x, u, m, lengths, 9.81, 0.1), rtol=1e-9, atol=1e-9
    )


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_batched_equals_loop(n):
    sys = make_n_link_pendulum_system(n=n)
    rng = np.random.default_rng(10 + n)
    chunk = sys.f.chunk
    B = 2 * chunk + 7  # several kernel blocks and a ragged tail
    x, u = random_states(rng, n, B), rng.uniform(-10, 10, (B, n))
    batched = sys.f(x, u)
    idx = np.r_[0:5, chunk - 2 : chunk + 2, B - 5 : B]
    loop = np.stack([sys.f(x[k : k + 1], u[k : k + 1])[0] for k in idx])
    np.testing.assert_allclose(batched[idx], loop, rtol=1e-12, atol=1e-12)
    # a middle-sized batch (one kernel call) agrees with the big one
    np.testing.assert_allclose(sys.f(x[:100], u[:100]), batched[:100], rtol=0, atol=0)


def test_linearisation_at_upright():
    sys = make_n_link_pendulum_system(n=2)
    eps = 1e-6
    x0, u0 = np.zeros(4), np.zeros(2)
    A = np.stack(
        [
            (sys.dynamics(x0 + eps * e, u0) - sys.dynamics(x0 - eps * e, u0)) / (2 * eps)
            for e in np.eye(4)
        ],
        axis=1,
    )
    Bm = np.stack(
        [
            (sys.dynamics(x0, u0 + eps * e) - sys.dynamics(x0, u0 - eps * e)) / (2 * eps)
            for e in np.eye(2)
        ],
        axis=1,
    )
    np.testing.assert_allclose(A[2:, :2], [[39.24, -19.62], [-39.24, 39.24]], atol=1e-6)
    np.testing.assert_allclose(A[2:, 2:], 0.0, atol=1e-6)
    np.testing.assert_allclose(A[:2], np.hstack([np.zeros((2, 2)), np.eye(2)]), atol=1e-9)
    np.testing.assert_allclose(Bm[2:], [[4.0, -4.0], [-4.0, 8.0]], atol=1e-6)
    np.testing.assert_allclose(Bm[:2], 0.0, atol=1e-12)
    np.testing.assert_allclose(sys.dynamics(x0, u0), 0.0, atol=1e-12)  # upright is an equilibrium


# ---------------------------------------------------------------- energy


@pytest.mark.parametrize("n", [1, 2, 3])
def test_energy_conserved_without_input(n):
    sys = make_n_link_pendulum_system(n=n)
    p = sys.params
    rng = np.random.default_rng(20 + n)
    # large swings about the hanging position (theta = pi): a fall from upright would reach
    # |omega| ~ 35 rad/s for n = 3, far outside X, where RK4 at dt = 1e-3 is no longer that exact
    x = random_states(rng, n, 3, theta=1.5, omega=2.0)
    x[:, :n] += np.pi
    E0 = energy(x, p["masses"], p["lengths"], p["g"])
    assert np.all(np.abs(E0) > 1.0)
    u = np.zeros((3, n))
    drift = np.zeros(3)
    moved = np.zeros(3)
    x0 = x.copy()
    for _ in range(10_000):  # 10 s at dt = 1e-3, RK4 (angles wrapped: energy is periodic)
        x = sys.step(x, u, dt=1e-3)
        E = energy(x, p["masses"], p["lengths"], p["g"])
        drift = np.maximum(drift, np.abs(E - E0) / np.abs(E0))
        moved = np.maximum(moved, np.abs(x - x0).max(axis=1))
    assert drift.max() < 1e-6, drift
    assert moved.min() > 1.0  # the pendulums really swung


@pytest.mark.parametrize("n", [1, 2, 3])
def test_power_balance_and_damping_dissipates(n):
    """dE/dt along f equals u . omega - b |omega|^2 (independent of the equations' form)."""
    b = 0.4
    sys = make_n_link_pendulum_system(n=n, damping=b, masses=np.linspace(1.0, 0.5, n))
    p = sys.params
    rng = np.random.default_rng(30 + n)
    x, u = random_states(rng, n, 100), rng.uniform(-10, 10, (100, n))

    def E(z):
        return energy(z, p["masses"], p["lengths"], p["g"])

    for uu in (u, np.zeros_like(u)):
        fx = sys.f(x, uu)
        h = 1e-6
        dE = (E(x + h * fx) - E(x - h * fx)) / (2 * h)
        w = x[:, n:]
        np.testing.assert_allclose(dE, (uu * w).sum(1) - b * (w**2).sum(1), rtol=1e-6, atol=1e-6)

    # and along a trajectory with u = 0 the energy only decreases
    z = x[:8].copy()
    Es = [E(z)]
    for _ in range(300):
        z = sys.step(z, np.zeros((8, n)), dt=1e-2)
        Es.append(E(z))
    Es = np.array(Es)
    assert np.all(np.diff(Es, axis=0) < 1e-9)
    assert np.all(Es[-1] < Es[0] - 1e-3)


# ---------------------------------------------------------------- system facts and kwargs


def test_system_facts():
    sys2 = make_n_link_pendulum_system(n=2)
    np.testing.assert_allclose(np.diag(sys2.Q), [0.60, 0.32, 0.045, 0.035])
    sys3 = make_n_link_pendulum_system(n=3)
    np.testing.assert_allclose(np.diag(sys3.Q), [0.50, 0.35, 0.20, 0.001, 0.001, 0.001])
    np.testing.assert_allclose(np.diag(default_Q(5))[:5], np.linspace(0.5, 0.2, 5))
    assert default_Q(1).shape == (2, 2)
    assert sys2.alpha == 0.5
    assert sys2.angle_indices == (0, 1)
    assert sys2.state_names == ("theta1", "theta2", "omega1", "omega2")
    np.testing.assert_allclose(sys2.u_high, [10.0, 10.0])
    np.testing.assert_allclose(sys2.state_bounds[:, 2:], [[-10, -10], [10, 10]])
    np.testing.assert_allclose(sys2.train_region[1], [np.pi / 3] * 2 + [10 / 3] * 2)
    assert sys2.params == {
        "n": 2,
        "masses": (1.0, 1.0),
        "lengths": (0.5, 0.5),
        "g": 9.81,
        "damping": 0.0,
    }
    assert make_n_link_pendulum_system(n=3).params["lengths"] == pytest.approx((1 / 3,) * 3)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"n": 0},
        {"n": 1.5},
        {"n": 2, "masses": [1.0]},
        {"n": 2, "masses": [1.0, -1.0]},
        {"n": 2, "lengths": 0.0},
        {"n": 2, "lengths": [0.5, 0.5, 0.5]},
        {"n": 2, "damping": -0.1},
        {"n": 2, "Q": np.diag([1.0, 1.0, 1.0, -1.0])},
        {"n": 2, "Q": np.eye(3)},
        {"n": 2, "alpha": 0.0},
        {"n": 2, "u_max": 0.0},
        {"n": 2, "dt": -0.01},
        {"n": 2, "g": float("nan")},
    ],
)
def test_bad_kwargs_raise_at_make(kwargs):
    with pytest.raises(ValueError):
        gym.make("NLinkPendulum-v0", **kwargs)


def test_bad_inputs_raise():
    env = gym.make("NLinkPendulum-v0")
    with pytest.raises(ValueError, match=r"\(4,\)"):
        env.unwrapped.f(np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="NaN"):
        env.unwrapped.f(np.array([0.0, np.nan, 0.0, 0.0]), np.zeros(2))


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_check_env(n):
    env = gym.make("NLinkPendulum-v0", n=n)
    assert env.observation_space.shape == (2 * n,)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*symmetric and normalized.*")
        check_env(env.unwrapped)


def test_gym_make_n3_and_vector_env():
    env = gym.make("NLinkPendulum-v0", n=3)
    obs, info = env.reset(seed=0)
    assert obs.shape == (6,) and info["state"].dtype == np.float64
    venv = gym.make_vec(
        "NLinkPendulum-v0", num_envs=5, vectorization_mode="vector_entry_point", n=3
    )
    obs, _ = venv.reset(seed=0)
    assert obs.shape == (5, 6)
    obs, rew, term, trunc, info = venv.step(np.zeros((5, 3)))
    assert rew.shape == (5,)


def test_upright_stays_and_hanging_is_equilibrium():
    env = gym.make("NLinkPendulum-v0", n=2)
    env.reset(options={"state": np.zeros(4)})
    for _ in range(50):
        obs, rew, term, trunc, info = env.step(np.zeros(2))
    np.testing.assert_allclose(info["state"], 0.0, atol=1e-12)
    sys = env.unwrapped.system
    down = np.array([np.pi, np.pi, 0.0, 0.0])
    np.testing.assert_allclose(sys.dynamics(down, np.zeros(2)), 0.0, atol=1e-12)
    # a small tilt of the upright falls over (unstable), of the hanging state does not
    x = np.array([[0.01, 0.0, 0.0, 0.0], [np.pi - 0.01, np.pi, 0.0, 0.0]])
    for _ in range(200):
        x = sys.step(x, np.zeros((2, 2)))
    assert abs(x[0, 0]) > 0.3
    assert abs(((x[1, 0]) % (2 * np.pi)) - np.pi) < 0.05


def test_render_draws_links():
    env = NLinkPendulumEnv(render_mode="rgb_array", n=3)
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (400, 400, 3) and img.dtype == np.uint8
    # some pixels are the link colour (tab:blue), the rest mostly white
    blue = (img[..., 2] > 150) & (img[..., 0] < 80)
    assert blue.sum() > 200
    env.close()


def test_pickle_roundtrip():
    sys = make_n_link_pendulum_system(n=2, damping=0.1)
    f2 = pickle.loads(pickle.dumps(sys.f))
    rng = np.random.default_rng(3)
    x, u = random_states(rng, 2, 30), rng.uniform(-10, 10, (30, 2))
    np.testing.assert_array_equal(f2(x, u), sys.f(x, u))


def test_layouts_broadcast_input_and_threads():
    """Non-contiguous/broadcast inputs and concurrent threads give the same numbers."""
    import threading

    sys = make_n_link_pendulum_system(n=3, damping=0.05)
    rng = np.random.default_rng(5)
    x, u = random_states(rng, 3, 5000), rng.uniform(-10, 10, (5000, 3))
    ref = sys.f(x, u)
    np.testing.assert_array_equal(sys.f(np.asfortranarray(x), np.asfortranarray(u)), ref)
    np.testing.assert_array_equal(sys.f(x[::2], u[::2]), ref[::2])
    one_u = sys.dynamics(x[:50], u[0])  # u broadcast over the batch (stride-0 view)
    np.testing.assert_allclose(one_u, sys.f(x[:50], np.repeat(u[:1], 50, axis=0)), rtol=1e-15)

    results: dict[int, np.ndarray] = {}

    def work(k: int) -> None:
        xs, us = x[k::2], u[k::2]
        for _ in range(20):
            results[k] = sys.f(xs, us)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    np.testing.assert_array_equal(results[0], ref[0::2])
    np.testing.assert_array_equal(results[1], ref[1::2])


@pytest.mark.parametrize("n", [MAX_LINKS + 1, 1000])
def test_n_above_the_limit_raises_before_deriving(n, monkeypatch):
    import ni4c_envs._codegen as codegen
    import ni4c_envs._kane as kane

    def no_derivation(*args, **kwargs):
        raise AssertionError("the symbolic derivation must not start for n > MAX_LINKS")

    monkeypatch.setattr(codegen, "compile_dynamics", no_derivation)
    monkeypatch.setattr(codegen, "derive", no_derivation)
    monkeypatch.setattr(kane, "derive", no_derivation)
    match = rf"n must be an integer <= {MAX_LINKS} \(MAX_LINKS\), got {n}"
    with pytest.raises(ValueError, match=match):
        gym.make("NLinkPendulum-v0", n=n)
    with pytest.raises(ValueError, match=match):
        gym.make_vec("NLinkPendulum-v0", num_envs=2, vectorization_mode="vector_entry_point", n=n)
    assert MAX_LINKS == 8 and f"n <= {MAX_LINKS}" in NLinkPendulumEnv.__doc__.replace("1 <= ", "")


@pytest.mark.slow
def test_the_largest_n_still_builds():
    env = gym.make("NLinkPendulum-v0", n=MAX_LINKS)
    assert env.observation_space.shape == (2 * MAX_LINKS,)
