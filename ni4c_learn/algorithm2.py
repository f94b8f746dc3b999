"""Algorithm 2 (paper sec. IV-C): data grown from a small safe region along the ROA.

Round 1 trains on samples from the sampling box shrunk around x_eq. After each round the ROA of
the current policy is estimated on the true plant (its simulated steps count as plant samples),
or on the learned model (``roa_fn="model"``, `model_check`: no plant samples),
and the next round samples new states around the starts it stabilises — beyond the training box
where the ROA reaches, never outside X — with the policy's action plus exploration noise. The
validation data grow with the training data.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Callable
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

import numpy as np

from ni4c_learn.config import TrainConfig, option_names
from ni4c_learn.data import Dataset, sample_states
from ni4c_learn.io import to_jsonable

if TYPE_CHECKING:
    from ni4c_learn.agent import NI4C

__all__ = ["fit_iterative", "model_check"]


def fit_iterative(
    agent: NI4C,
    rounds: int = 3,
    n_per_round: int = 5_000,
    n_val: int = 2_000,
    epochs: int = 100,
    initial_scale: float = 0.3,
    explore: float = 0.3,
    roa_fn: Callable | str | None = None,
    roa_n: int = 1_000,
    roa_horizon: float = 10.0,
    roa_kwargs: dict | None = None,
    **fit_options: Any,
) -> list[dict[str, Any]]:
    """Algorithm 2 (paper sec. IV-C): grow the data from a small safe region along the ROA.

    Round 1 trains on ``n_per_round`` samples from the sampling box shrunk around x_eq by
    ``initial_scale``. After each round the ROA of the current π is estimated with
    ``roa_fn(env, policy, n=roa_n, seed=..., horizon=roa_horizon, **roa_kwargs)`` (default:
    `ni4c_learn.judge.roa.estimate_roa`; any callable returning an object with ``fraction``,
    ``success`` (N,) and ``x0`` (N, nx) works; ``"model"``: the same rule on the learned model
    ``f̂₀ + ĝ``, `model_check`, for no plant samples). The next round samples ``n_per_round`` new
    states around the successful starts (jittered by 5% of the sampling box), applies
    ``π(x)`` plus uniform exploration of ``explore`` × the half-range, clipped to the bound,
    adds these samples to the data and retrains both stages. ``fit_options`` go to every
    round's `fit` (``log_dir``, ``quiet``, TrainConfig fields, ...).

    Returns
    -------
    list of dict
        Per round: ``round``, ``roa_fraction``, ``n_samples``, ``samples_used`` (data queries
        plus the plant steps the ROA simulations took, ``roa_steps``), ``roa`` (the
        estimator's ``to_dict()`` where it has one).
    """
    from ni4c_learn.judge.roa import estimate_roa

    t0 = time.perf_counter()
    if int(rounds) < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds}")
    if not 0 < initial_scale <= 1:
        raise ValueError(f"initial_scale must be in (0, 1], got {initial_scale}")
    if isinstance(roa_fn, str):
        if roa_fn != "model":
            raise ValueError(f"roa_fn must be a callable, 'model' or None, got {roa_fn!r}")
        roa_fn = model_check(agent)
    roa_fn = roa_fn or estimate_roa
    sys_ = agent.system
    region = agent.model_config.region
    tc = agent._fit_config(epochs=epochs, **{k: v for k, v in fit_options.items()
                                             if k in option_names()})
    run = {k: v for k, v in fit_options.items() if k not in option_names()}
    rng = np.random.default_rng(agent.seed + 1000)
    x_tr = sample_states(sys_, rng, int(n_per_round), region, 1.0, initial_scale)
    x_va = sample_states(sys_, rng, int(n_val), region, 1.0, initial_scale)
    # validation grows with the data: each round adds n_val/n_per_round of its new states
    n_val_round = max(1, int(round(int(n_val) * int(n_per_round) / max(len(x_tr), 1))))
    data = agent.collect_data(len(x_tr), int(rng.integers(2**31)), tc, x=x_tr)
    val = agent.collect_data(len(x_va), int(rng.integers(2**31)), tc, x=x_va)
    agent.history = []
    for r in range(int(rounds)):
        agent.fit(dataset=data, val_dataset=val, **dataclasses.asdict(tc), **run)
        res = roa_fn(agent.env, agent.policy, n=int(roa_n), seed=agent.seed + r,
                     horizon=roa_horizon, **(roa_kwargs or {}))
        # the ROA simulation runs the plant: count its steps as samples spent on learning
        full = int(round(roa_horizon / sys_.dt))
        stf = getattr(res, "steps_to_fail", None)
        if getattr(res, "plant_steps", None) is not None:  # the estimator's own count
            roa_steps = int(res.plant_steps)
        elif stf is not None:
            roa_steps = int(np.where(np.asarray(stf) >= 0, stf, full).sum())
        else:
            roa_steps = int(len(np.asarray(res.success)) * full)
        agent.samples_used += roa_steps
        rec = {"round": r + 1, "roa_steps": roa_steps, "roa_fraction": float(res.fraction),
               "n_samples": len(data), "samples_used": int(agent.samples_used)}
        if hasattr(res, "to_dict"):
            rec["roa"] = to_jsonable(res.to_dict())
        agent.history.append(rec)
        if r == int(rounds) - 1:
            break
        ok = np.asarray(res.x0)[np.asarray(res.success, dtype=bool)]
        if len(ok) == 0:
            warnings.warn("Algorithm 2: empty ROA estimate; sampling from the initial region",
                          stacklevel=2)
            ok = sample_states(sys_, rng, 100, region, 1.0, initial_scale)
        data = _concat(data, _grow(agent, ok, int(n_per_round), explore, rng, tc))
        val = _concat(val, _grow(agent, ok, n_val_round, explore, rng, tc))
    agent.dataset, agent.val_dataset = data, val
    agent.fit_seconds = time.perf_counter() - t0
    return agent.history


def model_check(agent: NI4C) -> Callable:
    """Algorithm 2's ROA check on the agent's learned model as it stands when called
    (`ni4c_learn.learned_plant.LearnedPlant`; needs a drift net, ``gain_choice="model"``): the ROA
    rule from ``n`` uniform ROA-box starts, with `rollout`'s settle verdict as the fit's own
    model comparisons use. Its result has ``plant_steps = 0``: it simulates no plant."""
    from ni4c_learn.learned_plant import SETTLE, LearnedPlant

    def check(env, policy, n: int, seed: int, horizon: float, **_: Any) -> SimpleNamespace:
        plant = LearnedPlant(agent.model, agent.system)
        x0, res = plant.rollout(policy, n, horizon, seed, settle=SETTLE)
        return SimpleNamespace(fraction=float(res.success.mean()), success=res.success, x0=x0,
                               plant_steps=0)

    return check


def _grow(agent: NI4C, ok: np.ndarray, n: int, explore: float, rng, tc: TrainConfig) -> Dataset:
    """Algorithm 2's new samples: ``n`` states jittered (5% of the sampling box) around the
    stabilised starts ``ok``, kept inside X (not the training box: the data follow the ROA
    outwards), with ``π(x)`` plus ``explore`` × the half-range of uniform input noise."""
    sys_ = agent.system
    box = sys_.region(agent.model_config.region)
    half = 0.5 * (box[1] - box[0])
    pick = ok[rng.integers(len(ok), size=n)]
    x = pick + 0.05 * half * rng.uniform(-1, 1, size=pick.shape)
    x = _inside_X(sys_, x)
    span = 0.5 * (sys_.u_high - sys_.u_low)
    noise = rng.uniform(-1, 1, size=(n, sys_.action_dim))
    u = sys_.clip_action(agent.policy(x) + explore * span * noise)
    return agent.collect_data(n, int(rng.integers(2**31)), tc, x=x, u=u)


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

