"""The learned model as a plant: NI4C judges candidate designs on ``f̂(x, u) = f̂₀(x) + ĝ(x, u)``.

After stage 1 a model with a drift net (``gain_choice="model"``) is a full model of the plant,
learned from the same data (`ni4c_learn.nets.DriftNet`, `ni4c_learn.nets.InputEffectNet`).
`learned_plant` wraps it as a `ControlSystem` with the true plant's facts (bounds, regions, dt, Q)
and that vector field, so the project's one rollout (`ni4c_learn.judge.rollout.rollout`, RK4 over dt,
the ROA rule) simulates it. `choose_gain` compares the seeded policy for every input weight of
the design's grid by its simulated ROA on that model: what the LQR baseline does on the true
plant with plant rollouts, here for no plant samples at all.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ni4c_envs.system import ControlSystem, EquilibriumWarning
from ni4c_learn.design import R_SCALES, design_weight, held_input_radius, redesign
from ni4c_learn.judge.rollout import Rollout, rollout, wrap_starts

if TYPE_CHECKING:
    from ni4c_learn.trainer import NI4C

__all__ = ["learned_plant", "model_roa", "model_rollout", "variants_roa", "choose_gain",
           "search_designs", "keep_better_policy", "CANDIDATE_R", "FINALISTS", "ROUND",
           "ELITES", "STEP", "RACE", "SETTLE"]

CANDIDATE_R = tuple(R_SCALES[::2])  # one input weight per decade, 1e-6 ... 1e3
FINALISTS = 5  # designs of a search scored again on all starts
ROUND = 16  # designs drawn per later round of the search (the first: a third of them, ≥ ROUND)
ELITES = 8  # best designs so far that a later round is drawn around
STEP = 0.15  # least spread of a later round, decades
RACE = 3  # finalists raced on more starts (``race``)
# a row whose V̄ and V fall to a tenth of the ROA threshold is judged converged on the model
# (`rollout`'s ``settle``): the same verdicts on every plant measured, in ~1/2 of the steps
SETTLE = 0.1


def learned_plant(model, system: ControlSystem) -> ControlSystem:
    """``system`` with its vector field replaced by the model's ``f̂₀ + ĝ`` (float32 nets,
    float64 in and out). Raises ValueError if the model has no drift net."""
    if model.f0 is None:
        raise ValueError("the model has no drift net: build it with gain_choice='model'")
    model.eval()

    def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            xt = torch.as_tensor(x, dtype=torch.float32)
            ut = torch.as_tensor(u, dtype=torch.float32)
            return (model.f0(xt) + model.g(xt, ut)).double().numpy()

    with warnings.catch_warnings():
        # a learned model's f(x_eq, u_eq) is ~0 only up to its fit error
        warnings.simplefilter("ignore", EquilibriumWarning)
        return dataclasses.replace(system, f=f, name=f"{system.name} (learned model)")


def model_roa(plant: ControlSystem, policy, n: int, horizon: float, seed: int,
              settle: float | None = None) -> float:
    """Fraction of ``n`` uniform starts of the ROA box that ``policy`` brings to x_eq on
    ``plant`` within ``horizon`` seconds (the ROA rule of `ni4c_learn.judge.roa`; with ``settle``,
    `rollout`'s early verdict, e.g. `SETTLE`, as the fit's comparisons use)."""
    return float(model_rollout(plant, policy, n, horizon, seed, settle)[1].success.mean())


def model_rollout(plant: ControlSystem, policy, n: int, horizon: float, seed: int,
                  settle: float | None = None) -> tuple[np.ndarray, Rollout]:
    """The starts and the `rollout` behind `model_roa`: ``(x0, result)``."""
    x0 = _starts(plant, n, seed)
    return x0, rollout(plant, policy, x0, _steps(plant, horizon), settle=settle)


def variants_roa(agent: NI4C, plant: ControlSystem, gains: torch.Tensor, learned: torch.Tensor,
                 n: int, horizon: float, seed: int) -> np.ndarray:
    """`model_roa` of several variants of the agent's seeded π at once: variant k uses the gain
    ``gains[k]`` (nu, ne) and its learned part times ``learned[k]`` (1: as trained, 0: the
    seed), all on the same ``n`` starts, in one batched rollout (the per-step cost of the small
    nets is overhead, not arithmetic). Returns the (C,) fractions."""
    c, n = len(gains), int(n)
    x0 = np.tile(_starts(plant, n, seed), (c, 1))

    def policy(x, rows):
        k = torch.as_tensor(rows // n)
        return agent.policy(x, gain=gains[k], learned=learned[k, None])

    res = rollout(plant, policy, x0, _steps(plant, horizon), rows_arg=True, settle=SETTLE)
    return res.success.reshape(c, n).mean(axis=1)


def _starts(plant: ControlSystem, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    box = plant.region("roa")
    return wrap_starts(plant, rng.uniform(box[0], box[1], size=(int(n), plant.state_dim)))


def _steps(plant: ControlSystem, horizon: float) -> int:
    return max(1, int(round(float(horizon) / plant.dt)))


def choose_gain(agent: NI4C, n: int, horizon: float, search: int = 0,
                race: int = 0) -> tuple[float, list | None, dict[str, Any]]:
    """The LQR design whose seeded policy has the largest simulated ROA on the learned model.

    Candidates: the system's Q with every input weight of `CANDIDATE_R` and the design's own r,
    then ``search`` designs of `search_designs`: a third of them (at least `ROUND`) drawn over
    the whole family, then rounds of `ROUND` around the `ELITES` best designs so far (a
    cross-entropy search). Each is tried with the agent's policy network as it stands after
    stage 1 (its learned part still zero: the saturated LQR law of that design), a round's
    designs all on the same starts in one rollout (`variants_roa`). With a search, every
    candidate is screened on ``n // 8`` starts (at least 20) and the `FINALISTS` best are
    scored again on all ``n``. A design whose linear loop is unstable with the input held over
    dt (`ni4c_learn.design.held_input_radius` ≥ 1) is never a candidate (a drawn one is
    replaced); ties keep the design's own r, then the r grid. With ``race`` the `RACE` best
    finalists are scored once more on ``race · n`` new starts and the design with the largest
    fraction over all its ``(1 + race) · n`` starts wins: top designs differ by less than one
    start in a hundred, about the sampling error of ``n`` starts.

    Returns
    -------
    r : float
    q : list or None
        The chosen state-cost weights (`ni4c_learn.design.design_weight`); None: the system's Q.
    record : dict
        ``"model_roa"`` (``{"%g" % r: fraction}`` over the r grid) and ``"search"`` (``[{"r",
        "q", "model_roa", "round"}]``), both on ``"screen_starts"`` starts, and ``"finalists"``
        on ``n`` (kept in ``agent.design_choice``); with ``race``, ``"race"`` (the raced
        designs' ``model_roa`` over all their starts) and ``"race_starts"``.
    """
    design, system = agent.design, agent.system
    plant = learned_plant(agent.model, system)
    search = int(search)
    screen = min(int(n), max(20, int(n) // 8)) if search else int(n)
    grid = _admissible(agent, [(r, None) for r in sorted({float(design.r), *CANDIDATE_R})])
    rng = np.random.default_rng(agent.seed + 17)
    own = float(design.r)
    rank = lambda c: (c[2], c[1] is None and c[0] == own, c[1] is None)  # noqa: E731
    ne = len(system.error_indices)
    first = min(search, max(ROUND, search // 3))
    # the grid and the first round depend on no score: one rollout for both (a rollout's cost
    # is mostly per step, not per row)
    drawn = _draw(agent, rng, first, ne, None) if search else []
    scored = _score_designs(agent, plant, grid + drawn, screen, horizon)
    rounds = [0] * len(drawn)
    for k, start in enumerate(range(first, search, ROUND), start=1):
        elites = sorted(scored, key=rank, reverse=True)[:ELITES]
        drawn = _draw(agent, rng, min(ROUND, search - start), ne, elites)
        scored += _score_designs(agent, plant, drawn, screen, horizon)
        rounds += [k] * len(drawn)
    finalists = scored
    if screen < n:
        best = sorted(scored, key=rank, reverse=True)[:FINALISTS]
        finalists = _score_designs(agent, plant, [(*c[:2], c[3]) for c in best], n, horizon)
    raced = []
    if race > 0 and len(finalists) > 1:
        best = sorted(finalists, key=rank, reverse=True)[:RACE]
        more = _score_designs(agent, plant, [(*c[:2], c[3]) for c in best], int(race) * int(n),
                              horizon, seed_offset=12)
        raced = [(*c[:2], (c[2] + int(race) * m[2]) / (1 + int(race)), c[3])
                 for c, m in zip(best, more, strict=True)]
    r, q = max(raced or finalists, key=rank)[:2] if finalists else (own, None)
    searched = [c for c in scored if c[1] is not None]
    record = {"model_roa": {f"{c[0]:g}": c[2] for c in scored if c[1] is None},
              "search": [{**_entry(c), "round": k} for c, k in zip(searched, rounds, strict=True)],
              "screen_starts": screen, "finalists": [_entry(c) for c in finalists]}
    if raced:
        record.update(race=[_entry(c) for c in raced], race_starts=(1 + int(race)) * int(n))
    return r, q, record


def _entry(c: tuple) -> dict[str, Any]:
    return {"r": c[0], "q": c[1], "model_roa": c[2]}


def search_designs(rng: np.random.Generator, ne: int, k: int,
                   elites: list | None = None) -> list:
    """``k`` random designs ``(r, q)``: log-uniform (q in 1e-2..1e2 per error coordinate, r in
    1e-4..1e2), or, given ``elites`` (designs ``(r, q)``, q None for all ones), normal in
    ``(log r, log q)`` with the elites' mean and per-coordinate spread (at least `STEP` decades:
    a single elite gives steps of `STEP` around it)."""
    if elites is None:
        q = 10.0 ** rng.uniform(-2.0, 2.0, size=(k, ne))
        r = 10.0 ** rng.uniform(-4.0, 2.0, size=k)
    else:
        theta = np.array([[np.log10(r), *(np.zeros(ne) if q is None else np.log10(q))]
                          for r, q in elites])
        spread = np.maximum(theta.std(axis=0), STEP)
        drawn = 10.0 ** (theta.mean(axis=0) + spread * rng.normal(size=(k, ne + 1)))
        r, q = drawn[:, 0], drawn[:, 1:]
    return [(float(ri), [float(w) for w in qi]) for ri, qi in zip(r, q, strict=True)]


def _admissible(agent: NI4C, designs: list) -> list[tuple[float, list | None, np.ndarray]]:
    """``(r, q, K)`` of every design with an LQR solution whose loop is stable with the input
    held over dt."""
    design, system = agent.design, agent.system
    kept = []
    for r, q in designs:
        try:
            K = redesign(design, system, r, Q=design_weight(system, q)).K
        except (ValueError, np.linalg.LinAlgError):
            continue
        if held_input_radius(design.A, design.B, K, system.dt) < 1.0:
            kept.append((r, q, K))
    return kept


def _draw(agent: NI4C, rng: np.random.Generator, k: int, ne: int,
          elites: list | None) -> list[tuple[float, list | None, np.ndarray]]:
    """``k`` admissible designs of `search_designs` (inadmissible draws replaced; fewer only if
    50 tries in a row find none)."""
    kept, tries = [], 0
    while len(kept) < k and tries < 50:
        more = _admissible(agent, search_designs(rng, ne, k - len(kept),
                                                 None if elites is None else
                                                 [c[:2] for c in elites]))
        tries = 0 if more else tries + 1
        kept += more
    return kept


def _score_designs(agent: NI4C, plant: ControlSystem, designs: list, n: int, horizon: float,
                   seed_offset: int = 11) -> list[tuple[float, list | None, float, np.ndarray]]:
    """``(r, q, model ROA, K)`` of admissible designs ``(r, q, K)``, all in one batched
    rollout on the starts of seed ``agent.seed + seed_offset``."""
    if not designs:
        return []
    stacked = torch.as_tensor(np.stack([K for _, _, K in designs]), dtype=torch.float32)
    fractions = variants_roa(agent, plant, stacked, torch.zeros(len(designs)), n, horizon,
                             agent.seed + seed_offset)
    return [(r, q, float(f), K) for (r, q, K), f in zip(designs, fractions, strict=True)]


def keep_better_policy(agent: NI4C, n: int, horizon: float) -> dict[str, float | str]:
    """After stage 2: the trained π against its seed (π with its learned part set to zero: the
    saturated LQR law) on the learned model, the same ``n`` starts for both (`variants_roa`);
    unless the trained π's simulated ROA is strictly larger, the learned part is zeroed: the
    model's evidence must favour it, since a learned part the model cannot tell from the seed
    can still be much worse on the plant (3-link, seed 0: 0.81 against the seed's 0.90).
    Returns both scores and which was kept."""
    pi = agent.model.pi
    gain = pi.gain.detach().clone().expand(2, -1, -1)
    trained, seeded = (float(f) for f in variants_roa(
        agent, learned_plant(agent.model, agent.system), gain, torch.tensor([1.0, 0.0]), n,
        horizon, agent.seed + 13))
    keep_trained = trained > seeded
    if not keep_trained:
        with torch.no_grad():
            pi.m.out.weight.zero_()
            pi.m.out.bias.zero_()
    return {"trained": trained, "seed": seeded, "kept": "trained" if keep_trained else "seed",
            "starts": int(n)}
