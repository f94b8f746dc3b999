"""stable-baselines3 callbacks of the PPO baseline: rollout curves and the checkpoint choice by ROA.

The episode cap is SB3's own `stable_baselines3.common.callbacks.StopTrainingOnMaxEpisodes`; this
module adds what SB3 does not ship:

* `RolloutCurves` records ``ep_rew_mean`` / ``ep_len_mean`` per rollout and counts episodes.
* `ROACheckpoint` is an `~stable_baselines3.common.callbacks.EventCallback` in the role of SB3's
  ``EvalCallback``, whose evaluation is the ROA estimator (`ni4c_learn.judge.roa.estimate_roa`) on
  held-out starts instead of the mean episode return, and which keeps the best policy weights in
  memory and puts them back into the model when training ends.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, EventCallback

from baselines.common import selection_roa

__all__ = ["RolloutCurves", "ROACheckpoint", "LOOSE_FACTOR"]

# The tie-break of the checkpoint choice: the fraction of starts whose energy ends below
# LOOSE_FACTOR times the strict threshold (closer to converging).
LOOSE_FACTOR = 50.0


class RolloutCurves(BaseCallback):
    """Record rollout statistics and count finished episodes (never stops training).

    Attributes
    ----------
    episodes : int
        Episodes finished while learning (``sum(dones)`` over all steps).
    curves : dict[str, list[float]]
        ``"rollout/ep_rew_mean"``, ``"rollout/ep_len_mean"`` (over SB3's episode-info buffer) and
        ``"rollout/timesteps"``, one entry per rollout with at least one finished episode.
    """

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose=verbose)
        self.episodes = 0
        self.curves: dict[str, list[float]] = {
            "rollout/ep_rew_mean": [],
            "rollout/ep_len_mean": [],
            "rollout/timesteps": [],
        }

    def _on_step(self) -> bool:
        self.episodes += int(np.sum(self.locals.get("dones", 0)))
        return True

    def _on_rollout_end(self) -> None:
        buf = self.model.ep_info_buffer
        if buf:
            self.curves["rollout/ep_rew_mean"].append(float(np.mean([e["r"] for e in buf])))
            self.curves["rollout/ep_len_mean"].append(float(np.mean([e["l"] for e in buf])))
            self.curves["rollout/timesteps"].append(float(self.model.num_timesteps))


class ROACheckpoint(EventCallback):
    """Checkpoint choice by ROA: keep the policy weights with the best ROA on held-out starts.

    Every ``select_every`` env steps, right after a policy update (at the start of the next
    rollout, so the judged policy is the updated one), and once more when training ends, the
    deterministic policy is judged by `ni4c_learn.judge.roa.estimate_roa` on ``n_select`` uniform
    starts in ``roa_region`` drawn with ``seed`` (choose one different from the evaluation's;
    `baselines.common.selection_roa`, as for LQR's choice of R). Score: ROA fraction, ties
    broken by the fraction whose energy ends below `LOOSE_FACTOR` times the strict threshold, then
    by the later checkpoint. When training ends the best weights are loaded back into
    ``model.policy``.

    Parameters
    ----------
    env : gymnasium.Env or ControlSystem
        The plant the ROA is estimated on (only its ``system`` is used).
    policy : callable
        ``policy(x (B, nx)) -> u (B, nu)`` in physical units, reading the model being trained.
    select_every : int
        Env steps between two estimates (>= 1).
    n_select : int
        Starts per estimate (>= 1).
    seed : int
        Seed of the start sample.
    horizon : float
        Seconds simulated per start.
    callback_on_new_best : BaseCallback, optional
        Triggered (``on_step``) each time a new best checkpoint is kept; its return value is
        ignored (the choice runs between rollouts, where training cannot be stopped).
    verbose : int
        1 prints each estimate.

    Attributes
    ----------
    curves : dict[str, list[float]]
        ``"select/roa"`` and ``"select/timesteps"``, one entry per estimate.
    scores : list[tuple[float, float]]
        ``(roa, loose fraction)`` per estimate.
    best_score : tuple[float, float] or None
    best_timesteps : int or None
        Env steps of the kept checkpoint.
    best_state : dict or None
        Its ``policy.state_dict()`` (a deep copy).
    tuning_steps : int
        Closed-loop plant steps simulated by the estimates (a failed start counts the steps until
        it failed).
    """

    def __init__(
        self,
        env: Any,
        policy: Callable[[np.ndarray], Any],
        select_every: int,
        n_select: int,
        seed: int,
        horizon: float,
        callback_on_new_best: BaseCallback | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(callback_on_new_best, verbose=verbose)
        if int(select_every) < 1:
            raise ValueError(f"select_every must be >= 1 env steps, got {select_every}")
        if int(n_select) < 1:
            raise ValueError(f"n_select must be >= 1, got {n_select}")
        self.env = env
        self.policy = policy
        self.select_every = int(select_every)
        self.n_select = int(n_select)
        self.seed = int(seed)
        self.horizon = float(horizon)
        self.next_at = self.select_every
        self.curves: dict[str, list[float]] = {"select/roa": [], "select/timesteps": []}
        self.scores: list[tuple[float, float]] = []
        self.best_score: tuple[float, float] | None = None
        self.best_timesteps: int | None = None
        self.best_state: dict | None = None
        self.tuning_steps = 0

    def _init_callback(self) -> None:
        super()._init_callback()
        self.next_at = int(self.model.num_timesteps) + self.select_every

    def _on_rollout_start(self) -> None:
        t = int(self.model.num_timesteps)
        if t > 0 and t >= self.next_at:
            self.evaluate(t)
            while self.next_at <= t:
                self.next_at += self.select_every

    def evaluate(self, timesteps: int) -> tuple[float, float]:
        """Judge the model's current policy; keep its weights if it is the best so far.

        Parameters
        ----------
        timesteps : int
            Env steps the policy was trained for (recorded with the estimate).

        Returns
        -------
        tuple[float, float]
            The score ``(roa, loose fraction)``.
        """
        res, steps = selection_roa(self.env, self.policy, self.n_select, self.seed, self.horizon)
        self.tuning_steps += steps
        threshold = LOOSE_FACTOR * float(res.settings.get("v_threshold", 1e-3))
        loose = float(np.mean(np.nan_to_num(res.v_bar, nan=np.inf) <= threshold))
        score = (float(res.fraction), loose)
        self.scores.append(score)
        self.curves["select/roa"].append(float(res.fraction))
        self.curves["select/timesteps"].append(float(timesteps))
        logger = getattr(self.model, "_logger", None)  # set once ``learn`` has started
        if logger is not None:
            logger.record("select/roa", float(res.fraction))
            logger.record("select/loose", loose)
        if self.verbose >= 1:
            print(f"ROA checkpoint at {timesteps} steps: roa {score[0]:.4f} loose {loose:.4f}")
        if self.best_score is None or score >= self.best_score:
            self.best_score, self.best_timesteps = score, int(timesteps)
            self.best_state = copy.deepcopy(self.model.policy.state_dict())
            self._on_event()
        return score

    def _on_training_end(self) -> None:
        t = int(self.model.num_timesteps)
        done = self.curves["select/timesteps"]
        if not done or done[-1] != t:
            self.evaluate(t)
        if self.best_state is not None:
            self.model.policy.load_state_dict(self.best_state)
