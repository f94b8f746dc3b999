"""The swing stage (`ni4c_learn.swing`) and the data over X it needs (``x_box_fraction``)."""

from __future__ import annotations

import copy
import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch
from test_design_search import _linear_env

import ni4c_envs  # noqa: F401
from ni4c_learn import NI4C
from ni4c_learn.data import full_state_box, sample_states
from ni4c_learn.learned_plant import SETTLE, LearnedPlant
from ni4c_learn.policy import PolicyFunction
from ni4c_learn.swing import EVAL_HORIZON, EVAL_STARTS, SwingStage, widen_reach
from ni4c_learn.training import frozen


def _env():
    return _linear_env(roa_region=[[-4, -4], [4, 4]])


@pytest.fixture(scope="module")
def fitted():
    torch.set_num_threads(1)
    agent = NI4C(_env(), seed=0, select_starts=60, select_horizon=3.0, swing_steps=0,
                 safety_filter=0.0)
    agent.fit(n_train=1500, n_val=300, epochs=8, quiet=True)
    return agent, LearnedPlant(agent.model, agent.system)


def _weights(module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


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


def test_swing_options_are_checked(fitted):
    _, plant = fitted
    with pytest.raises(ValueError, match="x_box_fraction must be in"):
        NI4C(_env(), roa_box_fraction=0.4, x_box_fraction=0.5)  # 0.2 near x_eq: 0.4 is left
    with pytest.raises(ValueError, match="swing_steps must be an integer >= 0"):
        NI4C(_env(), swing_steps=-1)
    unseeded = NI4C(_env(), preset="paper").model.pi
    with pytest.raises(ValueError, match="policy='lqr'"):
        SwingStage(5).propose(plant, unseeded, 0)


def test_frozen_turns_gradients_off_within_and_restores_each_flag():
    net = torch.nn.Sequential(torch.nn.Linear(2, 3), torch.nn.Linear(3, 1))
    net[1].bias.requires_grad_(False)
    with pytest.raises(RuntimeError, match="inside"):
        with frozen(net):
            assert not any(p.requires_grad for p in net.parameters())
            raise RuntimeError("inside")
    assert [p.requires_grad for p in net.parameters()] == [True, True, True, False]


def test_widen_reach_covers_the_box_and_never_narrows(fitted):
    agent, _ = fitted
    pi = copy.deepcopy(agent.model.pi)
    before = pi.reach.clone()
    assert torch.all(torch.isfinite(before))
    box = full_state_box(agent.system)
    widen_reach(pi, box)
    emap = pi.emap
    far = (emap.normalise(torch.as_tensor(box, dtype=torch.float32))
           - emap.normalise(emap.x_eq)).abs().amax(0)
    assert torch.equal(pi.reach, torch.maximum(before, far))
    assert torch.all(pi.reach > before)  # X is wider than the data's reach on this plant
    wider = pi.reach.clone()
    widen_reach(pi, np.zeros((2, 2)))  # a box at x_eq: nothing to widen
    assert torch.equal(pi.reach, wider)


def test_the_stage_trains_a_copy_of_the_learned_part_and_proposes_its_best_snapshot(fitted):
    agent, plant = fitted
    system, pi = agent.system, agent.model.pi
    saved = _weights(pi)
    model_before = {k: v for k, v in _weights(agent.model).items() if not k.startswith("pi.")}
    eps = 1e-4 * np.array([[1.0, -1.0]])
    near_before = agent.policy(system.x_eq + eps)
    out = SwingStage(25).propose(plant, pi, agent.seed)
    record = out["record"]
    assert record["steps"] == 25 and record["best_step"] in (-1, 25)
    # the incumbent π and the model's nets did not move, and the nets train again
    assert _same(_weights(pi), saved)
    after = {k: v for k, v in _weights(agent.model).items() if not k.startswith("pi.")}
    assert _same(after, model_before)
    assert all(p.requires_grad for p in agent.model.g.parameters())
    assert all(p.requires_grad for p in agent.model.f0.parameters())
    # the candidate differs from π only in its learned part and its reach (widened to X)
    cand = copy.deepcopy(pi)
    cand.load_state_dict(out["pi"])
    changed = {k for k in saved if not torch.equal(saved[k], out["pi"][k])}
    assert "reach" in changed and all(k == "reach" or k.startswith("m.") for k in changed)
    assert torch.all(cand.reach >= pi.reach)
    policy = PolicyFunction(cand, system)
    # π(x_eq) and π next to it are the seed's
    assert np.array_equal(policy(system.x_eq), system.u_eq)
    np.testing.assert_allclose(policy(system.x_eq + eps), near_before, atol=1e-6)
    # the candidate is the snapshot of the best score, on the stage's own starts
    again = plant.roa(policy, EVAL_STARTS, EVAL_HORIZON, agent.seed + 5, settle=SETTLE)
    assert again == record["best_model_roa"] >= record["start_model_roa"]
    assert record["scores"][0] == [0, record["start_model_roa"]]
    assert max(s for _, s in record["scores"]) == record["best_model_roa"]
    learned = {k for k in changed if k.startswith("m.")}
    assert (record["best_step"] == -1) == (not learned)


def test_a_fit_with_the_stage_records_it_and_keeps_what_the_model_favours():
    torch.set_num_threads(1)
    agent = NI4C(_env(), seed=1, select_starts=40, select_horizon=3.0, swing_steps=10,
                 x_box_fraction=0.2, safety_filter=0.0)
    agent.fit(n_train=500, n_val=200, epochs=6, quiet=True)
    choice = agent.design_choice
    assert choice["swing_stage"]["steps"] == 10
    assert len(agent.learning_curves["swing/loss"]) == choice["swing_stage"]["steps_run"] == 10
    kept = choice["swing"]["kept"]
    assert kept in ("trained", "seed", "before")
    zero = bool(torch.all(agent.model.pi.m.out.weight == 0))
    assert zero == (kept == "seed" and choice["final"]["kept"] == "seed")
    assert NI4C(_env(), preset="paper").config.refine.swing_steps == 0


def test_the_default_step_count_grows_with_the_data_up_to_120():
    cfg = NI4C(_env()).config
    assert cfg.refine.swing_steps == "auto" and cfg.data.x_box_fraction == 0.3
    assert [cfg.swing_for(n) for n in (10, 1000, 3000, 10_000)] == [0, 40, 120, 120]
    assert NI4C(_env(), swing_steps=7).config.swing_for(10_000) == 7


def test_a_perfect_score_ends_the_stage_before_it_trains(fitted):
    agent, _ = fitted
    pi = agent.model.pi
    # starts next to x_eq, which the seed law brings home on the model: nothing to gain
    near = dataclasses.replace(agent.system, roa_region=np.array([[-0.2, -0.2], [0.2, 0.2]]))
    out = SwingStage(30).propose(LearnedPlant(agent.model, near), pi, agent.seed)
    record = out["record"]
    assert record["start_model_roa"] == 1.0
    assert record["steps_run"] == 0 and record["best_step"] == -1
    assert record["scores"] == [[0, 1.0]] and record["stopped"] == "perfect"
    assert torch.equal(out["pi"]["m.out.weight"], pi.m.out.weight)


def test_the_stage_ends_at_the_first_whole_horizon_score_still_behind_the_start(fitted,
                                                                                 monkeypatch):
    import ni4c_learn.swing as swing

    agent, plant = fitted
    pi = agent.model.pi
    monkeypatch.setattr(swing, "LR", 0.0)  # π never moves: no snapshot beats the start
    monkeypatch.setattr(swing, "EVAL_EVERY", 5)
    out = SwingStage(40).propose(plant, pi, agent.seed)
    record = out["record"]  # the whole horizon from step 24; scores at 5, 10, ...
    assert 0.0 < record["start_model_roa"] < 1.0
    assert record["stopped"] == "behind" and record["steps_run"] == 25
    assert [s for s, _ in record["scores"]] == [0, 5, 10, 15, 20, 25]
    assert {score for _, score in record["scores"]} == {record["start_model_roa"]}
    assert record["best_step"] == -1
    assert torch.equal(out["pi"]["m.out.weight"], pi.m.out.weight)
