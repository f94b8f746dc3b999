"""`FittedNI4C`: what a fitted NI4C offers besides its fit — the deployed policy, MC-dropout
samples of it, its Lyapunov function, and its model files.

`ni4c_learn.agent.NI4C` is one; a subclass provides ``model`` (`ni4c_learn.model.NI4CModel`),
``system``, ``env``, ``seed``, ``fitted_`` and the counters, and builds itself in
``__init__(env, seed, preset, **options)`` as `load` calls it.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ni4c_envs.env import control_env
from ni4c_learn import persist, studies
from ni4c_learn.config import DECIDED, FitRecord, NI4CConfig
from ni4c_learn.learned_plant import LearnedPlant
from ni4c_learn.lyapunov import numpy_lyapunov
from ni4c_learn.model import NI4CModel
from ni4c_learn.policy import PolicyFunction

__all__ = ["FittedNI4C"]


class FittedNI4C:
    """The deployed policy, its MC-dropout samples, V and the model files of a fitted NI4C."""

    @property
    def structure(self) -> NI4CConfig:
        """What the model is built with: the input `config` with what the fit decided."""
        return self.config.replace(
                                   **{k: getattr(self.fitted_, k) for k in DECIDED})

    @property
    def design_choice(self) -> dict[str, Any] | None:
        """``fitted_.design_choice``: the fit's comparisons on the learned plant."""
        return self.fitted_.design_choice

    def count_samples(self, *datasets) -> None:
        """Count the black-box samples of datasets collected before (a resumed run's) as this
        agent's ``samples_used``."""
        self.samples_used = sum(int(d.meta.get("queries", 0)) + int(d.meta.get("env_steps", 0))
                                for d in datasets)

    @property
    def plant_samples(self) -> int:
        return int(self.samples_used)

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
        (`ni4c_learn.policy.BoundedPolicy.logits`), never filtered. With a safety filter kept by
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
        if self.config.networks.dropout <= 0:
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

    def failure_probability(self, x0: Any, n_mc: int = 50, horizon: float = 20.0,
                            seed: int | None = None, env=None,
                            v_threshold: float = 1e-3) -> np.ndarray:
        """Per-start failure probability over ``n_mc`` MC-dropout closed-loop simulations on
        the true plant (``env``, default the agent's; `ni4c_learn.studies.failure_probability`,
        paper sec. IV-C). Needs ``dropout > 0``. Returns an (N,) array."""
        _, system = control_env(env if env is not None else self.env)
        masks = self.sample_policy_masks(int(n_mc), seed)
        return studies.failure_probability(PolicyFunction(self.model.pi, self.system), masks,
                                           system, x0, horizon, v_threshold)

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
            "options": self.config.flat(),
            "fitted": fitted,
            "fit": self.last_fit,
            "system": persist.system_signature(self.system),
            "samples_used": int(self.samples_used),
            "fit_seconds": float(self.fit_seconds),
            "learning_curves": self.learning_curves,
            "history": self.history,
        })

    @classmethod
    def load(cls, path: str | os.PathLike, env) -> FittedNI4C:
        """Load a model written by `save` for ``env`` (weights-only loading: no code runs);
        corrupt or mismatched files raise ValueError."""
        _, system = control_env(env)
        meta, model_cfg, state = persist.load(path, system)
        cfg_path = Path(path) / persist.CONFIG_FILE
        fitted = meta.get("fitted")
        if fitted is None:  # files that kept the fit's decisions in the model options
            fitted = {k: model_cfg.get(k, getattr(FitRecord(), k)) for k in DECIDED}
            fitted["design_choice"] = meta.get("design_choice")
        # the saved options override the preset's (files that saved only the structural ones
        # take the preset's other options)
        try:
            seed = meta.get("seed", 0)
            if not isinstance(seed, int) or isinstance(seed, bool):
                raise TypeError(f"seed must be an integer, got {seed!r}")
            agent = cls(env, seed=seed, preset=meta.get("preset"), **model_cfg)
            agent.fitted_ = FitRecord(**fitted)
            structure = agent.structure
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{cfg_path}: invalid options ({exc})") from exc
        try:
            agent.model = NI4CModel(agent.system, structure)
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
