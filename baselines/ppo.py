"""PPO baseline: stable-baselines3 PPO on the same env, judged by the same ROA estimator.

Setup (paper sec. IV-A, "Baselines for comparisons")
----------------------------------------------------
* Environment: the ni4c env itself (reward ``-(e^T Q e + du^T R du) dt``, termination on leaving X
  with the env's terminal penalty, episodes truncated at 200 steps). Every reset -- including
  SB3's automatic resets -- starts uniform in ``roa_region`` (`RegionReset`). For PPO only,
  actions are rescaled to [-1, 1] (`gymnasium.wrappers.RescaleAction`); `PPO.policy` returns
  physical units.
* Budget: up to ``max_episodes = 3000`` episodes (SB3's `StopTrainingOnMaxEpisodes`) and
  ``total_timesteps = 3000 * 200 = 600_000`` env steps, whichever comes first. ``samples_used``
  counts env steps.
* Rollout buffer ``n_steps = 1000`` (one env), minibatches drawn from it for ``n_epochs`` passes,
  then the buffer is emptied (SB3's PPO is exactly the paper's description).
* Actor and critic: separate MLPs, 3 hidden layers of 64, ReLU.
* The remaining hyper-parameters per env id are `PPO_DEFAULTS` (any of them can be overridden by
  keyword), constants of `baselines.ppo_settings` chosen by
  ``python -m benchmarks.experiments.ppo_search`` (its records:
  ``benchmarks/results/ppo_search.json``).
* Checkpoint choice: every ``select_every`` (10K) env steps the deterministic policy is judged by
  the ROA estimator on a separate seeded sample and the best weights are kept
  (`baselines.callbacks.ROACheckpoint`; the LQR baseline's R is chosen the same way,
  `baselines.common`). Pass ``select_every=None`` for the last policy.

Model files
-----------
`PPO.save` writes a folder that loads without unpickling anything: ``ppo.json`` (options,
hyper-parameters, observation/action spaces, counts, curves), ``ppo.pt`` (the policy's state dict,
tensors only) and ``ppo_optimizer.pt`` (Adam's state, for continued training), the ``.pt`` files
read with ``torch.load(..., weights_only=True)``. The folder is written as one unit, names the
plant it was made for (``system_signature``; another plant is refused) and records the ``.pt``
files' sha256; every field of the JSON and the weights' shapes are checked before the SB3 model
is built (`baselines.ppo_files`). Folders of format 1 (SB3's zip, whose ``data``
entry holds cloudpickled objects that run code when loaded) are refused unless
``PPO.load(path, env, trust_pickle=True)``.
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import RescaleAction, TimeLimit
from stable_baselines3.common.callbacks import CallbackList, StopTrainingOnMaxEpisodes

from baselines.callbacks import ROACheckpoint, RolloutCurves
from baselines.common import SELECT_SEED_OFFSET, reject_unknown
from baselines.ppo_files import FORMAT_VERSION, read_ppo, write_ppo  # noqa: F401  (re-exported)
from baselines.ppo_settings import (  # noqa: F401  (re-exported)
    PAPER_EPISODE_STEPS,
    PAPER_EPISODES,
    PAPER_TIMESTEPS,
    PPO_BASE,
    PPO_COMMON,
    PPO_DEFAULTS,
    hyperparameter_names,
    ppo_settings,
    sb3_arguments,
)
from ni4c_envs.env import control_env
from ni4c_envs.system import as_batch

__all__ = [
    "PPO",
    "PPO_DEFAULTS",
    "PPO_COMMON",
    "RegionReset",
    "ppo_settings",
]

# Constructor options besides the hyper-parameters, with their defaults.
_OPTIONS: dict[str, Any] = {
    "total_timesteps": None,
    "max_episodes": PAPER_EPISODES,
    "env_kwargs": None,
    "tensorboard_log": None,
    "verbose": 0,
    "torch_threads": 1,
    "select_every": 10_000,
    "n_select": 300,
    "select_horizon": 20.0,
}
_FIT_BUDGET = {"total_timesteps", "max_episodes", "progress_bar", "tensorboard_log"}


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


def _logger(verbose: int, tensorboard_log: str | None, reset_num_timesteps: bool) -> Any:
    """SB3's logger for one `PPO.fit`: SB3's own configuration with a TensorBoard folder
    (``stable_baselines3.common.utils.configure_logger``, run ``ppo_<i>``); without one, the
    standard output at ``verbose >= 1`` and no folder (SB3 would make an empty ``SB3-<time>``
    folder in the temporary directory on every fit)."""
    from stable_baselines3.common.logger import HumanOutputFormat, Logger
    from stable_baselines3.common.utils import configure_logger

    if tensorboard_log is not None:
        return configure_logger(verbose, tensorboard_log, "ppo", reset_num_timesteps)
    return Logger(folder=None, output_formats=[HumanOutputFormat(sys.stdout)] if verbose else [])


class PPO:
    """Proximal policy optimisation (stable-baselines3) with the paper's budget and networks.

    Parameters
    ----------
    env : gymnasium.Env or str
        An ni4c env (trained on directly, wrapped) or a registered id
        (``gym.make(id, **env_kwargs)``).
    seed : int
        Seeds SB3 (torch, numpy) and the env.
    **options
        Any of `option_names`:

        total_timesteps : int, optional
            Env-step budget; default 600,000 (3000 episodes x 200 steps).
        max_episodes : int or None
            Episode cap (default 3000, SB3's `StopTrainingOnMaxEpisodes`); None for no cap.
        env_kwargs : dict, optional
            Passed to ``gym.make`` when ``env`` is an id.
        tensorboard_log : str, optional
            Folder for SB3's TensorBoard logs (``fit(log_dir=...)`` overrides it).
        verbose : int
            SB3 verbosity (0 by default).
        torch_threads : int or None
            ``torch.set_num_threads`` during `fit` (restored afterwards). Default 1: the 64-wide
            networks on batches <= 1000 gain nothing from more, and spinning intra-op threads are
            an order of magnitude slower when the cores are shared. None leaves torch's setting.
        select_every : int or None
            Judge the deterministic policy by ROA every this many env steps (and at the end) and
            keep the best checkpoint (`baselines.callbacks.ROACheckpoint`); None keeps the last
            policy. PPO's final policy is often worse than an earlier one, and the strict energy
            test rewards precise convergence, so this makes the baseline as strong as the budget
            allows (as R's choice does for LQR). The simulated closed-loop steps are recorded as
            ``tuning_steps``, not ``samples_used``.
        n_select, select_horizon : int, float
            Starts and seconds per selection estimate (300, 20 s).
        hyper-parameters
            Override `PPO_DEFAULTS` / `PPO_COMMON` entries: SB3 PPO keywords, ``net_arch``,
            ``activation_fn`` ("relu", "tanh", "elu"), ``log_std_init``, ``ortho_init`` for the
            policy and ``lr_schedule`` ("constant" or "linear", SB3's `LinearSchedule` to 0).

    Attributes (after `fit`)
    ------------------------
    model : stable_baselines3.PPO
    samples_used : int
        Env steps taken while learning.
    plant_samples : int
        Every true-plant step used: ``samples_used + tuning_steps``.
    queries_used : int
        Vector-field evaluations behind ``samples_used`` (4 per RK4 step).
    episodes : int
    tuning_steps : int
        Closed-loop plant steps simulated by the checkpoint choice.
    selected_timesteps : int or None
        Env steps of the kept checkpoint.
    hyperparameters : dict
        The resolved hyper-parameters (`ppo_settings`).
    learning_curves : dict
        ``"rollout/ep_rew_mean"``, ``"rollout/ep_len_mean"``, ``"rollout/timesteps"`` per rollout,
        and ``"select/roa"``, ``"select/timesteps"`` per selection estimate.
    fit_seconds : float
    """

    def __init__(self, env: Any, seed: int = 0, **options: Any) -> None:
        reject_unknown(options, self.option_names(), "PPO option(s)")
        opts = {k: options.pop(k, v) for k, v in _OPTIONS.items()}
        env_kwargs = opts["env_kwargs"]
        if isinstance(env, str):
            import ni4c_envs  # noqa: F401  (registers the ids)

            self.env = gym.make(env, **(env_kwargs or {}))
        elif isinstance(env, gym.Env):
            if env_kwargs:
                raise ValueError("env_kwargs only apply when env is an env id")
            self.env = env
        else:
            raise ValueError(f"env must be a gymnasium env or an env id, got {env!r}")
        try:
            _, self.system = control_env(self.env, need_f=False)
        except ValueError as exc:
            raise ValueError(f"PPO: {exc}") from None
        spec = getattr(self.env, "spec", None)
        self.env_id: str | None = env if isinstance(env, str) else getattr(spec, "id", None)
        self.env_kwargs = dict(env_kwargs or {})
        self.seed = int(seed)
        total = opts["total_timesteps"]
        self.total_timesteps = int(PAPER_TIMESTEPS if total is None else total)
        if self.total_timesteps < 1:
            raise ValueError(f"total_timesteps must be >= 1, got {total}")
        self.max_episodes = None if opts["max_episodes"] is None else int(opts["max_episodes"])
        self.tensorboard_log = opts["tensorboard_log"]
        self.verbose = int(opts["verbose"])
        self.torch_threads = opts["torch_threads"]
        select_every, n_select = opts["select_every"], opts["n_select"]
        if select_every is not None and int(select_every) < 1:
            raise ValueError(f"select_every must be None or >= 1 env steps, got {select_every}")
        if int(n_select) < 1:
            raise ValueError(f"n_select must be >= 1, got {n_select}")
        self.select_every = None if select_every is None else int(select_every)
        self.n_select = int(n_select)
        self.select_horizon = float(opts["select_horizon"])
        self.tuning_steps = 0
        self.selected_timesteps: int | None = None
        self.hyperparameters = ppo_settings(self.env_id, **options)
        self.model: Any = None
        self.samples_used = 0
        self.queries_used = 0
        self.episodes = 0
        self.learning_curves: dict[str, list[float]] = {}
        self.fit_seconds = 0.0

    @classmethod
    def option_names(cls) -> set[str]:
        """The keyword options the constructor accepts (besides ``env`` and ``seed``).

        Returns
        -------
        set of str
            The run options (``total_timesteps``, ``select_every``, ...) and every
            hyper-parameter name (SB3 PPO keywords and the policy's).
        """
        return set(_OPTIONS) | hyperparameter_names()

    @property
    def plant_samples(self) -> int:
        """Every true-plant step used: learning (``samples_used``) + checkpoint choice."""
        return int(self.samples_used) + int(self.tuning_steps)

    # ------------------------------------------------------------------ training
    def _train_env(self) -> gym.Env:
        env = self.env
        if not _has_time_limit(env):
            env = TimeLimit(env, PAPER_EPISODE_STEPS)
        env = RegionReset(env, "roa")
        ones = np.ones(self.system.action_dim, dtype=np.float32)
        return RescaleAction(env, min_action=-ones, max_action=ones)

    def _build(self, tensorboard_log: str | None = None, verbose: int = 0) -> Any:
        from stable_baselines3 import PPO as SB3PPO

        policy_kwargs, hp = sb3_arguments(self.hyperparameters)
        return SB3PPO(
            "MlpPolicy",
            self._train_env(),
            seed=self.seed,
            device="cpu",
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            **hp,
        )

    def fit(self, *, log_dir: str | None = None, quiet: bool = False, **budget: Any) -> PPO:
        """Train new weights (or continue a loaded model) for the budget.

        Parameters
        ----------
        log_dir : str, optional
            TensorBoard folder (SB3's ``tensorboard_log``); default the constructor's
            ``tensorboard_log``. Without one nothing is written (no SB3 log folder either).
        quiet : bool
            No SB3 output and no progress bar.
        **budget
            Any of ``total_timesteps`` (overrides the constructor's env-step budget),
            ``max_episodes`` (overrides the episode cap; None: no cap), ``progress_bar`` (SB3's
            progress bar, needs tqdm and rich; off by default) and ``tensorboard_log`` (the old
            name of ``log_dir``).

        Returns
        -------
        PPO
            ``self``.
        """
        import torch

        reject_unknown(budget, _FIT_BUDGET, "PPO.fit budget key(s)")
        if "total_timesteps" in budget:
            total = budget["total_timesteps"]
            if total is not None:
                if int(total) < 1:
                    raise ValueError(f"total_timesteps must be >= 1, got {total}")
                self.total_timesteps = int(total)
        if "max_episodes" in budget and budget["max_episodes"] != -1:  # -1: the old "keep"
            cap = budget["max_episodes"]
            self.max_episodes = None if cap is None else int(cap)
        old_tb = budget.get("tensorboard_log")
        if log_dir is not None and old_tb is not None and str(log_dir) != str(old_tb):
            raise ValueError(
                f"log_dir={log_dir!r} and tensorboard_log={old_tb!r} disagree; pass only log_dir"
            )
        if log_dir is not None or old_tb is not None:
            self.tensorboard_log = str(log_dir if log_dir is not None else old_tb)
        progress_bar = bool(budget.get("progress_bar", False)) and not quiet
        verbose = 0 if quiet else self.verbose

        t0 = time.perf_counter()
        old_threads = torch.get_num_threads()
        if self.torch_threads is not None:
            torch.set_num_threads(int(self.torch_threads))
        try:
            if self.model is None:
                self.model = self._build(self.tensorboard_log, verbose)
            else:
                if self.model.get_env() is None:
                    self.model.set_env(self._train_env())
                if self.tensorboard_log is not None:
                    self.model.tensorboard_log = self.tensorboard_log
            self.model.verbose = verbose
            q0 = int(getattr(self.env.unwrapped, "query_count", 0))
            steps0 = int(self.model.num_timesteps)
            curves = RolloutCurves()
            callbacks: list[Any] = [curves]
            if self.max_episodes is not None:
                callbacks.append(StopTrainingOnMaxEpisodes(self.max_episodes))
            selector = None
            if self.select_every:
                selector = ROACheckpoint(
                    self.env, self.policy, self.select_every, self.n_select,
                    seed=self.seed + SELECT_SEED_OFFSET, horizon=self.select_horizon,
                    verbose=verbose,
                )
                callbacks.append(selector)
            self.model.set_logger(_logger(verbose, self.tensorboard_log, steps0 == 0))
            self.model.learn(
                total_timesteps=self.total_timesteps,
                callback=CallbackList(callbacks),
                progress_bar=progress_bar,
                tb_log_name="ppo",
                reset_num_timesteps=steps0 == 0,
            )
        finally:
            torch.set_num_threads(old_threads)
            if self.model is not None:
                self.model.verbose = self.verbose
        self.samples_used += int(self.model.num_timesteps) - steps0
        self.queries_used += int(getattr(self.env.unwrapped, "query_count", 0)) - q0
        self.episodes += curves.episodes
        new_curves = dict(curves.curves)
        if selector is not None:
            self.tuning_steps += selector.tuning_steps
            self.selected_timesteps = selector.best_timesteps
            new_curves.update(selector.curves)
        for k, v in new_curves.items():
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
        """Write the folder ``path``: ``ppo.pt`` (policy state dict), ``ppo_optimizer.pt``
        (optimizer state) and ``ppo.json`` (settings, the plant's signature, spaces, counts,
        curves, the ``.pt`` files' sha256), as one unit: an interrupted save leaves the old
        folder. Nothing in them needs unpickling to load (`baselines.ppo_files`).

        Raises
        ------
        RuntimeError
            No model yet.
        ValueError
            ``path`` is a file, or a folder holding files that are not a PPO model's (a save
            replaces the whole folder).
        """
        write_ppo(self, path)

    @classmethod
    def load(cls, path: str | os.PathLike, env: Any, *, trust_pickle: bool = False) -> PPO:
        """Rebuild a PPO saved by `save` for ``env`` (an env instance or id).

        The SB3 model is rebuilt from the JSON settings and the policy's weights are loaded
        (strict) with ``torch.load(..., weights_only=True)``: no code in the files runs. The
        settings are checked (types, ranges, ``net_arch`` against the weights' shapes) before
        anything is built. The model must have been made for ``env``'s plant: refused for a
        plant with other dimensions, indices, equilibrium or bounds, loaded with a
        `~ni4c_learn.persist.PlantMismatchWarning` for one whose constants, dt, regions, Q or
        alpha differ. Folders written before the plant's signature was stored load wherever
        their spaces and shapes fit.

        Parameters
        ----------
        path : path-like
            The folder written by `save`.
        env : gymnasium.Env or str
        trust_pickle : bool
            Also load folders of format 1 (SB3's zip, ``ppo.zip``), whose ``data`` entry holds
            cloudpickled objects: unpickling runs whatever code the file names, so pass True only
            for files from a source you trust (then save them again in the safe format).

        Raises
        ------
        ValueError
            Missing, corrupt or truncated files; a field of ``ppo.json`` of the wrong type or out
            of range (named with its file); another plant; spaces/weights that do not match
            ``env`` or the settings, or non-finite weights; ``.pt`` files not those recorded in
            ``ppo.json`` (a folder mixing two saves); a format-1 folder without
            ``trust_pickle=True``.
        """
        return read_ppo(cls, path, env, trust_pickle=trust_pickle)
