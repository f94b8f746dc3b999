"""`ROAResult`, what `ni4c_learn.judge.roa.estimate_roa` returns, and its Wilson interval."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ni4c_learn.io import to_jsonable
from ni4c_learn.judge.rollout import FAIL_REASONS

__all__ = ["ROAResult", "wilson_interval"]


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval for ``k`` successes out of ``n`` trials (default 95%).

    Returns ``(nan, nan)`` when ``n == 0``.
    """
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    z2 = z * z
    denom = 1.0 + z2 / n
    center = (p + z2 / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1.0 - p) / n + z2 / (4.0 * n * n))
    return (max(0.0, center - half), min(1.0, center + half))


@dataclass
class ROAResult:
    """Outcome of `estimate_roa`.

    Attributes
    ----------
    fraction : float
        Fraction of starts that succeed.
    ci95 : tuple of float
        Wilson 95% interval of ``fraction``.
    success : numpy.ndarray of bool, shape (N,)
    x0 : numpy.ndarray, shape (N, nx)
        The starts.
    fail_reason : numpy.ndarray of str, shape (N,)
        ``""`` (success), ``"left_X"``, ``"non_finite"``, ``"non_finite_action"`` or
        ``"not_converged"``.
    steps_to_fail : numpy.ndarray of int, shape (N,)
        Step on which a start failed mid-run (1-based: the state after step k left X; 0 means the
        start itself was outside X or its first action was NaN); -1 if it never failed mid-run
        (successes and ``"not_converged"``).
    v_bar : numpy.ndarray, shape (N,)
        Final running-average energy (``nan`` for starts that failed mid-run).
    inside_train : numpy.ndarray of bool, shape (N,)
        Start lies in ``train_region``.
    fraction_inside_train, fraction_outside_train : float
        Success fraction among starts inside / outside ``train_region`` (``nan`` if none).
    ci95_inside_train, ci95_outside_train : tuple of float
    n_inside_train, n_outside_train : int
    n : int
        Number of starts.
    n_success : int
    horizon : float
        Simulated seconds (``n_steps * dt``).
    n_steps : int
    settings : dict
        The arguments that define the rule (thresholds, seed, region, slice, dt, ...).
    seconds : float
        Wall time of the estimate.
    grid_shape : tuple of int or None
        ``(gi, gj)`` for a slice grid, else None.
    v_bar_exempt : dict of str to numpy.ndarray
        Final V̄ (N,) under each ``also_exempt`` set (NaN where ``v_bar`` is NaN).
    exempt_sets : dict of str to tuple of int
        The coordinates each ``v_bar_exempt`` entry leaves out (``"full"``: the whole V).
    """

    fraction: float
    ci95: tuple[float, float]
    success: np.ndarray
    x0: np.ndarray
    fail_reason: np.ndarray
    steps_to_fail: np.ndarray
    v_bar: np.ndarray
    inside_train: np.ndarray
    fraction_inside_train: float
    ci95_inside_train: tuple[float, float]
    n_inside_train: int
    fraction_outside_train: float
    ci95_outside_train: tuple[float, float]
    n_outside_train: int
    n: int
    n_success: int
    horizon: float
    n_steps: int
    settings: dict = field(default_factory=dict)
    seconds: float = 0.0
    grid_shape: tuple[int, int] | None = None
    v_bar_exempt: dict = field(default_factory=dict)
    exempt_sets: dict = field(default_factory=dict)

    def judge(self, v_threshold: float | None = None, exempt: str | None = None) -> np.ndarray:
        """Re-judge the same trajectories: boolean (N,), a start succeeds if it never failed
        mid-run and its final V̄ (that of ``v_bar_exempt[exempt]`` if given) is <= the threshold.

        ``judge()`` equals ``success``; V̄ is the same whatever the threshold, so a looser
        threshold never loses a success of a stricter one.
        """
        thr = float(self.settings["v_threshold"] if v_threshold is None else v_threshold)
        if not (math.isfinite(thr) and thr > 0):
            raise ValueError(f"v_threshold must be > 0, got {v_threshold}")
        if exempt is None:
            v = self.v_bar
        elif exempt in self.v_bar_exempt:
            v = self.v_bar_exempt[exempt]
        else:
            raise ValueError(f"no V̄ kept for exempt set {exempt!r}; estimate_roa's also_exempt "
                             f"kept {sorted(self.v_bar_exempt)}")
        with np.errstate(invalid="ignore"):
            return np.isfinite(v) & (v <= thr)

    def fail_counts(self) -> dict[str, int]:
        """Number of starts per outcome (``"success"`` for ``""``)."""
        out = {}
        for reason in FAIL_REASONS:
            c = int(np.sum(self.fail_reason == reason))
            if c:
                out[reason or "success"] = c
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary (no per-start arrays; NaN becomes None)."""

        def num(v: float) -> float | None:
            return None if v is None or not math.isfinite(v) else float(v)

        def ci(c: tuple[float, float]) -> list[float | None]:
            return [num(c[0]), num(c[1])]

        return {
            "fraction": num(self.fraction),
            "ci95": ci(self.ci95),
            "n": int(self.n),
            "n_success": int(self.n_success),
            "fraction_inside_train": num(self.fraction_inside_train),
            "ci95_inside_train": ci(self.ci95_inside_train),
            "n_inside_train": int(self.n_inside_train),
            "fraction_outside_train": num(self.fraction_outside_train),
            "ci95_outside_train": ci(self.ci95_outside_train),
            "n_outside_train": int(self.n_outside_train),
            "fail_counts": self.fail_counts(),
            "horizon": float(self.horizon),
            "n_steps": int(self.n_steps),
            "grid_shape": None if self.grid_shape is None else list(self.grid_shape),
            "seconds": float(self.seconds),
            "settings": to_jsonable(self.settings),
        }
