"""Refinements after stage 2, and the one keep rule that decides each of them on the learned plant.

A refinement is an object of the small `Refinement` protocol: ``propose(plant, pi, seed, log)``
returns a candidate (new policy weights ``"pi"`` and/or a ``"safety_filter"`` setting, and a
``"record"``); it never changes the policy it is given. `select` is the keep rule of the whole
fit: the first candidate (the incumbent) stays unless a later one scores strictly higher on
the judge's starts. `refine` runs the list: the trained π against its seed law (stage 2's own
comparison), then each refinement's candidate against the incumbent. Every score is a
simulated ROA on the learned plant: no plant samples.

The refinements of the default fit are the swing stage (`ni4c_learn.swing.SwingStage`) and
the safety filter (`ni4c_learn.shield.SafetyFilter`); their list comes from the config.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import torch

from ni4c_learn.policy import PolicyFunction
from ni4c_learn.shield import SafetyFilter
from ni4c_learn.swing import SwingStage

__all__ = ["Refinement", "Candidate", "select", "refine", "refinements"]


class Refinement(Protocol):
    """What `refine` requires of a refinement."""

    name: str
    judge_seed: int  # its comparison's starts: the fit's seed plus this

    def propose(self, plant: Any, pi: Any, seed: int, log: Any = None) -> dict[str, Any]:
        """A candidate: ``{"pi": state dict (optional), "safety_filter": seconds (optional),
        "record": dict}``; ``pi`` (the incumbent's network) is left as it is."""
        ...


@dataclass
class Candidate:
    """One policy the keep rule may choose: π's weights and the filter's setting."""

    name: str
    pi: dict[str, torch.Tensor]
    safety_filter: float = 0.0
    seed_law: bool = False  # π's learned part is off (the saturated LQR law of the design)
    score: float | None = None
    record: dict[str, Any] = field(default_factory=dict)


def select(candidates: Sequence[Candidate],
           judge: Callable[[Sequence[Candidate]], Sequence[float]]) -> Candidate:
    """The keep rule: the first candidate unless a later one scores strictly higher than every
    one before it. ``judge`` scores the candidates whose ``score`` is None (all on the same
    starts); scores already known are kept."""
    todo = [c for c in candidates if c.score is None]
    if todo:
        _score(judge, todo)
    best = candidates[0]
    for c in candidates[1:]:
        if c.score > best.score:
            best = c
    return best


def refinements(swing_steps: int, safety_filter: float) -> list[Refinement]:
    """The config's refinements, in order: the swing stage (``swing_steps`` > 0), then the
    safety filter (``safety_filter`` > 0 seconds)."""
    steps: list[Refinement] = []
    if swing_steps:
        steps.append(SwingStage(swing_steps))
    if safety_filter > 0:
        steps.append(SafetyFilter(safety_filter))
    return steps


def refine(plant, pi, seed: int, refinements: Sequence[Refinement], n: int, horizon: float,
           log: Any = None) -> tuple[Candidate, dict[str, Any]]:
    """Stage 2's π against its seed law, then every refinement against the incumbent.

    Parameters
    ----------
    plant : LearnedPlant
    pi : BoundedPolicy
        The seeded policy after stage 2; left at the chosen candidate's weights.
    seed : int
        The fit's seed (each comparison's starts: ``seed + judge_seed``).
    refinements : sequence of Refinement
    n, horizon : int, float
        Starts and seconds of each comparison.

    Returns
    -------
    kept : Candidate
    record : dict
        ``"final"`` (the trained π against its seed: ``{"trained", "seed", "kept", "starts"}``)
        and, per refinement, its ``propose`` record under ``"<name>_stage"`` and its
        comparison under ``"<name>"``.
    """
    record: dict[str, Any] = {}
    t0 = time.perf_counter()
    weights = _state(pi)
    trained = Candidate("trained", weights)
    seed_law = Candidate("seed", weights, seed_law=True)
    _score(_PolicyJudge(plant, pi, seed + 13, n, horizon), [trained, seed_law])
    kept = select([seed_law, trained], _no_judge)
    record["final"] = {"trained": trained.score, "seed": seed_law.score,
                       "kept": "trained" if kept is trained else "seed", "starts": int(n),
                       "seconds": time.perf_counter() - t0}
    for step in refinements:
        t0 = time.perf_counter()
        _load(pi, kept)
        proposal = step.propose(plant, pi, seed, log)
        if proposal.get("record"):
            record[f"{step.name}_stage"] = proposal["record"]
        cand = Candidate(step.name, proposal.get("pi", kept.pi),
                         proposal.get("safety_filter", kept.safety_filter),
                         seed_law="pi" not in proposal and kept.seed_law)
        judge = _PolicyJudge(plant, pi, seed + step.judge_seed, n, horizon)
        if "pi" in proposal:
            # the candidate against the seed law on the same starts, as stage 2's π was
            base = Candidate("seed", cand.pi, seed_law=True)
            _score(judge, [cand, base])
            before = kept
            kept = select([kept, cand], _no_judge) if cand.score > base.score else kept
            record[step.name] = {"trained": cand.score, "seed": base.score,
                                 "kept": _kept_name(kept, cand, before), "starts": int(n)}
        else:
            incumbent = Candidate(kept.name, kept.pi, kept.safety_filter, kept.seed_law)
            chosen = select([incumbent, cand], judge)
            record[step.name] = {"horizon": cand.safety_filter, "with": cand.score,
                                 "without": incumbent.score, "kept": chosen is cand,
                                 "starts": int(n)}
            kept = Candidate(chosen.name, kept.pi, chosen.safety_filter, kept.seed_law,
                             kept.score)
        record[step.name]["seconds"] = time.perf_counter() - t0
    _load(pi, kept)
    return kept, record


def _score(judge: Callable, candidates: list[Candidate]) -> None:
    for c, s in zip(candidates, judge(candidates), strict=True):
        c.score = float(s)


def _no_judge(candidates: Sequence[Candidate]) -> list[float]:
    raise ValueError(f"{[c.name for c in candidates]} were to be scored already")


def _kept_name(kept: Candidate, cand: Candidate, before: Candidate) -> str:
    if kept is cand:
        return "trained"
    return "seed" if before.seed_law else "before"


def _state(pi) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in pi.state_dict().items()}


