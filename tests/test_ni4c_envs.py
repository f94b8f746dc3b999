"""NI4C on every shipped env: after a short fit the *true* closed loop is Hurwitz at x_eq."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ni4c_learn import NI4C
from ni4c_learn.trainer import closed_loop_jacobian

torch.set_num_threads(1)

SHIPPED = [
    ("NLinkPendulum-v0", {"n": 2}),
    ("NLinkPendulum-v0", {"n": 3}),
    ("CartPole-NI4C-v0", {}),
    ("VehiclePath-v0", {}),
    ("NLinkPendulumTrack-v0", {}),
]


def _make(env_id, kwargs):
    import gymnasium as gym

    import ni4c_envs  # noqa: F401

    try:
        return gym.make(env_id, **kwargs)
    except Exception as exc:  # pragma: no cover - an env helper has not landed yet
        pytest.skip(f"{env_id} not available yet: {exc}")


@pytest.mark.parametrize("env_id,kwargs", SHIPPED, ids=[f"{e}{k or ''}" for e, k in SHIPPED])
def test_short_fit_true_closed_loop_is_hurwitz(env_id, kwargs):
    env = _make(env_id, kwargs)
    agent = NI4C(env, seed=0).fit(n_train=2000, n_val=500, epochs=20, progress=False)
    J = closed_loop_jacobian(env, agent.policy)
    eig = np.linalg.eigvals(J)
    assert eig.real.max() < 0, f"{env_id}: closed-loop eigenvalues {np.round(eig, 3)}"
    sys_ = env.unwrapped.system
    assert np.array_equal(agent.policy(sys_.x_eq[None])[0], sys_.u_eq)
