"""The boundary stage (`ni4c_learn.boundary`): options, what it trains, what it leaves alone."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_surrogate import _linear_env

from ni4c_learn import NI4C
from ni4c_learn.boundary import train_boundary


def _env():
    # the ROA box is X itself, so starts near |v| = 4 leave X unless braked at once
    return _linear_env(roa_region=[[-4, -4], [4, 4]])


@pytest.fixture(scope="module")
def fitted():
    torch.set_num_threads(1)
    agent = NI4C(_env(), seed=0, select_starts=60, select_horizon=3.0)
    agent.fit(n_train=1500, n_val=300, epochs=8, quiet=True)
    return agent


def test_boundary_options_are_checked():
    with pytest.raises(ValueError, match="boundary_steps"):
        NI4C(_env(), boundary_steps=-1)
    with pytest.raises(ValueError, match="boundary_horizon"):
        NI4C(_env(), boundary_horizon=0.0)
    paper = NI4C(_env(), preset="paper")
    with pytest.raises(ValueError, match="policy='lqr'"):
        train_boundary(paper, 5, 0.1, 0.01)


def test_the_stage_trains_only_the_learned_part_and_leaves_pi_at_x_eq_alone(fitted):
    agent = fitted
    system = agent.system
    reach_before = agent.model.pi.reach.clone()
    eps = 1e-4 * np.array([[1.0, -1.0]])
    near_before = agent.policy(system.x_eq + eps)
    before = [p.detach().clone() for p in agent.model.pi.m.parameters()]
    g_before = [p.detach().clone() for p in agent.model.g.parameters()]
    out = train_boundary(agent, steps=30, horizon=0.2, weight=0.0)
    assert out["steps"] == 30 and out["barrier_first"] > 0.0
    # π's learned part moved (its output layer left zero); the model's nets did not
    assert not torch.equal(agent.model.pi.m.out.weight, before[-2])
    assert all(torch.equal(p, q) for p, q in zip(agent.model.g.parameters(), g_before,
                                                  strict=True))
    # the learned part now reaches the ROA box (normalised: 2 training half-widths)
    assert torch.all(agent.model.pi.reach >= reach_before)
    assert torch.allclose(agent.model.pi.reach, torch.full((2,), 2.0))
    # π(x_eq) = u_eq exactly, and next to x_eq π is still the seed's linear law
    assert np.array_equal(agent.policy(system.x_eq), system.u_eq)
    np.testing.assert_allclose(agent.policy(system.x_eq + eps), near_before, atol=1e-6)
    # only π's learned part was trained: every other net has gradients enabled again
    assert all(p.requires_grad for p in agent.model.g.parameters())


def test_a_fit_with_the_stage_records_it_and_keeps_the_policy_the_model_favours():
    torch.set_num_threads(1)
    # boundary_steps=None: one step per 25 training samples
    agent = NI4C(_env(), seed=1, select_starts=60, select_horizon=3.0, boundary_steps=None,
                 boundary_horizon=0.2)
    agent.fit(n_train=500, n_val=300, epochs=8, quiet=True)
    choice = agent.design_choice
    assert choice["boundary_stage"]["steps"] == 20
    assert len(agent.learning_curves["boundary/loss"]) == 20
    final = choice["boundary"]
    assert final["kept"] == ("trained" if final["trained"] > final["seed"] else "seed")
    zero = bool(torch.all(agent.model.pi.m.out.weight == 0))
    assert zero == (final["kept"] == "seed")
    assert NI4C(_env()).train_config.boundary_steps == 0  # off by default
    assert NI4C(_env(), preset="near-eq").train_config.boundary_steps == 0
    assert NI4C(_env(), preset="paper").train_config.boundary_steps == 0


def test_the_budget_scaled_step_count_grows_with_the_data_up_to_400():
    tc = NI4C(_env(), boundary_steps=None).train_config
    assert [tc.boundary_for(n) for n in (10, 500, 10_000, 30_000)] == [0, 20, 400, 400]
    assert NI4C(_env(), boundary_steps=7).train_config.boundary_for(10_000) == 7


@pytest.mark.parametrize("stage_score, kept", [(0.75, "before"), (0.85, "trained"),
                                               (0.60, "before")])
def test_the_stage_replaces_the_policy_only_if_the_model_scores_it_above_the_one_before(
        fitted, monkeypatch, stage_score, kept):
    from ni4c_learn import boundary, surrogate

    pi = fitted.model.pi
    saved = {k: v.clone() for k, v in pi.state_dict().items()}
    saved_choice = fitted.design_choice
    scores = iter([(0.80, 0.70), (stage_score, 0.70)])  # (trained, seed): final, then boundary

    def scripted(agent, n, horizon):
        trained, seed = next(scores)
        if trained <= seed:  # as the real comparison does: the learned part zeroed
            with torch.no_grad():
                agent.model.pi.m.out.weight.zero_()
                agent.model.pi.m.out.bias.zero_()
        return {"trained": trained, "seed": seed,
                "kept": "trained" if trained > seed else "seed", "starts": int(n)}

    def stage(agent, steps, horizon, weight, log=None):
        with torch.no_grad():
            agent.model.pi.m.out.bias.add_(1.0)
        return {"steps": steps}

    monkeypatch.setattr(surrogate, "keep_better_policy", scripted)
    monkeypatch.setattr(boundary, "train_boundary", stage)
    try:
        boundary.finish_policy(fitted, fitted.train_config.__class__(boundary_steps=5), 1500)
        assert fitted.design_choice["boundary"]["kept"] == kept
        after = pi.state_dict()
        same = all(torch.equal(after[k], saved[k]) for k in saved)
        # 0.75 is above the seed but not the π before it; at 0.60 the comparison falls back to
        # the seed, which the stage-2 π (0.80) beat: the stage-2 π comes back either way
        assert same == (kept == "before")
    finally:
        pi.load_state_dict(saved)
        fitted.design_choice = saved_choice
