"""Faults of plants and their description are caught early, with errors that say what is wrong."""

from __future__ import annotations

import json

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
