"""PPO baseline: stable-baselines3 PPO on the same env, judged by the same ROA estimator.

Setup (paper sec. IV-A, "Baselines for comparisons")
----------------------------------------------------
* Environment: the ni4c env itself (reward ``-(e^T Q e + du^T R du) dt``, termination on leaving X
  with the env's terminal penalty, episodes truncated at 200 steps). Every reset -- including
  SB3's automatic resets -- starts uniform in ``roa_region`` (`RegionReset`). For PPO only,
  actions are rescaled to [-1, 1] (`gymnasium.wrappers.RescaleAction`); `PPO.policy` returns
  physical units.
* Budget: up to ``max_episodes = 3000`` episodes and ``total_timesteps = 3000 * 200 = 600_000``
  env steps, whichever comes first. ``samples_used`` counts env steps.
* Rollout buffer ``n_steps = 1000`` (one env), minibatches drawn from it for ``n_epochs`` passes,
  then the buffer is emptied (SB3's PPO is exactly the paper's description).
* Actor and critic: separate MLPs, 3 hidden layers of 64, ReLU.
* The remaining hyper-parameters per env id are `PPO_DEFAULTS` (any of them can be overridden by
  keyword); the search behind them is documented in `PPO_SEARCH`.
* Checkpoint choice: every ``select_every`` (10K) env steps the deterministic policy is judged by
  the ROA estimator on a separate seeded sample and the best weights are kept (the LQR
  baseline's R is chosen the same way). Pass ``select_every=None`` for the last policy.
"""

from __future__ import annotations

import io
import json
import os
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import RescaleAction, TimeLimit
from stable_baselines3.common.callbacks import BaseCallback

from ni4c_envs.system import ControlSystem, as_batch
from ni4c_learn.io import atomic_write_bytes, atomic_write_json

__all__ = ["PPO", "PPO_DEFAULTS", "PPO_COMMON", "PPO_SEARCH", "RegionReset", "ppo_settings"]

FORMAT_VERSION = 1
PAPER_EPISODES = 3000
PAPER_EPISODE_STEPS = 200
PAPER_TIMESTEPS = PAPER_EPISODES * PAPER_EPISODE_STEPS
SELECT_SEED_OFFSET = 10_007

# Fixed by the paper for every system.
PPO_COMMON: dict[str, Any] = {
    "n_steps": 1000,
    "net_arch": {"pi": [64, 64, 64], "vf": [64, 64, 64]},
    "activation_fn": "relu",
}

# Per-system hyper-parameters (SB3 PPO keyword arguments). See PPO_SEARCH for how they were chosen.
_BASE: dict[str, Any] = {
    "learning_rate": 3e-4,
    "batch_size": 100,
    "n_epochs": 10,
    "gamma": 0.995,
    "gae_lambda": 0.98,
    "clip_range": 0.2,
    "ent_coef": 0.0,
    "vf_coef": 0.5,
    "max_grad_norm": 0.5,
    "log_std_init": 0.0,
}
PPO_DEFAULTS: dict[str, dict[str, Any]] = {
    "NLinkPendulum-v0": dict(_BASE),
    "NLinkPendulumTrack-v0": {**_BASE, "gamma": 0.99, "gae_lambda": 0.95},
    "CartPole-NI4C-v0": {**_BASE, "gamma": 0.99, "gae_lambda": 0.95},
    "VehiclePath-v0": {**_BASE, "log_std_init": -0.5},
}

