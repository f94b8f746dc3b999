"""The learned plant: ``f̂(x, u) = f̂₀(x) + ĝ(x, u)`` with the true plant's facts, and its rollouts.

After stage 1 a model with a drift net (``gain_choice="model"``) is a full model of the plant,
learned from the same data (`ni4c_learn.nets.DriftNet`, `ni4c_learn.nets.InputEffectNet`).
`LearnedPlant` owns that one vector field: in torch (`LearnedPlant.field`, `LearnedPlant.step`,
differentiable, for the refinements that train through it) and as a `ControlSystem` with the
true plant's bounds, regions, dt and Q (`LearnedPlant.system`), so the judge's one closed-loop
loop (`ni4c_learn.judge.rollout`) simulates it under the ROA rule. Every comparison the fit makes
(`LearnedPlant.roa`, `LearnedPlant.variants_roa`) costs no plant samples.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable

import numpy as np
import torch

from ni4c_envs.system import ControlSystem, EquilibriumWarning, rk4_step
from ni4c_learn.judge.rollout import Rollout, rollout, wrap_starts

__all__ = ["LearnedPlant", "SETTLE"]

# a row whose V̄ and V fall to a tenth of the ROA threshold is judged converged on the model
# (`rollout`'s ``settle``): the same verdicts on every plant measured, in ~1/2 of the steps
SETTLE = 0.1


class LearnedPlant:
    """The learned vector field of ``model`` with the facts of ``system``.

    Parameters
    ----------
    model : NI4CModel
        A model with a drift net (``model.f0``); its networks are used as they stand (in
        evaluation mode), so a plant made after stage 1 sees later changes of π only through
        the policies passed to its rollouts.
    system : ControlSystem
        The true plant's facts (bounds, regions, dt, Q); its ``f`` is never called.

    Raises
    ------
    ValueError
        If the model has no drift net.
    """

    def __init__(self, model, system: ControlSystem):
        if model.f0 is None:
            raise ValueError("the model has no drift net: build it with gain_choice='model'")
        model.eval()
        self.model = model
        self.facts = system
        with warnings.catch_warnings():
            # a learned model's f(x_eq, u_eq) is ~0 only up to its fit error
            warnings.simplefilter("ignore", EquilibriumWarning)
            self.system = dataclasses.replace(system, f=self._numpy_field,
                                              name=f"{system.name} (learned model)")

    def field(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``f̂₀(x) + ĝ(x, u)`` on float32 tensors (differentiable)."""
        return self.model.f0(x) + self.model.g(x, u)

    def step(self, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
        """One RK4 step of `field` over ``dt`` with ``u`` held (the project's one RK4)."""
        return rk4_step(self.field, x, u, dt)

    def _numpy_field(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            xt = torch.as_tensor(x, dtype=torch.float32)
            ut = torch.as_tensor(u, dtype=torch.float32)
            return self.field(xt, ut).double().numpy()

    # ------------------------------------------------------------------ rollouts
    def starts(self, n: int, seed: int) -> np.ndarray:
        """``n`` uniform starts of the ROA box, angles wrapped."""
        rng = np.random.default_rng(seed)
        box = self.system.region("roa")
        return wrap_starts(self.system,
                           rng.uniform(box[0], box[1], size=(int(n), self.system.state_dim)))

    def n_steps(self, horizon: float) -> int:
        """Steps of dt in ``horizon`` seconds (at least one)."""
        return max(1, int(round(float(horizon) / self.system.dt)))

    def rollout(self, policy: Callable, n: int, horizon: float, seed: int,
                settle: float | None = None) -> tuple[np.ndarray, Rollout]:
        """``(x0, result)``: the ROA rule from ``n`` starts (`starts`) under ``policy`` for
        ``horizon`` seconds (with ``settle``, `rollout`'s early verdict, e.g. `SETTLE`)."""
        x0 = self.starts(n, seed)
        return x0, rollout(self.system, policy, x0, self.n_steps(horizon), settle=settle)

    def roa(self, policy: Callable, n: int, horizon: float, seed: int,
            settle: float | None = None) -> float:
        """Fraction of `rollout`'s starts that ``policy`` brings to x_eq on the model."""
        return float(self.rollout(policy, n, horizon, seed, settle)[1].success.mean())

    def variants_roa(self, variant_policy: Callable, gains: torch.Tensor, learned: torch.Tensor,
                     n: int, horizon: float, seed: int) -> np.ndarray:
        """The model ROA of several variants of a seeded π at once: variant k is
        ``variant_policy(x, gain=gains[k], learned=learned[k])`` (``gains`` (C, nu, ne),
        ``learned`` (C,) scales of π's learned part: 1 as trained, 0 the seed law), all on the
        same ``n`` starts in one batched rollout with the `SETTLE` verdict (the per-step cost of
        the small nets is overhead, not arithmetic). Returns the (C,) fractions."""
        c, n = len(gains), int(n)
        x0 = np.tile(self.starts(n, seed), (c, 1))

        def policy(x, rows):
            k = torch.as_tensor(rows // n)
            return variant_policy(x, gain=gains[k], learned=learned[k, None])

        res = rollout(self.system, policy, x0, self.n_steps(horizon), rows_arg=True,
                      settle=SETTLE)
        return res.success.reshape(c, n).mean(axis=1)
