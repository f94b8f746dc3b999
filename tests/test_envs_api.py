"""The Gymnasium API of every registered plant and of a user's own `ControlEnv`."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ni4c_envs
from ni4c_envs import ControlEnv, ControlSystem, ControlVectorEnv
from ni4c_envs.wrappers import ZeroInputQuery

# every registered id, the pendulum for n = 1..4
CASES = [("NLinkPendulum-v0", {"n": n}) for n in (1, 2, 3, 4)] + [
    (env_id, {}) for env_id in ni4c_envs.ENV_IDS if env_id != "NLinkPendulum-v0"
]
CASE_IDS = [f"{i}-{k}" if k else i for i, k in CASES]


def double_integrator(**overrides) -> ControlSystem:
    kwargs = dict(
        name="double-integrator",
        state_dim=2,
        action_dim=1,
        dt=0.05,
        f=lambda x, u: np.stack([x[:, 1], u[:, 0]], axis=1),
        state_bounds=[[-5.0, -5.0], [5.0, 5.0]],
        train_region=[[-1.0, -1.0], [1.0, 1.0]],
        Q=[1.0, 0.5],
        alpha=0.5,
        u_low=[-1.0],
        u_high=[1.0],
    )
    kwargs.update(overrides)
    return ControlSystem(**kwargs)


@pytest.mark.parametrize(("env_id", "kwargs"), CASES, ids=CASE_IDS)
def test_gymnasium_check_env_without_warnings(env_id, kwargs):
    env = gym.make(env_id, **kwargs)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    # the one expected advice: normalise the action space (actions are physical units by design;
    # PPO gets a RescaleAction wrapper)
    messages = [str(w.message) for w in caught if "symmetric and normalized" not in str(w.message)]
    assert messages == []
    # rgb_array rendering is checked by check_env through the spec; also look at one frame
    frame = gym.make(env_id, render_mode="rgb_array", **kwargs)
    frame.reset(seed=0)
    img = frame.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert img.std() > 0  # something was drawn
    frame.close()


@pytest.mark.parametrize(("env_id", "kwargs"), CASES, ids=CASE_IDS)
def test_sb3_check_env(env_id, kwargs):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(env_id, **kwargs)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3_check_env(env, warn=True)
    # the only advice expected: normalise the action space (PPO gets RescaleAction)
    others = [str(w.message) for w in caught if "symmetric and normalized" not in str(w.message)]
    assert others == []


@pytest.mark.parametrize(("env_id", "kwargs"), CASES, ids=CASE_IDS)
def test_spaces_system_and_registered_limit(env_id, kwargs):
    env = gym.make(env_id, **kwargs)
    system = env.unwrapped.system
    assert isinstance(system, ControlSystem)
    assert env.spec.max_episode_steps == 200
    assert env.observation_space.shape == (system.state_dim,)
    assert env.observation_space.dtype == np.float32
    assert np.isfinite(env.observation_space.low).all()
    assert np.isfinite(env.observation_space.high).all()
    np.testing.assert_allclose(env.action_space.low, system.u_low.astype(np.float32))
    np.testing.assert_allclose(env.action_space.high, system.u_high.astype(np.float32))
    # the equilibrium is an equilibrium of the black box (a tracking task has none: its
    # exogenous reference phase keeps moving and the feed-forward is state-dependent)
    if len(system.error_indices) == system.state_dim:
        np.testing.assert_allclose(env.unwrapped.f(system.x_eq, system.u_eq), 0.0, atol=1e-9)
    # the regions lie inside X
    for box in (system.train_region, system.roa_region):
        assert system.in_bounds(box).all()


def test_pendulum_state_dimension_follows_n():
    assert gym.make("NLinkPendulum-v0", n=3).observation_space.shape == (6,)
    assert gym.make("NLinkPendulum-v0").observation_space.shape == (4,)


@pytest.mark.parametrize(
    ("env_id", "kwargs"), CASES[:2] + CASES[4:], ids=CASE_IDS[:2] + CASE_IDS[4:]
)
def test_seeded_reset_is_reproducible_and_inside_regions(env_id, kwargs):
    env = gym.make(env_id, **kwargs)
    system = env.unwrapped.system
    a = [env.reset(seed=7)[1]["state"], env.reset()[1]["state"]]
    b = [env.reset(seed=7)[1]["state"], env.reset()[1]["state"]]
    np.testing.assert_array_equal(np.array(a), np.array(b))
    assert not np.array_equal(a[0], a[1])
    starts = np.array([env.reset()[1]["state"] for _ in range(200)])
    low, high = system.train_region
    assert ((starts >= low) & (starts <= high)).all()
    roa = np.array([env.reset(options={"region": "roa"})[1]["state"] for _ in range(200)])
    low, high = system.roa_region
    assert ((roa >= low) & (roa <= high)).all()
    # the roa box is larger than the train box somewhere (or equal): samples reach outside train
    if not np.allclose(system.roa_region, system.train_region):
        inside = ((roa >= system.train_region[0]) & (roa <= system.train_region[1])).all(axis=1)
        assert not inside.all()


@pytest.mark.parametrize(
    ("env_id", "kwargs"), CASES[:2] + CASES[4:], ids=CASE_IDS[:2] + CASE_IDS[4:]
)
def test_step_is_rk4_of_the_black_box_and_info_state_is_float64(env_id, kwargs):
    env = gym.make(env_id, **kwargs)
    base = env.unwrapped
    system = base.system
    x0 = system.sample(np.random.default_rng(0), 1, "train")[0]
    obs, info = env.reset(options={"state": x0})
    np.testing.assert_array_equal(info["state"], x0)
    assert info["state"].dtype == np.float64
    u = (0.3 * system.u_high).astype(np.float32).astype(np.float64)  # what the env receives
    # an independent RK4 of f with the action held, angles wrapped
    h = system.dt
    f = lambda x: base.f(x, u)  # noqa: E731
    k1 = f(x0)
    k2 = f(x0 + h / 2 * k1)
    k3 = f(x0 + h / 2 * k2)
    k4 = f(x0 + h * k3)
    expected = x0 + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    idx = list(system.angle_indices)
    expected[idx] = np.where(
        np.abs(expected[idx]) < np.pi,
        expected[idx],
        np.mod(expected[idx] + np.pi, 2 * np.pi) - np.pi,
    )
    obs, reward, terminated, truncated, info = env.step(u.astype(np.float32))
    np.testing.assert_allclose(info["state"], expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(obs, expected.astype(np.float32))
    e = system.error(x0)
    du = u - system.u_eq
    assert reward == pytest.approx(-(e @ system.Q @ e + du @ system.R @ du) * system.dt)
    assert not terminated and not truncated


@pytest.mark.parametrize(
    ("env_id", "kwargs"), CASES[:1] + CASES[4:], ids=CASE_IDS[:1] + CASE_IDS[4:]
)
def test_actions_outside_the_bound_are_clipped(env_id, kwargs):
    env = gym.make(env_id, **kwargs)
    system = env.unwrapped.system
    x0 = system.x_eq + 0.01
    env.reset(options={"state": x0})
    big = env.step((10 * system.u_high).astype(np.float32))[4]["state"]
    env.reset(options={"state": x0})
    at_bound = env.step(system.u_high.astype(np.float32))[4]["state"]
    np.testing.assert_array_equal(big, at_bound)


@pytest.mark.parametrize(
    ("env_id", "kwargs"), CASES[:1] + CASES[4:], ids=CASE_IDS[:1] + CASE_IDS[4:]
)
def test_leaving_x_terminates_with_a_penalty_that_never_pays(env_id, kwargs):
    env = gym.make(env_id, **kwargs)
    system = env.unwrapped.system
    low, high = system.state_bounds
    # a start just inside the edge of X in the first bounded coordinate, pushed outwards
    i = next(k for k in range(system.state_dim) if k not in system.angle_indices)
    x0 = system.x_eq.copy()
    x0[i] = high[i] - 1e-9
    rng = np.random.default_rng(0)
    terminated, total, steps = False, 0.0, 0
    env.reset(options={"state": x0})
    while not terminated and steps < 200:
        u = rng.uniform(system.u_low, system.u_high).astype(np.float32)
        _, r, terminated, truncated, info = env.step(u)
        total += r
        steps += 1
    if terminated:
        assert not system.in_bounds(info["state"])[0]
        # staying 200 steps at the worst state of X with the worst input costs no more
        assert -total >= system.worst_step_cost() * system.dt * (200 - steps)
        assert env.unwrapped.terminal_penalty >= system.worst_step_cost() * system.dt * 200


def test_terminal_penalty_on_a_user_plant_and_observation_clip():
    system = double_integrator()
    env = ControlEnv(system)
    env.reset(options={"state": [4.99, 5.0]})
    obs, r, terminated, _, info = env.step(np.array([1.0], dtype=np.float32))
    assert terminated
    assert info["state"][0] > 5.0
    assert env.observation_space.contains(obs)  # clipped into the Box; exact state in info
    worst = 5.0**2 * 1.0 + 5.0**2 * 0.5 + system.R[0, 0] * 1.0
    assert system.worst_step_cost() == pytest.approx(worst)
    assert r < -worst * system.dt * 200 + 1e-12


@pytest.mark.parametrize(
    ("env_id", "kwargs"), CASES[:2] + CASES[4:], ids=CASE_IDS[:2] + CASE_IDS[4:]
)
def test_batched_black_box_counts_queries_and_f0_is_zero_input(env_id, kwargs):
    env = ZeroInputQuery(gym.make(env_id, **kwargs))
    base = env.unwrapped
    system = base.system
    x = system.sample(np.random.default_rng(1), 16, "train")
    before = base.query_count
    f0 = env.f0(x)
    assert base.query_count == before + 16
    np.testing.assert_array_equal(f0, base.f(x, np.zeros((16, system.action_dim))))
    assert base.query_count == before + 32
    # reachable through the wrapper stack
    assert env.get_wrapper_attr("f0")(x[:1]).shape == (1, system.state_dim)
    assert env.get_wrapper_attr("system") is system
    # one step evaluates f at four RK4 stages
    env.reset(seed=0)
    before = base.query_count
    env.step(np.zeros(system.action_dim, dtype=np.float32))
    assert base.query_count == before + 4
    # single vectors in, single vectors out
    assert base.f(x[0], np.zeros(system.action_dim)).shape == (system.state_dim,)


@pytest.mark.parametrize(
    ("env_id", "kwargs"), CASES[:2] + CASES[4:], ids=CASE_IDS[:2] + CASE_IDS[4:]
)
def test_bad_inputs_raise_clear_errors(env_id, kwargs):
    env = gym.make(env_id, **kwargs)
    base = env.unwrapped
    nx, nu = base.system.state_dim, base.system.action_dim
    with pytest.raises(ValueError, match=rf"\({nx},\)"):
        base.f(np.zeros(nx + 1), np.zeros(nu))
    with pytest.raises(ValueError, match=rf"\({nu},\)"):
        base.f(np.zeros((3, nx)), np.zeros((3, nu + 1)))
    with pytest.raises(ValueError, match="batch sizes"):
        base.f(np.zeros((3, nx)), np.zeros((2, nu)))
    with pytest.raises(ValueError, match="NaN or inf"):
        base.f(np.full(nx, np.nan), np.zeros(nu))
    with pytest.raises(ValueError, match="NaN or inf"):
        base.f(np.zeros(nx), np.full(nu, np.inf))
    with pytest.raises(ValueError, match="NaN or inf"):
        env.reset(options={"state": np.full(nx, np.nan)})
    with pytest.raises(ValueError, match="shape"):
        env.reset(options={"state": np.zeros(nx + 2)})
    with pytest.raises(ValueError, match="region"):
        env.reset(options={"region": "nowhere"})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.full(nu, np.nan, dtype=np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(nu + 1, dtype=np.float32))


@pytest.mark.parametrize(
    "overrides",
    [
        {"Q": [1.0, -1.0]},
        {"Q": [[1.0, 2.0], [2.0, 1.0]]},
        {"alpha": 0.0},
        {"alpha": -1.0},
        {"dt": 0.0},
        {"u_low": [1.0], "u_high": [-1.0]},
        {"train_region": [[1.0, 1.0], [-1.0, -1.0]]},
        {"Q": [1.0, 1.0, 1.0]},
        {"u_eq": [2.0]},
    ],
)
def test_control_system_validates_its_description(overrides):
    with pytest.raises(ValueError):
        double_integrator(**overrides)


@pytest.mark.parametrize(
    ("env_id", "kwargs"),
    [
        ("NLinkPendulum-v0", {"n": 0}),
        ("NLinkPendulum-v0", {"Q": np.diag([1.0, -1.0, 1.0, 1.0])}),
        ("NLinkPendulum-v0", {"alpha": 0.0}),
        ("CartPole-NI4C-v0", {"alpha": -0.5}),
        ("VehiclePath-v0", {"Q": [[1.0, 0.0], [0.0, 0.0]]}),
    ],
)
def test_invalid_kwargs_raise_at_make(env_id, kwargs):
    with pytest.raises(ValueError):
        gym.make(env_id, **kwargs)


@pytest.mark.parametrize(
    ("env_id", "kwargs"), CASES[:2] + CASES[4:], ids=CASE_IDS[:2] + CASE_IDS[4:]
)
def test_vector_env_equals_single_envs(env_id, kwargs):
    n_envs = 4
    venv = gym.make_vec(env_id, num_envs=n_envs, vectorization_mode="vector_entry_point", **kwargs)
    system = venv.unwrapped.system
    assert isinstance(venv.unwrapped, ControlVectorEnv)
    rng = np.random.default_rng(3)
    x0 = system.sample(rng, n_envs, "train")
    venv.reset(seed=0, options={"state": x0})
    singles = [gym.make(env_id, **kwargs) for _ in range(n_envs)]
    for env, x in zip(singles, x0, strict=True):
        env.reset(options={"state": x})
    for _ in range(25):
        u = rng.uniform(system.u_low, system.u_high, size=(n_envs, system.action_dim))
        vobs, vrew, vterm, vtrunc, vinfo = venv.step(u.astype(np.float32))
        for k, env in enumerate(singles):
            obs, rew, term, trunc, info = env.step(u[k].astype(np.float32))
            np.testing.assert_allclose(vinfo["state"][k], info["state"], rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(vobs[k], obs)
            assert vrew[k] == pytest.approx(rew, rel=1e-12, abs=1e-15)
            assert bool(vterm[k]) == term
    # seeded vector resets are reproducible
    a = venv.reset(seed=5)[0]
    b = venv.reset(seed=5)[0]
    np.testing.assert_array_equal(a, b)


def test_vector_env_truncates_at_the_limit_and_autoresets_next_step():
    venv = ControlVectorEnv(double_integrator(), num_envs=3, max_episode_steps=5)
    venv.reset(seed=0, options={"state": np.zeros((3, 2))})
    for _ in range(5):
        _, rew, term, trunc, _ = venv.step(np.zeros((3, 1), dtype=np.float32))
    assert trunc.all() and not term.any()
    obs, rew, term, trunc, info = venv.step(np.zeros((3, 1), dtype=np.float32))
    np.testing.assert_array_equal(rew, 0.0)  # the autoreset step
    low, high = venv.system.train_region
    assert ((info["state"] >= low) & (info["state"] <= high)).all()
    assert not np.allclose(info["state"], 0.0)


def test_user_plant_through_control_env_passes_both_checkers():
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = ControlEnv(double_integrator(), render_mode="rgb_array")
    check_env(env, skip_render_check=False)
    sb3_check_env(env, warn=False)
    env.reset(seed=0)
    assert env.render().shape[2] == 3


def test_package_root_exports_the_black_box_helpers():
    import ni4c_envs.wrappers
    from ni4c_envs import ZeroInputQuery as RootZIQ

    assert RootZIQ is ni4c_envs.wrappers.ZeroInputQuery
    assert {"ZeroInputQuery", "ControlEnv", "ControlSystem"} <= set(ni4c_envs.__all__)
    namespace: dict = {}
    exec("from ni4c_envs import *", namespace)
    env = namespace["ZeroInputQuery"](gym.make("CartPole-NI4C-v0"))
    assert env.f0(np.zeros(4)).shape == (4,)


@pytest.mark.parametrize(
    ("env_id", "kwargs"), CASES[1:2] + CASES[4:], ids=CASE_IDS[1:2] + CASE_IDS[4:]
)
def test_plant_envs_share_one_constructor_and_keep_their_entry_points(env_id, kwargs):
    from gymnasium.envs.registration import load_env_creator

    from ni4c_envs.env import PlantEnv, PlantVectorEnv

    spec = gym.spec(env_id)
    module = spec.entry_point.split(":")[0]
    assert spec.vector_entry_point == spec.entry_point.replace("Env", "VectorEnv")
    assert module.startswith("ni4c_envs.") and module == spec.vector_entry_point.split(":")[0]
    single_cls, vector_cls = (
        load_env_creator(spec.entry_point),
        load_env_creator(spec.vector_entry_point),
    )
    assert issubclass(single_cls, PlantEnv) and issubclass(vector_cls, PlantVectorEnv)
    assert single_cls.make_system is vector_cls.make_system
    # the same keywords reach the same system description in both
    env = gym.make(env_id, penalty_horizon=7, **kwargs).unwrapped
    venv = gym.make_vec(
        env_id, num_envs=2, vectorization_mode="vector_entry_point", penalty_horizon=7, **kwargs
    ).unwrapped
    assert (
        env.terminal_penalty
        == venv.terminal_penalty
        == pytest.approx(env.system.worst_step_cost() * env.system.dt * 7)
    )
    np.testing.assert_array_equal(env.system.train_region, venv.system.train_region)
    assert env.system.name == venv.system.name
    with pytest.raises(TypeError):
        gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point", bogus=1)


def test_a_plant_class_without_make_system_says_so():
    from ni4c_envs.env import PlantEnv, PlantVectorEnv

    class NoFactory(PlantVectorEnv):
        pass

    class NoFactoryEnv(PlantEnv):
        pass

    with pytest.raises(TypeError, match="must set make_system"):
        NoFactory(num_envs=2)
    with pytest.raises(TypeError, match="must set make_system"):
        NoFactoryEnv()

    class Mine(PlantVectorEnv):
        make_system = staticmethod(double_integrator)

    venv = Mine(num_envs=3, dt=0.1)
    assert venv.num_envs == 3 and venv.system.dt == 0.1