# What was tried (``python -m benchmarks.ppo_search``; raw records, one per run, in
# benchmarks/results/ppo_search.json). Every row is ONE run with ONE seed (0), so differences of
# a few points are within seed noise. ROA by estimate_roa on 2000 uniform roa_region starts,
# seed 1234 (not the bench's evaluation seed), 20 s; "loose" = fraction with the energy threshold
# 5e-2 instead of 1e-3.
# NLinkPendulum-v0 (n=2): base = _BASE with gamma 0.99, gae_lambda 0.95. Only gamma 0.995
# ever passed the strict test; a longer horizon (0.999) made early episodes fail so fast that the
# 3000-episode cap ended training after 69K steps. The verdict is very sensitive: the same
# gamma-0.995 run is at ROA 0.66 after its 150th update and at 0.002 one update earlier, and its
# final paper-budget policy parks near the upright (median Vbar 3e-3, 92% loose) without passing.
# Hence the checkpoint choice by ROA (select_every): with it the paper-budget run reaches ROA
# 0.94 on the held-out sample (last row).
# CartPole-NI4C-v0, VehiclePath-v0, NLinkPendulumTrack-v0: all runs with the checkpoint choice on
# (select_every 10K, 300 selection starts); "base" = the 2-link values (_BASE, gamma 0.995, gae
# 0.98); 100K env steps per run, 200K / 300K where nothing passed at 100K (far below the paper's
# 600K, for time); wall_s on 2 shared CPU cores, including the selection and the evaluation.
# Not tried on these three: lr 1e-4, other batch sizes / epochs / clip ranges, entropy bonus,
# the full 600K budget, more seeds.
# * CartPole: nothing passes at 100K (base: 1973 of 2000 starts drive the cart out of X;
#   gamma 0.99 keeps it inside, 17% loose; gamma 0.999 and lr 1e-3 are worse). At 200K gamma
#   0.99 reaches 0.893 [0.879, 0.906] and the base 0.003 [0.001, 0.006] -> gamma 0.99, gae 0.95.
# * Vehicle: every config reaches 0.93-0.96 at 100K; log_std_init -0.5 (the initial policy's
#   std is 0.61 of the steering half-range instead of 1) gives 0.957 [0.947, 0.965] against the
#   base's 0.932 [0.920, 0.942]; gamma 0.99 changes nothing (0.935; 0.956 with std -0.5)
#   -> base with log_std_init -0.5.
# * Track: nothing passes at 100K or 200K; gamma 0.99 gets closer at 200K (23% loose vs 7%,
#   ep_rew_mean -5.9 vs -7.7); at 300K it is at 68% loose (median Vbar 0.011; base 18%) but
#   still 0 strict, so PPO on the track likely needs the full budget -> gamma 0.99, gae 0.95
#   (chosen on the loose fraction, since no run passes the strict test).
PPO_SEARCH: dict[str, list[dict[str, Any]]] = {
    "NLinkPendulum-v0": [
        {"config": "base", "steps": 150_000, "roa": 0.000, "final_ep_rew_mean": -7.65},
        {"config": "lr 1e-3", "steps": 150_000, "roa": 0.000, "final_ep_rew_mean": -9.59},
        {"config": "gamma 0.995, gae 0.98", "steps": 150_000, "roa": 0.663,
         "final_ep_rew_mean": -7.36},
        {"config": "log_std_init -1", "steps": 150_000, "roa": 0.000, "final_ep_rew_mean": -13.85},
        {"config": "batch 250, 20 epochs", "steps": 150_000, "roa": 0.000,
         "final_ep_rew_mean": -8.42},
        {"config": "gamma 0.995, gae 0.98, log_std_init -1", "steps": 150_000, "roa": 0.000,
         "final_ep_rew_mean": -12.89},
        {"config": "gamma 0.999, gae 0.98", "steps": 68_752, "roa": 0.000,
         "note": "3000-episode cap reached (episodes of ~23 steps)", "final_ep_rew_mean": -34.97},
        {"config": "gamma 0.995, gae 0.98, batch 50", "steps": 150_000, "roa": 0.000,
         "loose": 0.834},
        {"config": "gamma 0.995, gae 0.98 (paper budget, last policy)", "steps": 524_459,
         "episodes": 3000, "roa": 0.000, "loose": 0.916, "median_vbar": 2.9e-3},
        {"config": "gamma 0.995, gae 0.98, select every 25K (judged before the update)",
         "steps": 524_459, "roa": 0.003, "selected_at": 150_000},
        {"config": "gamma 0.995, gae 0.98, linear lr, select every 25K", "steps": 531_596,
         "roa": 0.000, "loose": 0.939},
        {"config": "PPO_DEFAULTS: gamma 0.995, gae 0.98, select every 10K after updates "
         "(300 starts)", "steps": 524_459, "episodes": 3000, "roa": 0.9385,
         "ci95": [0.927, 0.948], "selected_at": 280_000,
         "note": "2 of 53 checkpoints pass on the selection sample (0.637 at 150K, 0.943 at "
         "280K); the held-out 2000-start ROA confirms the choice"},
    ],
    "CartPole-NI4C-v0": [
        {"config": "base (gamma 0.995, gae 0.98)", "steps": 100_000,
         "roa": 0, "ci95": [0.0, 0.002], "loose": 0.0005,
         "final_ep_rew_mean": -5.18, "selected_at": 100_000, "wall_s": 138},
        {"config": "gamma 0.99, gae 0.95", "steps": 100_000,
         "roa": 0, "ci95": [0.0, 0.002], "loose": 0.169,
         "final_ep_rew_mean": -6.19, "selected_at": 90_000, "wall_s": 136},
        {"config": "gamma 0.999, gae 0.98", "steps": 100_000,
         "roa": 0, "ci95": [0.0, 0.002], "loose": 0,
         "final_ep_rew_mean": -14.47, "selected_at": 100_000, "wall_s": 90},
        {"config": "gamma 0.99, gae 0.95, lr 1e-3", "steps": 100_000,
         "roa": 0.0005, "ci95": [0.0, 0.003], "loose": 0.055,
         "final_ep_rew_mean": -5.89, "selected_at": 40_000, "wall_s": 81},
        {"config": "gamma 0.99, gae 0.95", "steps": 200_000,
         "roa": 0.893, "ci95": [0.879, 0.906], "loose": 0.893,
         "final_ep_rew_mean": -5.01, "selected_at": 200_000, "wall_s": 162},
        {"config": "base (gamma 0.995, gae 0.98)", "steps": 200_000,
         "roa": 0.0025, "ci95": [0.001, 0.006], "loose": 0.065,
         "final_ep_rew_mean": -5.04, "selected_at": 180_000, "wall_s": 154},
    ],
    "VehiclePath-v0": [
        {"config": "base (gamma 0.995, gae 0.98)", "steps": 100_000,
         "roa": 0.932, "ci95": [0.92, 0.942], "loose": 0.932,
         "final_ep_rew_mean": -3.20, "selected_at": 80_000, "wall_s": 88},
        {"config": "gamma 0.99, gae 0.95", "steps": 100_000,
         "roa": 0.935, "ci95": [0.923, 0.945], "loose": 0.935,
         "final_ep_rew_mean": -3.22, "selected_at": 50_000, "wall_s": 74},
        {"config": "log_std_init -0.5", "steps": 100_000,
         "roa": 0.9565, "ci95": [0.947, 0.965], "loose": 0.957,
         "final_ep_rew_mean": -3.29, "selected_at": 30_000, "wall_s": 73},
        {"config": "gamma 0.99, gae 0.95, log_std_init -0.5", "steps": 100_000,
         "roa": 0.9555, "ci95": [0.946, 0.964], "loose": 0.956,
         "final_ep_rew_mean": -3.05, "selected_at": 30_000, "wall_s": 71},
    ],
    "NLinkPendulumTrack-v0": [
        {"config": "base (gamma 0.995, gae 0.98)", "steps": 100_000,
         "roa": 0, "ci95": [0.0, 0.002], "loose": 0,
         "final_ep_rew_mean": -9.78, "selected_at": 100_000, "wall_s": 140},
        {"config": "gamma 0.99, gae 0.95", "steps": 100_000,
         "roa": 0, "ci95": [0.0, 0.002], "loose": 0.001,
         "final_ep_rew_mean": -9.26, "selected_at": 100_000, "wall_s": 131},
        {"config": "base (gamma 0.995, gae 0.98)", "steps": 200_000,
         "roa": 0, "ci95": [0.0, 0.002], "loose": 0.0685,
         "final_ep_rew_mean": -7.70, "selected_at": 170_000, "wall_s": 182},
        {"config": "gamma 0.99, gae 0.95", "steps": 200_000,
         "roa": 0, "ci95": [0.0, 0.002], "loose": 0.234,
         "final_ep_rew_mean": -5.94, "selected_at": 180_000, "wall_s": 173},
        {"config": "gamma 0.99, gae 0.95", "steps": 300_000,
         "roa": 0, "ci95": [0.0, 0.002], "loose": 0.684,
         "final_ep_rew_mean": -4.50, "selected_at": 290_000, "wall_s": 265},
        {"config": "base (gamma 0.995, gae 0.98)", "steps": 300_000,
         "roa": 0, "ci95": [0.0, 0.002], "loose": 0.176,
         "final_ep_rew_mean": -6.48, "selected_at": 220_000, "wall_s": 269},
    ],

}