def _load(pi, cand: Candidate) -> None:
    """π with the candidate's weights; a seed-law candidate's learned part is zeroed."""
    pi.load_state_dict(cand.pi)
    if cand.seed_law:
        with torch.no_grad():
            pi.m.out.weight.zero_()
            pi.m.out.bias.zero_()


class _PolicyJudge:
    """Model ROA of candidates on ``n`` starts of ``seed``: candidates that share π's weights
    and differ only in the seed law are scored together in one batched rollout of variants
    (learned part 1 or 0); a candidate with a filter is scored through the filtered policy."""

    def __init__(self, plant, pi, seed: int, n: int, horizon: float):
        self.plant, self.pi, self.seed, self.n, self.horizon = plant, pi, seed, n, horizon

    def __call__(self, candidates: Sequence[Candidate]) -> list[float]:
        from ni4c_learn.learned_plant import SETTLE

        if not candidates:
            return []
        if all(c.safety_filter == 0 for c in candidates) and len(
                {id(c.pi) for c in candidates}) == 1:  # one set of weights: one rollout
            _load(self.pi, Candidate("", candidates[0].pi))
            gains = self.pi.gain.detach().clone().expand(len(candidates), -1, -1)
            learned = torch.tensor([0.0 if c.seed_law else 1.0 for c in candidates])
            policy = PolicyFunction(self.pi, self.plant.facts)
            return [float(f) for f in self.plant.variants_roa(
                policy, gains, learned, self.n, self.horizon, self.seed)]
        scores = []
        for c in candidates:
            _load(self.pi, c)
            policy = PolicyFunction(self.pi, self.plant.facts, c.safety_filter, self.plant)
            scores.append(self.plant.roa(lambda x, p=policy: p(x), self.n, self.horizon,
                                         self.seed, settle=SETTLE))
        return scores
