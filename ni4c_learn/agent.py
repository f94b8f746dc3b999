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

import dataclasses
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ni4c_envs.env import control_env
from ni4c_learn import algorithm2, persist
from ni4c_learn.config import ModelConfig, TrainConfig, option_names, resolve_config, split_options
from ni4c_learn.data import Dataset, collect
from ni4c_learn.design import decay_alpha, design_weight, linear_design, redesign
from ni4c_learn.design_search import choose_design
from ni4c_learn.io import to_jsonable
from ni4c_learn.learned_plant import LearnedPlant
from ni4c_learn.lyapunov import numpy_lyapunov
from ni4c_learn.model import (
    NI4CModel,
    compute_scales,
    lyapunov_weight,
    squared_residual,
    stage1_loss,
    stage1_tensors,
    stage2_loss,
    stage2_tensors,
)
from ni4c_learn.policy import PolicyFunction
from ni4c_learn.refine import refine
from ni4c_learn.shield import SafetyFilter
from ni4c_learn.swing import SwingStage
from ni4c_learn.training import (
    Stage,
    TrainingLog,
    checkpointer,
    run_stage,
    training_context,
    write_hparams,
)

__all__ = ["NI4C", "PaperNI4C", "FitRecord"]

# the fields of ModelConfig that a fit decides (given by hand, the fit keeps them)
DECIDED = ("Q", "alpha", "gain_r", "gain_q", "safety_filter")


@dataclass
class FitRecord:
    """What a fit decided (`NI4C.fitted_`): the values of `DECIDED` the model is built with,
    and ``design_choice``, the record of every comparison the fit made on the learned plant."""

    Q: list | None = None
    alpha: float | None = None
    gain_r: float | None = None
    gain_q: list | None = None
    safety_filter: float = 0.0
    design_choice: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)