_POLICY_KEYS = {"log_std_init", "net_arch", "activation_fn", "ortho_init"}


def ppo_settings(env_id: str | None, **overrides: Any) -> dict[str, Any]:
    """The hyper-parameters PPO uses on ``env_id``: common + per-env defaults + ``overrides``."""
    out = dict(PPO_COMMON)
    out.update(PPO_DEFAULTS.get(env_id or "", _BASE))
    out.update(overrides)
    return out


class RegionReset(gym.Wrapper):
    """Injects ``options={"region": region}`` into every ``reset`` (SB3's auto-resets included).

    Explicit options passed to ``reset`` are merged on top (an explicit ``"state"`` wins).
    """

    def __init__(self, env: gym.Env, region: str = "roa") -> None:
        super().__init__(env)
        self.region = region

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> Any:
        opts = {"region": self.region}
        opts.update(options or {})
        return self.env.reset(seed=seed, options=opts)


def _has_time_limit(env: gym.Env) -> bool:
    e = env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, TimeLimit):
            return True
        e = e.env
    return False


def _activation(name: str) -> Any:
    import torch

    acts = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh, "elu": torch.nn.ELU}
    if name not in acts:
        raise ValueError(f"activation_fn must be one of {sorted(acts)}, got {name!r}")
    return acts[name]


