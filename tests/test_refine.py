"""The keep rule (`ni4c_learn.refine.select`) and the refinements after stage 2
(`ni4c_learn.refine.refine`): the trained π against its seed law, then the swing stage and the
safety filter, each kept only where the learned plant scores it strictly higher."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_design_search import _linear_env

from ni4c_learn import NI4C
from ni4c_learn.learned_plant import SETTLE, LearnedPlant
from ni4c_learn.policy import PolicyFunction
from ni4c_learn.refine import Candidate, refine, select
from ni4c_learn.shield import SafetyFilter
from ni4c_learn.swing import SwingStage


def _c(name: str, score: float | None = None) -> Candidate:
    return Candidate(name, {}, score=score)


def _never(candidates):
    raise AssertionError(f"{[c.name for c in candidates]} were judged again")


class _Judge:
    """Scores by name; records every call."""

    def __init__(self, scores: dict[str, float]):
        self.scores, self.calls = scores, []

    def __call__(self, candidates):
        self.calls.append(list(candidates))
        return [self.scores[c.name] for c in candidates]


def test_the_first_candidate_stays_unless_a_later_one_scores_strictly_higher():
    a, b = _c("a", 0.5), _c("b", 0.5)
    assert select([a, b], _never) is a  # a tie keeps the incumbent
    assert select([a, _c("b", 0.6)], _never).name == "b"
    assert select([a, _c("b", 0.4)], _never) is a
    # a later one must beat every one before it, not only the first
    assert select([a, _c("b", 0.7), _c("c", 0.6)], _never).name == "b"
    assert select([a, _c("b", 0.7), _c("c", 0.7)], _never).name == "b"
    assert select([a, _c("b", 0.4), _c("c", 0.5)], _never) is a
    assert select([a, _c("b", 0.4), _c("c", 0.6)], _never).name == "c"
    assert select([a], _never) is a


def test_only_candidates_without_a_score_are_judged_all_at_once():
    a, b, c = _c("a", 0.5), _c("b"), _c("c")
    judge = _Judge({"a": 0.0, "b": 0.5, "c": 0.9})
    assert select([a, b, c], judge) is c
    assert len(judge.calls) == 1 and judge.calls[0][0] is b and judge.calls[0][1] is c
    assert (a.score, b.score, c.score) == (0.5, 0.5, 0.9)  # a's known score was kept
    # scored now, the same candidates are not judged again
    assert select([a, b, c], _never) is c
    # an unscored incumbent is judged too, and keeps a tie
    inc = _c("inc")
    judge = _Judge({"inc": 0.3})
    assert select([inc, _c("b", 0.3)], judge) is inc and inc.score == 0.3
    assert [[x.name for x in call] for call in judge.calls] == [["inc"]]


@pytest.fixture(scope="module")
def fitted():
    torch.set_num_threads(1)
    agent = NI4C(_linear_env(), seed=0, select_starts=40, select_horizon=3.0, swing_steps=0,
                 safety_filter=0.0)
    agent.fit(n_train=1500, n_val=300, epochs=8, quiet=True)
    return agent, LearnedPlant(agent.model, agent.system)


@pytest.fixture
def pi(fitted):
    """The fitted π, restored after the test."""
    agent, _ = fitted
    saved = {k: v.clone() for k, v in agent.model.pi.state_dict().items()}
    yield agent.model.pi
    agent.model.pi.load_state_dict(saved)


def _weights(pi) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in pi.state_dict().items()}


def _learned_part_that_rescues_a_poor_gain(pi) -> None:
    """π's gain cut to a tenth (its seed law: a model ROA near 0), its learned part fitted to
    the full gain's law over the training box (about the fit's own ROA)."""
    xs = torch.as_tensor(np.random.default_rng(0).uniform(-2, 2, size=(2048, 2)),
                         dtype=torch.float32)
    with torch.no_grad():
        target = pi(xs, learned=torch.zeros(len(xs), 1))
        pi.gain.mul_(0.1)
    params = list(pi.m.parameters())
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.Adam(params, lr=1e-2)
    for _ in range(200):
        loss = ((pi(xs) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    for p in params:
        p.requires_grad_(False)


def _model_roa(plant, pi, seed: int, n: int = 80, horizon: float = 3.0,
               safety_filter: float = 0.0) -> float:
    policy = PolicyFunction(pi, plant.facts, safety_filter, plant)
    return plant.roa(policy, n, horizon, seed, settle=SETTLE)


def test_refine_keeps_a_trained_pi_that_scores_higher_than_its_seed_law(fitted, pi):
    agent, plant = fitted
    _learned_part_that_rescues_a_poor_gain(pi)
    trained = _weights(pi)
    kept, record = refine(plant, pi, agent.seed, [], 80, 3.0)
    final = record["final"]
    assert set(record) == {"final"}
    assert final["trained"] > final["seed"] and final["kept"] == "trained"
    assert kept.name == "trained" and not kept.seed_law and kept.score == final["trained"]
    # π is left at the kept weights, and they score what the record says on the same starts
    assert all(torch.equal(v, trained[k]) for k, v in pi.state_dict().items())
    assert _model_roa(plant, pi, agent.seed + 13) == final["trained"]


def test_refine_drops_a_learned_part_that_scores_lower_or_the_same(fitted, pi):
    agent, plant = fitted
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():  # a learned part of large random weights: worse than the LQR law
        pi.m.out.weight.normal_(0.0, 2.0, generator=gen)
    kept, record = refine(plant, pi, agent.seed, [], 80, 3.0)
    final = record["final"]
    assert final["trained"] < final["seed"] and final["kept"] == "seed"
    assert kept.seed_law and kept.score == final["seed"]
    assert bool(torch.all(pi.m.out.weight == 0)) and bool(torch.all(pi.m.out.bias == 0))
    assert _model_roa(plant, pi, agent.seed + 13) == final["seed"]
    with torch.no_grad():  # a learned part too small to move any rollout: a tie, the seed
        pi.m.out.weight.fill_(1e-12)
    kept, record = refine(plant, pi, agent.seed, [], 80, 3.0)
    assert record["final"]["trained"] == record["final"]["seed"]
    assert record["final"]["kept"] == "seed" and kept.seed_law
    assert bool(torch.all(pi.m.out.weight == 0))


class _Propose:
    """A refinement that proposes the given weights and records the π it was handed."""

    name = "fake"
    judge_seed = 13

    def __init__(self, weights: dict[str, torch.Tensor]):
        self.weights, self.seen = weights, None

    def propose(self, plant, pi, seed, log=None):
        self.seen = _weights(pi)
        return {"pi": self.weights, "record": {"proposed": True}}


def test_a_proposed_pi_is_judged_against_its_seed_law_and_the_incumbent(fitted, pi):
    agent, plant = fitted
    _learned_part_that_rescues_a_poor_gain(pi)
    rescued = _weights(pi)
    with torch.no_grad():  # the incumbent: the poor gain's seed law (no learned part)
        pi.m.out.weight.zero_()
        pi.m.out.bias.zero_()
    step = _Propose(rescued)
    kept, record = refine(plant, pi, agent.seed, [step], 80, 3.0)
    assert record["final"]["kept"] == "seed"  # no learned part: a tie
    assert torch.equal(step.seen["m.out.weight"], torch.zeros_like(rescued["m.out.weight"]))
    assert record["fake_stage"] == {"proposed": True}
    fake = record["fake"]
    assert fake["trained"] > fake["seed"] == record["final"]["seed"] and fake["kept"] == "trained"
    assert kept.name == "fake" and not kept.seed_law
    assert all(torch.equal(v, rescued[k]) for k, v in pi.state_dict().items())
    # proposed again over itself with its learned part gone: no better than its seed law, so
    # the incumbent (trained, not a seed law) stays
    flat = {k: (torch.zeros_like(v) if k.startswith("m.out.") else v) for k, v in rescued.items()}
    step = _Propose(flat)
    kept, record = refine(plant, pi, agent.seed, [step], 80, 3.0)
    assert record["final"]["kept"] == "trained" and record["fake"]["kept"] == "before"
    assert torch.equal(step.seen["m.out.weight"], rescued["m.out.weight"])
    assert all(torch.equal(v, rescued[k]) for k, v in pi.state_dict().items())


def test_refine_runs_the_swing_stage_and_the_filter_and_records_each(fitted, pi):
    agent, plant = fitted
    kept, record = refine(plant, pi, agent.seed, [SwingStage(5), SafetyFilter(0.1)], 40, 2.0)
    assert set(record) == {"final", "swing_stage", "swing", "safety_filter"}
    assert record["swing_stage"]["steps"] == 5
    swing = record["swing"]
    assert set(swing) == {"trained", "seed", "kept", "starts", "seconds"}
    final = record["final"]
    assert swing["seed"] == final["seed"]  # the seed law on stage 2's starts, as scored there
    # the stage's π is kept only over both its seed law and the incumbent, each strictly
    won = swing["trained"] > swing["seed"] and swing["trained"] > final[final["kept"]]
    assert swing["kept"] == ("trained" if won else
                             "seed" if final["kept"] == "seed" else "before")
    filt = record["safety_filter"]
    assert set(filt) == {"horizon", "with", "without", "kept", "starts", "seconds"}
    assert filt["horizon"] == 0.1 and filt["starts"] == 40
    assert filt["kept"] == (filt["with"] > filt["without"])
    assert kept.safety_filter == (0.1 if filt["kept"] else 0.0)
    # π as kept, with the filter as kept, scores the chosen side on the filter's starts
    assert all(torch.equal(v, kept.pi[k]) for k, v in pi.state_dict().items()
               if not (kept.seed_law and k.startswith("m.out.")))
    assert kept.seed_law == bool(torch.all(pi.m.out.weight == 0))
    chosen = filt["with"] if filt["kept"] else filt["without"]
    assert _model_roa(plant, pi, agent.seed + 19, 40, 2.0, kept.safety_filter) == chosen


def test_the_fit_ends_with_the_better_of_the_trained_policy_and_its_seed(fitted):
    agent, plant = fitted
    final = agent.design_choice["final"]
    assert set(agent.design_choice) >= {"final", "r", "model_roa"}
    assert "swing" not in agent.design_choice and "safety_filter" not in agent.design_choice
    zeroed = bool(torch.all(agent.model.pi.m.out.weight == 0))
    assert (final["kept"] == "seed") == zeroed
    # the learned part stays only where the model scores it strictly higher: a tie is the seed
    assert zeroed == (final["trained"] <= final["seed"])
    kept_score = final["seed"] if zeroed else final["trained"]
    assert final["starts"] == 2 * 40
    again = _model_roa(plant, agent.model.pi, agent.seed + 13, final["starts"],
                       agent.config.design.select_horizon)
    assert again == kept_score  # the policy kept is the one that scored
    assert agent.fitted_.safety_filter == 0.0
