"""Algorithm 2 (paper sec. IV-C): data grown from a small safe region along the ROA.

Round 1 trains on samples from the sampling box shrunk around x_eq. After each round the ROA of
the current policy is estimated on the true plant (its simulated steps count as plant samples),
or on the learned model (``roa_fn="model"``, `model_check`: no plant samples),
and the next round samples new states around the starts it stabilises — beyond the training box
where the ROA reaches, never outside X — with the policy's action plus exploration noise. The
validation data grow with the training data.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from ni4c_learn.data import Dataset, sample_states
from ni4c_learn.io import to_jsonable

__all__ = ["Learner", "fit_iterative", "roa_check", "model_check"]


@dataclass
class Learner:
    """What Algorithm 2 needs of a learner, as callables (it never holds the learner itself).

    Attributes
    ----------
    fit : callable
        ``fit(data, val)``: train both stages on these datasets.
    collect : callable
        ``collect(x, u, seed) -> Dataset``: counted black-box samples at states ``x`` with
        inputs ``u`` (None: the learner's own input sampling).
    policy : callable
        The current π (numpy).
    check : callable
        ``check(n, seed)``: an ROA estimate of the current π (``fraction``, ``success``,
        ``x0``, and ``plant_steps`` or ``steps_to_fail`` where it has them).
    spend : callable
        ``spend(steps) -> samples used so far``: counts the plant steps a check simulated.
    """

    fit: Callable[[Dataset, Dataset], Any]
    collect: Callable[[np.ndarray, np.ndarray | None, int], Dataset]
    policy: Callable[[np.ndarray], np.ndarray]
    check: Callable[[int, int], Any]
    spend: Callable[[int], int]


def fit_iterative(learner: Learner, system, region: str, seed: int, rounds: int = 3,
                  n_per_round: int = 5_000, n_val: int = 2_000, initial_scale: float = 0.3,
                  explore: float = 0.3, roa_n: int = 1_000, roa_horizon: float = 10.0
                  ) -> tuple[list[dict[str, Any]], Dataset, Dataset]:
    """Algorithm 2 (paper sec. IV-C): grow the data from a small safe region along the ROA.

    Round 1 trains on ``n_per_round`` samples from the sampling box ``region`` shrunk around
    x_eq by ``initial_scale``. After each round the ROA of the current π is estimated with
    ``learner.check(roa_n, seed + round)``; the next round samples ``n_per_round`` new states
    around the successful starts (jittered by 5% of the sampling box), applies ``π(x)`` plus
    uniform exploration of ``explore`` × the half-range, clipped to the bound, adds these
    samples to the data and trains again. Validation grows with the data.

    Returns
    -------
    history : list of dict
        Per round: ``round``, ``roa_fraction``, ``n_samples``, ``samples_used`` (data queries
        plus the plant steps the ROA simulations took, ``roa_steps``), ``roa`` (the
        estimator's ``to_dict()`` where it has one).
    data, val : Dataset
        The last round's data.
    """
    if int(rounds) < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds}")
    if not 0 < initial_scale <= 1:
        raise ValueError(f"initial_scale must be in (0, 1], got {initial_scale}")
    rng = np.random.default_rng(seed + 1000)
    x_tr = sample_states(system, rng, int(n_per_round), region, 1.0, initial_scale)
    x_va = sample_states(system, rng, int(n_val), region, 1.0, initial_scale)
    # validation grows with the data: each round adds n_val/n_per_round of its new states
    n_val_round = max(1, int(round(int(n_val) * int(n_per_round) / max(len(x_tr), 1))))
    data = learner.collect(x_tr, None, int(rng.integers(2**31)))
    val = learner.collect(x_va, None, int(rng.integers(2**31)))
    history = []
    for r in range(int(rounds)):
        learner.fit(data, val)
        res = learner.check(int(roa_n), seed + r)
        roa_steps = _plant_steps(res, int(round(roa_horizon / system.dt)))
        rec = {"round": r + 1, "roa_steps": roa_steps, "roa_fraction": float(res.fraction),
               "n_samples": len(data), "samples_used": int(learner.spend(roa_steps))}
        if hasattr(res, "to_dict"):
            rec["roa"] = to_jsonable(res.to_dict())
        history.append(rec)
        if r == int(rounds) - 1:
            break
        ok = np.asarray(res.x0)[np.asarray(res.success, dtype=bool)]
        if len(ok) == 0:
            warnings.warn("Algorithm 2: empty ROA estimate; sampling from the initial region",
                          stacklevel=3)
            ok = sample_states(system, rng, 100, region, 1.0, initial_scale)
        data = _concat(data, _grow(learner, system, region, ok, int(n_per_round), explore, rng))
        val = _concat(val, _grow(learner, system, region, ok, n_val_round, explore, rng))
    return history, data, val


def roa_check(roa_fn: Callable | str | None, env, policy: Callable, horizon: float,
              roa_kwargs: dict | None, model_plant: Callable[[], Any]) -> Callable[[int, int], Any]:
    """``check(n, seed)`` for `Learner`: ``roa_fn(env, policy, n=, seed=, horizon=,
    **roa_kwargs)`` (None: `ni4c_learn.judge.roa.estimate_roa`, any callable returning an
    object with ``fraction``, ``success`` (N,) and ``x0`` (N, nx)), or ``"model"``:
    `model_check` on the learned plant ``model_plant()`` makes as it stands when called."""
    from ni4c_learn.judge.roa import estimate_roa

    if isinstance(roa_fn, str):
        if roa_fn != "model":
            raise ValueError(f"roa_fn must be a callable, 'model' or None, got {roa_fn!r}")
        roa_fn = lambda env, policy, n, seed, horizon, **_: model_check(  # noqa: E731
            model_plant())(env, policy, n=n, seed=seed, horizon=horizon)
    roa_fn = roa_fn or estimate_roa
    return lambda n, seed: roa_fn(env, policy, n=n, seed=seed, horizon=horizon,
                                  **(roa_kwargs or {}))


def model_check(plant) -> Callable:
    """Algorithm 2's ROA check on a learned plant (`ni4c_learn.learned_plant.LearnedPlant`):
    the ROA rule from ``n`` uniform ROA-box starts, with `rollout`'s settle verdict as the
    fit's own model comparisons use. Its result has ``plant_steps = 0``: it simulates no
    plant."""
    from ni4c_learn.learned_plant import SETTLE

    def check(env, policy, n: int, seed: int, horizon: float, **_: Any) -> SimpleNamespace:
        x0, res = plant.rollout(policy, n, horizon, seed, settle=SETTLE)
        return SimpleNamespace(fraction=float(res.success.mean()), success=res.success, x0=x0,
                               plant_steps=0)

    return check


def _plant_steps(res: Any, full: int) -> int:
    """The plant steps an ROA estimate simulated: its own count where it has one, else from
    its failure steps, else every start for the whole horizon."""
    stf = getattr(res, "steps_to_fail", None)
    if getattr(res, "plant_steps", None) is not None:
        return int(res.plant_steps)
    if stf is not None:
        return int(np.where(np.asarray(stf) >= 0, stf, full).sum())
    return int(len(np.asarray(res.success)) * full)


def _grow(learner: Learner, system, region: str, ok: np.ndarray, n: int, explore: float,
          rng) -> Dataset:
    """Algorithm 2's new samples: ``n`` states jittered (5% of the sampling box) around the
    stabilised starts ``ok``, kept inside X (not the training box: the data follow the ROA
    outwards), with ``π(x)`` plus ``explore`` × the half-range of uniform input noise."""
    box = system.region(region)
    half = 0.5 * (box[1] - box[0])
    pick = ok[rng.integers(len(ok), size=n)]
    x = pick + 0.05 * half * rng.uniform(-1, 1, size=pick.shape)
    x = _inside_X(system, x)
    span = 0.5 * (system.u_high - system.u_low)
    noise = rng.uniform(-1, 1, size=(n, system.action_dim))
    u = system.clip_action(learner.policy(x) + explore * span * noise)
    return learner.collect(x, u, int(rng.integers(2**31)))


def _inside_X(system, x: np.ndarray) -> np.ndarray:
    """``x`` with angles wrapped and the other coordinates clipped to X (where X is finite)."""
    from ni4c_envs.system import wrap_angles

    low, high = system.state_bounds
    x = np.clip(x, np.where(np.isfinite(low), low, -np.inf), np.where(np.isfinite(high), high,
                                                                         np.inf))
    return wrap_angles(x, system.angle_indices)


def _concat(a: Dataset, b: Dataset) -> Dataset:
    meta = dict(a.meta)
    meta["n_parts"] = int(meta.get("n_parts", 1)) + 1
    parts = (np.concatenate([getattr(a, k), getattr(b, k)]) for k in ("x", "u", "fu", "f0"))
    return Dataset(*parts, meta)