class _Curves(BaseCallback):
    """SB3 callback: stop after ``max_episodes`` episodes; record rollout statistics."""

    def __init__(self, max_episodes: int | None, on_rollout: Any = None) -> None:
        super().__init__()
        self.max_episodes = max_episodes
        self.on_rollout = on_rollout
        self.episodes = 0
        self.curves: dict[str, list[float]] = {
            "rollout/ep_rew_mean": [],
            "rollout/ep_len_mean": [],
            "rollout/timesteps": [],
        }

    def _on_step(self) -> bool:
        self.episodes += int(np.sum(self.locals.get("dones", 0)))
        return self.max_episodes is None or self.episodes < self.max_episodes

    def _on_rollout_start(self) -> None:
        # called after the previous rollout's policy update: judge the updated policy
        if self.on_rollout is not None and self.model.num_timesteps > 0:
            self.on_rollout(int(self.model.num_timesteps))

    def _on_rollout_end(self) -> None:
        buf = self.model.ep_info_buffer
        if buf:
            self.curves["rollout/ep_rew_mean"].append(float(np.mean([e["r"] for e in buf])))
            self.curves["rollout/ep_len_mean"].append(float(np.mean([e["l"] for e in buf])))
            self.curves["rollout/timesteps"].append(float(self.model.num_timesteps))


class LinearSchedule:
    """Learning rate decaying linearly from ``initial`` to 0 over training (SB3 schedule)."""

    def __init__(self, initial: float) -> None:
        self.initial = float(initial)

    def __call__(self, progress_remaining: float) -> float:
        return self.initial * progress_remaining