class NI4C:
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
        Any `ModelConfig` or `TrainConfig` field (``Q``, ``alpha``, ``hidden``, ``dropout``,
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
        self.model_config, self.train_config = resolve_config(preset, **options)
        self.samples_used = 0
        self.learning_curves: dict[str, list[float]] = {}
        self.fit_seconds = 0.0
        self.dataset: Dataset | None = None
        self.val_dataset: Dataset | None = None
        self.history: list[dict[str, Any]] = []
        self.last_fit: dict[str, Any] = {}
        self.design = None  # the black-box linear design, once an option needs it
        mc = self.model_config
        self.fitted_ = FitRecord(**{k: getattr(mc, k) for k in DECIDED})
        self._lr_steps = 0
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            self.model = NI4CModel(self.system, self.structure)
        self.model.eval()

    @property
    def structure(self) -> ModelConfig:
        """The model's structural config: the input `model_config` with what the fit decided."""
        return dataclasses.replace(self.model_config,
                                   **{k: getattr(self.fitted_, k) for k in DECIDED})

    @property
    def design_choice(self) -> dict[str, Any] | None:
        """``fitted_.design_choice``: the fit's comparisons on the learned plant."""
        return self.fitted_.design_choice

    @classmethod
    def option_names(cls) -> set[str]:
        """The options ``NI4C(env, **options)`` accepts (fields of ModelConfig and TrainConfig)."""
        return option_names() | {"preset"}

    @property
    def plant_samples(self) -> int:
        return int(self.samples_used)

    # ------------------------------------------------------------------ data
    def collect_data(self, n: int, seed: int, tc: TrainConfig | None = None, **kw: Any) -> Dataset:
        """Collect ``n`` samples with this agent's sampling options (source, region, near-x_eq
        fraction); counted in ``samples_used``."""
        tc = tc or self.train_config
        spec = getattr(getattr(self.env, "unwrapped", self.env), "spec", None)
        meta = {
            "env_id": getattr(spec, "id", None) if spec else None,
            "env_kwargs": dict(getattr(spec, "kwargs", {}) or {}) if spec else {},
            "system": self.system.name,
        }
        kw.setdefault("region", self.model_config.region)
        kw.setdefault("near_eq_fraction", tc.near_eq_fraction)
        kw.setdefault("near_eq_scale", tc.near_eq_scale)
        kw.setdefault("near_eq_shape", tc.near_eq_shape)
        kw.setdefault("roa_box_fraction", tc.roa_box_fraction)
        kw.setdefault("x_box_fraction", tc.x_box_fraction)
        kw.setdefault("Q", self.fitted_.Q)
        data = collect(self.env, n, seed=seed, source=tc.data, obs_noise=tc.obs_noise,
                       meta=to_jsonable(meta), **kw)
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
            `TrainConfig` fields for this fit (paper: 300, 32, 1e-3, 0.99).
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
            ``torch.set_num_threads`` while training (restored afterwards); None leaves it.
            Default 1: batch-32 steps are overhead-bound and intra-op threads only add
            synchronisation (30x slower on a busy 2-core machine).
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
            Other `TrainConfig` fields, for this fit only (the agent's own options stay).

        Returns
        -------
        NI4C
            ``self``.
        """
        t0 = time.perf_counter()
        tc = self._fit_config(epochs=epochs, batch_size=batch_size, lr=lr, lr_decay=lr_decay,
                              **train_options)
        # collect
        if dataset is None:
            if int(n_train) < 1 or int(n_val) < 1:
                raise ValueError(f"n_train and n_val must be >= 1, got {n_train}, {n_val}")
            ss = np.random.SeedSequence(self.seed).spawn(2)
            dataset = self.collect_data(int(n_train), int(ss[0].generate_state(1)[0]), tc)
            val_dataset = self.collect_data(int(n_val), int(ss[1].generate_state(1)[0]), tc)
        elif val_dataset is None:
            raise ValueError("pass val_dataset together with dataset")
        self.dataset, self.val_dataset = dataset, val_dataset
        self.prepare_design()
        show = False if quiet else (_stderr_is_terminal() if progress is None else bool(progress))
        with training_context(threads, log_dir) as writer:
            log = TrainingLog(self.learning_curves, writer, self._lr_steps)
            ckpt = checkpointer(lambda: self.model, checkpoint_dir)
            try:
                with torch.random.fork_rng(devices=[]):
                    torch.manual_seed(self.seed + 1)
                    if not skip_stage1:
                        self._identify(dataset, val_dataset, tc, log, ckpt, show)
                        if on_stage_end is not None:
                            on_stage_end("stage1", self)
                    self._train_stage2(dataset, val_dataset, tc, stage2_loss, log, ckpt, show)
                    self._refine(tc, len(dataset), log)
                    if on_stage_end is not None:
                        on_stage_end("stage2", self)
            finally:
                self._lr_steps = log.lr_steps
            self.last_fit = {"train": dataclasses.asdict(tc), "n_train": len(dataset),
                             "n_val": len(val_dataset), "skip_stage1": bool(skip_stage1)}
            if writer is not None:
                write_hparams(writer, self.structure, tc, self.learning_curves)
        self.model.eval()
        self.fit_seconds = time.perf_counter() - t0
        return self

    # the stages of `fit`, in order -------------------------------------------------------
    def _identify(self, data: Dataset, val: Dataset, tc: TrainConfig, log, ckpt, show) -> None:
        """Stage 1 (eq. 7): ĝ and, with a drift net, f̂₀; then the design search on the
        learned plant (``gain_choice="model"``)."""
        scales = compute_scales(self.system, data, self.structure, tc)
        self._build_model(scales, data, tc)
        m = self.model
        params = [*m.g.parameters(), *([] if m.f0 is None else m.f0.parameters())]
        stage = Stage("stage1", params, stage1_loss(m), stage1_tensors(m, data),
                      stage1_tensors(m, val), [m.g] if m.f0 is None else [m.g, m.f0],
                      tc.epochs, tc.batch_size, tc.lr, tc.lr_decay, min(tc.lr_min, tc.lr),
                      tc.weight_decay)
        run_stage(stage, torch.Generator().manual_seed(self.seed + 2), log, ckpt, show)
        if m.f0 is not None and self.model_config.gain_r is None:
            self._choose_design(scales, data, tc)

    def _train_stage2(self, data: Dataset, val: Dataset, tc: TrainConfig, loss, log, ckpt,
                      show) -> None:
        """Stage 2 (eq. 11): NN_P, π (and a trained V) with ĝ frozen."""
        torch.manual_seed(self.seed + 3)  # stage 2 starts alike after a resume
        m = self.model
        m.g.eval()  # frozen ĝ: no dropout in stage 2
        m.g.requires_grad_(False)
        params = [*m.p.parameters(), *m.pi.parameters(), *m.fs.V.parameters()]
        reduce = loss or squared_residual
        stage = Stage("stage2", params, stage2_loss(m, reduce), stage2_tensors(m, data, tc),
                      stage2_tensors(m, val, tc), [m.p, m.pi, m.fs.V],
                      tc.epochs_stage2 or tc.epochs, tc.batch_size, tc.lr, tc.lr_decay,
                      min(tc.lr_min, tc.lr))
        try:
            run_stage(stage, torch.Generator().manual_seed(self.seed + 4), log, ckpt, show)
        finally:
            m.g.requires_grad_(True)

    def _refine(self, tc: TrainConfig, n_data: int, log) -> None:
        """Refine and select on the learned plant (`ni4c_learn.refine`): the trained π against
        its seed law, then the swing stage and the safety filter, each kept only where the
        model scores it strictly higher. Without a learned plant there is nothing to judge on
        and the filter stays off."""
        if self.model.f0 is None or not self.model.pi.seeded:
            self.fitted_.safety_filter = 0.0
            return
        steps = []
        if tc.swing_for(n_data):
            steps.append(SwingStage(tc.swing_for(n_data)))
        if self.model_config.safety_filter > 0:
            steps.append(SafetyFilter(self.model_config.safety_filter))
        plant = LearnedPlant(self.model, self.system)
        kept, record = refine(plant, self.model.pi, self.seed, steps,
                              2 * tc.starts_for(n_data), tc.select_horizon, log)
        self.fitted_.safety_filter = float(kept.safety_filter)
        self.fitted_.design_choice = {**(self.fitted_.design_choice or {}), **record}

    def prepare_design(self) -> None:
        """Apply the black-box linear design (`ni4c_learn.design`, ``2(nx + nu)`` counted
        queries plus a tracking task's feed-forward table, once per agent) where the options ask
        for it: a Riccati V (``lyapunov="riccati"``), an LQR-seeded policy (``policy="lqr"``),
        or an α for a plant that gives none. The design uses ``fitted_``'s r and q once chosen;
        its Q, α, r and q go into `fitted_`. `fit` calls it; so does `restore_stage1`."""
        given, sys_, fitted = self.model_config, self.system, self.fitted_
        fitted_v = given.lyapunov in ("riccati", "neural")
        riccati = fitted_v and given.Q is None
        auto_alpha = given.alpha is None and (sys_.alpha is None or fitted_v)
        if not (riccati or auto_alpha or given.policy == "lqr"):
            return
        if self.design is None:
            tc = self.train_config
            self.design = linear_design(self.env, region=given.region, source=tc.data,
                                        obs_noise=tc.obs_noise,
                                        feedforward=given.feedforward and given.policy == "lqr")
            self.samples_used += self.design.queries
        if fitted.gain_r is not None and (fitted.gain_r != self.design.r or fitted.gain_q):
            self.design = redesign(self.design, sys_, float(fitted.gain_r),
                                   Q=design_weight(sys_, fitted.gain_q))
        fitted.gain_r = float(self.design.r)
        if riccati:
            S = self.design.S
            fitted.Q = (S * np.trace(sys_.Q) / np.trace(S)).tolist()
        if auto_alpha:
            Q = lyapunov_weight(sys_, dataclasses.replace(given, Q=fitted.Q))
            fitted.alpha = decay_alpha(self.design, Q)

    def _fit_config(self, **overrides: Any) -> TrainConfig:
        """This fit's TrainConfig: the agent's with ``overrides`` (None values ignored)."""
        overrides = {k: v for k, v in overrides.items() if v is not None}
        structural, train = split_options(overrides)
        changed = sorted(k for k, v in structural.items() if v != getattr(self.model_config, k))
        if changed:
            raise ValueError(f"{changed} fix the network structure; pass them to NI4C(...)")
        return dataclasses.replace(self.train_config, **train)

    def _build_model(self, scales: dict[str, Any], data: Dataset, tc: TrainConfig,
                     identified: dict[str, torch.Tensor] | None = None) -> None:
        """A fresh model for this config and data: the LQR seed in π, f̂₀'s anchor ``f(x_eq, 0)``
        (one sample from the data's source: two counted queries) or, given ``identified``, ĝ and
        f̂₀ kept."""
        self.model = m = NI4CModel(self.system, self.structure, scales)
        if identified is not None:
            m.load_state_dict({**m.state_dict(), **identified})
        elif m.f0 is not None:
            sys_ = self.system
            at_eq = self.collect_data(1, self.seed, tc, x=sys_.x_eq[None],
                                      u=np.zeros((1, sys_.action_dim)))
            m.f0.f_eq.copy_(torch.as_tensor(at_eq.f0[0], dtype=torch.float32))
        if self.model_config.policy == "lqr":
            m.pi.gain.copy_(torch.as_tensor(self.design.K))
            if m.pi.phase_index is not None:
                m.pi.ff_table.copy_(torch.as_tensor(self.design.ff_table))
            xn = m.emap.normalise(torch.as_tensor(data.x, dtype=torch.float32))
            m.pi.reach.copy_((xn - m.emap.normalise(m.emap.x_eq)).abs().amax(0))

    def _choose_design(self, scales: dict[str, Any], data: Dataset, tc: TrainConfig) -> None:
        """``gain_choice="model"``: pick the design on the learned plant
        (`ni4c_learn.design_search.choose_design`), then rebuild P, f_s and π for it around the
        trained ĝ and f̂₀."""
        starts = tc.starts_for(len(data))
        t0 = time.perf_counter()
        search = tc.search_for(len(data), len(self.system.error_indices))
        plant = LearnedPlant(self.model, self.system)
        variants = PolicyFunction(self.model.pi, self.system)
        r, q, record = choose_design(self.design, plant, variants, self.seed, starts,
                                     tc.select_horizon, search)
        self.fitted_.design_choice = {"r": r, "q": q, **record, "starts": starts,
                                      "horizon": float(tc.select_horizon),
                                      "region_choice": float(self.design.r),
                                      "seconds": time.perf_counter() - t0}
        if r == self.design.r and q is None:
            return
        identified = {k: v for k, v in self.model.state_dict().items()
                      if k.startswith(("g.", "f0."))}
        self.fitted_.gain_r, self.fitted_.gain_q = r, q
        self.prepare_design()
        # V's mean over the data for the new Q (ĝ's and f̂₀'s scales do not depend on it)
        scales = compute_scales(self.system, data, self.structure, tc)
        self._build_model(scales, data, tc, identified)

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
        scales = compute_scales(self.system, data, self.structure, self.train_config)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed + 1)  # as `fit` builds it
            self.model = NI4CModel(self.system, self.structure, scales)
        self.model.load_state_dict(state, strict=True)
        if record:
            self.learning_curves = {k: list(v)
                                    for k, v in record.get("learning_curves", {}).items()}
            self.samples_used = int(record.get("samples_used", self.samples_used))
            self._lr_steps = len(self.learning_curves.get("stage1/val_loss", []))

    # ------------------------------------------------------------------ Algorithm 2
    def fit_iterative(self, rounds: int = 3, **options: Any) -> list[dict[str, Any]]:
        """Algorithm 2 (paper sec. IV-C): grow the data from a small safe region along the ROA;
        see `ni4c_learn.algorithm2.fit_iterative` for the arguments. Returns the per-round
        history (also in ``self.history``)."""
        return algorithm2.fit_iterative(self, rounds=rounds, **options)

    # ------------------------------------------------------------------ policy
    @property
    def policy_function(self) -> PolicyFunction:
        """The deployed policy (`ni4c_learn.policy.PolicyFunction`): π with the filter the fit
        kept, on the learned plant (made once per model and filter setting)."""
        filt = self.fitted_.safety_filter if self.model.f0 is not None else 0.0
        key = (id(self.model), filt)
        if getattr(self, "_policy", (None,))[0] != key:
            plant = LearnedPlant(self.model, self.system) if filt > 0 else None
            self._policy = (key, PolicyFunction(self.model.pi, self.system, filt, plant))
        return self._policy[1]

    def policy(self, x: Any, gain=None, learned=None, safety: bool = True) -> np.ndarray:
        """``π(x)`` in physical units: (B, nx) -> (B, nu) (or (nx,) -> (nu,)), inside the bound.

        Exactly ``u_eq`` at ``x_eq`` (the feed-forward's input there on a tracking task); finite
        for every finite ``x`` (states beyond 1000 box half-widths are clamped there: the policy
        is bounded by construction). ``gain``/``learned``: per-row variants of a seeded π
        (`ni4c_learn.nets.BoundedPolicy.logits`), never filtered. With a safety filter kept by
        the fit (`ni4c_learn.shield`) π's actions pass through it unless ``safety=False``.
        """
        return self.policy_function(x, gain=gain, learned=learned, safety=safety)

    __call__ = policy

    def policy_samples(self, x: Any, n_mc: int = 50, seed: int | None = None) -> np.ndarray:
        """MC-dropout samples of π: (n_mc, B, nu); sample k uses one fixed dropout mask for the
        whole batch (a sampled policy). Needs ``dropout > 0``."""
        _, xt, single = self.policy_function.as_tensor(x)
        masks = self.sample_policy_masks(n_mc, seed)
        u = self.policy_with_masks(xt.unsqueeze(0).expand(int(n_mc), -1, -1), masks)
        return u[:, 0] if single else u

    def sample_policy_masks(self, n_mc: int, seed: int | None = None) -> list[torch.Tensor]:
        """``n_mc`` fixed dropout masks of the policy net (see `policy_samples`)."""
        if self.model_config.dropout <= 0:
            raise ValueError(
                "MC dropout needs a model trained with dropout > 0 (NI4C(env, dropout=0.2))"
            )
        if int(n_mc) < 1:
            raise ValueError(f"n_mc must be >= 1, got {n_mc}")
        gen = torch.Generator().manual_seed(self.seed + 7 if seed is None else int(seed))
        return self.model.pi.m.sample_masks(int(n_mc), gen)

    def policy_with_masks(self, xt: torch.Tensor, masks: list[torch.Tensor]) -> np.ndarray:
        """π with the given dropout masks (each broadcastable to its layer's output), clipped."""
        return PolicyFunction(self.model.pi, self.system).with_masks(xt, masks)

    def lyapunov_function(self) -> Callable[[np.ndarray], np.ndarray]:
        """The learner's own V (`ni4c_learn.lyapunov`: ``eᵀQe`` with the system's, the Riccati
        or the trained Q, or the convex neural V) as a batched numpy callable
        ``(B, nx) -> (B,)``; for a quadratic V its attribute ``S`` is Q (what
        `ni4c_learn.judge.certify` certifies sublevel sets of)."""
        return numpy_lyapunov(self.model.fs.V, self.system)

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike) -> Path:
        """Write ``path/model.pt`` (a state dict of tensors) and ``path/config.json``; atomic."""
        fitted = dataclasses.asdict(self.fitted_)
        return persist.save(path, self.model.state_dict(), {
            "seed": self.seed,
            "preset": self.preset,
            "model": dataclasses.asdict(self.model_config),
            "fitted": fitted,
            "train": self.last_fit.get("train", dataclasses.asdict(self.train_config)),
            "fit": {k: v for k, v in self.last_fit.items() if k != "train"},
            "system": persist.system_signature(self.system),
            "samples_used": int(self.samples_used),
            "fit_seconds": float(self.fit_seconds),
            "learning_curves": self.learning_curves,
            "history": self.history,
        })

    @classmethod
    def load(cls, path: str | os.PathLike, env) -> NI4C:
        """Load a model written by `save` for ``env`` (weights-only loading: no code runs);
        corrupt or mismatched files raise ValueError."""
        _, system = control_env(env)
        meta, model_cfg, state = persist.load(path, system)
        fitted = meta.get("fitted")
        if fitted is None:  # files that kept the fit's decisions in the model options
            fitted = {k: model_cfg.get(k, getattr(FitRecord(), k)) for k in DECIDED}
            fitted["design_choice"] = meta.get("design_choice")
        # the saved model fields override the preset's; the preset's training options are the
        # defaults of a later refit (training options are never restored)
        try:
            agent = cls(env, seed=int(meta.get("seed", 0)), preset=meta.get("preset"),
                        **model_cfg)
            agent.fitted_ = FitRecord(**fitted)
            agent.model = NI4CModel(agent.system, agent.structure)
            agent.model.load_state_dict(state, strict=True)
        except (RuntimeError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: weights do not match the config ({exc})") from exc
        agent.model.eval()
        agent.samples_used = int(meta.get("samples_used", 0))
        agent.fit_seconds = float(meta.get("fit_seconds", 0.0))
        agent.learning_curves = {k: list(v) for k, v in meta.get("learning_curves", {}).items()}
        agent.history = list(meta.get("history", []))
        curves = agent.learning_curves
        agent._lr_steps = sum(len(v) for k, v in curves.items() if k.endswith("val_loss"))
        return agent


def _stderr_is_terminal() -> bool:
    return bool(getattr(sys.stderr, "isatty", lambda: False)())


class PaperNI4C(NI4C):
    """`NI4C` with ``preset="paper"``: the paper's Algorithm 1 as published (the bench's
    ``ni4c-paper`` row, so the paper's claims stay testable beside the default learner)."""

    def __init__(self, env, seed: int = 0, preset: str | None = "paper", **options: Any):
        super().__init__(env, seed=seed, preset=preset, **options)
