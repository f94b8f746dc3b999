"""The swing stage (`ni4c_learn.swing`) and the data over X it needs (``x_box_fraction``)."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch
from test_surrogate import _linear_env

import ni4c_envs  # noqa: F401
from ni4c_learn import NI4C
from ni4c_learn.data import full_state_box, sample_states
from ni4c_learn.surrogate import SETTLE, learned_plant, model_roa
from ni4c_learn.swing import EVAL_HORIZON, EVAL_STARTS, train_swing


def _env():
    return _linear_env(roa_region=[[-4, -4], [4, 4]])


@pytest.fixture(scope="module")
def fitted():
    torch.set_num_threads(1)
    agent = NI4C(_env(), seed=0, select_starts=60, select_horizon=3.0, boundary_steps=0,
                 safety_filter=0.0)
    agent.fit(n_train=1500, n_val=300, epochs=8, quiet=True)
    return agent


def test_the_x_box_is_x_with_whole_turns_and_draws_its_share():
    system = gym.make("CartPole-NI4C-v0").unwrapped.system
    box = full_state_box(system)
    np.testing.assert_allclose(box[:, 1], [-np.pi, np.pi])  # the pole angle: a whole turn
    np.testing.assert_allclose(box[:, [0, 2, 3]], system.region("X")[:, [0, 2, 3]])
    rng = np.random.default_rng(0)
    x = sample_states(system, rng, 40_000, "train", 0.2, roa_box_fraction=0.3,
                      x_box_fraction=0.3)
    # only the X draws pass |θ| > π/2 (half of them) or |v| > 2.5 (3/4 of them)
    assert abs(np.mean(np.abs(x[:, 1]) > np.pi / 2) - 0.3 * 0.5) < 0.01
    assert abs(np.mean(np.abs(x[:, 2]) > 2.5) - 0.3 * 0.75) < 0.01
    assert np.all(np.abs(x[:, 1]) <= np.pi)


def test_swing_options_are_checked():
    with pytest.raises(ValueError, match="x_box_fraction must be in"):
        NI4C(_env(), roa_box_fraction=0.4, x_box_fraction=0.5)  # 0.2 near x_eq: 0.4 is left
    with pytest.raises(ValueError, match="swing_steps must be >= 0"):
        NI4C(_env(), swing_steps=-1)
    with pytest.raises(ValueError, match="policy='lqr'"):
        train_swing(NI4C(_env(), preset="paper"), 5)


def test_the_stage_trains_only_the_learned_part_and_returns_its_best_snapshot(fitted):
    agent, system = fitted, fitted.system
    saved = {k: v.clone() for k, v in agent.model.pi.state_dict().items()}
    g_before = [p.detach().clone() for p in agent.model.g.parameters()]
    eps = 1e-4 * np.array([[1.0, -1.0]])
    near_before = agent.policy(system.x_eq + eps)
    try:
        out = train_swing(agent, 25)
        assert out["steps"] == 25 and out["best_step"] in (-1, 25)
        # the model's nets did not move and train again; π(x_eq) and π next to it are the seed's
        assert all(torch.equal(p, q) for p, q in zip(agent.model.g.parameters(), g_before,
                                                      strict=True))
        assert all(p.requires_grad for p in agent.model.g.parameters())
        assert np.array_equal(agent.policy(system.x_eq), system.u_eq)
        np.testing.assert_allclose(agent.policy(system.x_eq + eps), near_before, atol=1e-6)
        # the π left behind is the snapshot of the best score, on the stage's own starts
        plant = learned_plant(agent.model, system)
        again = model_roa(plant, lambda x: agent.policy(x, safety=False), EVAL_STARTS,
                          EVAL_HORIZON, agent.seed + 5, settle=SETTLE)
        assert again == out["best_model_roa"] >= out["start_model_roa"]
        assert out["scores"][0] == [0, out["start_model_roa"]]
        assert max(s for _, s in out["scores"]) == out["best_model_roa"]
        if out["best_step"] == -1:
            assert torch.equal(agent.model.pi.m.out.weight, saved["m.out.weight"])
    finally:
        agent.model.pi.load_state_dict(saved)


def test_a_fit_with_the_stage_records_it_and_keeps_what_the_model_favours():
    torch.set_num_threads(1)
    agent = NI4C(_env(), seed=1, select_starts=40, select_horizon=3.0, boundary_steps=0,
                 swing_steps=10, x_box_fraction=0.2)
    agent.fit(n_train=500, n_val=200, epochs=6, quiet=True)
    choice = agent.design_choice
    assert choice["swing_stage"]["steps"] == 10
    assert len(agent.learning_curves["swing/loss"]) == 10
    kept = choice["swing"]["kept"]
    assert kept in ("trained", "seed", "before")
    zero = bool(torch.all(agent.model.pi.m.out.weight == 0))
    assert zero == (kept == "seed" and choice["final"]["kept"] == "seed")
    assert NI4C(_env(), preset="paper").train_config.swing_steps == 0


def test_the_default_step_count_grows_with_the_data_up_to_120():
    tc = NI4C(_env()).train_config
    assert tc.swing_steps is None and tc.x_box_fraction == 0.3
    assert [tc.swing_for(n) for n in (10, 1000, 3000, 10_000)] == [0, 40, 120, 120]
    assert NI4C(_env(), swing_steps=7).train_config.swing_for(10_000) == 7


def test_a_perfect_score_ends_the_stage_before_it_trains(fitted):
    agent, system = fitted, fitted.system
    saved = {k: v.clone() for k, v in agent.model.pi.state_dict().items()}
    try:  # starts next to x_eq, which the seed law brings home on the model: nothing to gain
        agent.system = dataclasses.replace(system, roa_region=np.array([[-0.2, -0.2],
                                                                         [0.2, 0.2]]))
        out = train_swing(agent, 30)
        assert out["start_model_roa"] == 1.0
        assert out["steps_run"] == 0 and out["best_step"] == -1 and out["scores"] == [[0, 1.0]]
        assert out["stopped"] == "perfect"
        assert torch.equal(agent.model.pi.m.out.weight, saved["m.out.weight"])
    finally:
        agent.system = system
        agent.model.pi.load_state_dict(saved)


def test_the_stage_ends_at_the_first_whole_horizon_score_still_behind_the_start(fitted,
                                                                                 monkeypatch):
    import ni4c_learn.swing as swing

    agent = fitted
    saved = {k: v.clone() for k, v in agent.model.pi.state_dict().items()}
    monkeypatch.setattr(swing, "LR", 0.0)  # π never moves: no snapshot beats the start
    monkeypatch.setattr(swing, "EVAL_EVERY", 5)
    try:
        out = train_swing(agent, 40)  # the whole horizon from step 24; scores at 5, 10, ...
        assert 0.0 < out["start_model_roa"] < 1.0
        assert out["stopped"] == "behind" and out["steps_run"] == 25
        assert [s for s, _ in out["scores"]] == [0, 5, 10, 15, 20, 25]
        assert {score for _, score in out["scores"]} == {out["start_model_roa"]}
        assert out["best_step"] == -1
        assert torch.equal(agent.model.pi.m.out.weight, saved["m.out.weight"])
    finally:
        agent.model.pi.load_state_dict(saved)
