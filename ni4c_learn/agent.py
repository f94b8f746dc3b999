"""`NI4C`: the learner, read top to bottom as the method (`NI4C.fit`).

collect data (`ni4c_learn.data`) → identify ĝ and f̂₀ (stage 1, `ni4c_learn.model`) → design
(the black-box linear design, `ni4c_learn.design`, and the design search on the learned plant,
`ni4c_learn.design_search`) → train (stage 2: Theorem 1's f_s and π) → refine (the swing stage
and the safety filter, `ni4c_learn.refine`) → select (the keep rule on the learned plant).
What a fit decides lives in `NI4C.fitted_` (saved with the model); the input configs are never
changed. Only ``env.unwrapped.system`` facts and black-box queries (``env.unwrapped.f``,
`ZeroInputQuery.f0`, ``env.step``) are used.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from ni4c_envs.env import control_env
from ni4c_learn import algorithm2
from ni4c_learn.config import DECIDED, STRUCTURAL, FitRecord, NI4CConfig, option_names
from ni4c_learn.data import Dataset, collect, env_meta, sampling_options
from ni4c_learn.design import decide_design
from ni4c_learn.design_search import choose_design
from ni4c_learn.fitted import FittedNI4C
from ni4c_learn.learned_plant import LearnedPlant
from ni4c_learn.model import (
    NI4CModel,
    compute_scales,
    frozen_input_effect,
    squared_residual,
    stage1,
    stage2,
)
from ni4c_learn.policy import PolicyFunction
from ni4c_learn.refine import refine, refinements
from ni4c_learn.training import (
    TrainingLog,
    checkpointer,
    run_stage,
    stderr_is_terminal,
    training_context,
    write_hparams,
)

__all__ = ["NI4C", "PaperNI4C"]

class NI4C(FittedNI4C):
    """Neural Identification for Control (Saha & Mukhopadhyay), on any ni4c ``ControlEnv``.

    Parameters
    ----------
    env : gymnasium.Env
        The black-box plant (``env.unwrapped.system`` facts and ``env.unwrapped.f`` queries).
    seed : int
        Seeds data sampling, weight initialisation and batching (same seed, same numbers on CPU).
    preset : str, optional
        A named set of options (`ni4c_learn.config.PRESETS`; default ``"seeded"``;
        ``"paper"`` is Algorithm 1 exactly as published).
    **options
        Any option of `ni4c_learn.config.NI4CConfig` by its flat name (``Q``, ``alpha``,
        ``hidden``, ``dropout``,
        ``weighting``, ``epochs``, ...); they override the preset's.

    Attributes
    ----------
    samples_used, plant_samples : int
        True-plant samples spent learning: black-box ``f`` queries (or env steps with
        ``data="transitions"``) plus, for Algorithm 2, the closed-loop steps its ROA checks
        simulate (NI4C spends nothing else, so both are the same number).
    learning_curves : dict[str, list[float]]
        ``stage1/train_loss``, ``stage1/val_loss``, ``stage2/train_loss``, ``stage2/val_loss``.
    fit_seconds : float
        Wall time of the last `fit` / `fit_iterative`, data collection included.
    fitted_ : FitRecord
        What the last fit decided: the design's Q, α, r and q, the safety filter kept, and
        ``design_choice`` (every comparison's scores). Saved with the model.

    Examples
    --------
    >>> import gymnasium as gym, ni4c_envs
    >>> from ni4c_learn import NI4C
    >>> env = gym.make("NLinkPendulum-v0", n=2)
    >>> agent = NI4C(env, seed=0)
    >>> agent.fit(n_train=10_000, n_val=5_000, epochs=300)  # doctest: +SKIP
    >>> u = agent.policy(env.unwrapped.system.x_eq[None])  # doctest: +SKIP
    """

    def __init__(self, env, seed: int = 0, preset: str | None = None, **options: Any):
        _, self.system = control_env(env)
        self.env = env
        self.seed = int(seed)
        self.preset = preset
        self.config = NI4CConfig.from_options(preset, **options)
        self.samples_used = 0
        self.learning_curves: dict[str, list[float]] = {}
        self.fit_seconds = 0.0
        self.dataset: Dataset | None = None
        self.val_dataset: Dataset | None = None
        self.history: list[dict[str, Any]] = []
        self.last_fit: dict[str, Any] = {}
        self.design = None  # the black-box linear design, once an option needs it
        given = self.config.flat()
        self.fitted_ = FitRecord(**{k: given[k] for k in DECIDED})
        self._lr_steps = 0
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            self.model = NI4CModel(self.system, self.structure)
        self.model.eval()

    @classmethod
    def option_names(cls) -> set[str]:
        """The options ``NI4C(env, **options)`` accepts (`NI4CConfig`'s, by flat name)."""
        return option_names() | {"preset"}

    # ------------------------------------------------------------------ data
    def collect_data(self, n: int, seed: int, cfg: NI4CConfig | None = None,
                     **kw: Any) -> Dataset:
        """Collect ``n`` samples with this agent's sampling options (source, region, near-x_eq
        fraction); counted in ``samples_used``."""
        d = (cfg or self.config).data
        kw = {**sampling_options(d, self.fitted_.Q), **kw}
        data = collect(self.env, n, seed=seed, source=d.data, obs_noise=d.obs_noise,
                       meta=env_meta(self.env, self.system), **kw)
        self.samples_used += int(data.meta.get("queries", 0)) + int(data.meta.get("env_steps", 0))
        return data
    # ------------------------------------------------------------------ Algorithm 1
    def fit(
        self,
        n_train: int = 10_000,
        n_val: int = 5_000,
        epochs: int | None = None,
        batch_size: int | None = None,
        lr: float | None = None,
        lr_decay: float | None = None,
        dataset: Dataset | None = None,
        val_dataset: Dataset | None = None,
        skip_stage1: bool = False,
        *,
        log_dir: str | os.PathLike | None = None,
        quiet: bool = False,
        progress: bool | None = None,
        threads: int | None = 1,
        checkpoint_dir: str | os.PathLike | None = None,
        stage2_loss: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
        on_stage_end: Callable[[str, NI4C], None] | None = None,
        **train_options: Any,
    ) -> NI4C:
        """Algorithm 1: collect data, train ĝ (stage 1, eq. 7), then NN_P and π (stage 2, eq. 11).

        Parameters
        ----------
        n_train, n_val : int
            Training / validation samples (paper: 10K / 5K). Ignored for a given ``dataset``.
        epochs, batch_size, lr, lr_decay : optional
            Options for this fit (paper: 300, 32, 1e-3, 0.99).
        dataset, val_dataset : Dataset, optional
            Use these instead of collecting (``samples_used`` is then not increased).
        skip_stage1 : bool
            Keep the current ĝ (resume after stage 1).
        log_dir : path, optional
            TensorBoard folder (scalars ``stage1/…``, ``stage2/…``, ``lr`` and the hparams).
        quiet : bool
            No progress bars (overrides ``progress``).
        progress : bool, optional
            tqdm bars; None = only when stderr is a terminal.
        threads : int or None
            ``torch.set_num_threads`` while training (restored afterwards); None leaves it
            (small batches are overhead-bound: more threads only add synchronisation).
        checkpoint_dir : path, optional
            Where the best weights so far are written during training (``stage1_best.pt``,
            ``stage2_best.pt``).
        stage2_loss : callable, optional
            ``loss(r, w) -> scalar`` of the row-normalised eq. 11 residual ``r`` (B, ne) and
            the per-sample weights ``w`` (B,), instead of ``mean w‖r‖²`` (a hook for studies).
        on_stage_end : callable, optional
            ``on_stage_end(stage_name, agent)`` after each stage (``ni4c-train`` marks
            stage 1 as done for ``--resume`` this way).
        **train_options
            Other non-structural options, for this fit only (the agent's own stay).

        Returns
        -------
        NI4C
            ``self``.
        """
        t0 = time.perf_counter()
        cfg = self._fit_config(epochs=epochs, batch_size=batch_size, lr=lr, lr_decay=lr_decay,
                              **train_options)
        # collect
        if dataset is None:
            if int(n_train) < 1 or int(n_val) < 1:
                raise ValueError(f"n_train and n_val must be >= 1, got {n_train}, {n_val}")
            ss = np.random.SeedSequence(self.seed).spawn(2)
            dataset = self.collect_data(int(n_train), int(ss[0].generate_state(1)[0]), cfg)
            val_dataset = self.collect_data(int(n_val), int(ss[1].generate_state(1)[0]), cfg)
        elif val_dataset is None:
            raise ValueError("pass val_dataset together with dataset")
        self.dataset, self.val_dataset = dataset, val_dataset
        self.prepare_design()
        show = False if quiet else (stderr_is_terminal() if progress is None else bool(progress))
        with training_context(threads, log_dir) as writer:
            log = TrainingLog(self.learning_curves, writer, self._lr_steps)
            ckpt = checkpointer(lambda: self.model, checkpoint_dir)
            try:
                with torch.random.fork_rng(devices=[]):
                    torch.manual_seed(self.seed + 1)
                    if not skip_stage1:
                        self._identify(dataset, val_dataset, cfg, log, ckpt, show)
                        if on_stage_end is not None:
                            on_stage_end("stage1", self)
                    self._train_stage2(dataset, val_dataset, cfg, stage2_loss, log, ckpt, show)
                    self._refine(cfg, len(dataset), log)
                    if on_stage_end is not None:
                        on_stage_end("stage2", self)
            finally:
                self._lr_steps = log.lr_steps
            self.last_fit = {"options": cfg.flat(), "n_train": len(dataset),
                             "n_val": len(val_dataset), "skip_stage1": bool(skip_stage1)}
            if writer is not None:
                write_hparams(writer, self._with_fit(cfg), self.learning_curves)
        self.model.eval()
        self.fit_seconds = time.perf_counter() - t0
        return self

    # the stages of `fit`, in order -------------------------------------------------------
    def _identify(self, data: Dataset, val: Dataset, cfg: NI4CConfig, log, ckpt, show) -> None:
        """Stage 1 (eq. 7): ĝ and, with a drift net, f̂₀; then the design search on the
        learned plant (``gain_choice="model"``)."""
        scales = compute_scales(self.system, data, self._with_fit(cfg))
        self._build_model(scales, data, cfg)
        run_stage(stage1(self.model, data, val, cfg),
                  torch.Generator().manual_seed(self.seed + 2), log, ckpt, show)
        if self.model.f0 is not None and self.config.design.gain_r is None:
            self._choose_design(scales, data, cfg)

    def _train_stage2(self, data: Dataset, val: Dataset, cfg: NI4CConfig, loss, log, ckpt,
                      show) -> None:
        """Stage 2 (eq. 11): NN_P, π (and a trained V) with ĝ frozen."""
        torch.manual_seed(self.seed + 3)  # stage 2 starts alike after a resume
        m = self.model
        with frozen_input_effect(m):
            run_stage(stage2(m, data, val, self._with_fit(cfg), loss or squared_residual),
                      torch.Generator().manual_seed(self.seed + 4), log, ckpt, show)

    def _refine(self, cfg: NI4CConfig, n_data: int, log) -> None:
        """Refine and select on the learned plant (`ni4c_learn.refine`): the trained π against
        its seed law, then the swing stage and the safety filter, each kept only where the
        model scores it strictly higher. Without a learned plant there is nothing to judge on
        and the filter stays off."""
        if self.model.f0 is None or not self.model.pi.seeded:
            self.fitted_.safety_filter = 0.0
            return
        steps = refinements(cfg.swing_for(n_data), cfg.refine.safety_filter)
        plant = LearnedPlant(self.model, self.system)
        kept, record = refine(plant, self.model.pi, self.seed, steps,
                              2 * cfg.starts_for(n_data), cfg.design.select_horizon, log)
        self.fitted_.safety_filter = float(kept.safety_filter)
        self.fitted_.design_choice = {**(self.fitted_.design_choice or {}), **record}

    def prepare_design(self) -> None:
        """Apply the black-box linear design (`ni4c_learn.design`, ``2(nx + nu)`` counted
        queries plus a tracking task's feed-forward table, once per agent) where the options ask
        for it: a Riccati V (``lyapunov="riccati"``), an LQR-seeded policy (``policy="lqr"``),
        or an α for a plant that gives none. The design uses ``fitted_``'s r and q once chosen;
        its Q, α, r and q go into `fitted_`. `fit` calls it; so does `restore_stage1`."""
        self.design, queries = decide_design(self.env, self.system, self.config, self.fitted_,
                                             self.design)
        self.samples_used += queries

    def _fit_config(self, **overrides: Any) -> NI4CConfig:
        """This fit's config: the agent's with ``overrides`` (None values ignored; structural
        options must stay as the agent has them)."""
        overrides = {k: v for k, v in overrides.items() if v is not None}
        given = self.config.flat()
        unknown = sorted(set(overrides) - set(given))
        if unknown:
            raise ValueError(f"unknown NI4C options {unknown}")
        changed = sorted(k for k, v in overrides.items() if k in STRUCTURAL and v != given[k])
        if changed:
            raise ValueError(f"{changed} fix the network structure; pass them to NI4C(...)")
        return self.config.replace(**overrides)

    def _with_fit(self, cfg: NI4CConfig) -> NI4CConfig:
        """``cfg`` with the values the fit decided (`fitted_`): what the model is built with."""
        return cfg.replace(**{k: getattr(self.fitted_, k) for k in DECIDED})

    def _build_model(self, scales: dict[str, Any], data: Dataset, cfg: NI4CConfig,
                     identified: dict[str, torch.Tensor] | None = None) -> None:
        """A fresh model for this config and data: the LQR seed in π, f̂₀'s anchor ``f(x_eq, 0)``
        (one sample from the data's source: two counted queries) or, given ``identified``, ĝ and
        f̂₀ kept."""
        self.model = m = NI4CModel(self.system, self.structure, scales)
        if identified is not None:
            m.load_state_dict({**m.state_dict(), **identified})
        elif m.f0 is not None:
            sys_ = self.system
            at_eq = self.collect_data(1, self.seed, cfg, x=sys_.x_eq[None],
                                      u=np.zeros((1, sys_.action_dim)))
            m.f0.f_eq.copy_(torch.as_tensor(at_eq.f0[0], dtype=torch.float32))
        if self.config.design.policy == "lqr":
            m.pi.gain.copy_(torch.as_tensor(self.design.K))
            if m.pi.phase_index is not None:
                m.pi.ff_table.copy_(torch.as_tensor(self.design.ff_table))
            xn = m.emap.normalise(torch.as_tensor(data.x, dtype=torch.float32))
            m.pi.reach.copy_((xn - m.emap.normalise(m.emap.x_eq)).abs().amax(0))

    def _choose_design(self, scales: dict[str, Any], data: Dataset, cfg: NI4CConfig) -> None:
        """``gain_choice="model"``: pick the design on the learned plant
        (`ni4c_learn.design_search.choose_design`), then rebuild P, f_s and π for it around the
        trained ĝ and f̂₀."""
        starts = cfg.starts_for(len(data))
        t0 = time.perf_counter()
        search = cfg.search_for(len(data), len(self.system.error_indices))
        plant = LearnedPlant(self.model, self.system)
        variants = PolicyFunction(self.model.pi, self.system)
        r, q, record = choose_design(self.design, plant, variants, self.seed, starts,
                                     cfg.design.select_horizon, search)
        self.fitted_.design_choice = {"r": r, "q": q, **record, "starts": starts,
                                      "horizon": float(cfg.design.select_horizon),
                                      "region_choice": float(self.design.r),
                                      "seconds": time.perf_counter() - t0}
        if r == self.design.r and q is None:
            return
        identified = {k: v for k, v in self.model.state_dict().items()
                      if k.startswith(("g.", "f0."))}
        self.fitted_.gain_r, self.fitted_.gain_q = r, q
        self.prepare_design()
        # V's mean over the data for the new Q (ĝ's and f̂₀'s scales do not depend on it)
        scales = compute_scales(self.system, data, self._with_fit(cfg))
        self._build_model(scales, data, cfg, identified)

    def restore_stage1(self, data: Dataset, state: dict[str, torch.Tensor],
                       record: dict[str, Any]) -> None:
        """Rebuild the model as a fit did after stage 1 and load its weights ``state``;
        ``record`` holds that fit's ``gain_r``, ``gain_q``, ``design_choice``,
        ``learning_curves`` and ``samples_used`` (what ``ni4c-train --resume`` saved). A
        following ``fit(..., skip_stage1=True)`` goes on from there."""
        if record.get("gain_r") is not None:  # the design stage 1 chose on the learned model
            self.fitted_.gain_r = float(record["gain_r"])
            self.fitted_.gain_q = record.get("gain_q")
            self.fitted_.design_choice = record.get("design_choice")
        self.prepare_design()  # the same V, alpha and gain choices as the interrupted run
        scales = compute_scales(self.system, data, self.structure)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed + 1)  # as `fit` builds it
            self.model = NI4CModel(self.system, self.structure, scales)
        self.model.load_state_dict(state, strict=True)
        curves = record.get("learning_curves", {})
        self.learning_curves = {k: list(v) for k, v in curves.items()} or self.learning_curves
        self.samples_used = int(record.get("samples_used", self.samples_used))
        self._lr_steps = len(self.learning_curves.get("stage1/val_loss", []))

    # ------------------------------------------------------------------ Algorithm 2
    def fit_iterative(self, rounds: int = 3, n_per_round: int = 5_000, n_val: int = 2_000,
                      epochs: int = 100, initial_scale: float = 0.3, explore: float = 0.3,
                      roa_fn: Callable | str | None = None, roa_n: int = 1_000,
                      roa_horizon: float = 10.0, roa_kwargs: dict | None = None,
                      **fit_options: Any) -> list[dict[str, Any]]:
        """Algorithm 2 (paper sec. IV-C; `ni4c_learn.algorithm2.fit_iterative` documents the
        arguments): ``roa_fn`` None checks each round with `estimate_roa` on the plant (its steps
        counted as plant samples), ``"model"`` on the learned plant (no plant samples).
        ``fit_options`` go to every round's `fit`. Returns the history (``self.history``)."""
        t0 = time.perf_counter()
        cfg = self._fit_config(epochs=epochs, **{k: v for k, v in fit_options.items()
                                                if k in option_names()})
        run = {k: v for k, v in fit_options.items() if k not in option_names()}

        def spend(steps: int) -> int:
            self.samples_used += int(steps)
            return self.samples_used

        learner = algorithm2.Learner(
            fit=lambda d, v: self.fit(dataset=d, val_dataset=v, **cfg.non_structural(), **run),
            collect=lambda x, u, seed: self.collect_data(len(x), seed, cfg, x=x, u=u),
            policy=self.policy,
            check=algorithm2.roa_check(roa_fn, self.env, self.policy, roa_horizon, roa_kwargs,
                                       lambda: LearnedPlant(self.model, self.system)),
            spend=spend)
        self.history, self.dataset, self.val_dataset = algorithm2.fit_iterative(
            learner, self.system, self.config.data.region, self.seed, rounds, n_per_round,
            n_val, initial_scale, explore, roa_n, roa_horizon)
        self.fit_seconds = time.perf_counter() - t0
        return self.history

class PaperNI4C(NI4C):
    """`NI4C` with ``preset="paper"``: the paper's Algorithm 1 as published (the bench's
    ``ni4c-paper`` row, so the paper's claims stay testable beside the default learner)."""

    def __init__(self, env, seed: int = 0, preset: str | None = "paper", **options: Any):
        super().__init__(env, seed=seed, preset=preset, **options)
