"""The design search: the LQR design whose seeded policy has the largest ROA on the learned plant.

After stage 1 the learned plant (`ni4c_learn.learned_plant.LearnedPlant`) can judge candidate
designs for no plant samples: `choose_design` compares the seeded policy of every input weight of
the design's grid, then of a cross-entropy search over per-coordinate state-cost weights, by its
simulated ROA on that model — what the LQR baseline does on the true plant with plant rollouts.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ni4c_learn.design import R_SCALES, design_weight, held_input_radius, redesign

__all__ = ["choose_design", "search_designs", "CANDIDATE_R", "FINALISTS", "ROUND", "ELITES",
           "STEP"]

CANDIDATE_R = tuple(R_SCALES[::2])  # one input weight per decade, 1e-6 ... 1e3
FINALISTS = 5  # designs of a search scored again on all starts
ROUND = 16  # designs drawn per later round of the search (the first: a third of them, ≥ ROUND)
ELITES = 8  # best designs so far that a later round is drawn around
STEP = 0.15  # least spread of a later round, decades


def choose_design(design, plant, policy, seed: int, n: int, horizon: float,
                  search: int = 0) -> tuple[float, list | None, dict[str, Any]]:
    """The LQR design whose seeded policy has the largest simulated ROA on the learned plant.

    Candidates: the system's Q with every input weight of `CANDIDATE_R` and the design's own r,
    then ``search`` designs of `search_designs`: a third of them (at least `ROUND`) drawn over
    the whole family, then rounds of `ROUND` around the `ELITES` best designs so far (a
    cross-entropy search). Each is tried with the policy network as it stands after stage 1
    (its learned part still zero: the saturated LQR law of that design), a round's designs all
    on the same starts in one rollout (`LearnedPlant.variants_roa`). With a search, every
    candidate is screened on ``n // 8`` starts (at least 20) and the `FINALISTS` best are
    scored again on all ``n``. A design whose linear loop is unstable with the input held over
    dt (`ni4c_learn.design.held_input_radius` ≥ 1) is never a candidate (a drawn one is
    replaced); ties keep the design's own r, then the r grid.

    Parameters
    ----------
    design : LinearDesign
        The black-box linear design (`ni4c_learn.design.linear_design`).
    plant : LearnedPlant
    policy : PolicyFunction
        The seeded π, called with per-row ``gain`` and ``learned`` variants.
    seed : int
        Seeds the search's draws (``seed + 17``) and its starts (``seed + 11``).
    n : int
        Starts of a finalist's score.
    horizon : float
        Seconds simulated per start.
    search : int
        Designs drawn besides the r grid (0: the grid only).

    Returns
    -------
    r : float
    q : list or None
        The chosen state-cost weights (`ni4c_learn.design.design_weight`); None: the system's Q.
    record : dict
        ``"model_roa"`` (``{"%g" % r: fraction}`` over the r grid) and ``"search"`` (``[{"r",
        "q", "model_roa", "round"}]``), both on ``"screen_starts"`` starts, and ``"finalists"``
        on ``n``.
    """
    system = plant.facts
    search = int(search)
    screen = min(int(n), max(20, int(n) // 8)) if search else int(n)
    grid = _admissible(design, system, [(r, None) for r in sorted({float(design.r),
                                                                    *CANDIDATE_R})])
    rng = np.random.default_rng(seed + 17)
    own = float(design.r)
    rank = lambda c: (c[2], c[1] is None and c[0] == own, c[1] is None)  # noqa: E731
    ne = len(system.error_indices)
    first = min(search, max(ROUND, search // 3))

    def score(designs: list, n_starts: int) -> list:
        return _score_designs(plant, policy, designs, n_starts, horizon, seed + 11)

    # the grid and the first round depend on no score: one rollout for both (a rollout's cost
    # is mostly per step, not per row)
    drawn = _draw(design, system, rng, first, ne, None) if search else []
    scored = score(grid + drawn, screen)
    rounds = [0] * len(drawn)
    for k, start in enumerate(range(first, search, ROUND), start=1):
        elites = sorted(scored, key=rank, reverse=True)[:ELITES]
        drawn = _draw(design, system, rng, min(ROUND, search - start), ne, elites)
        scored += score(drawn, screen)
        rounds += [k] * len(drawn)
    finalists = scored
    if screen < n:
        best = sorted(scored, key=rank, reverse=True)[:FINALISTS]
        finalists = score([(*c[:2], c[3]) for c in best], n)
    r, q = max(finalists, key=rank)[:2] if finalists else (own, None)
    searched = [c for c in scored if c[1] is not None]
    record = {"model_roa": {f"{c[0]:g}": c[2] for c in scored if c[1] is None},
              "search": [{**_entry(c), "round": k} for c, k in zip(searched, rounds, strict=True)],
              "screen_starts": screen, "finalists": [_entry(c) for c in finalists]}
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


def _admissible(design, system, designs: list) -> list[tuple[float, list | None, np.ndarray]]:
    """``(r, q, K)`` of every design with an LQR solution whose loop is stable with the input
    held over dt."""
    kept = []
    for r, q in designs:
        try:
            K = redesign(design, system, r, Q=design_weight(system, q)).K
        except (ValueError, np.linalg.LinAlgError):
            continue
        if held_input_radius(design.A, design.B, K, system.dt) < 1.0:
            kept.append((r, q, K))
    return kept


def _draw(design, system, rng: np.random.Generator, k: int, ne: int,
          elites: list | None) -> list[tuple[float, list | None, np.ndarray]]:
    """``k`` admissible designs of `search_designs` (inadmissible draws replaced; fewer only if
    50 tries in a row find none)."""
    kept, tries = [], 0
    while len(kept) < k and tries < 50:
        more = _admissible(design, system, search_designs(rng, ne, k - len(kept),
                                                 None if elites is None else
                                                 [c[:2] for c in elites]))
        tries = 0 if more else tries + 1
        kept += more
    return kept


def _score_designs(plant, policy, designs: list, n: int, horizon: float,
                   seed: int) -> list[tuple[float, list | None, float, np.ndarray]]:
    """``(r, q, model ROA, K)`` of admissible designs ``(r, q, K)``, all in one batched
    rollout on the starts of ``seed``."""
    if not designs:
        return []
    stacked = torch.as_tensor(np.stack([K for _, _, K in designs]), dtype=torch.float32)
    fractions = plant.variants_roa(policy, stacked, torch.zeros(len(designs)), n, horizon, seed)
    return [(r, q, float(f), K) for (r, q, K), f in zip(designs, fractions, strict=True)]
