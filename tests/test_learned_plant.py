"""The learned plant (`ni4c_learn.learned_plant.LearnedPlant`): f̂₀ + ĝ with the true plant's
facts, its rollouts under the ROA rule, and the batched variants the fit compares."""

import dataclasses

import numpy as np
import pytest
import torch
from test_design_search import A_TRUE, B_TRUE, _linear_env

from ni4c_envs.system import rk4_step
from ni4c_learn import NI4C
from ni4c_learn.judge.linearize import lqr
from ni4c_learn.judge.rollout import rollout
from ni4c_learn.learned_plant import SETTLE, LearnedPlant


@pytest.fixture(scope="module")
def fitted():
    torch.set_num_threads(1)
    env = _linear_env()
    agent = NI4C(env, seed=0, select_starts=40, select_horizon=3.0, swing_steps=0,
                 safety_filter=0.0)
    agent.fit(n_train=2000, n_val=300, epochs=12, quiet=True)
    return agent, LearnedPlant(agent.model, env.unwrapped.system)


def test_the_learned_plant_matches_the_plant_and_is_exact_at_x_eq(fitted):
    agent, plant = fitted
    x = np.random.default_rng(0).uniform(-2, 2, size=(500, 2))
    u = np.random.default_rng(1).uniform(-3, 3, size=(500, 1))
    true = x @ A_TRUE.T + u @ B_TRUE.T
    err = np.abs(plant.system.f(x, u) - true).max(0) / np.abs(true).max(0)
    assert np.all(err < 0.1)
    np.testing.assert_allclose(plant.system.f(np.zeros((1, 2)), np.zeros((1, 1))), 0.0,
                               atol=1e-6)
    sysm = agent.system  # the plant's own facts, only f differs
    assert plant.facts is sysm and plant.system.f is not sysm.f
    assert np.array_equal(plant.system.Q, sysm.Q) and plant.system.dt == sysm.dt
    assert np.array_equal(plant.system.state_bounds, sysm.state_bounds)
    assert np.array_equal(plant.system.region("roa"), sysm.region("roa"))
    assert "learned model" in plant.system.name


def test_the_field_is_the_drift_plus_the_input_effect_in_torch_and_numpy(fitted):
    agent, plant = fitted
    m = agent.model
    x = torch.as_tensor(np.random.default_rng(2).uniform(-2, 2, size=(64, 2)),
                        dtype=torch.float32)
    u = torch.as_tensor(np.random.default_rng(3).uniform(-3, 3, size=(64, 1)),
                        dtype=torch.float32)
    with torch.no_grad():
        expected = m.f0(x) + m.g(x, u)
    with torch.no_grad():
        assert torch.equal(plant.field(x, u), expected)
    as_numpy = plant.system.f(x.double().numpy(), u.double().numpy())
    assert as_numpy.dtype == np.float64
    np.testing.assert_allclose(as_numpy, expected.double().numpy(), rtol=1e-6, atol=1e-6)
    # one RK4 step of the field with u held, differentiable in x and u
    xg, ug = x.clone().requires_grad_(True), u.clone().requires_grad_(True)
    nxt = plant.step(xg, ug, 0.05)
    with torch.no_grad():
        assert torch.allclose(nxt, rk4_step(plant.field, x, u, 0.05))
        assert not torch.allclose(nxt, x + 0.05 * expected, atol=1e-7)  # not an Euler step
    nxt.sum().backward()
    assert xg.grad is not None and ug.grad is not None and ug.grad.abs().sum() > 0
    # the numpy plant's step is the same RK4 over its dt
    np.testing.assert_allclose(plant.system.step(x.double().numpy(), u.double().numpy()),
                               plant.step(x, u, plant.system.dt).detach().double().numpy(),
                               rtol=1e-5, atol=1e-5)


def test_a_model_without_a_drift_net_is_no_plant():
    agent = NI4C(_linear_env(), seed=0, gain_choice="region")
    assert agent.model.f0 is None
    with pytest.raises(ValueError, match="no drift net"):
        LearnedPlant(agent.model, agent.system)


