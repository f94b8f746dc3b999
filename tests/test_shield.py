"""The predictive safety filter (`ni4c_learn.shield`): where it acts, what it picks, the fit's
choice, options and files."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from test_design_search import A_TRUE, B_TRUE, _linear_env

from ni4c_envs import ControlEnv, ControlSystem
from ni4c_learn import NI4C
from ni4c_learn.learned_plant import LearnedPlant
from ni4c_learn.policy import PolicyFunction
from ni4c_learn.refine import refine
from ni4c_learn.shield import LIMIT, SCREEN, SafetyFilter, candidate_inputs, filter_actions


def _env():
    # the ROA box is X itself (|x_i| <= 4), so starts near |v| = 4 leave X unless braked
    return _linear_env(roa_region=[[-4, -4], [4, 4]])


@pytest.fixture(scope="module")
def fitted():
    torch.set_num_threads(1)
    agent = NI4C(_env(), seed=0, select_starts=60, select_horizon=3.0, swing_steps=0,
                 safety_filter=0.0)
    agent.fit(n_train=1500, n_val=300, epochs=8, quiet=True)
    agent.fitted_.safety_filter = 0.1  # whatever a fit would choose, the filter is on here
    return agent


def test_filter_options_are_checked():
    with pytest.raises(ValueError, match="safety_filter must be >= 0"):
        NI4C(_env(), safety_filter=-0.1)
    # without a learned drift (gain_choice="region") the fit turns the filter off; the input
    # config keeps what was asked
    region = NI4C(_env(), seed=0, gain_choice="region")
    region.fit(n_train=200, n_val=50, epochs=2, quiet=True)
    assert region.model.f0 is None and region.fitted_.safety_filter == 0.0
    assert region.config.refine.safety_filter == 0.1
    assert region.policy_function.safety_filter == 0.0
    assert NI4C(_env()).config.refine.safety_filter == 0.1  # the default preset's
    assert NI4C(_env(), preset="paper").config.refine.safety_filter == 0.0
    with pytest.raises(ValueError, match="needs the learned plant"):
        PolicyFunction(region.model.pi, region.system, 0.1)


def test_candidates_are_the_box_grid_for_few_inputs_and_one_axis_at_a_time_for_many():
    one = candidate_inputs(SimpleNamespace(u_low=[-3.0], u_high=[1.0]))
    np.testing.assert_array_equal(one.numpy(), [[-3.0], [-1.0], [1.0]])
    two = candidate_inputs(SimpleNamespace(u_low=[-1.0, 0.0], u_high=[1.0, 2.0])).numpy()
    assert len(two) == 9 and len({tuple(r) for r in two}) == 9
    assert [-1.0, 2.0] in two.tolist() and [0.0, 1.0] in two.tolist()
    four = candidate_inputs(SimpleNamespace(u_low=[-1.0] * 4, u_high=[1.0] * 4)).numpy()
    assert len(four) == 9
    assert np.all((four != 0).sum(1) <= 1) and np.all(np.abs(four).sum(1) <= 1)


def test_states_inside_the_screen_pass_unchanged(fitted):
    x = np.random.default_rng(0).uniform(-4 * SCREEN, 4 * SCREEN, size=(300, 2))
    assert fitted.policy_function.safety_filter == 0.1
    np.testing.assert_array_equal(fitted.policy(x), fitted.policy(x, safety=False))


def test_a_pi_that_does_not_brake_is_overridden_near_a_bound(fitted):
    """π with no feedback (u = 0) at v = 3.85 of 4: the model predicts the state above LIMIT,
    and full braking (u = -3: v' = 2x - 0.5v - 3 < 0) keeps it furthest inside."""
    pi = fitted.model.pi
    saved = {k: v.clone() for k, v in pi.state_dict().items()}
    x = np.array([[0.5, 3.85], [-0.5, -3.85], [0.5, 1.0]])
    plant = LearnedPlant(fitted.model, fitted.system)
    try:
        with torch.no_grad():
            pi.gain.zero_()
            pi.m.out.weight.zero_()
            pi.m.out.bias.zero_()
        raw = fitted.policy(x, safety=False)
        filtered = fitted.policy(x)
        with torch.inference_mode():  # the filter alone, on the learned plant
            xt = torch.as_tensor(x, dtype=torch.float32)
            u = pi(xt)
            direct = filter_actions(plant, pi, xt, u, 0.1)
            unfiltered = u.clone()
            # below LIMIT and rising (v' = 2x - 0.5v > 0): out within 0.1 s, not in one step
            rising = torch.tensor([[2.0, 3.7]])
            ahead = filter_actions(plant, pi, rising, pi(rising), 0.1)
            one_step = filter_actions(plant, pi, rising, pi(rising), 0.01)
    finally:
        pi.load_state_dict(saved)
    np.testing.assert_allclose(raw, 0.0, atol=1e-6)
    assert 3.85 / 4 > LIMIT
    np.testing.assert_array_equal(filtered[:2, 0], [-3.0, 3.0])  # braking on both sides
    assert filtered[2, 0] == raw[2, 0]  # inside the screen: π's own action
    np.testing.assert_allclose(direct.double().numpy(), filtered, atol=1e-6)
    assert torch.equal(u, unfiltered)  # π's actions are not changed in place
    assert 3.7 / 4 < LIMIT and ahead[0, 0] == -3.0 and one_step[0, 0] == 0.0
    # on the true plant, one step of each: the braked velocity is lower
    f = lambda s, u: s @ A_TRUE.T + u @ B_TRUE.T  # noqa: E731
    assert f(x[:1], filtered[:1])[0, 1] < f(x[:1], raw[:1])[0, 1]
    assert f(x[1:2], filtered[1:2])[0, 1] > f(x[1:2], raw[1:2])[0, 1]


def test_the_keep_rule_records_its_choice_and_a_saved_model_keeps_the_filter(fitted, tmp_path):
    plant = LearnedPlant(fitted.model, fitted.system)
    pi = fitted.model.pi
    saved = {k: v.clone() for k, v in pi.state_dict().items()}
    try:
        kept, record = refine(plant, pi, fitted.seed, [SafetyFilter(0.1)], 40, 2.0)
    finally:
        pi.load_state_dict(saved)
    choice = record["safety_filter"]
    assert set(choice) == {"horizon", "with", "without", "kept", "starts", "seconds"}
    assert choice["horizon"] == 0.1 and choice["starts"] == 40
    assert choice["kept"] == (choice["with"] > choice["without"])
    assert kept.safety_filter == (0.1 if choice["kept"] else 0.0)
    # nothing is trained: the proposal is the setting alone
    assert SafetyFilter(0.25).propose(plant, pi, 0) == {"safety_filter": 0.25}
    loaded = NI4C.load(fitted.save(tmp_path / "m"), _env())
    assert loaded.fitted_.safety_filter == 0.1 and loaded.config.refine.safety_filter == 0.0
    x = np.array([[0.5, 3.9], [-3.9, 0.2], [3.0, -3.5]])
    np.testing.assert_array_equal(loaded.policy(x), fitted.policy(x))


def test_where_no_state_nears_a_bound_the_filter_does_nothing_and_the_fit_drops_it(tmp_path):
    """A stable plant whose X is 10 times its ROA box: no trajectory gets near X's bounds, the
    model's ROA is the same with the filter and without, so the fit turns it off."""
    a_stable = np.array([[0.0, 1.0], [-2.0, -0.5]])
    env = ControlEnv(ControlSystem(
        name="linear_stable", state_dim=2, action_dim=1, dt=0.01,
        f=lambda x, u: x @ a_stable.T + u @ B_TRUE.T, u_low=[-3.0], u_high=[3.0],
        state_bounds=[[-40, -40], [40, 40]], train_region=[[-2, -2], [2, 2]],
        roa_region=[[-4, -4], [4, 4]], Q=np.diag([1.0, 0.1]),
    ))
    agent = NI4C(env, seed=0, select_starts=40, select_horizon=2.0, swing_steps=0)
    agent.fit(n_train=1000, n_val=200, epochs=4, quiet=True)
    choice = agent.design_choice["safety_filter"]
    assert choice["with"] == choice["without"] and not choice["kept"]
    assert agent.fitted_.safety_filter == 0.0 and agent.config.refine.safety_filter == 0.1
    assert agent.policy_function.safety_filter == 0.0
    loaded = NI4C.load(agent.save(tmp_path / "m"), env)
    assert loaded.fitted_.safety_filter == 0.0