class _Selector:
    """Checkpoint choice by ROA, every ``select_every`` env steps (right after a policy update)
    and at the end of training: the deterministic policy is judged by `estimate_roa` on
    ``n_select`` starts in ``roa_region`` drawn with seed ``seed + SELECT_SEED_OFFSET`` (not the
    evaluation's sample); the best policy weights are kept. Score: ROA fraction, ties broken by
    the fraction with a 50x looser energy threshold (closer to converging), then by the later
    checkpoint."""

    def __init__(self, owner: PPO) -> None:
        self.owner = owner
        self.next_at = int(owner.model.num_timesteps) + owner.select_every
        self.best: tuple[float, float] | None = None
        self.best_state: dict | None = None
        self.best_at: int | None = None
        self.curves: dict[str, list[float]] = {"select/roa": [], "select/timesteps": []}

    def __call__(self, timesteps: int) -> None:
        if timesteps >= self.next_at:
            self.evaluate(timesteps)
            while self.next_at <= timesteps:
                self.next_at += self.owner.select_every

    def evaluate(self, timesteps: int) -> None:
        import copy

        from ni4c_learn.roa import estimate_roa

        o = self.owner
        res = estimate_roa(
            o.env, o.policy, n=o.n_select, seed=o.seed + SELECT_SEED_OFFSET,
            horizon=o.select_horizon,
        )
        o.tuning_steps += int(
            np.where(res.steps_to_fail >= 0, res.steps_to_fail, res.n_steps).sum()
        )
        loose = float(np.mean(np.nan_to_num(res.v_bar, nan=np.inf) <= 50 * 1e-3))
        score = (res.fraction, loose)
        self.curves["select/roa"].append(res.fraction)
        self.curves["select/timesteps"].append(float(timesteps))
        if self.best is None or score >= self.best:
            self.best, self.best_at = score, timesteps
            self.best_state = copy.deepcopy(o.model.policy.state_dict())

    def finish(self, timesteps: int) -> None:
        if not self.curves["select/timesteps"] or self.curves["select/timesteps"][-1] != timesteps:
            self.evaluate(timesteps)
        if self.best_state is not None:
            self.owner.model.policy.load_state_dict(self.best_state)
            self.owner.selected_timesteps = self.best_at