def test_starts_are_seeded_in_the_roa_box_and_roa_is_the_rollouts_verdict(fitted):
    agent, plant = fitted
    box = dataclasses.replace(agent.system, roa_region=np.array([[-1.0, -3.0], [1.0, 3.0]]))
    small = LearnedPlant(agent.model, box)
    x0 = small.starts(500, 7)
    assert x0.shape == (500, 2)
    assert np.all(np.abs(x0[:, 0]) <= 1.0) and np.all(np.abs(x0[:, 1]) <= 3.0)
    assert x0[:, 0].std() == pytest.approx(2 / np.sqrt(12), rel=0.1)  # uniform over it
    np.testing.assert_array_equal(small.starts(500, 7), x0)
    assert not np.array_equal(small.starts(500, 8), x0)
    assert plant.n_steps(3.0) == 300 and plant.n_steps(1e-4) == 1
    K = lqr(A_TRUE, B_TRUE, agent.system.Q, np.eye(1))[0]
    law = lambda x: np.clip(-x @ K.T, -3, 3)  # noqa: E731
    starts, res = plant.rollout(law, 60, 2.0, 5)
    np.testing.assert_array_equal(starts, plant.starts(60, 5))
    assert res.n_steps == 200
    again = rollout(plant.system, law, starts, 200)
    np.testing.assert_array_equal(res.reason, again.reason)
    assert plant.roa(law, 60, 2.0, 5) == again.success.mean()
    assert 0.0 < again.success.mean() < 1.0  # a test where the verdicts differ
    # the early verdict (SETTLE) changes no verdict of this loop
    assert plant.roa(law, 60, 2.0, 5, settle=SETTLE) == again.success.mean()


def test_variants_share_one_rollout_and_score_as_each_alone(fitted):
    agent, plant = fitted
    pi, system = agent.model.pi, agent.system
    before = pi.gain.clone()
    # per-row variants of π equal π with that gain set, or with its learned part zeroed
    x = np.random.default_rng(3).uniform(-2, 2, size=(64, 2))
    K2 = torch.as_tensor(lqr(A_TRUE, B_TRUE, system.Q, 10.0 * np.eye(1))[0],
                         dtype=torch.float32)
    trained = {k: v.clone() for k, v in pi.m.out.state_dict().items()}
    gen = torch.Generator().manual_seed(0)
    try:
        with torch.no_grad():
            pi.m.out.weight.normal_(0.0, 0.5, generator=gen)  # a learned part that matters
        gains, learned = torch.stack([before, K2]), torch.tensor([1.0, 0.0])
        half = np.repeat([0, 1], 32)
        both = agent.policy(x, gain=gains[half], learned=learned[half, None])
        with torch.no_grad():
            kept = {k: v.clone() for k, v in pi.m.out.state_dict().items()}
            try:
                alone_first = agent.policy(x[:32])
                pi.gain.copy_(K2)
                pi.m.out.weight.zero_()
                pi.m.out.bias.zero_()
                alone_second = agent.policy(x[32:])
            finally:
                pi.gain.copy_(before)
                pi.m.out.load_state_dict(kept)
        assert not np.allclose(alone_first, alone_second)
        np.testing.assert_allclose(both, np.concatenate([alone_first, alone_second]),
                                   atol=1e-6)
        # one batched rollout of two variants scores each as its own rollout does
        fractions = plant.variants_roa(agent.policy, gains, learned, 60, 2.0, 5)
        assert fractions.shape == (2,)
        for k in range(2):
            one = plant.variants_roa(agent.policy, gains[k : k + 1], learned[k : k + 1], 60,
                                     2.0, 5)[0]
            assert fractions[k] == one
        assert fractions[0] == plant.roa(agent.policy, 60, 2.0, 5, settle=SETTLE)
    finally:
        pi.m.out.load_state_dict(trained)
    assert torch.equal(pi.gain, before)
