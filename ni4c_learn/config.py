"""NI4C's options by capability, the named presets that fill them, and the record of a fit.

`NI4CConfig` holds one small frozen dataclass per capability: `DataOptions` (what is sampled),
`NetworkOptions`, `LyapunovOptions`, `DesignOptions` (the black-box linear design and its search
on the learned plant), `StageOptions` (the two training stages' losses and epochs),
`RefineOptions` (what refines π after stage 2) and `OptimOptions`. Users pass the fields by
their flat names, ``NI4C(env, hidden=32, epochs=50)``; a preset is a dict of such names, and
explicit options override it. ``"auto"`` marks a value that follows the data budget (see each
field). A fit never changes its config: what it decides lives in `FitRecord`.

Presets (``NI4C(env, preset=...)``): ``"paper"`` is Algorithm 1 as published; ``"near-eq"``
adds the near-x_eq sampling, the V-weighted stage-2 loss and a preconditioned P (Theorem 1
untouched); ``"seeded"`` (the default) adds the Riccati V, the LQR-seeded policy, the design
search on the learned plant, data in the ROA box and over X, the swing stage and the safety
filter, with batches of 128 for 100 epochs (`docs/learner.md`; the evidence for each value is in
`docs/decisions.md`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

__all__ = ["NI4CConfig", "DataOptions", "NetworkOptions", "LyapunovOptions", "DesignOptions",
           "StageOptions", "RefineOptions", "OptimOptions", "FitRecord", "DECIDED", "STRUCTURAL",
           "PRESETS", "DEFAULT_PRESET", "option_names"]

AUTO = "auto"


@dataclass(frozen=True)
class DataOptions:
    """What the black box is asked, and where."""

    data: str = "derivatives"
    """"derivatives" (black-box ``f(x, u)`` and ``f(x, 0)``, the paper) or "transitions"
    (``env.reset(options={"state": x})`` then ``env.step(u)``; f estimated)."""
    obs_noise: float = 0.0
    """Std of Gaussian noise on observed next states (transitions only), relative to the
    training box half-width of each coordinate."""
    region: str = "train"
    """The box the data are drawn from and the networks normalise over ("train": the
    system's training region, the paper's box)."""
    near_eq_fraction: float = 0.0
    """Fraction drawn from `ni4c_learn.data.near_eq_box` (denser near x_eq; 0: the paper)."""
    near_eq_scale: float = 0.3
    """Size of the near-x_eq box relative to the largest V-balanced box."""
    near_eq_shape: str = "lyapunov"
    """"lyapunov" (every error coordinate adds alike to V at the box's corner) or "scaled"
    (the sampling box shrunk around x_eq by ``near_eq_scale``)."""
    roa_box_fraction: float = 0.0
    """Fraction drawn uniform in the ROA box, where the controller is judged."""
    x_box_fraction: float = 0.0
    """Fraction drawn uniform over X with whole turns of the angles
    (`ni4c_learn.data.full_state_box`), where swings through the hanging position go."""

    def __post_init__(self) -> None:
        _one_of("data", self.data, ("derivatives", "transitions"))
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
        if not 0.0 < self.near_eq_scale <= 1.0:
            raise ValueError(f"near_eq_scale must be in (0, 1], got {self.near_eq_scale}")
        if self.obs_noise < 0:
            raise ValueError(f"obs_noise must be >= 0, got {self.obs_noise}")


@dataclass(frozen=True)
class NetworkOptions:
    """The three MLPs (ĝ, NN_P, π) and f̂₀."""

    hidden: int = 64
    """Width of every hidden layer (paper: 64)."""
    depth: int = 3
    """Hidden layers per MLP (paper: 3)."""
    dropout: float = 0.0
    """Dropout probability in all nets (0.2 for MC dropout, paper sec. IV-C)."""
    p_rank: int | None = None
    """Rows of A in ``P = AᵀA + B − Bᵀ`` (None: the number of error coordinates)."""
    p_precondition: str = "none"
    """A fixed diagonal D in ``P = D(ÃᵀÃ + B̃ − B̃ᵀ)D`` (still Theorem 1's form): "balanced"
    (``D_i = sqrt(s_i / (2 Q_ii h_i))``, s_i the row's spread in the data, h_i the box
    half-width) or "none" (the paper)."""
    eps: float = 1e-9
    """Guard of ``‖∇V‖²`` in Theorem 1's correction (active only within ``‖e‖ < √eps``)."""

    def __post_init__(self) -> None:
        _one_of("p_precondition", self.p_precondition, ("balanced", "none"))
        for name in ("hidden", "depth"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.eps <= 0:
            raise ValueError(f"eps must be > 0, got {self.eps}")


@dataclass(frozen=True)
class LyapunovOptions:
    """The learner's V and its decay rate α."""

    lyapunov: str = "system"
    """"system" (V = eᵀQe with ``Q`` or the system's Q: the paper), "riccati" (Q = the
    Riccati solution of the black-box LQR design scaled to the system Q's trace; α half V's
    decay rate along that loop) or "neural" (a convex neural V around that quadratic,
    `ni4c_learn.lyapunov.ConvexV`, trained in stage 2)."""
    lyapunov_trained: bool = False
    """Train the quadratic V's factor jointly with NN_P and π in stage 2."""
    Q: list | None = None
    """V's weight over the error coordinates (None: the system's or the Riccati choice)."""
    alpha: float | None = None
    """V's decay rate in f_s (None: the system's, or the design's choice)."""

    def __post_init__(self) -> None:
        _one_of("lyapunov", self.lyapunov, ("system", "riccati", "neural"))
        if self.alpha is not None and not self.alpha > 0:
            raise ValueError(f"alpha must be > 0, got {self.alpha}")
        if self.Q is not None:
            import numpy as np

            object.__setattr__(self, "Q", np.asarray(self.Q, dtype=np.float64).tolist())


@dataclass(frozen=True)
class DesignOptions:
    """The policy's seed: the black-box LQR design and its choice on the learned plant."""

    policy: str = "mlp"
    """"mlp" (π a bounded MLP: the paper) or "lqr" (π's linear part the black-box LQR gain
    and a gated MLP the rest, `ni4c_learn.policy.BoundedPolicy`)."""
    gain_choice: str = "region"
    """"region" (r of the largest saturation-free Riccati ellipsoid in the training box) or
    "model" (the design with the largest ROA on the learned plant after stage 1, adding the
    drift net f̂₀; with ``policy="lqr"``)."""
    feedforward: bool = True
    """With ``policy="lqr"`` on a tracking task: a phase feed-forward table from the black box
    (`ni4c_learn.judge.linearize.feedforward_table`) replaces ``u_eq`` in π."""
    gain_r: float | None = None
    """The design's input weight given by hand (overrides ``gain_choice``)."""
    gain_q: list | None = None
    """The design's state-cost weights given by hand, one per error coordinate (``D Q D``,
    ``D = diag(√gain_q)``); needs ``gain_r``."""
    design_search: int | str = 0
    """Designs drawn on the learned plant besides the r grid (a cross-entropy search,
    `ni4c_learn.design_search.choose_design`); 0: the grid only; "auto": one per 50 training
    samples, at most 192, times ``(d/5)²`` for ``d = ne + 1 > 5`` design parameters."""
    select_starts: int | str = AUTO
    """ROA-box starts of each comparison on the learned plant (twice as many for the policy
    comparisons after stage 2); "auto": one per 30 training samples, between 20 and 300."""
    select_horizon: float = 10.0
    """Seconds simulated per start in those comparisons."""

    def __post_init__(self) -> None:
        _one_of("policy", self.policy, ("mlp", "lqr"))
        _one_of("gain_choice", self.gain_choice, ("region", "model"))
        if self.gain_r is not None and not self.gain_r > 0:
            raise ValueError(f"gain_r must be > 0, got {self.gain_r}")
        if self.gain_q is not None:
            if self.gain_r is None:
                raise ValueError("gain_q needs gain_r (the design's input weight)")
            object.__setattr__(self, "gain_q", [float(w) for w in self.gain_q])
            if not all(w > 0 and math.isfinite(w) for w in self.gain_q):
                raise ValueError(f"gain_q must be finite weights > 0, got {self.gain_q}")
        _count_or_auto("design_search", self.design_search, 0)
        _count_or_auto("select_starts", self.select_starts, 1)
        if not self.select_horizon > 0:
            raise ValueError(f"select_horizon must be > 0, got {self.select_horizon}")


@dataclass(frozen=True)
class StageOptions:
    """The two training stages: eq. 7's and eq. 11's losses and their epochs."""

    epochs: int = 300
    """Epochs per stage (paper: 300)."""
    epochs_stage2: int | str = AUTO
    """Epochs of stage 2 ("auto": ``epochs``)."""
    weighting: str = "none"
    """Stage-2 residual weighting: "none" (plain eq. 11, the paper) or "lyapunov"
    (residual² · (1 + c) / (V(x)/mean V + c)); only the loss changes, never f_s."""
    weight_c: float = 0.05
    """Offset c of the weighting (relative to the data's mean V)."""
    normalise_residual: bool = True
    """Divide each stage-2 residual row by its spread in the data (floored)."""
    scale_floor: float = 1e-3
    """Floor of every per-row output scale, relative to the largest row's."""

    def __post_init__(self) -> None:
        _one_of("weighting", self.weighting, ("none", "lyapunov"))
        if int(self.epochs) < 1:
            raise ValueError(f"epochs must be >= 1, got {self.epochs}")
        _count_or_auto("epochs_stage2", self.epochs_stage2, 1)


@dataclass(frozen=True)
class RefineOptions:
    """What refines π after stage 2 on the learned plant (`ni4c_learn.refine`), in order."""

    swing_steps: int | str = 0
    """Optimiser steps of the swing stage (`ni4c_learn.swing`); 0: off; "auto": one per 25
    training samples, at most 120."""
    safety_filter: float = 0.0
    """Seconds a predictive safety filter looks ahead on the learned plant
    (`ni4c_learn.shield`); 0: off."""

    def __post_init__(self) -> None:
        _count_or_auto("swing_steps", self.swing_steps, 0)
        if not (math.isfinite(self.safety_filter) and self.safety_filter >= 0):
            raise ValueError(f"safety_filter must be >= 0 seconds, got {self.safety_filter}")


@dataclass(frozen=True)
class OptimOptions:
    """Adam and its schedule, for both stages."""

    batch_size: int = 32
    """Mini-batch size (paper: 32)."""
    lr: float = 1e-3
    """Initial learning rate (paper: 1e-3)."""
    lr_decay: float = 0.99
    """Per-epoch factor of the learning rate (paper: 0.99)."""
    lr_min: float = 1e-4
    """Learning-rate floor (the authors' code: 1e-4)."""
    weight_decay: float = 0.0
    """L2 weight decay of stage 1 (the authors' code: 3e-7)."""

    def __post_init__(self) -> None:
        if int(self.batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if not (self.lr > 0 and 0 < self.lr_decay <= 1):
            raise ValueError(
                f"lr must be > 0 and lr_decay in (0, 1], got {self.lr}, {self.lr_decay}")


GROUPS: dict[str, type] = {"data": DataOptions, "networks": NetworkOptions,
                           "lyapunov": LyapunovOptions, "design": DesignOptions,
                           "stages": StageOptions, "refine": RefineOptions,
                           "optim": OptimOptions}
_GROUP_OF = {f.name: g for g, cls in GROUPS.items() for f in dataclasses.fields(cls)}
# the options that fix a saved model's networks (a fit may not change them)
STRUCTURAL = frozenset({*(f.name for f in dataclasses.fields(NetworkOptions)),
                        *(f.name for f in dataclasses.fields(LyapunovOptions)),
                        "policy", "gain_choice", "feedforward", "gain_r", "gain_q", "region",
                        "safety_filter"})


@dataclass(frozen=True)
class NI4CConfig:
    """Every NI4C option, one frozen group per capability (see the module docstring)."""

    data: DataOptions = field(default_factory=DataOptions)
    networks: NetworkOptions = field(default_factory=NetworkOptions)
    lyapunov: LyapunovOptions = field(default_factory=LyapunovOptions)
    design: DesignOptions = field(default_factory=DesignOptions)
    stages: StageOptions = field(default_factory=StageOptions)
    refine: RefineOptions = field(default_factory=RefineOptions)
    optim: OptimOptions = field(default_factory=OptimOptions)

    @classmethod
    def from_options(cls, preset: str | None = None, **options: Any) -> NI4CConfig:
        """The config of ``preset`` (default `DEFAULT_PRESET`) with ``options`` on top."""
        name = DEFAULT_PRESET if preset is None else preset
        if name not in PRESETS:
            raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {name!r}")
        return cls().replace(**{**PRESETS[name], **options})

    def replace(self, **options: Any) -> NI4CConfig:
        """A copy with these options (flat names) changed; unknown names raise."""
        unknown = sorted(set(options) - set(_GROUP_OF))
        if unknown:
            raise ValueError(f"unknown NI4C options {unknown}; expected one of "
                             f"{sorted(_GROUP_OF)}")
        groups: dict[str, dict[str, Any]] = {}
        for k, v in options.items():
            if v is None and k in _AUTO_OK:
                v = AUTO  # None is read as "auto" where that exists
            groups.setdefault(_GROUP_OF[k], {})[k] = v
        return dataclasses.replace(self, **{g: dataclasses.replace(getattr(self, g), **kv)
                                            for g, kv in groups.items()})

    def flat(self) -> dict[str, Any]:
        """Every option by its flat name."""
        return {k: v for g in GROUPS for k, v in dataclasses.asdict(getattr(self, g)).items()}

    def structural(self) -> dict[str, Any]:
        """The options that fix a saved model's networks (`STRUCTURAL`)."""
        return {k: v for k, v in self.flat().items() if k in STRUCTURAL}

    def non_structural(self) -> dict[str, Any]:
        """The other options: those a fit may be given for itself."""
        return {k: v for k, v in self.flat().items() if k not in STRUCTURAL}

    # the values "auto" stands for, at a data budget of n_data training samples
    def starts_for(self, n_data: int) -> int:
        s = self.design.select_starts
        return int(min(300, max(20, n_data // 30))) if s == AUTO else int(s)

    def search_for(self, n_data: int, n_error: int = 4) -> int:
        s = self.design.design_search
        if s != AUTO:
            return int(s)
        per_dimension = max(1.0, ((int(n_error) + 1) / 5.0) ** 2)
        return int(round(min(192, n_data // 50) * per_dimension))

    def swing_for(self, n_data: int) -> int:
        s = self.refine.swing_steps
        return int(min(120, int(n_data) // 25)) if s == AUTO else int(s)

    def stage2_epochs(self) -> int:
        e = self.stages.epochs_stage2
        return int(self.stages.epochs) if e == AUTO else int(e)


_AUTO_OK = {"design_search", "select_starts", "epochs_stage2", "swing_steps"}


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


# the options whose value a fit decides (given by hand, the fit keeps them)
DECIDED = ("Q", "alpha", "gain_r", "gain_q", "safety_filter")

_NEAR_EQ = {"weighting": "lyapunov", "near_eq_fraction": 0.2, "near_eq_shape": "lyapunov",
            "near_eq_scale": 0.3, "p_precondition": "balanced"}
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "near-eq": _NEAR_EQ,
    "seeded": {**_NEAR_EQ, "lyapunov": "riccati", "policy": "lqr", "gain_choice": "model",
               "design_search": AUTO, "roa_box_fraction": 0.3, "x_box_fraction": 0.3,
               "swing_steps": AUTO, "safety_filter": 0.1, "batch_size": 128, "epochs": 100},
}
DEFAULT_PRESET = "seeded"


def option_names() -> set[str]:
    """Every option ``NI4C(env, **options)`` accepts."""
    return set(_GROUP_OF)


def _one_of(name: str, value: Any, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {allowed}, got {value!r}")


def _count_or_auto(name: str, value: Any, least: int) -> None:
    if value == AUTO:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value \
            or int(value) < least:
        raise ValueError(f"{name} must be an integer >= {least} or 'auto', got {value!r}")