class PPO:
    """Proximal policy optimisation (stable-baselines3) with the paper's budget and networks.

    Parameters
    ----------
    env_or_id : gymnasium.Env or str
        An ni4c env (trained on directly, wrapped) or a registered id
        (``gym.make(id, **env_kwargs)``).
    seed : int
        Seeds SB3 (torch, numpy) and the env.
    total_timesteps : int, optional
        Env-step budget; default 600,000 (3000 episodes x 200 steps).
    max_episodes : int, optional
        Episode cap (default 3000); None for no cap.
    env_kwargs : dict, optional
        Passed to ``gym.make`` when ``env_or_id`` is an id.
    tensorboard_log : str, optional
        Folder for SB3's TensorBoard logs.
    verbose : int
        SB3 verbosity.
    torch_threads : int or None
        ``torch.set_num_threads`` during `fit` (restored afterwards). Default 1: the 64-wide
        networks on batches <= 1000 gain nothing from more, and spinning intra-op threads are
        an order of magnitude slower when the cores are shared. None leaves torch's setting.
    select_every : int or None
        Judge the deterministic policy by ROA every this many env steps (and at the end) and keep
        the best checkpoint (see `_Selector`); None keeps the last policy. PPO's final policy is
        often worse than an earlier one, and the strict energy test rewards precise convergence,
        so this makes the baseline as strong as the budget allows (as R's choice does for LQR).
        The simulated closed-loop steps are recorded as ``tuning_steps``, not ``samples_used``.
    n_select, select_horizon : int, float
        Starts and seconds per selection estimate.
    **ppo_kwargs
        Override `PPO_DEFAULTS` / `PPO_COMMON` entries (SB3 PPO keywords, plus ``net_arch``,
        ``activation_fn`` ("relu", "tanh", "elu") and ``log_std_init`` for the policy).

    Attributes (after `fit`)
    ------------------------
    model : stable_baselines3.PPO
    samples_used : int
        Env steps taken while learning.
    queries_used : int
        Vector-field evaluations behind them (4 per RK4 step).
    episodes : int
    tuning_steps : int
        Closed-loop plant steps simulated by the checkpoint choice.
    selected_timesteps : int or None
        Env steps of the kept checkpoint.
    learning_curves : dict
        ``"rollout/ep_rew_mean"``, ``"rollout/ep_len_mean"``, ``"rollout/timesteps"`` per rollout,
        and ``"select/roa"``, ``"select/timesteps"`` per selection estimate.
    fit_seconds : float
    """

    def __init__(
        self,
        env_or_id: Any,
        seed: int = 0,
        total_timesteps: int | None = None,
        max_episodes: int | None = PAPER_EPISODES,
        env_kwargs: dict | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        torch_threads: int | None = 1,
        select_every: int | None = 10_000,
        n_select: int = 300,
        select_horizon: float = 20.0,
        **ppo_kwargs: Any,
    ) -> None:
        if isinstance(env_or_id, str):
            import ni4c_envs  # noqa: F401  (registers the ids)

            self.env = gym.make(env_or_id, **(env_kwargs or {}))
        elif isinstance(env_or_id, gym.Env):
            if env_kwargs:
                raise ValueError("env_kwargs only apply when env_or_id is an env id")
            self.env = env_or_id
        else:
            raise ValueError(f"env_or_id must be a gymnasium env or an env id, got {env_or_id!r}")
        system = getattr(self.env.unwrapped, "system", None)
        if not isinstance(system, ControlSystem):
            raise ValueError("PPO needs an ni4c env (env.unwrapped.system)")
        self.system: ControlSystem = system
        spec = getattr(self.env, "spec", None)
        self.env_id: str | None = (
            env_or_id if isinstance(env_or_id, str) else getattr(spec, "id", None)
        )
        self.env_kwargs = dict(env_kwargs or {})
        self.seed = int(seed)
        self.total_timesteps = int(PAPER_TIMESTEPS if total_timesteps is None else total_timesteps)
        if self.total_timesteps < 1:
            raise ValueError(f"total_timesteps must be >= 1, got {total_timesteps}")
        self.max_episodes = None if max_episodes is None else int(max_episodes)
        self.tensorboard_log = tensorboard_log
        self.verbose = int(verbose)
        self.torch_threads = torch_threads
        if select_every is not None and int(select_every) < 1:
            raise ValueError(f"select_every must be None or >= 1 env steps, got {select_every}")
        if int(n_select) < 1:
            raise ValueError(f"n_select must be >= 1, got {n_select}")
        self.select_every = None if select_every is None else int(select_every)
        self.n_select = int(n_select)
        self.select_horizon = float(select_horizon)
        self.tuning_steps = 0
        self.selected_timesteps: int | None = None
        self.hyperparameters = ppo_settings(self.env_id, **ppo_kwargs)
        self.model: Any = None
        self.samples_used = 0
        self.queries_used = 0
        self.episodes = 0
        self.learning_curves: dict[str, list[float]] = {}
        self.fit_seconds = 0.0

    # ------------------------------------------------------------------ training
    def _train_env(self) -> gym.Env:
        env = self.env
        if not _has_time_limit(env):
            env = TimeLimit(env, PAPER_EPISODE_STEPS)
        env = RegionReset(env, "roa")
        ones = np.ones(self.system.action_dim, dtype=np.float32)
        return RescaleAction(env, min_action=-ones, max_action=ones)

    def _build(self) -> Any:
        from stable_baselines3 import PPO as SB3PPO

        hp = dict(self.hyperparameters)
        policy_kwargs = {
            "net_arch": hp.pop("net_arch"),
            "activation_fn": _activation(hp.pop("activation_fn")),
        }
        for key in list(hp):
            if key in _POLICY_KEYS:
                policy_kwargs[key] = hp.pop(key)
        schedule = hp.pop("lr_schedule", "constant")
        if schedule == "linear":
            hp["learning_rate"] = LinearSchedule(hp["learning_rate"])
        elif schedule != "constant":
            raise ValueError(f"lr_schedule must be 'constant' or 'linear', got {schedule!r}")
        return SB3PPO(
            "MlpPolicy",
            self._train_env(),
            seed=self.seed,
            device="cpu",
            policy_kwargs=policy_kwargs,
            tensorboard_log=self.tensorboard_log,
            verbose=self.verbose,
            **hp,
        )

    def fit(
        self,
        total_timesteps: int | None = None,
        max_episodes: int | None = -1,
        progress_bar: bool = False,
        tensorboard_log: str | None = None,
    ) -> PPO:
        """Train from scratch (or continue a loaded model) for the budget.

        Parameters
        ----------
        total_timesteps : int, optional
            Overrides the constructor's env-step budget.
        max_episodes : int or None, optional
            Overrides the episode cap (None: no cap; -1, the default, keeps the constructor's).
        progress_bar : bool
            SB3's progress bar (needs tqdm and rich).
        tensorboard_log : str, optional
            Overrides the constructor's TensorBoard folder.

        Returns
        -------
        PPO
            ``self``.
        """
        import torch

        if total_timesteps is not None:
            if int(total_timesteps) < 1:
                raise ValueError(f"total_timesteps must be >= 1, got {total_timesteps}")
            self.total_timesteps = int(total_timesteps)
        if max_episodes != -1:
            self.max_episodes = None if max_episodes is None else int(max_episodes)
        if tensorboard_log is not None:
            self.tensorboard_log = tensorboard_log
        t0 = time.perf_counter()
        old_threads = torch.get_num_threads()
        if self.torch_threads is not None:
            torch.set_num_threads(int(self.torch_threads))
        try:
            if self.model is None:
                self.model = self._build()
            else:
                if self.model.get_env() is None:
                    self.model.set_env(self._train_env())
                if self.tensorboard_log is not None:
                    self.model.tensorboard_log = self.tensorboard_log
            q0 = int(getattr(self.env.unwrapped, "query_count", 0))
            steps0 = int(self.model.num_timesteps)
            selector = _Selector(self) if self.select_every else None
            cb = _Curves(self.max_episodes, selector)
            self.model.learn(
                total_timesteps=self.total_timesteps,
                callback=cb,
                progress_bar=progress_bar,
                tb_log_name="ppo",
                reset_num_timesteps=steps0 == 0,
            )
            if selector is not None:
                selector.finish(int(self.model.num_timesteps))
                cb.curves.update(selector.curves)
        finally:
            torch.set_num_threads(old_threads)
        self.samples_used += int(self.model.num_timesteps) - steps0
        self.queries_used += int(getattr(self.env.unwrapped, "query_count", 0)) - q0
        self.episodes += cb.episodes
        for k, v in cb.curves.items():
            self.learning_curves.setdefault(k, []).extend(v)
        self.fit_seconds += time.perf_counter() - t0
        return self

    # ------------------------------------------------------------------ policy
    def policy(self, x: Any) -> np.ndarray:
        """Deterministic action in physical units; (B, nx) -> (B, nu) or (nx,) -> (nu,)."""
        if self.model is None:
            raise RuntimeError("call fit() (or load()) before policy()")
        xb, single = as_batch(x, self.system.state_dim, "x")
        # Converged closed-loop states reach ~1e-40: as float32 those are denormals, which make
        # the network's first layer ~100x slower. Below 1e-30 the input is zero for the network.
        obs = np.where(np.abs(xb) < 1e-30, 0.0, xb).astype(np.float32)
        a, _ = self.model.predict(obs, deterministic=True)
        a = np.clip(np.asarray(a, dtype=np.float64).reshape(xb.shape[0], -1), -1.0, 1.0)
        low, high = self.system.u_low, self.system.u_high
        u = low + 0.5 * (a + 1.0) * (high - low)
        return u[0] if single else u

    __call__ = policy

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike) -> None:
        """Write ``path/ppo.zip`` (SB3's format) and ``path/ppo.json`` (settings, counts, curves),
        each atomically."""
        if self.model is None:
            raise RuntimeError("call fit() before save()")
        d = Path(path)
        d.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        self.model.save(buf)
        atomic_write_bytes(d / "ppo.zip", buf.getvalue())
        meta = {
            "method": "ppo",
            "format_version": FORMAT_VERSION,
            "env_id": self.env_id,
            "env_kwargs": self.env_kwargs,
            "system": self.system.name,
            "state_dim": self.system.state_dim,
            "action_dim": self.system.action_dim,
            "seed": self.seed,
            "total_timesteps": self.total_timesteps,
            "max_episodes": self.max_episodes,
            "hyperparameters": self.hyperparameters,
            "samples_used": int(self.samples_used),
            "queries_used": int(self.queries_used),
            "episodes": int(self.episodes),
            "select_every": self.select_every,
            "n_select": self.n_select,
            "select_horizon": self.select_horizon,
            "tuning_steps": int(self.tuning_steps),
            "selected_timesteps": self.selected_timesteps,
            "fit_seconds": float(self.fit_seconds),
            "learning_curves": self.learning_curves,
        }
        atomic_write_json(d / "ppo.json", meta, sort_keys=False)

    @classmethod
    def load(cls, path: str | os.PathLike, env: Any) -> PPO:
        """Rebuild a PPO saved by `save` for ``env`` (an env instance or id).

        Raises
        ------
        ValueError
            Missing or corrupt files, or spaces that do not match ``env``.
        """
        from stable_baselines3 import PPO as SB3PPO

        d = Path(path)
        try:
            meta = json.loads((d / "ppo.json").read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"cannot read PPO metadata {d / 'ppo.json'}: {exc}") from exc
        if meta.get("method") != "ppo":
            raise ValueError(f"{d} does not hold a PPO model (method={meta.get('method')!r})")
        hp = dict(meta.get("hyperparameters") or {})
        env_kwargs = meta.get("env_kwargs") if isinstance(env, str) else None
        obj = cls(
            env,
            seed=meta.get("seed", 0),
            total_timesteps=meta.get("total_timesteps"),
            max_episodes=meta.get("max_episodes"),
            env_kwargs=env_kwargs,
            select_every=meta.get("select_every"),
            n_select=meta.get("n_select", 300),
            select_horizon=meta.get("select_horizon", 20.0),
            **hp,
        )
        if (obj.system.state_dim, obj.system.action_dim) != (
            meta.get("state_dim"),
            meta.get("action_dim"),
        ):
            raise ValueError(
                f"{d}: model is for state/action dims {meta.get('state_dim')}/"
                f"{meta.get('action_dim')}, env has {obj.system.state_dim}/{obj.system.action_dim}"
            )
        try:
            obj.model = SB3PPO.load(d / "ppo.zip", device="cpu")
        except Exception as exc:  # noqa: BLE001  (SB3 raises many kinds on a bad zip)
            raise ValueError(f"cannot load the SB3 model {d / 'ppo.zip'}: {exc}") from exc
        if obj.model.observation_space.shape != (obj.system.state_dim,):
            raise ValueError(f"{d}: observation space {obj.model.observation_space} != env's")
        obj.samples_used = int(meta.get("samples_used", 0))
        obj.queries_used = int(meta.get("queries_used", 0))
        obj.episodes = int(meta.get("episodes", 0))
        obj.tuning_steps = int(meta.get("tuning_steps", 0))
        obj.selected_timesteps = meta.get("selected_timesteps")
        obj.fit_seconds = float(meta.get("fit_seconds", 0.0))
        obj.learning_curves = {k: list(v) for k, v in (meta.get("learning_curves") or {}).items()}
        return obj
