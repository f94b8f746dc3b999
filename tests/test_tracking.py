"""NLinkPendulumTrack-v0: error dynamics against hand-written 2-link inverse dynamics."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ni4c_envs  # noqa: F401  (registers the ids)
from ni4c_envs.n_link_pendulum import make_n_link_pendulum_system
from ni4c_envs.n_link_pendulum_track import NLinkPendulumTrackEnv, make_n_link_pendulum_track_system
from ni4c_envs.system import rk4_step


def reference_by_hand(params, phi):
    """r_i = sum_k a_ik sin(k phi + c_ik) and its first two time derivatives (dphi/dt = w0)."""
    a = np.asarray(params["reference_amplitudes"])
    c = np.asarray(params["reference_phases"])
    w0 = params["w0"]
    k = np.arange(1, a.shape[1] + 1)
    arg = k[None, None, :] * np.asarray(phi)[:, None, None] + c[None]  # (B, n, K)
    r = (a * np.sin(arg)).sum(-1)
    rd = w0 * (k * a * np.cos(arg)).sum(-1)
    rdd = -(w0**2) * (k**2 * a * np.sin(arg)).sum(-1)
    return r, rd, rdd


def feedforward_by_hand(params, phi):
    """Inverse dynamics from the hand-written 2-link equations (settings.md, q from down):

    u0 = (m1+m2) l1^2 q0'' + m2 l1 l2 c q1'' + m2 l1 l2 s q1'^2 + (m1+m2) g l1 sin q0 + b q0'
    u1 = m2 l2^2 q1'' + m2 l1 l2 c q0'' - m2 l1 l2 s q0'^2 + m2 g l2 sin q1 + b q1'
    evaluated on the reference (q = r + pi, q' = r', q'' = r'').
    """
    m1, m2 = params["masses"]
    l1, l2 = params["lengths"]
    g, b = params["g"], params["damping"]
    r, rd, rdd = reference_by_hand(params, phi)
    q0, q1 = r[:, 0] + np.pi, r[:, 1] + np.pi
    c, s = np.cos(q0 - q1), np.sin(q0 - q1)
    u0 = (
        (m1 + m2) * l1**2 * rdd[:, 0]
        + m2 * l1 * l2 * c * rdd[:, 1]
        + m2 * l1 * l2 * s * rd[:, 1] ** 2
        + (m1 + m2) * g * l1 * np.sin(q0)
        + b * rd[:, 0]
    )
    u1 = (
        m2 * l2**2 * rdd[:, 1]
        + m2 * l1 * l2 * c * rdd[:, 0]
        - m2 * l1 * l2 * s * rd[:, 0] ** 2
        + m2 * g * l2 * np.sin(q1)
        + b * rd[:, 1]
    )
    return np.stack([u0, u1], axis=1)


@pytest.mark.parametrize(
    "kwargs", [{}, {"reference_seed": 5, "damping": 0.2, "masses": [1.0, 0.5]}]
)
def test_zero_error_is_invariant_under_exact_feedforward(kwargs):
    sys = make_n_link_pendulum_track_system(**kwargs)
    p = sys.params
    phi = np.linspace(-np.pi, np.pi, 257)
    x = np.zeros((phi.size, 5))
    x[:, 4] = phi
    uff = feedforward_by_hand(p, phi)
    dx = sys.f(x, uff)
    np.testing.assert_allclose(dx[:, :4], 0.0, atol=1e-11)
    np.testing.assert_allclose(dx[:, 4], p["w0"])
    # the module's own feed-forward (computed from f alone) agrees
    np.testing.assert_allclose(sys.f.feedforward(phi), uff, atol=1e-9)

    # and a simulation from zero error with u = u_ff(phi(t)) stays at zero error
    def closed_loop(z, _u):
        return sys.f(z, feedforward_by_hand(p, z[:, 4]))

    z = np.zeros((4, 5))
    z[:, 4] = [-3.0, -1.0, 0.5, 2.5]
    for _ in range(1000):  # 1 s, RK4 dt = 1e-3 (open-loop unstable: errors would grow fast)
        z = rk4_step(closed_loop, z, None, 1e-3)
    assert np.abs(z[:, :4]).max() < 1e-7


def test_error_dynamics_match_the_pendulum_in_absolute_coordinates():
    """Tracking state and the plain pendulum, same input: e_theta(t) = theta(t) - r(phi(t))."""
    sys = make_n_link_pendulum_track_system(reference_seed=3)
    pend = make_n_link_pendulum_system(n=2)
    p = sys.params
    rng = np.random.default_rng(0)
    B = 6
    x = np.hstack([rng.uniform(-0.5, 0.5, (B, 4)), rng.uniform(-np.pi, np.pi, (B, 1))])
    r, rd, _ = reference_by_hand(p, x[:, 4])
    xp = np.hstack([r + x[:, :2], rd + x[:, 2:4]])
    u = rng.uniform(-10, 10, (B, 2))
    for _ in range(1000):  # 1 s, RK4 at dt = 1e-3 in both coordinates
        x = sys.step(x, u, dt=1e-3)
        xp = pend.step(xp, u, dt=1e-3)
    r, rd, _ = reference_by_hand(p, x[:, 4])
    wrap = lambda a: (a + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
    np.testing.assert_allclose(wrap(xp[:, :2] - r - x[:, :2]), 0.0, atol=1e-8)
    np.testing.assert_allclose(xp[:, 2:] - rd - x[:, 2:4], 0.0, atol=1e-7)
    assert np.abs(xp[:, 2:]).max() > 1.0  # it really moved


def test_reference_reproducible_from_seed():
    a = make_n_link_pendulum_track_system(reference_seed=7)
    b = make_n_link_pendulum_track_system(reference_seed=7)
    c = make_n_link_pendulum_track_system(reference_seed=8)
    assert a.params["reference_amplitudes"] == b.params["reference_amplitudes"]
    assert a.params["reference_phases"] == b.params["reference_phases"]
    assert a.params["reference_phases"] != c.params["reference_phases"]
    env1 = gym.make("NLinkPendulumTrack-v0", reference_seed=7)
    env1.reset(seed=123)  # the env's seed does not change the reference
    assert env1.unwrapped.system.params["reference_phases"] == a.params["reference_phases"]
    x = np.random.default_rng(1).uniform(-1, 1, (20, 5))
    u = np.random.default_rng(2).uniform(-10, 10, (20, 2))
    np.testing.assert_array_equal(a.f(x, u), b.f(x, u))
    assert not np.allclose(a.f(x, u), c.f(x, u))
    # the drawn amplitudes follow the documented rule
    amp = np.asarray(a.params["reference_amplitudes"])
    np.testing.assert_allclose(amp.sum(axis=1), 0.3)
    assert np.all(amp[:, 0] > amp[:, 1])


def test_default_references_are_trackable_inside_the_bound():
    phi = np.linspace(-np.pi, np.pi, 721)
    for seed in range(10):
        p = make_n_link_pendulum_track_system(reference_seed=seed).params
        uff = feedforward_by_hand(p, phi)
        assert np.abs(uff).max() < 5.0  # well inside |u| <= 10


def test_batched_equals_loop():
    sys = make_n_link_pendulum_track_system()
    rng = np.random.default_rng(4)
    x = np.hstack([rng.uniform(-3, 3, (50, 4)), rng.uniform(-np.pi, np.pi, (50, 1))])
    u = rng.uniform(-10, 10, (50, 2))
    loop = np.stack([sys.dynamics(x[k], u[k]) for k in range(50)])
    np.testing.assert_allclose(sys.f(x, u), loop, rtol=1e-12, atol=1e-12)


def test_system_facts():
    sys = make_n_link_pendulum_track_system()
    assert sys.state_dim == 5 and sys.action_dim == 2
    assert sys.error_indices == (0, 1, 2, 3)
    assert sys.angle_indices == (0, 1, 4)
    np.testing.assert_allclose(np.diag(sys.Q), [0.60, 0.32, 0.045, 0.035])
    assert sys.alpha == 0.5
    np.testing.assert_allclose(sys.x_eq, 0.0)
    np.testing.assert_allclose(sys.u_eq, 0.0)
    np.testing.assert_allclose(sys.state_bounds[:, 2:4], [[-10, -10], [10, 10]])
    np.testing.assert_allclose(sys.train_region[:, 4], [-np.pi, np.pi])
    # V ignores the phase
    x = np.array([0.1, -0.2, 0.3, 0.0, 0.0])
    y = x.copy()
    y[4] = 2.0
    assert sys.lyapunov(x) == pytest.approx(sys.lyapunov(y))
    assert sys.state_names[-1] == "phi"


@pytest.mark.parametrize(
    "kwargs",
    [
        {"w0": 0.0},
        {"amplitude": -0.1},
        {"amplitude": 2.0},
        {"n_harmonics": 0},
        {"reference_seed": "a"},
        {"masses": [1.0, -1.0]},
        {"alpha": -1.0},
        {"Q": np.diag([1.0, 1.0, 1.0, 0.0])},
    ],
)
def test_bad_kwargs_raise_at_make(kwargs):
    with pytest.raises(ValueError):
        gym.make("NLinkPendulumTrack-v0", **kwargs)


def test_check_env_and_vector_env():
    env = gym.make("NLinkPendulumTrack-v0")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*symmetric and normalized.*")
        check_env(env.unwrapped)
    venv = gym.make_vec(
        "NLinkPendulumTrack-v0", num_envs=3, vectorization_mode="vector_entry_point"
    )
    obs, _ = venv.reset(seed=0)
    assert obs.shape == (3, 5)
    obs, rew, *_ = venv.step(np.zeros((3, 2)))
    assert rew.shape == (3,)


def test_render_shows_links_and_ghost():
    env = NLinkPendulumTrackEnv(render_mode="rgb_array")
    env.reset(seed=0, options={"state": np.array([0.8, -0.8, 0.0, 0.0, 1.0])})
    img = env.render()
    assert img.shape == (400, 400, 3)
    blue = (img[..., 2] > 150) & (img[..., 0] < 80)
    grey = (
        (np.abs(img[..., 0].astype(int) - img[..., 2]) < 8)
        & (img[..., 0] > 120)
        & (img[..., 0] < 200)
    )
    assert blue.sum() > 200 and grey.sum() > 100
    env.close()


def test_tracking_n_above_the_pendulum_limit_raises(monkeypatch):
    import ni4c_envs._codegen as codegen
    from ni4c_envs.n_link_pendulum import MAX_LINKS

    def no_derivation(*args, **kwargs):
        raise AssertionError("the symbolic derivation must not start for n > MAX_LINKS")

    monkeypatch.setattr(codegen, "compile_dynamics", no_derivation)
    for make in (
        lambda: gym.make("NLinkPendulumTrack-v0", n=MAX_LINKS + 1),
        lambda: gym.make_vec(
            "NLinkPendulumTrack-v0", num_envs=2, vectorization_mode="vector_entry_point", n=500
        ),
    ):
        with pytest.raises(ValueError, match=rf"n must be an integer <= {MAX_LINKS}"):
            make()
