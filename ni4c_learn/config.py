"""`NI4CConfig`: every NI4C hyper-parameter in one dataclass, saved with the model as JSON."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

__all__ = ["NI4CConfig"]


@dataclass
class NI4CConfig:
    """Hyper-parameters of NI4C. Defaults are the paper's (sec. IV-A) unless noted.

    Plant facts (Q, alpha, bounds, regions, x_eq, u_eq) are *not* repeated here: they are read from
    ``env.unwrapped.system``. ``Q`` and ``alpha`` may be overridden
    (``NI4C(env, Q=..., alpha=...)``);
    ``None`` means "the system's value".
    """

    hidden: int = 64
    """Width of every hidden layer of all three MLPs (paper: 64)."""
    depth: int = 3
    """Number of hidden layers of all three MLPs (paper: 3)."""
    p_rank: int | None = None
    """Rows ``l`` of A in ``P = AᵀA + B − Bᵀ``; None = number of error coordinates."""
    p_precondition: str = "balanced"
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

    data: str = "derivatives"
    """Data source: "derivatives" (black-box ``f(x, u)`` and ``f(x, 0)``, the paper) or
    "transitions" (only ``env.reset(options={"state": x})`` + ``env.step(u)``; f estimated)."""
    obs_noise: float = 0.0
    """Std of additive Gaussian noise on observed next states (``data="transitions"`` only),
    relative to the training box half-width of each coordinate."""
    region: str = "train"
    """Region the data are sampled from ("train" = ``system.train_region``, the paper's box)."""
    near_eq_fraction: float = 0.2
    """Fraction of the data drawn from `ni4c_learn.data.near_eq_box` (densifies samples near
    x_eq; 0 = the paper's uniform sampling). Part of the Hurwitz fix."""
    near_eq_scale: float = 0.3
    """Size of the near-x_eq box relative to the largest V-balanced box (see ``near_eq_shape``)."""
    near_eq_shape: str = "lyapunov"
    """"lyapunov": the V-balanced box (every error coordinate contributes equally to V at its
    corner, so coordinates with Q ~ 1e-4 dominate V there); "scaled": the sampling box shrunk
    around x_eq by ``near_eq_scale``."""

    weighting: str = "lyapunov"
    """Stage-2 residual weighting: "none" (plain eq. 11 MSE, the paper), "lyapunov"
    (residual² · (1 + c) / (V(x)/mean V + c)) or "distance" (the same with the squared distance
    to x_eq in box-normalised error coordinates instead of V, so coordinates with tiny Q weights
    count too). Relative errors near x_eq then matter; Theorem 1 stays intact since only the loss
    changes, never f_s. Part of the Hurwitz fix."""
    weight_c: float = 0.05
    """Offset c of the Lyapunov weighting (relative to the mean V of the data)."""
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
    threads: int | None = 1
    """``torch.set_num_threads`` during training (restored afterwards); None = leave torch's
    setting. Default 1: batch-32 steps are overhead-bound and intra-op threads only add
    synchronisation (30x slower on a busy 2-core machine)."""
    torchscript: bool = True
    """Run the hand-written training steps as TorchScript (~10% faster per batch-32 step than
    Python; same arithmetic up to float rounding); falls back to Python where TorchScript is
    unavailable."""
    progress: bool | None = None
    """tqdm bars: True / False, or None = only when stderr is a terminal."""
    tensorboard: str | None = None
    """Directory for TensorBoard logs (None: no logging)."""
    checkpoint_dir: str | None = None
    """Directory where the best weights so far are kept during training (None: memory only)."""

    extra: dict[str, Any] = field(default_factory=dict)
    """Free-form metadata stored with the model (env id, kwargs)."""

    def __post_init__(self) -> None:
        if self.data not in ("derivatives", "transitions"):
            raise ValueError(f"data must be 'derivatives' or 'transitions', got {self.data!r}")
        if self.p_precondition not in ("balanced", "none"):
            raise ValueError(
                f"p_precondition must be 'balanced' or 'none', got {self.p_precondition!r}"
            )
        if self.weighting not in ("none", "lyapunov", "distance"):
            raise ValueError(
                f"weighting must be 'none', 'lyapunov' or 'distance', got {self.weighting!r}"
            )
        if not 0.0 <= self.near_eq_fraction < 1.0:
            raise ValueError(f"near_eq_fraction must be in [0, 1), got {self.near_eq_fraction}")
        if self.near_eq_shape not in ("lyapunov", "scaled"):
            raise ValueError(
                f"near_eq_shape must be 'lyapunov' or 'scaled', got {self.near_eq_shape!r}"
            )
        if not 0.0 < self.near_eq_scale <= 1.0:
            raise ValueError(f"near_eq_scale must be in (0, 1], got {self.near_eq_scale}")
        for name in ("hidden", "depth", "epochs", "batch_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not (self.lr > 0 and 0 < self.lr_decay <= 1):
            raise ValueError(
                f"lr must be > 0 and lr_decay in (0, 1], got {self.lr}, {self.lr_decay}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.eps <= 0:
            raise ValueError(f"eps must be > 0, got {self.eps}")
        if self.obs_noise < 0:
            raise ValueError(f"obs_noise must be >= 0, got {self.obs_noise}")

    @classmethod
    def field_names(cls) -> set[str]:
        return {f.name for f in dataclasses.fields(cls)}

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NI4CConfig:
        unknown = set(d) - cls.field_names()
        if unknown:
            raise ValueError(f"unknown NI4C config keys {sorted(unknown)}")
        return cls(**d)
