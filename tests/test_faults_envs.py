"""Faults of plants and their description are caught early, with errors that say what is wrong."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from ni4c_envs import ControlEnv, ControlSystem


def _system(f, **overrides) -> ControlSystem:
    kwargs = dict(
        name="double-integrator",
        state_dim=2,
        action_dim=1,
        dt=0.05,
        f=f,
        state_bounds=[[-5.0, -5.0], [5.0, 5.0]],
        train_region=[[-1.0, -1.0], [1.0, 1.0]],
        Q=[1.0, 0.5],
        alpha=0.5,
        u_low=[-1.0],
        u_high=[1.0],
    )
    kwargs.update(overrides)
    return ControlSystem(**kwargs)


def _nan_near(point, radius=0.15):
    """A double integrator that answers NaN in a small ball around ``point``."""
    point = np.asarray(point, dtype=np.float64)

    def f(x, u):
        out = np.stack([x[:, 1], u[:, 0]], axis=1)
        out[np.linalg.norm(x - point, axis=1) < radius] = np.nan
        return out

    return f


# ------------------------------------------------------------------ 1. NaN answers in collect
@pytest.mark.parametrize("source", ["derivatives", "transitions"])
def test_collect_names_the_first_nan_answer(source):
    from ni4c_learn.data import collect

    env = ControlEnv(_system(_nan_near([0.5, 0.5])))
    with pytest.raises(ValueError, match="non-finite answer to f\\(x, u\\)") as exc:
        collect(env, 2000, seed=0, source=source)
    msg = str(exc.value)
    assert "first at sample" in msg and "x=[" in msg and "u=[" in msg
    i = int(msg.split("first at sample ")[1].split(":")[0])
    # the named sample is one that is really in the NaN ball
    x_bad = np.array(json.loads(msg.split("x=")[1].split("]")[0] + "]"))
    assert i >= 0 and np.linalg.norm(x_bad - [0.5, 0.5]) < 0.15 + 0.05


def test_collect_names_f0_when_only_the_autonomous_field_is_nan():
    from ni4c_learn.data import collect

    def f(x, u):
        out = np.stack([x[:, 1], u[:, 0]], axis=1)
        out[(u[:, 0] == 0.0) & (x[:, 0] > 0.5)] = np.nan
        return out

    env = ControlEnv(_system(f, train_region=[[-1.0, -1.0], [1.0, 1.0]]))
    with pytest.raises(ValueError, match="non-finite answer to f\\(x, 0\\)"):
        collect(env, 100, seed=0)


def test_collect_on_a_clean_plant_is_unchanged():
    from ni4c_learn.data import collect

    env = ControlEnv(_system(_nan_near([50.0, 50.0])))  # the NaN ball is far outside X
    ds = collect(env, 50, seed=0)
    assert len(ds) == 50 and np.isfinite(ds.fu).all() and ds.meta["queries"] == 100
    ds = collect(env, 50, seed=0, source="transitions")
    assert len(ds) == 50 and np.isfinite(ds.fu).all()


# ------------------------------------------------------------ 2. ControlSystem validates early
def _integrator(x, u):
    return np.stack([x[:, 1], u[:, 0]], axis=1)


@pytest.mark.parametrize(
    ("f", "match"),
    [
        (
            lambda x, u: np.concatenate([x, u], axis=1),
            r"shape \(B, nx\) = \(10, 2\).*got \(10, 3\)",
        ),
        (lambda x, u: x[:, 1] + u[:, 0], r"shape \(B, nx\) = \(10, 2\).*got \(10,\)"),
        (lambda x, u: _integrator(x, u)[:1], r"shape \(B, nx\) = \(10, 2\).*got \(1, 2\)"),
        (lambda x, u: np.full_like(x, np.nan), "non-finite value at x=.*x_eq"),
        (lambda x, u: 1.0 / (x - x), "non-finite"),
        (lambda x, u: x[:, 5], "raised IndexError on the construction-time probe"),
    ],
    ids=["too-wide", "flat", "one-row", "nan", "div0", "raises"],
)
def test_bad_vector_field_fails_at_construction(f, match):
    with np.errstate(all="ignore"), pytest.raises(ValueError, match=match):
        _system(f)


def test_flat_output_of_a_one_state_plant_is_not_broadcast():
    kwargs = dict(
        name="scalar",
        state_dim=1,
        action_dim=1,
        dt=0.01,
        state_bounds=[[-2.0], [2.0]],
        train_region=[[-1.0], [1.0]],
        Q=[1.0],
        alpha=0.5,
        u_low=[-1.0],
        u_high=[1.0],
    )
    ControlSystem(f=lambda x, u: -x + u, **kwargs)  # (B, 1): fine
    with pytest.raises(ValueError, match=r"\(B, nx\) = \(10, 1\).*got \(10,\)"):
        ControlSystem(f=lambda x, u: -x[:, 0] + u[:, 0], **kwargs)


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"train_region": [[-1.0, -1.0], [1.0, 6.0]]}, r"train_region\[:, 1\] = \[-1.0, 6.0\]"),
        ({"train_region": [[-7.0, -1.0], [1.0, 1.0]]}, r"train_region\[:, 0\].*\[-5.0, 5.0\]"),
        ({"roa_region": [[-6.0, -6.0], [6.0, 6.0]]}, r"roa_region\[:, 0\].*inside X"),
    ],
)
def test_regions_outside_X_are_rejected(overrides, match):
    with pytest.raises(ValueError, match=match):
        _system(_integrator, **overrides)


def _pendulum(x, u):
    return np.stack([x[:, 1], 9.81 * np.sin(x[:, 0]) + u[:, 0]], axis=1)


@pytest.mark.parametrize("region", ["train_region", "roa_region", "state_bounds"])
@pytest.mark.parametrize("interval", [(3.5, 4.0), (-5.0, -3.2)])
def test_an_angle_range_emptied_by_clamping_names_the_coordinate(region, interval):
    box = {
        "state_bounds": [[-np.pi, -8.0], [np.pi, 8.0]],
        "train_region": [[-1.0, -1.0], [1.0, 1.0]],
        "roa_region": [[-2.0, -2.0], [2.0, 2.0]],
    }
    w = 8.0 if region == "state_bounds" else 1.0
    box[region] = [[interval[0], -w], [interval[1], w]]
    with pytest.raises(ValueError, match=rf"{region}\[:, 0\].*angle coordinate 0.*\[-pi, pi\]"):
        _system(_pendulum, angle_indices=(0,), **box)
    # an angle range wider than the circle is clamped, not rejected
    box[region] = [[-4.0, -w], [4.0, w]]
    sysm = _system(_pendulum, angle_indices=(0,), **box)
    assert sysm.region({"train_region": "train", "roa_region": "roa"}.get(region, "X"))[
        1, 0
    ] == pytest.approx(np.pi)


@pytest.mark.parametrize("dt", ["0.01", None, [0.01], True, np.nan, -0.01])
def test_dt_must_be_a_number(dt):
    with pytest.raises(ValueError, match="dt must be a positive finite number of seconds"):
        _system(_integrator, dt=dt)


def test_numeric_dt_types_are_accepted():
    for dt in (0.05, np.float32(0.05), np.float64(0.05), np.array(0.05), 1):
        assert isinstance(_system(_integrator, dt=dt).dt, float)


def test_x_eq_that_is_not_an_equilibrium_warns():
    from ni4c_envs.system import EquilibriumWarning

    with pytest.warns(EquilibriumWarning, match=r"\|f\(x_eq, u_eq\)\| = 0.5"):
        _system(_integrator, x_eq=[0.0, 0.5])
    with pytest.warns(EquilibriumWarning, match="not an equilibrium"):
        _system(lambda x, u: _integrator(x, u) + [0.0, 1.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _system(_integrator, x_eq=[0.5, 0.0])  # any position at rest is an equilibrium
        _system(lambda x, u: _integrator(x, u - 0.3), u_eq=[0.3])


def test_construction_probe_calls_f_once_and_counts_no_query():
    calls = []

    def f(x, u):
        calls.append(x.shape)
        return _integrator(x, u)

    env = ControlEnv(_system(f))
    assert calls == [(10, 2)] and env.query_count == 0
    env.f(np.zeros((3, 2)), np.zeros((3, 1)))
    assert env.query_count == 3


def _readme_pendulum(x, u):
    theta, omega = x[:, 0], x[:, 1]
    return np.stack([omega, 9.81 * np.sin(theta) - 0.1 * omega + u[:, 0]], axis=1)


def test_shipped_plants_and_the_readme_plant_construct_without_warnings():
    import gymnasium as gym

    import ni4c_envs

    cases = [("NLinkPendulum-v0", {"n": n}) for n in (1, 2, 3)]
    cases += [(i, {}) for i in ni4c_envs.ENV_IDS if i != "NLinkPendulum-v0"]
    cases += [("VehiclePath-v0", {"curvature": 0.2})]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for env_id, kwargs in cases:
            gym.make(env_id, **kwargs)
            gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point", **kwargs)
        ControlSystem(
            name="my-pendulum",
            state_dim=2,
            action_dim=1,
            dt=0.01,
            f=_readme_pendulum,
            u_low=[-5.0],
            u_high=[5.0],
            state_bounds=[[-np.pi, -8.0], [np.pi, 8.0]],
            angle_indices=(0,),
            train_region=[[-1.0, -2.0], [1.0, 2.0]],
            roa_region=[[-2.0, -4.0], [2.0, 4.0]],
            Q=np.diag([1.0, 0.1]),
            alpha=0.5,
            state_names=("theta", "omega"),
            action_names=("torque",),
        )


# ------------------------------------------ 3. numbers of the description and f after the probe
@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"x_eq": [6.0, 0.0]}, r"x_eq\[0\] = 6.0 \(x0\) must lie inside X.*\[-5.0, 5.0\]"),
        ({"x_eq": [0.0, -5.5]}, r"x_eq\[1\] = -5.5 \(x1\) must lie inside X"),
        ({"x_eq": [np.nan, 0.0]}, r"x_eq must be finite"),
        ({"u_eq": [np.nan]}, r"u_eq must be finite"),
        ({"state_dim": 2.7}, r"state_dim must be an integer >= 1, got 2.7 \(float\)"),
        ({"action_dim": 0.5}, r"action_dim must be an integer >= 1, got 0.5"),
        ({"action_dim": True}, r"action_dim must be an integer >= 1, got True \(bool\)"),
        ({"state_dim": "2"}, r"state_dim must be an integer >= 1, got '2' \(str\)"),
        ({"state_dim": 0}, r"state_dim must be an integer >= 1, got 0"),
    ],
)
def test_bad_equilibrium_or_dimension_names_the_field(overrides, match):
    with pytest.raises(ValueError, match=match):
        _system(_integrator, **overrides)


def test_integral_dimensions_and_an_angle_x_eq_outside_the_wrapped_range_are_accepted():
    sysm = _system(_integrator, state_dim=np.int64(2), action_dim=1.0)
    assert (sysm.state_dim, sysm.action_dim) == (2, 1) and isinstance(sysm.action_dim, int)
    _system(_integrator, x_eq=[5.0, 0.0])  # on the boundary of X: inside
    _system(_pendulum, angle_indices=(0,), x_eq=[0.0, 0.0],
            state_bounds=[[-np.pi, -8.0], [np.pi, 8.0]])


def _changes_after(n_calls, bad):
    """A double integrator whose output turns into ``bad(out)`` after ``n_calls`` calls."""
    calls = []

    def f(x, u):
        calls.append(1)
        out = _integrator(x, u)
        return out if len(calls) <= n_calls else bad(out)

    return f


@pytest.mark.parametrize(
    ("bad", "got"),
    [
        (lambda out: out[0], r"shape \(2,\)"),  # flat: numpy would broadcast it
        (lambda out: np.vstack([out, out]), r"shape \(2, 2\)"),  # rows of another batch
        (lambda out: out[:, :1], r"shape \(1, 1\)"),  # one column: broadcast over the state
        (lambda out: out.tolist(), r"a list of shape \(1, 2\)"),  # not an array
    ],
    ids=["flat", "two-rows", "one-column", "list"],
)
def test_an_output_shape_that_changes_after_the_probe_is_caught_where_the_env_uses_f(bad, got):
    env = ControlEnv(_system(_changes_after(1, bad)))  # the construction probe is call 1
    env.reset(seed=0)
    with pytest.raises(ValueError, match=rf"f\(x, u\) returned {got} for x of shape "
                                         r"\(1, 2\).*expected an array of shape \(1, 2\)"):
        env.step(np.zeros(1))


def test_changed_output_shape_is_caught_by_the_vector_env_the_query_and_the_system_step():
    from ni4c_envs.env import ControlVectorEnv

    venv = ControlVectorEnv(_system(_changes_after(1, lambda out: out[:1])), num_envs=3)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"returned shape \(1, 2\) for x of shape \(3, 2\)"):
        venv.step(np.zeros((3, 1)))
    env = ControlEnv(_system(_changes_after(1, lambda out: out[:1])))
    with pytest.raises(ValueError, match=r"returned shape \(1, 2\) for x of shape \(4, 2\)"):
        env.unwrapped.f(np.zeros((4, 2)), np.zeros((4, 1)))
    sysm = _system(_changes_after(1, lambda out: out.ravel()))
    with pytest.raises(ValueError, match=r"returned shape \(10,\) for x of shape \(5, 2\)"):
        sysm.step(np.zeros((5, 2)), np.zeros((5, 1)))
