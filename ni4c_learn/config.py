"""NI4C's options in two dataclasses, and the named presets that fill them.

* `ModelConfig`: the structural fields that define a saved model (networks, V's weight Q, α, the
  preconditioner of P, the box the networks normalise over). Saved with the model and restored
  by `NI4C.load`.
* `TrainConfig`: how a fit learns (data source and sampling, loss weighting, optimiser, epochs).
  Recorded next to every fit, never restored: a loaded model is refitted with whatever the new
  `fit` asks for.

Run-time switches (threads, progress bars, TensorBoard folder, checkpoint folder) are arguments of
`NI4C.fit` and are not part of either.

Presets (``NI4C(env, preset=...)``; explicit keyword arguments override a preset's fields):

``"paper"``
    Algorithm 1 as published: plain eq. 11 MSE, uniform samples of the training box, P as the
    network outputs it.
``"near-eq"``
    The paper plus the near-x_eq fix, four fields that only change the data, the loss weights and
    a fixed diagonal factor inside P's ``AᵀA + B − Bᵀ`` form (Theorem 1 untouched):
    ``weighting="lyapunov"``, ``near_eq_fraction=0.2`` with ``near_eq_shape="lyapunov"`` /
    ``near_eq_scale=0.3``, and ``p_precondition="balanced"``.
``"seeded"`` (the default)
    ``"near-eq"`` with a V fitted to the plant and an LQR-seeded policy, both from a black-box
    linear design at x_eq (`ni4c_learn.design`): ``lyapunov="riccati"`` (V = the Riccati
    solution, α half its decay rate along the LQR loop) and ``policy="lqr"`` (π's linear part is
    the LQR gain, so the true closed loop is Hurwitz whenever the black-box linearisation is
    right; a gated MLP learns the rest where the data are), with the design (its input
    weight and, among 192 more designs tried (more where a design has over 4 error
    coordinates), its state-cost weights) chosen by simulated
    ROA on the model learned in stage 1 (``gain_choice="model"``, ``design_search``), trained
    with batches of 128 for 100 epochs per stage (the paper's data budget in ~1/12 of its
    optimiser steps), then the swing stage (``swing_steps=None``: 120 steps at the paper's
    10K; π's learned part trained on the model over 3 s towards x_eq, on data that also cover
    X with whole turns of the angles, ``x_box_fraction=0.3``, beside ``roa_box_fraction=0.3``
    in the ROA box; kept only where the model favours it), and a predictive safety filter on
    the model (``safety_filter=0.1``, `ni4c_learn.shield`, kept likewise).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

__all__ = ["ModelConfig", "TrainConfig", "FitRecord", "DECIDED", "PRESETS", "DEFAULT_PRESET",
           "resolve_config"]


@dataclass
class ModelConfig:
    """Structural fields of an NI4C model (saved and restored with it)."""

    hidden: int = 64
    """Width of every hidden layer of all three MLPs (paper: 64)."""
    depth: int = 3
    """Number of hidden layers of all three MLPs (paper: 3)."""
    p_rank: int | None = None
    """Rows ``l`` of A in ``P = AᵀA + B − Bᵀ``; None = number of error coordinates."""
    p_precondition: str = "none"
    """Fixed diagonal D in ``P = D(ÃᵀÃ + B̃ − B̃ᵀ)D`` (still Theorem 1's form): "balanced"
    (``D_i = sqrt(s_i / (2 Q_ii h_i))``, s_i the row's spread in the data, h_i the box
    half-width) or "none" (D = 1, the paper). Without it P must reach ~1/Q_ii (1e4 for the
    cart's Q = 1e-4), which the nets do not learn in the paper's budget."""
    dropout: float = 0.0
    """Dropout probability in all nets (0: off; 0.2 for MC dropout, paper sec. IV-C)."""
    eps: float = 1e-9
    """Guard of ``‖∇V‖²`` in Theorem 1's correction: clamped below at ``eps·4λ_min(Q)²``, i.e.
    active only within ``‖e‖ < √eps`` of x_eq (the authors' code added an absolute 1e-7)."""
    Q: list | None = None
    """Lyapunov weight over the error coordinates; None = ``system.Q``."""
    alpha: float | None = None
    """Decay rate of V in the stable hypothesis; None = ``system.alpha``."""
    region: str = "train"
    """Region the data are sampled from and the networks normalise over ("train" =
    ``system.train_region``, the paper's box)."""
    lyapunov: str = "system"
    """The learner's V = eᵀQe: "system" (``Q`` above, else the system's Q: the paper) or
    "riccati" (Q = the Riccati solution of the black-box LQR design, `ni4c_learn.design`,
    scaled to the system Q's trace; α then defaults to half V's decay rate along that loop).
    "neural" is a convex neural V around that Riccati quadratic (`ni4c_learn.lyapunov.ConvexV`,
    trained in stage 2). Either way the system's Q still judges convergence in the ROA rule."""
    lyapunov_trained: bool = False
    """Train the quadratic V's factor L (``Q = LLᵀ + εI``, starting at the Q above) jointly with
    NN_P and π in stage 2 (a "neural" V is always trained)."""
    policy: str = "mlp"
    """"mlp" (π = bounded MLP, the paper) or "lqr" (π's linear part fixed to the black-box LQR
    gain, a gated MLP adding the nonlinear part: the true closed loop's Jacobian at x_eq is the
    LQR loop's, Hurwitz whenever the linearisation is; see `ni4c_learn.policy.BoundedPolicy`)."""
    gain_choice: str = "region"
    """How the black-box LQR design picks its input weight r: "region" (largest
    saturation-free Riccati ellipsoid inside the training box, from the linearisation alone) or
    "model" (largest simulated ROA of the seeded policy on the learned model ``f̂₀ + ĝ`` after
    stage 1; with ``policy="lqr"`` only, else "region" applies): adds a drift net f̂₀ to the
    model, trained in stage 1 on the same data; no plant rollouts, see `ni4c_learn.learned_plant`.
    With "model" the fit also ends by comparing the trained π with its seed (the saturated LQR
    law) on that model and keeps the trained one only if it scores strictly higher
    (`ni4c_learn.refine`)."""
    feedforward: bool = True
    """With ``policy="lqr"`` on a plant with a reference phase (one exogenous angle, a tracking
    task): a phase feed-forward table from the black box
    (`ni4c_learn.judge.linearize.feedforward_table`) replaces ``u_eq`` in π, so π holds the error
    at zero along the whole reference."""
    gain_r: float | None = None
    """The chosen input weight (set by the fit and saved, so a resumed or reloaded model keeps
    its design); given by hand it overrides ``gain_choice``."""
    gain_q: list | None = None
    """The chosen design's state-cost weights, one per error coordinate: the LQR design uses
    ``D Q D`` with ``D = diag(√gain_q)`` and the system's Q (None: Q itself). Set by the fit's
    design search (`TrainConfig.design_search`) and saved; needs ``gain_r``."""

    safety_filter: float = 0.0
    """Seconds of the learned model a predictive safety filter looks ahead
    (`ni4c_learn.shield`): where the model predicts that π takes the state near X's bounds,
    `NI4C.policy` applies the box input it predicts keeps the state furthest inside instead.
    0: off (the field's default, so the "paper" and "near-eq" presets are unchanged); 0.1 in
    the "seeded" preset, NI4C's default. Needs ``policy="lqr"``; the fit turns it off (saved
    as 0) unless the learned model's ROA is strictly larger with it, and without a drift net
    (``gain_choice="region"``: no model to predict with)."""

    def __post_init__(self) -> None:
        _one_of("p_precondition", self.p_precondition, ("balanced", "none"))
        _one_of("lyapunov", self.lyapunov, ("system", "riccati", "neural"))
        _one_of("policy", self.policy, ("mlp", "lqr"))
        _one_of("gain_choice", self.gain_choice, ("region", "model"))
        if self.gain_r is not None and not self.gain_r > 0:
            raise ValueError(f"gain_r must be > 0, got {self.gain_r}")
        if self.gain_q is not None:
            if self.gain_r is None:
                raise ValueError("gain_q needs gain_r (the design's input weight)")
            self.gain_q = [float(w) for w in self.gain_q]
            if not all(w > 0 and math.isfinite(w) for w in self.gain_q):
                raise ValueError(f"gain_q must be finite weights > 0, got {self.gain_q}")
        for name in ("hidden", "depth"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.eps <= 0:
            raise ValueError(f"eps must be > 0, got {self.eps}")
        if self.alpha is not None and not self.alpha > 0:
            raise ValueError(f"alpha must be > 0, got {self.alpha}")
        if not (math.isfinite(self.safety_filter) and self.safety_filter >= 0):
            raise ValueError(f"safety_filter must be >= 0 seconds, got {self.safety_filter}")


@dataclass
class TrainConfig:
    """How a fit learns (recorded with every fit, not restored with a model)."""

    data: str = "derivatives"
    """Data source: "derivatives" (black-box ``f(x, u)`` and ``f(x, 0)``, the paper) or
    "transitions" (only ``env.reset(options={"state": x})`` + ``env.step(u)``; f estimated)."""
    obs_noise: float = 0.0
    """Std of additive Gaussian noise on observed next states (``data="transitions"`` only),
    relative to the training box half-width of each coordinate."""
    near_eq_fraction: float = 0.0
    """Fraction of the data drawn from `ni4c_learn.data.near_eq_box` (densifies samples near
    x_eq; 0 = the paper's uniform sampling)."""
    near_eq_scale: float = 0.3
    """Size of the near-x_eq box relative to the largest V-balanced box (see ``near_eq_shape``)."""
    roa_box_fraction: float = 0.0
    """Fraction of the data drawn uniform in the ROA box (``system.roa_region``) instead of the
    sampling region, so the learned model is fitted where the controller is judged, not only
    extrapolated there (0: the paper's box only, the field's default; 0.3 in the "seeded"
    preset, NI4C's default). Validation data are drawn alike."""
    x_box_fraction: float = 0.0
    """Fraction of the data drawn uniform over X with every angle over a whole turn
    (`ni4c_learn.data.full_state_box`), so the model also knows the states a swing through
    the hanging position passes (0: off, the field's default; 0.3 in the "seeded" preset).
    Validation data are drawn alike."""
    near_eq_shape: str = "lyapunov"
    """"lyapunov": the V-balanced box (every error coordinate contributes equally to V at its
    corner, so coordinates with Q ~ 1e-4 dominate V there); "scaled": the sampling box shrunk
    around x_eq by ``near_eq_scale``."""
    weighting: str = "none"
    """Stage-2 residual weighting: "none" (plain eq. 11 MSE, the paper) or "lyapunov"
    (residual² · (1 + c) / (V(x)/mean V + c)). Only the loss changes, never f_s, so Theorem 1
    stays intact."""
    weight_c: float = 0.05
    """Offset c of the weighting (relative to the mean V of the data)."""
    normalise_residual: bool = True
    """Divide each row of the stage-2 residual by that row's spread in the data (floored, see
    ``scale_floor``) so rows with small dynamics (Q ~ 1e-3 coordinates) are not ignored."""
    scale_floor: float = 1e-3
    """Floor of every per-row output scale, relative to the largest row's scale (rows that are
    identically zero, e.g. a heading rate in f(x, 0), keep a finite weight)."""
    epochs: int = 300
    """Epochs per stage (paper: 300)."""
    epochs_stage2: int | None = None
    """Epochs of stage 2; None = ``epochs``."""
    batch_size: int = 32
    """Mini-batch size (paper: 32)."""
    lr: float = 1e-3
    """Initial Adam learning rate (paper: 1e-3)."""
    lr_decay: float = 0.99
    """Learning rate multiplied by this every epoch (paper: 0.99)."""
    lr_min: float = 1e-4
    """Learning-rate floor (the authors' code: 1e-4)."""
    weight_decay: float = 0.0
    """Adam (L2) weight decay of stage 1 (the authors' code used 3e-7)."""
    select_starts: int | None = None
    """Starts (uniform in the ROA box) of each simulated ROA on the learned model that
    ``gain_choice="model"`` compares designs by (twice as many for the final comparison of the
    trained policy with its seed). None: one per 30 training samples, between 20 and 300 (300
    at the paper's 10K: a model fitted to little data is not worth many rollouts)."""
    select_horizon: float = 10.0
    """Seconds simulated per start in those comparisons."""
    design_search: int | None = 0
    """Designs tried on the learned model besides the r grid (``gain_choice="model"``): LQR
    designs with the system's Q reweighted per error coordinate and their own r: a third drawn
    log-uniformly (weights 1e-2..1e2, r 1e-4..1e2), then rounds of 16 around the 8 best designs
    so far (a cross-entropy search, `ni4c_learn.design_search.choose_design`); 0: the r grid only;
    None: one per 50 training samples, at most 192 (192 at the paper's 10K), times
    ``(d/5)²`` where a design has ``d = ne + 1 > 5`` parameters (r and one weight per error
    coordinate): a cross-entropy search needs ~d² evaluations to settle in d parameters, so a
    6-coordinate plant (the 3-link) gets 376 at 10K (`benchmarks/search_budget.py`, 3 draws on
    each of its 3 saved fits: the chosen design's true ROA 0.847 ± 0.038 with 192 designs,
    0.883 ± 0.022 with 376)."""

    swing_steps: int | None = 0
    """Optimiser steps of the swing stage after stage 2
    (`ni4c_learn.swing`: π's learned part trained on the learned model over 3 s from ROA-box
    starts towards x_eq, the best of its snapshots by the model's ROA, kept only if the model
    scores it strictly above the π before it); 0: off (the field's default); None (the
    "seeded" preset, NI4C's default): one per 25 training samples, at most 120 (120 from 3,000
    samples on). Needs a seeded π and a drift net; meant with ``x_box_fraction`` > 0, so the
    model knows the states the swings pass."""

    def starts_for(self, n_data: int) -> int:
        """``select_starts``, or its default for ``n_data`` training samples (see above)."""
        if self.select_starts is not None:
            return int(self.select_starts)
        return int(min(300, max(20, n_data // 30)))

    def swing_for(self, n_data: int) -> int:
        """``swing_steps``, or its default for ``n_data`` training samples (see above)."""
        if self.swing_steps is not None:
            return int(self.swing_steps)
        return int(min(120, int(n_data) // 25))

    def search_for(self, n_data: int, n_error: int = 4) -> int:
        """``design_search``, or its default for ``n_data`` training samples and a design over
        ``n_error`` error coordinates (see above)."""
        if self.design_search is not None:
            return int(self.design_search)
        per_dimension = max(1.0, ((int(n_error) + 1) / 5.0) ** 2)
        return int(round(min(192, n_data // 50) * per_dimension))

    def __post_init__(self) -> None:
        _one_of("data", self.data, ("derivatives", "transitions"))
        _one_of("weighting", self.weighting, ("none", "lyapunov"))
        _one_of("near_eq_shape", self.near_eq_shape, ("lyapunov", "scaled"))
        if not 0.0 <= self.near_eq_fraction < 1.0:
            raise ValueError(f"near_eq_fraction must be in [0, 1), got {self.near_eq_fraction}")
        if not 0.0 <= self.roa_box_fraction <= 1.0 - self.near_eq_fraction:
            raise ValueError("roa_box_fraction must be in [0, 1 - near_eq_fraction], got "
                             f"{self.roa_box_fraction} (near_eq_fraction {self.near_eq_fraction})")
        rest = 1.0 - self.near_eq_fraction - self.roa_box_fraction
        if not 0.0 <= self.x_box_fraction <= rest + 1e-12:
            raise ValueError("x_box_fraction must be in [0, 1 - near_eq_fraction - "
                             f"roa_box_fraction] = [0, {rest:g}], got {self.x_box_fraction}")
        if self.swing_steps is not None and int(self.swing_steps) < 0:
            raise ValueError(f"swing_steps must be >= 0, got {self.swing_steps}")
        if not 0.0 < self.near_eq_scale <= 1.0:
            raise ValueError(f"near_eq_scale must be in (0, 1], got {self.near_eq_scale}")
        for name in ("epochs", "batch_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.epochs_stage2 is not None and int(self.epochs_stage2) < 1:
            raise ValueError(f"epochs_stage2 must be >= 1, got {self.epochs_stage2}")
        if not (self.lr > 0 and 0 < self.lr_decay <= 1):
            raise ValueError(
                f"lr must be > 0 and lr_decay in (0, 1], got {self.lr}, {self.lr_decay}"
            )
        if self.select_starts is not None and int(self.select_starts) < 1:
            raise ValueError(f"select_starts must be >= 1, got {self.select_starts}")
        if self.design_search is not None and int(self.design_search) < 0:
            raise ValueError(f"design_search must be >= 0, got {self.design_search}")
        if not self.select_horizon > 0:
            raise ValueError(f"select_horizon must be > 0, got {self.select_horizon}")
        if self.obs_noise < 0:
            raise ValueError(f"obs_noise must be >= 0, got {self.obs_noise}")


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


_NEAR_EQ = {
    "weighting": "lyapunov",
    "near_eq_fraction": 0.2,
    "near_eq_shape": "lyapunov",
    "near_eq_scale": 0.3,
    "p_precondition": "balanced",
}
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "near-eq": _NEAR_EQ,
    "seeded": {
        **_NEAR_EQ,
        "lyapunov": "riccati",
        "policy": "lqr",
        "gain_choice": "model",
        "design_search": None,
        "roa_box_fraction": 0.3,
        "x_box_fraction": 0.3,
        "swing_steps": None,
        "safety_filter": 0.1,
        "batch_size": 128,
        "epochs": 100,
    },
}
DEFAULT_PRESET = "seeded"


def _one_of(name: str, value: Any, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {allowed}, got {value!r}")


def field_names(cls: type) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


def option_names() -> set[str]:
    """Every option ``NI4C(env, **options)`` accepts (fields of both configs)."""
    return field_names(ModelConfig) | field_names(TrainConfig)


def split_options(options: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``options`` as (ModelConfig fields, TrainConfig fields); unknown names raise."""
    unknown = set(options) - option_names()
    if unknown:
        raise ValueError(
            f"unknown NI4C options {sorted(unknown)}; expected fields of ModelConfig "
            f"{sorted(field_names(ModelConfig))} or TrainConfig {sorted(field_names(TrainConfig))}"
        )
    model = {k: v for k, v in options.items() if k in field_names(ModelConfig)}
    train = {k: v for k, v in options.items() if k in field_names(TrainConfig)}
    return model, train


def resolve_config(
    preset: str | None = None, **options: Any
) -> tuple[ModelConfig, TrainConfig]:
    """The configs of ``preset`` (default `DEFAULT_PRESET`) with ``options`` on top."""
    name = DEFAULT_PRESET if preset is None else preset
    if name not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {name!r}")
    model, train = split_options({**PRESETS[name], **options})
    if model.get("Q") is not None:
        import numpy as np

        model["Q"] = np.asarray(model["Q"], dtype=np.float64).tolist()
    return ModelConfig(**model), TrainConfig(**train)
