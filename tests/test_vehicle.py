"""VehiclePath-v0: the path-error model against a simulation in world coordinates."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy.integrate import solve_ivp

import ni4c_envs  # noqa: F401  (registers the ids)
from ni4c_envs.vehicle import VehiclePathEnv, make_vehicle_path_system

ENV_ID = "VehiclePath-v0"
V, L = 2.0, 1.0


def world_rhs(t, s, steer, v=V, wheelbase=L):
    """Front-axle kinematic bicycle in the world frame: s = (X, Y, psi).

    The front wheel moves with speed v along psi + delta; the rear wheel (at front - L e_psi)
    has no side slip, which gives psi' = v sin(delta) / L.
    """
    X, Y, psi = s
    delta = steer(t)
    return [v * np.cos(psi + delta), v * np.sin(psi + delta), v * np.sin(delta) / wheelbase]


def path_errors(sol_y, kappa):
    """d_e (left of the path positive) and theta_e from world states, computed geometrically.

    Path: through the origin with tangent +X there; straight (kappa = 0) or a circle with
    centre (0, 1/kappa), counter-clockwise for kappa > 0 (left turn), clockwise for kappa < 0.
    """
    X, Y, psi = sol_y
    if kappa == 0.0:
        d_e, tangent = Y, np.zeros_like(X)
    else:
        radius = 1.0 / kappa
        rx, ry = X, Y - radius
        r = np.hypot(rx, ry)
        phi = np.arctan2(ry, rx)  # polar angle of the front axle around the centre
        d_e = np.sign(kappa) * (abs(radius) - r)
        tangent = phi + np.sign(kappa) * np.pi / 2
    theta_e = (psi - tangent + np.pi) % (2 * np.pi) - np.pi
    return d_e, theta_e


def compare_with_world(kappa, x0, steer, t_end=3.0):
    system = make_vehicle_path_system(speed=V, wheelbase=L, curvature=kappa)
    t_eval = np.linspace(0.0, t_end, 61)
    # world frame: nearest path point of the start is the origin, left normal = +Y
    world = solve_ivp(world_rhs, (0, t_end), [0.0, x0[0], x0[1]], args=(steer,),
                      t_eval=t_eval, rtol=1e-11, atol=1e-12, method="DOP853")
    d_w, th_w = path_errors(world.y, kappa)
    model = solve_ivp(
        lambda t, x: system.dynamics(x, np.array([steer(t)])), (0, t_end), x0,
        t_eval=t_eval, rtol=1e-11, atol=1e-12, method="DOP853",
    )
    return system, (d_w, th_w), model.y


def steering_signal(u_eq):
    return lambda t: u_eq + 0.3 * np.sin(1.7 * t) - 0.15 * np.cos(0.6 * t)


@pytest.mark.parametrize("kappa", [0.0, 0.2, -0.15])
def test_error_model_equals_world_frame_simulation(kappa):
    u_eq = float(np.arcsin(kappa * L))
    x0 = np.array([-0.5, -u_eq + 0.3])
    system, (d_w, th_w), (d_m, th_m) = compare_with_world(kappa, x0, steering_signal(u_eq))
    np.testing.assert_allclose(d_m, d_w, atol=1e-7)
    np.testing.assert_allclose(th_m, th_w, atol=1e-7)
    # the run was informative: the errors changed a lot and stayed inside X
    assert np.ptp(d_w) > 0.5 and np.ptp(th_w) > 0.3
    assert system.in_bounds(np.stack([d_w, th_w], axis=1)).all()


def test_straight_model_fails_on_curved_world():
    # the curvature term matters: the straight-line model does not reproduce a circle
    x0 = np.array([0.3, 0.1])
    steer = steering_signal(0.0)
    _, (d_w, th_w), _ = compare_with_world(0.2, x0, steer)
    _, _, (d_s, th_s) = compare_with_world(0.0, x0, steer)
    assert np.abs(th_s - th_w).max() > 0.1


@pytest.mark.parametrize("kappa", [0.25, 0.1, -0.2])
def test_equilibrium_of_curved_path(kappa):
    system = make_vehicle_path_system(curvature=kappa)
    u_eq = np.arcsin(kappa * L)
    np.testing.assert_allclose(system.u_eq, [u_eq])
    np.testing.assert_allclose(system.x_eq, [0.0, -u_eq])
    np.testing.assert_allclose(system.dynamics(system.x_eq, system.u_eq), 0.0, atol=1e-14)
    assert abs(u_eq) <= 0.5 * system.u_high[0]
    # in the world frame the vehicle at x_eq with u_eq drives along the circle forever
    world = solve_ivp(world_rhs, (0, 10.0), [0.0, 0.0, -u_eq], args=(lambda t: u_eq,),
                      t_eval=np.linspace(0, 10, 21), rtol=1e-11, atol=1e-12)
    d_w, th_w = path_errors(world.y, kappa)
    np.testing.assert_allclose(d_w, 0.0, atol=1e-8)
    np.testing.assert_allclose(th_w, -u_eq, atol=1e-8)
    # train region centred on x_eq, inside X
    tr = system.train_region
    np.testing.assert_allclose(tr.mean(axis=0), system.x_eq, atol=1e-15)
    np.testing.assert_allclose(tr[1] - tr[0], [2.0, np.pi / 2])
    assert (tr[0] >= system.state_bounds[0]).all() and (tr[1] <= system.state_bounds[1]).all()


def test_straight_path_closed_form_and_zero_input_field():
    system = make_vehicle_path_system()
    rng = np.random.default_rng(0)
    x = rng.uniform([-3, -np.pi / 2], [3, np.pi / 2], size=(100, 2))
    u = rng.uniform(-np.pi / 6, np.pi / 6, size=(100, 1))
    ref = np.stack([V * np.sin(x[:, 1] + u[:, 0]), V * np.sin(u[:, 0]) / L], axis=1)
    np.testing.assert_allclose(system.dynamics(x, u), ref, rtol=1e-13, atol=1e-15)
    f0 = system.dynamics(x, np.zeros((100, 1)))
    np.testing.assert_allclose(f0[:, 1], 0.0, atol=0)  # heading error needs steering
    # non-affine in u: f(x, u) - f(x, 0) is not linear in u
    d1 = system.dynamics(x, u) - f0
    d2 = system.dynamics(x, 2 * u) - f0
    assert np.abs(d2 - 2 * d1).max() > 1e-2


def test_batched_f_equals_loop_over_single_states():
    system = make_vehicle_path_system(curvature=0.2)
    rng = np.random.default_rng(1)
    x = rng.uniform(-1.5, 1.5, size=(50, 2))
    u = rng.uniform(-0.5, 0.5, size=(50, 1))
    looped = np.stack([system.dynamics(x[k], u[k]) for k in range(50)])
    np.testing.assert_allclose(system.dynamics(x, u), looped, rtol=0, atol=1e-15)


def test_system_description_defaults():
    system = make_vehicle_path_system()
    np.testing.assert_allclose(system.Q, np.diag([0.96, 0.04]))
    assert system.alpha == 0.05 and system.angle_indices == ()
    np.testing.assert_allclose(system.u_high, [np.pi / 6])
    np.testing.assert_allclose(system.state_bounds, [[-3, -np.pi / 2], [3, np.pi / 2]])
    np.testing.assert_allclose(system.train_region, [[-1, -np.pi / 4], [1, np.pi / 4]])
    np.testing.assert_allclose(system.x_eq, 0.0)
    np.testing.assert_allclose(system.u_eq, 0.0)


def test_heading_error_not_wrapped_and_driving_away_terminates():
    env = VehiclePathEnv()
    env.reset(options={"state": [0.0, np.pi / 2 - 0.005]})
    _, reward, terminated, _, info = env.step(np.array([np.pi / 6], dtype=np.float32))
    assert terminated  # theta_e left [-pi/2, pi/2]
    assert info["state"][1] > np.pi / 2
    assert reward < -env.terminal_penalty * 0.99
    env.reset(options={"state": [2.995, 1.0]})
    _, _, terminated, _, _ = env.step(np.zeros(1, dtype=np.float32))
    assert terminated  # d_e > 3


@pytest.mark.parametrize(
    "bad",
    [
        {"speed": 0.0},
        {"speed": -1.0},
        {"wheelbase": 0.0},
        {"steer_max": 0.0},
        {"steer_max": 2.0},
        {"curvature": 0.4},  # radius 2.5 < crosstrack bound 3
        {"curvature": -0.3},  # arcsin(0.3) = 0.305 > 0.5 * pi/6
        {"curvature": float("nan")},
        {"Q": [1.0, 0.0]},
        {"alpha": 0.0},
        {"alpha": -1.0},
    ],
)
def test_bad_kwargs_raise_at_make(bad):
    with pytest.raises(ValueError):
        gym.make(ENV_ID, **bad)


@pytest.mark.parametrize("kwargs", [{}, {"curvature": 0.2}])
def test_check_env(kwargs):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(gym.make(ENV_ID, **kwargs).unwrapped)
    others = [str(w.message) for w in caught if "symmetric and normalized" not in str(w.message)]
    assert others == []


def test_render_shows_vehicle_and_steering():
    env = gym.make(ENV_ID, render_mode="rgb_array", curvature=0.2)
    env.reset(options={"state": [0.5, 0.2]})
    a = env.render()
    env.unwrapped.state = np.array([0.5, 0.2])
    env.unwrapped.last_action = np.array([-0.5])
    b = env.render()
    assert a.shape[2] == 3 and a.dtype == np.uint8 and a.std() > 0
    assert np.abs(a.astype(int) - b.astype(int)).sum() > 0  # the steered wheel moved
    env.step(np.array([0.3], dtype=np.float32))
    np.testing.assert_allclose(env.unwrapped.last_action, [0.3], rtol=1e-6)
    env.close()


def test_vector_env_matches_single_envs():
    n = 4
    venv = gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="vector_entry_point",
                        curvature=-0.1)
    _, info = venv.reset(seed=5)
    state0 = info["state"]
    assert state0.shape == (n, 2)
    singles = [VehiclePathEnv(curvature=-0.1) for _ in range(n)]
    for env, s in zip(singles, state0, strict=True):
        env.reset(options={"state": s})
    rng = np.random.default_rng(2)
    for _ in range(15):
        a = rng.uniform(-0.5, 0.5, size=(n, 1)).astype(np.float32)
        obs, rew, *_ = venv.step(a)
        for k, env in enumerate(singles):
            o, r, *_ = env.step(a[k])
            np.testing.assert_array_equal(obs[k], o)
            np.testing.assert_allclose(rew[k], r, rtol=1e-12)
