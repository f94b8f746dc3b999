"""`NI4C`: Algorithm 1 (two-stage training), Algorithm 2 (iterative), policy, MC dropout, files.

Only ``env.unwrapped.system`` facts (dims, boxes, bounds, x_eq, u_eq, Q, alpha, dt, error and angle
indices) and black-box queries (``env.unwrapped.f``, `ZeroInputQuery.f0`, ``env.step``) are used.
The networks and losses are in `ni4c_learn.model`, the stage runner in `ni4c_learn.training`,
persistence in `ni4c_learn.persist`, studies (MC-dropout failure maps) in `ni4c_learn.studies`.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ni4c_learn import persist
from ni4c_learn.config import TrainConfig, option_names, resolve_config, split_options
from ni4c_learn.data import Dataset, collect
from ni4c_learn.io import to_jsonable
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
from ni4c_learn.training import Stage, TrainingLog, run_stage, save_state

__all__ = ["NI4C", "PaperNI4C", "env_system"]

# Policy inputs are clamped to this many training-box half-widths from its centre: far outside
# every plant's X, and small enough that float32 activations stay finite (a bounded policy).
_INPUT_CLAMP = 1e3


def env_system(env):
    """``(env.unwrapped, env.unwrapped.system)`` of an ni4c env, or a clear ValueError."""
    base = getattr(env, "unwrapped", env)
    if not hasattr(base, "system") or not hasattr(base, "f"):
        raise ValueError(
            "env must be an ni4c ControlEnv (env.unwrapped.system and env.unwrapped.f)"
        )
    return base, base.system


class NI4C:
    """Neural Identification for Control (Saha & Mukhopadhyay), on any ni4c ``ControlEnv``.

    Parameters
    ----------
    env : gymnasium.Env
        The black-box plant (``env.unwrapped.system`` facts and ``env.unwrapped.f`` queries).
    seed : int
        Seeds data sampling, weight initialisation and batching (same seed, same numbers on CPU).
    preset : str, optional
        A named set of options (`ni4c_learn.config.PRESETS`; default ``"near-eq"``;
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
        _, self.system = env_system(env)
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
        # the options as given, before the design fills Q, alpha and gain_r in
        self._given_config = self.model_config
        self.design_choice: dict[str, Any] | None = None
        self._lr_steps = 0
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            self.model = NI4CModel(self.system, self.model_config)
        self.model.eval()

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
        kw.setdefault("Q", self.model_config.Q)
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
        run = dict(log_dir=log_dir, progress=show, threads=threads, checkpoint_dir=checkpoint_dir,
                   stage2_loss=stage2_loss, on_stage_end=on_stage_end)
        self._train(dataset, val_dataset, tc, skip_stage1=skip_stage1, **run)
        self.fit_seconds = time.perf_counter() - t0
        return self

    def prepare_design(self) -> None:
        """Apply the black-box linear design (`ni4c_learn.design`, ``2(nx + nu)`` counted
        queries plus a tracking task's feed-forward table, once per agent) where the options ask
        for it: a Riccati V (``lyapunov="riccati"``), an LQR-seeded policy (``policy="lqr"``),
        or an α for a plant that gives none. The design uses ``gain_r`` and ``gain_q`` once
        chosen. The choices of Q, α, r and q go into the model's config (saved with it). `fit`
        calls it; so does ``ni4c-train --resume`` before it rebuilds a model."""
        mc, sys_ = self.model_config, self.system
        given = dataclasses.replace(self._given_config, gain_r=mc.gain_r, gain_q=mc.gain_q)
        fitted_v = given.lyapunov in ("riccati", "neural")
        riccati = fitted_v and given.Q is None
        auto_alpha = given.alpha is None and (sys_.alpha is None or fitted_v)
        if not (riccati or auto_alpha or given.policy == "lqr"):
            return
        from ni4c_learn.design import decay_alpha, design_weight, linear_design, redesign

        if self.design is None:
            tc = self.train_config
            self.design = linear_design(self.env, region=mc.region, source=tc.data,
                                        obs_noise=tc.obs_noise,
                                        feedforward=given.feedforward and given.policy == "lqr")
            self.samples_used += self.design.queries
        if given.gain_r is not None and (given.gain_r != self.design.r or given.gain_q):
            self.design = redesign(self.design, sys_, float(given.gain_r),
                                   Q=design_weight(sys_, given.gain_q))
        updates: dict[str, Any] = {"gain_r": float(self.design.r), "gain_q": given.gain_q}
        if riccati:
            S = self.design.S
            updates["Q"] = (S * np.trace(sys_.Q) / np.trace(S)).tolist()
        if auto_alpha:
            Q = lyapunov_weight(sys_, dataclasses.replace(given, **updates))
            updates["alpha"] = decay_alpha(self.design, Q)
        self.model_config = dataclasses.replace(given, **updates)

    def _fit_config(self, **overrides: Any) -> TrainConfig:
        """This fit's TrainConfig: the agent's with ``overrides`` (None values ignored)."""
        overrides = {k: v for k, v in overrides.items() if v is not None}
        structural, train = split_options(overrides)
        changed = sorted(k for k, v in structural.items() if v != getattr(self.model_config, k))
        if changed:
            raise ValueError(f"{changed} fix the network structure; pass them to NI4C(...)")
        return dataclasses.replace(self.train_config, **train)

    def _train(self, data, val, tc: TrainConfig, skip_stage1=False, log_dir=None, progress=False,
               threads=1, checkpoint_dir=None, stage2_loss=None, on_stage_end=None) -> None:
        threads_before = torch.get_num_threads()
        if threads:
            torch.set_num_threads(int(threads))
        # subnormal floats (Adam's moments of rarely-used weights decay into them) make the
        # kernels touching them several times slower; flush them to zero while training
        flushed_before = torch.tensor(1e-40).mul(1.0).item() == 0.0
        torch.set_flush_denormal(True)
        writer = None
        if log_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(log_dir))
        log = TrainingLog(self.learning_curves, writer, self._lr_steps)
        ckpt = None
        if checkpoint_dir is not None:
            Path(checkpoint_dir).mkdir(parents=True, exist_ok=True)

            def ckpt(name: str) -> None:
                save_state(self.model, Path(checkpoint_dir) / f"{name}_best.pt")

        try:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(self.seed + 1)
                if not skip_stage1:
                    scales = compute_scales(self.system, data, self.model_config, tc)
                    self._build_model(scales, data, tc)
                    gen = torch.Generator().manual_seed(self.seed + 2)
                    run_stage(self._stage1(data, val, tc), gen, log, ckpt, progress)
                    if self.model.f0 is not None and self._given_config.gain_r is None:
                        self._choose_gain(scales, data, tc)
                    if on_stage_end is not None:
                        on_stage_end("stage1", self)
                torch.manual_seed(self.seed + 3)  # stage 2 starts alike after a resume
                gen = torch.Generator().manual_seed(self.seed + 4)
                stage = self._stage2(data, val, tc, stage2_loss or squared_residual)
                try:
                    run_stage(stage, gen, log, ckpt, progress)
                finally:
                    self.model.g.requires_grad_(True)
                if self.model.f0 is not None and self.model.pi.seeded:
                    from ni4c_learn.boundary import finish_policy

                    finish_policy(self, tc, len(data), log)
                elif self.model_config.safety_filter > 0:
                    self.model_config.safety_filter = 0.0  # no learned drift to predict with
                if on_stage_end is not None:
                    on_stage_end("stage2", self)
            self.last_fit = {"train": dataclasses.asdict(tc), "n_train": len(data),
                             "n_val": len(val), "skip_stage1": bool(skip_stage1)}
            if writer is not None:
                hp = {k: (v if isinstance(v, (int, float, str, bool)) else str(v))
                      for k, v in {**dataclasses.asdict(self.model_config),
                                   **dataclasses.asdict(tc)}.items()}
                final = {f"hparam/{k}": min(c) for k, c in self.learning_curves.items()
                         if k.endswith("val_loss") and c}
                writer.add_hparams(hp, final, run_name="hparams")
        finally:
            self._lr_steps = log.lr_steps
            if writer is not None:
                writer.close()
            if threads:
                torch.set_num_threads(threads_before)
            torch.set_flush_denormal(flushed_before)
        self.model.eval()

    def _build_model(self, scales: dict[str, Any], data: Dataset, tc: TrainConfig,
                     identified: dict[str, torch.Tensor] | None = None) -> None:
        """A fresh model for this config and data: the LQR seed in π, f̂₀'s anchor ``f(x_eq, 0)``
        (one sample from the data's source: two counted queries) or, given ``identified``, ĝ and
        f̂₀ kept."""
        self.model = m = NI4CModel(self.system, self.model_config, scales)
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

    def _choose_gain(self, scales: dict[str, Any], data: Dataset, tc: TrainConfig) -> None:
        """``gain_choice="model"``: pick the design on the learned model
        (`ni4c_learn.surrogate.choose_gain`), then rebuild P, f_s and π for it around the
        trained ĝ and f̂₀."""
        from ni4c_learn.surrogate import choose_gain

        starts = tc.starts_for(len(data))
        t0 = time.perf_counter()
        search = tc.search_for(len(data), len(self.system.error_indices))
        r, q, record = choose_gain(self, starts, tc.select_horizon, search, tc.select_race)
        self.design_choice = {"r": r, "q": q, **record, "starts": starts,
                              "horizon": float(tc.select_horizon),
                              "region_choice": float(self.design.r),
                              "seconds": time.perf_counter() - t0}
        if r == self.design.r and q is None:
            return
        identified = {k: v for k, v in self.model.state_dict().items()
                      if k.startswith(("g.", "f0."))}
        self.model_config = dataclasses.replace(self.model_config, gain_r=r, gain_q=q)
        self.prepare_design()
        # V's mean over the data for the new Q (ĝ's and f̂₀'s scales do not depend on it)
        scales = compute_scales(self.system, data, self.model_config, tc)
        self._build_model(scales, data, tc, identified)

    def _stage1(self, data: Dataset, val: Dataset, tc: TrainConfig) -> Stage:
        m = self.model
        params = [*m.g.parameters(), *([] if m.f0 is None else m.f0.parameters())]
        return Stage("stage1", params, stage1_loss(m), stage1_tensors(m, data),
                     stage1_tensors(m, val), [m.g] if m.f0 is None else [m.g, m.f0], tc.epochs,
                     tc.batch_size, tc.lr, tc.lr_decay, min(tc.lr_min, tc.lr), tc.weight_decay)

    def _stage2(self, data: Dataset, val: Dataset, tc: TrainConfig, reduce) -> Stage:
        m = self.model
        m.g.eval()  # frozen ĝ: no dropout in stage 2
        m.g.requires_grad_(False)
        params = [*m.p.parameters(), *m.pi.parameters(), *m.fs.V.parameters()]
        return Stage("stage2", params, stage2_loss(m, reduce), stage2_tensors(m, data, tc),
                     stage2_tensors(m, val, tc), [m.p, m.pi, m.fs.V], tc.epochs_stage2 or tc.epochs,
                     tc.batch_size, tc.lr, tc.lr_decay, min(tc.lr_min, tc.lr))

    # ------------------------------------------------------------------ Algorithm 2
    def fit_iterative(self, rounds: int = 3, **options: Any) -> list[dict[str, Any]]:
        """Algorithm 2 (paper sec. IV-C): grow the data from a small safe region along the ROA;
        see `ni4c_learn.algorithm2.fit_iterative` for the arguments. Returns the per-round
        history (also in ``self.history``)."""
        from ni4c_learn.algorithm2 import fit_iterative

        return fit_iterative(self, rounds=rounds, **options)

    # ------------------------------------------------------------------ policy
    def _as_tensor(self, x: Any) -> tuple[np.ndarray, torch.Tensor, bool]:
        nx = self.system.state_dim
        arr = np.asarray(x, dtype=np.float64)
        single = arr.ndim == 1
        if single:
            arr = arr[None]
        if arr.ndim != 2 or arr.shape[1] != nx:
            raise ValueError(f"x must have shape ({nx},) or (B, {nx}), got {np.shape(x)}")
        if not np.isfinite(arr).all():
            raise ValueError("x contains NaN or inf")
        center, scale = (t.double().numpy() for t in (self.model.emap.x_center,
                                                        self.model.emap.x_scale))
        far = _INPUT_CLAMP * scale
        clamped = np.clip(arr, center - far, center + far)
        return arr, torch.as_tensor(clamped, dtype=torch.float32), single

    def policy(self, x: Any, gain=None, learned=None, safety: bool = True) -> np.ndarray:
        """``π(x)`` in physical units: (B, nx) -> (B, nu) (or (nx,) -> (nu,)), inside the bound.

        Exactly ``u_eq`` at ``x_eq`` (the feed-forward's input there on a tracking task); finite
        for every finite ``x`` (states beyond 1000 box half-widths are clamped there: the policy
        is bounded by construction). ``gain``/``learned``: per-row variants of a seeded π
        (`ni4c_learn.nets.BoundedPolicy.logits`), never filtered. With a safety filter
        (``safety_filter`` > 0, `ni4c_learn.shield`) π's actions pass through it unless
        ``safety=False``.
        """
        arr, xt, single = self._as_tensor(x)
        if self.model.training:  # eval() walks every submodule: not once per rollout step
            self.model.eval()
        with torch.inference_mode():
            u = self.model.pi(xt, gain=gain, learned=learned)
            horizon = self.model_config.safety_filter
            if (safety and horizon > 0 and gain is None and learned is None
                    and self.model.f0 is not None):
                from ni4c_learn.shield import filter_actions

                u = filter_actions(self, xt, u, horizon)
            u = u.double().numpy()
        u = self.system.clip_action(u)
        if self.model.pi.phase_index is None:  # else x_eq's input is the feed-forward's
            u[(arr == self.system.x_eq).all(axis=1)] = self.system.u_eq
        return u[0] if single else u

    __call__ = policy

    def policy_samples(self, x: Any, n_mc: int = 50, seed: int | None = None) -> np.ndarray:
        """MC-dropout samples of π: (n_mc, B, nu); sample k uses one fixed dropout mask for the
        whole batch (a sampled policy). Needs ``dropout > 0``."""
        _, xt, single = self._as_tensor(x)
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
        with torch.no_grad():
            u = self.model.pi(xt, masks).double().numpy()
        return np.clip(u, self.system.u_low, self.system.u_high)

    def lyapunov_function(self) -> Callable[[np.ndarray], np.ndarray]:
        """The learner's own V (`ni4c_learn.lyapunov`: ``eᵀQe`` with the system's, the Riccati
        or the trained Q, or the convex neural V) as a batched numpy callable
        ``(B, nx) -> (B,)``; for a quadratic V its attribute ``S`` is Q (what
        `ni4c_learn.judge.certify` certifies sublevel sets of)."""
        return numpy_lyapunov(self.model.fs.V, self.system)

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike) -> Path:
        """Write ``path/model.pt`` (a state dict of tensors) and ``path/config.json``; atomic."""
        return persist.save(self, path)

    @classmethod
    def load(cls, path: str | os.PathLike, env) -> NI4C:
        """Load a model written by `save` for ``env`` (weights-only loading: no code runs);
        corrupt or mismatched files raise ValueError."""
        return persist.load(cls, path, env)


def _stderr_is_terminal() -> bool:
    import sys

    return bool(getattr(sys.stderr, "isatty", lambda: False)())


class PaperNI4C(NI4C):
    """`NI4C` with ``preset="paper"``: the paper's Algorithm 1 as published (the bench's
    ``ni4c-paper`` row, so the paper's claims stay testable beside the default learner)."""

    def __init__(self, env, seed: int = 0, preset: str | None = "paper", **options: Any):
        super().__init__(env, seed=seed, preset=preset, **options)
