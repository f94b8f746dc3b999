"""The default learner's true closed loop is Hurwitz at x_eq on every registered plant, every seed.

By construction: π's Jacobian at x_eq is the black-box LQR gain (its learned part vanishes to
third order there), so the true loop's Jacobian is the LQR loop's whatever the training did.
"""

import gymnasium as gym
import numpy as np
import pytest

import ni4c_envs  # noqa: F401
from benchmarks.suite_def import PAPER_PLANTS
from ni4c_learn import NI4C
from ni4c_learn.judge.linearize import closed_loop_jacobian

PLANTS = PAPER_PLANTS  # every registered plant, in the configurations the bench compares


def _max_real_eig(env_id, kwargs, seed, **fit):
    env = gym.make(env_id, **kwargs)
    agent = NI4C(env, seed=seed, select_starts=20, select_horizon=1.0)
    agent.fit(quiet=True, **fit)
    J = closed_loop_jacobian(env, agent.policy)
    return float(np.linalg.eigvals(J).real.max()), agent


@pytest.mark.parametrize("env_id,kwargs", PLANTS, ids=lambda v: str(v))
def test_true_closed_loop_is_hurwitz_tiny_budget(env_id, kwargs):
    lam, agent = _max_real_eig(env_id, kwargs, 0, n_train=300, n_val=150, epochs=2)
    assert lam < 0, f"{env_id} {kwargs}: max Re λ = {lam}"
    # and the Jacobian is the design's own loop: A − B K of the black-box linearisation
    d = agent.design
    lam_design = float(np.linalg.eigvals(d.A - d.B @ d.K).real.max())
    assert lam == pytest.approx(lam_design, rel=0.05, abs=0.02)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("env_id,kwargs", PLANTS, ids=lambda v: str(v))
def test_true_closed_loop_is_hurwitz_paper_budget(env_id, kwargs, seed):
    lam, _ = _max_real_eig(env_id, kwargs, seed, n_train=10_000, n_val=5_000)
    assert lam < 0, f"{env_id} {kwargs} seed {seed}: max Re λ = {lam}"
