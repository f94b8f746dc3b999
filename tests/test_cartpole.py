"""CartPole-NI4C-v0: Kane-derived equations against hand-written references."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ni4c_envs  # noqa: F401  (registers the ids)
from ni4c_envs.cartpole import CartPoleEnv, cartpole_energy, make_cartpole_system
from ni4c_envs.system import rk4_step

ENV_ID = "CartPole-NI4C-v0"
PARAM_SETS = [
    {},  # defaults: M = 1, m = 0.1, l = 1, g = 9.81
    {"cart_mass": 2.3, "pole_mass": 0.7, "pole_length": 0.6, "g": 9.0},
]


def lagrange_reference(x: np.ndarray, u: np.ndarray, M, m, ell, g) -> np.ndarray:
    """dx/dt from the Lagrange equations, solved state by state with a 2x2 linear solve.

    (M + m) x'' + m l cos(th) th'' - m l sin(th) th'^2 = F
    m l cos(th) x'' + m l^2 th'' - m g l sin(th) = 0
    with theta from the upright, positive leaning towards +x.
    """
    out = np.empty_like(x)
    for k, (_, th, v, om) in enumerate(x):
        mass = np.array([[M + m, m * ell * np.cos(th)], [m * ell * np.cos(th), m * ell**2]])
        rhs = np.array([u[k, 0] + m * ell * np.sin(th) * om**2, m * g * ell * np.sin(th)])
        xdd, thdd = np.linalg.solve(mass, rhs)
        out[k] = (v, om, xdd, thdd)
    return out


def bob_energy(x: np.ndarray, M, m, ell, g) -> np.ndarray:
    """Energy from world-frame positions/velocities of cart and bob (zero at the lowest bob)."""
    cart_pos, th, v, om = x[:, 0], x[:, 1], x[:, 2], x[:, 3]
    bob_y = ell * np.cos(th)
    # world velocity of the bob = d/dt (cart_pos + l sin th, l cos th)
    bob_vx = v + ell * np.cos(th) * om
    bob_vy = -ell * np.sin(th) * om
    del cart_pos
    kinetic = 0.5 * M * v**2 + 0.5 * m * (bob_vx**2 + bob_vy**2)
    return kinetic + m * g * (bob_y + ell)


def _params(system):
    p = system.params
    return p["cart_mass"], p["pole_mass"], p["pole_length"], p["g"]


@pytest.mark.parametrize("kwargs", PARAM_SETS)
def test_kane_f_equals_lagrange_closed_form(kwargs):
    system = make_cartpole_system(**kwargs)
    rng = np.random.default_rng(0)
    x = rng.uniform([-4, -np.pi, -8, -8], [4, np.pi, 8, 8], size=(200, 4))
    u = rng.uniform(-50, 50, size=(200, 1))
    np.testing.assert_allclose(
        system.dynamics(x, u), lagrange_reference(x, u, *_params(system)), rtol=1e-10, atol=1e-10
    )


def test_batched_f_equals_loop_over_single_states():
    system = make_cartpole_system()
    rng = np.random.default_rng(1)
    x = rng.uniform(-3, 3, size=(64, 4))
    u = rng.uniform(-50, 50, size=(64, 1))
    batched = system.dynamics(x, u)
    looped = np.stack([system.dynamics(x[k], u[k]) for k in range(64)])
    assert batched.shape == (64, 4)
    np.testing.assert_allclose(batched, looped, rtol=0, atol=1e-14)


@pytest.mark.parametrize("kwargs", PARAM_SETS)
def test_energy_conserved_without_input(kwargs):
    system = make_cartpole_system(**kwargs)
    params = _params(system)
    x = np.array(
        [
            [0.0, 0.3, 0.0, 0.0],
            [0.5, -1.2, 1.0, 2.0],
            [-1.0, 2.5, -0.5, -1.0],  # large swings through the bottom
            [0.0, np.pi - 0.1, 0.0, 0.0],
        ]
    )
    u = np.zeros((len(x), 1))
    e0 = bob_energy(x, *params)
    M, m, ell, g = params  # the module's helper: same energy, potential zero at hinge height
    np.testing.assert_allclose(cartpole_energy(system, x) + m * g * ell, e0, rtol=1e-13)
    dt, worst = 1e-3, 0.0
    for _ in range(10_000):  # 10 s; no wrapping, so positions stay continuous
        x = rk4_step(system.f, x, u, dt)
        worst = max(worst, float(np.max(np.abs(bob_energy(x, *params) - e0) / e0)))
    assert worst < 1e-6
    # the motion was not trivial: the pendulum really swung
    assert np.abs(x[:, 1] - np.array([0.3, -1.2, 2.5, np.pi - 0.1])).max() > 0.5


@pytest.mark.parametrize("kwargs", PARAM_SETS)
def test_linearisation_at_upright_matches_textbook(kwargs):
    system = make_cartpole_system(**kwargs)
    M, m, ell, g = _params(system)
    h = 1e-6
    x0, u0 = np.zeros(4), np.zeros(1)
    A = np.stack(
        [(system.dynamics(x0 + h * e, u0) - system.dynamics(x0 - h * e, u0)) / (2 * h)
         for e in np.eye(4)],
        axis=1,
    )
    B = (system.dynamics(x0, u0 + h) - system.dynamics(x0, u0 - h)) / (2 * h)
    A_ref = np.zeros((4, 4))
    A_ref[0, 2] = A_ref[1, 3] = 1.0
    A_ref[2, 1] = -m * g / M  # x'' = (F - m g theta) / M
    A_ref[3, 1] = (M + m) * g / (M * ell)  # theta'' = ((M + m) g theta - F) / (M l)
    B_ref = np.array([0.0, 0.0, 1.0 / M, -1.0 / (M * ell)])
    np.testing.assert_allclose(A, A_ref, atol=1e-7)
    np.testing.assert_allclose(B, B_ref, atol=1e-7)
    if not kwargs:  # the default numbers
        np.testing.assert_allclose([A[2, 1], A[3, 1], B[2], B[3]], [-0.981, 10.791, 1.0, -1.0],
                                   atol=1e-6)
    np.testing.assert_allclose(system.dynamics(x0, u0), 0.0, atol=0)


def test_system_description():
    system = make_cartpole_system()
    np.testing.assert_allclose(np.diag(system.Q), [0.0001, 1.0, 0.0001, 0.004])
    assert system.Q.shape == (4, 4) and system.alpha == 0.5
    assert system.angle_indices == (1,)
    np.testing.assert_allclose(system.u_high, [50.0])
    np.testing.assert_allclose(system.u_low, [-50.0])
    np.testing.assert_allclose(system.state_bounds[1], [5.0, np.pi, 10.0, 10.0])
    np.testing.assert_allclose(system.train_region[1], [1.0, np.pi / 6, 1.0, 1.0])
    np.testing.assert_allclose(system.roa_region[1], [2.5, np.pi / 2, 2.5, 5.0])
    np.testing.assert_allclose(system.train_region[0], -system.train_region[1])
    assert system.in_bounds(np.array([[0.0, 3.0, 0.0, 0.0]]))[0]  # theta is exempt
    assert not system.in_bounds(np.array([[5.1, 0.0, 0.0, 0.0]]))[0]
    assert not system.in_bounds(np.array([[0.0, 0.0, 0.0, 10.5]]))[0]


@pytest.mark.parametrize(
    "bad",
    [
        {"cart_mass": 0.0},
        {"pole_mass": -0.1},
        {"pole_length": 0.0},
        {"force_max": 0.0},
        {"g": -1.0},
        {"Q": [1.0, -1.0, 1.0, 1.0]},
        {"Q": [1.0, 1.0]},
        {"alpha": 0.0},
        {"dt": -0.01},
    ],
)
def test_bad_kwargs_raise_at_make(bad):
    with pytest.raises(ValueError):
        gym.make(ENV_ID, **bad)


def test_check_env_and_kwargs_reach_the_plant():
    env = gym.make(ENV_ID, pole_length=0.5)
    assert env.unwrapped.system.params["pole_length"] == 0.5
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(gym.make(ENV_ID).unwrapped)
    others = [str(w.message) for w in caught if "symmetric and normalized" not in str(w.message)]
    assert others == []


def test_step_wraps_angle_and_terminates_outside_x():
    env = CartPoleEnv()
    env.reset(seed=0, options={"state": [0.0, np.pi - 1e-3, 0.0, 5.0]})
    _, _, terminated, _, info = env.step(np.zeros(1, dtype=np.float32))
    assert not terminated
    assert -np.pi <= info["state"][1] < 0.0  # crossed pi and was wrapped
    env.reset(options={"state": [4.99, 0.0, 9.0, 0.0]})
    _, reward, terminated, _, _ = env.step(np.array([50.0], dtype=np.float32))
    assert terminated and reward < -env.terminal_penalty * 0.99


def test_push_accelerates_cart_and_tips_pole_backwards():
    # sign convention check: a push to +x accelerates the cart to +x, the pole leans to -x
    d = make_cartpole_system().dynamics(np.zeros(4), np.array([10.0]))
    assert d[2] > 0 and d[3] < 0


def test_render_shows_the_pole_angle():
    env = gym.make(ENV_ID, render_mode="rgb_array")
    env.reset(options={"state": [0.0, 0.0, 0.0, 0.0]})
    upright = env.render()
    env.reset(options={"state": [0.0, 1.0, 0.0, 0.0]})
    tilted = env.render()
    assert upright.shape == tilted.shape and upright.shape[2] == 3 and upright.dtype == np.uint8
    assert np.abs(upright.astype(int) - tilted.astype(int)).sum() > 0
    env.close()


def test_vector_env_matches_single_envs():
    n = 3
    venv = gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="vector_entry_point")
    x0 = np.array([[0.1, 0.2, 0.0, 0.0], [-0.5, -0.4, 0.3, 0.1], [0.0, 0.5, -0.2, 0.9]])
    venv.reset(seed=0, options={"state": x0})
    singles = [CartPoleEnv() for _ in range(n)]
    for env, s in zip(singles, x0, strict=True):
        env.reset(options={"state": s})
    rng = np.random.default_rng(3)
    for _ in range(20):
        a = rng.uniform(-50, 50, size=(n, 1)).astype(np.float32)
        obs, rew, *_ = venv.step(a)
        for k, env in enumerate(singles):
            o, r, *_ = env.step(a[k])
            np.testing.assert_allclose(obs[k], o, rtol=0, atol=0)
            np.testing.assert_allclose(rew[k], r, rtol=1e-12)
