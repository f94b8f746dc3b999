"""`ControlSystem`: everything a learner may know about a plant, in one place.

A system's bounds, regions, Lyapunov weights ``Q`` and decay rate ``alpha`` live here and
nowhere else: environments, learners, baselines and the ROA estimator all read them from the
system description.
"""

from __future__ import annotations

import math
import numbers
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["ControlSystem", "EquilibriumWarning", "as_batch", "wrap_angles", "wrap_to_pi",
           "rk4_step"]

VectorField = Callable[[np.ndarray, np.ndarray], np.ndarray]

# |f(x_eq, u_eq)| above this fraction of the largest |f| seen at construction warns
EQUILIBRIUM_RTOL = 1e-6
N_PROBE_RANDOM = 4  # random train-region states in the construction-time probe of f


class EquilibriumWarning(UserWarning):
    """``f(x_eq, u_eq)`` is not ~0: the state to stabilise is not an equilibrium."""


def _positive_number(value: Any, name: str, unit: str = "") -> float:
    """``value`` as a positive finite float; anything else (a string, None, an array) raises."""
    is_number = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "fiu":
        is_number = True
    if not is_number or not (np.isfinite(value) and value > 0):
        raise ValueError(
            f"{name} must be a positive finite number{unit}, got {value!r} ({type(value).__name__})"
        )
    return float(value)


def _dimension(value: Any, name: str) -> int:
    """``value`` as an integer >= 1 (an integral float such as 2.0 included); anything else, a
    fraction such as 2.7, a bool or a string, raises a ValueError naming ``name``."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "fiu":
        ok, value = True, value.item()
    if not ok or not (np.isfinite(value) and float(value).is_integer() and value >= 1):
        raise ValueError(f"{name} must be an integer >= 1, got {value!r} ({type(value).__name__})")
    return int(value)


def _as_array(value: Any, name: str, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.array(value, dtype=np.float64)
    if arr.ndim == 0 and len(shape) == 1:
        arr = np.full(shape, float(arr))
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    return arr


def _as_box(value: Any, name: str, dim: int) -> np.ndarray:
    """A box as a (2, dim) array of [low, high] rows, low <= high."""
    box = np.array(value, dtype=np.float64)
    if box.shape != (2, dim):
        raise ValueError(f"{name} must be a (2, {dim}) array of [low, high], got shape {box.shape}")
    if np.isnan(box).any() or np.any(box[0] > box[1]):
        raise ValueError(f"{name} must satisfy low <= high in every coordinate, got {box.tolist()}")
    return box


def as_batch(x: Any, dim: int, name: str = "x") -> tuple[np.ndarray, bool]:
    """Validate ``x`` as a (B, dim) float64 batch; return it and whether it was a single vector.

    Raises
    ------
    ValueError
        If the last axis is not ``dim``, the array has more than two axes, or it holds NaN/inf.
    """
    arr = np.asarray(x, dtype=np.float64)
    single = arr.ndim == 1
    if single:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"{name} must have shape ({dim},) or (B, {dim}), got {np.shape(x)}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf")
    return arr, single


def wrap_to_pi(a):
    """``(a + π) mod 2π − π`` elementwise, for numpy arrays and torch tensors alike (the
    project's one angle wrap; `wrap_angles` applies it to a state's angle columns)."""
    if isinstance(a, np.ndarray) or np.isscalar(a):
        return (a + np.pi) % (2.0 * np.pi) - np.pi
    import torch

    return torch.remainder(a + math.pi, 2.0 * math.pi) - math.pi


def wrap_angles(x, angle_indices: Sequence[int]):
    """Wrap the given columns of a (B, nx) state batch to [-pi, pi); returns the batch.

    A numpy array is changed in place and its in-range values are left bit-exact; a torch
    tensor is returned as a new tensor with every angle value wrapped (differentiable)."""
    if not len(angle_indices):
        return x
    idx = list(angle_indices)
    if not isinstance(x, np.ndarray):
        import torch

        return x.index_copy(1, torch.as_tensor(idx), wrap_to_pi(x[:, idx]))
    ang = x[:, idx]
    outside = (ang < -np.pi) | (ang >= np.pi)
    if outside.any():  # leave in-range values bit-exact
        x[:, idx] = np.where(outside, wrap_to_pi(ang), ang)
    return x


def rk4_step(f: VectorField, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """One classical Runge-Kutta step of ``dx/dt = f(x, u)`` with ``u`` held (zero-order hold)."""
    k1 = f(x, u)
    k2 = f(x + (0.5 * dt) * k1, u)
    k3 = f(x + (0.5 * dt) * k2, u)
    k4 = f(x + dt * k3, u)
    return x + (dt / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)


@dataclass
class ControlSystem:
    """Description of a controlled plant ``dx/dt = f(x, u)``: all a learner may know.

    Parameters
    ----------
    name : str
        Human-readable name (also used in file names).
    state_dim, action_dim : int
        ``nx`` and ``nu``.
    dt : float
        Control period in seconds (the action is held over it; one env step).
    f : callable
        Batched vector field ``f(x, u) -> dx/dt`` with shapes ``(B, nx), (B, nu) -> (B, nx)``.
        It receives validated float64 2-D arrays; `ControlSystem.dynamics` adds validation and
        single-vector support on top.
    x_eq, u_eq : array_like
        The equilibrium to stabilise, ``f(x_eq, u_eq) = 0``. Default zeros.
    u_low, u_high : array_like
        The actuator bound (physical units). One bound everywhere: data, policy, plant.
    state_bounds : array_like, shape (2, nx)
        The admissible set X as ``[low, high]`` rows. A state outside it is a failure; angle
        coordinates are exempt (after wrapping they are always inside [-pi, pi)).
    angle_indices : sequence of int
        Coordinates wrapped to [-pi, pi) after every step.
    train_region : array_like, shape (2, nx)
        Box that training data are sampled from (the paper's sampling box).
    roa_region : array_like, shape (2, nx), optional
        Box that ROA starts are drawn from. Default: X (``state_bounds``).
    Q : array_like
        Positive-definite Lyapunov weight of ``V = e^T Q e`` over the error coordinates
        ``e = (x - x_eq)[error_indices]``.
    alpha : float, optional
        Exponential decay rate of V in the stable hypothesis (Theorem 1), > 0. None (the
        default): the plant prescribes none and a learner chooses one (NI4C derives it from a
        black-box linearisation, see `ni4c_learn.design`).
    error_indices : sequence of int, optional
        Coordinates V and Q weigh. Default: all. The remaining coordinates are exogenous (for
        example a reference phase in a tracking task): policies see them, V ignores them.
    R : array_like, optional
        Input weight of the RL reward ``-(e^T Q e + du^T R du) dt`` (``du = u - u_eq``). Default:
        ``diag(1e-3 / ubar_i^2)`` with ``ubar = (u_high - u_low) / 2``, so a full-scale input
        costs 1e-3 per second: small next to the state cost. NI4C ignores it.
    state_names, action_names : sequence of str, optional
        Labels for tables and plots.
    params : dict
        Physical constants, for documentation and tests only. Learners must not read them.
    roa_exempt : mapping of str to sequence of int, optional
        Named variants of the ROA rule's convergence test (`ni4c_learn.judge.roa.estimate_roa`'s
        ``exempt``): each name lists the error coordinates left out of the energy
        ``V = e^T Q e`` the test averages (their error is taken as 0, i.e. ``e_S^T Q_SS e_S``
        over the kept set S). The failure tests (leaving X, non-finite) are unchanged. The
        cart-pole names ``"pole_only"`` = (x, v): the pole must converge, the cart may drift
        inside its track. Default: none.

    Raises
    ------
    ValueError
        At construction, for any inconsistent description: besides the shapes and bounds of the
        parameters, ``f`` is evaluated once on a small probe batch (``x_eq`` with ``u_eq``,
        ``u_low`` and ``u_high``; the corners, centre and a few seeded random states of
        ``train_region`` with those inputs) and must return a finite ``(B, nx)`` array;
        ``train_region`` and ``roa_region`` must lie inside X (angle coordinates are exempt
        from X, but clamping them to [-pi, pi] must not leave an empty interval).
        The probe calls ``f`` directly: it is not a black-box query of any env.

    Warns
    -----
    EquilibriumWarning
        When ``|f(x_eq, u_eq)|`` over the error coordinates exceeds ``1e-6`` times the largest
        ``|f|`` of the probe batch. Checked only when every coordinate is an error coordinate:
        with exogenous coordinates (a reference phase) ``x_eq`` is a point of a trajectory, not
        an equilibrium.
    """

    name: str
    state_dim: int
    action_dim: int
    dt: float
    f: VectorField
    state_bounds: Any
    train_region: Any
    Q: Any
    u_low: Any
    u_high: Any
    alpha: float | None = None
    x_eq: Any = None
    u_eq: Any = None
    angle_indices: Sequence[int] = ()
    roa_region: Any = None
    error_indices: Sequence[int] | None = None
    R: Any = None
    state_names: Sequence[str] | None = None
    action_names: Sequence[str] | None = None
    params: dict = field(default_factory=dict)
    roa_exempt: Mapping[str, Sequence[int]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        nx = _dimension(self.state_dim, "state_dim")
        nu = _dimension(self.action_dim, "action_dim")
        self.state_dim, self.action_dim = nx, nu
        if not callable(self.f):
            raise ValueError("f must be callable as f(x, u) -> dx/dt")
        self.dt = _positive_number(self.dt, "dt", " of seconds")
        self.x_eq = _as_array(np.zeros(nx) if self.x_eq is None else self.x_eq, "x_eq", (nx,))
        self.u_eq = _as_array(np.zeros(nu) if self.u_eq is None else self.u_eq, "u_eq", (nu,))
        self.u_low = _as_array(self.u_low, "u_low", (nu,))
        self.u_high = _as_array(self.u_high, "u_high", (nu,))
        for name in ("x_eq", "u_eq"):
            if not np.isfinite(getattr(self, name)).all():
                raise ValueError(f"{name} must be finite, got {getattr(self, name).tolist()}")
        if not (np.isfinite(self.u_low).all() and np.isfinite(self.u_high).all()):
            raise ValueError("u_low and u_high must be finite (a bounded actuator)")
        if np.any(self.u_low >= self.u_high):
            raise ValueError(f"u_low < u_high required, got {self.u_low} and {self.u_high}")
        if np.any(self.u_eq < self.u_low) or np.any(self.u_eq > self.u_high):
            raise ValueError(f"u_eq={self.u_eq} must lie inside [u_low, u_high]")

        self.angle_indices = tuple(int(i) for i in self.angle_indices)
        if any(not 0 <= i < nx for i in self.angle_indices):
            raise ValueError(f"angle_indices must lie in [0, {nx}), got {self.angle_indices}")
        self.state_bounds = _as_box(self.state_bounds, "state_bounds", nx)
        self.train_region = _as_box(self.train_region, "train_region", nx)
        self.roa_region = _as_box(
            self.state_bounds if self.roa_region is None else self.roa_region, "roa_region", nx
        )
        for name in ("state_bounds", "train_region", "roa_region"):
            box = getattr(self, name)
            for i in self.angle_indices:
                lo, hi = box[0, i], box[1, i]
                box[0, i] = max(lo, -np.pi)
                box[1, i] = min(hi, np.pi)
                if box[0, i] > box[1, i]:
                    raise ValueError(
                        f"{name}[:, {i}] = [{lo}, {hi}] on angle coordinate {i} lies outside "
                        f"[-pi, pi]: clamping it leaves an empty interval; give the angle "
                        f"range within [-pi, pi]"
                    )
            if name != "state_bounds" and not np.isfinite(box).all():
                raise ValueError(f"{name} must be finite (it is sampled from)")
        for name in ("train_region", "roa_region"):
            self._check_inside_X(name)
        self._check_x_eq_inside_X()

        err = tuple(range(nx)) if self.error_indices is None else self.error_indices
        self.error_indices = tuple(int(i) for i in err)
        if not self.error_indices or any(not 0 <= i < nx for i in self.error_indices):
            raise ValueError(f"error_indices must be non-empty and lie in [0, {nx})")
        ne = len(self.error_indices)
        self.Q = self._check_pd(self.Q, "Q", ne)
        if self.alpha is not None:
            self.alpha = _positive_number(self.alpha, "alpha", " (decay rate of V)")
        if self.R is None:
            ubar = 0.5 * (self.u_high - self.u_low)
            self.R = np.diag(1e-3 / ubar**2)
        self.R = self._check_pd(self.R, "R", nu)

        self.roa_exempt = self._check_exempt(self.roa_exempt)
        self.state_names = tuple(self.state_names or (f"x{i}" for i in range(nx)))
        self.action_names = tuple(self.action_names or (f"u{i}" for i in range(nu)))
        if len(self.state_names) != nx or len(self.action_names) != nu:
            raise ValueError("state_names/action_names must have state_dim/action_dim entries")
        self._probe_f()

    def _check_inside_X(self, name: str) -> None:
        """``name`` (a region) must lie inside ``state_bounds``; angle coordinates are exempt."""
        box, (low, high) = getattr(self, name), self.state_bounds
        for i in range(self.state_dim):
            if i in self.angle_indices:
                continue
            if box[0, i] < low[i] or box[1, i] > high[i]:
                raise ValueError(
                    f"{name}[:, {i}] = [{box[0, i]}, {box[1, i]}] ({self._coord_name(i)})"
                    f" must lie inside X = state_bounds[:, {i}] = [{low[i]}, {high[i]}]"
                )

    def _check_x_eq_inside_X(self) -> None:
        """``x_eq`` must lie in X (``state_bounds``); angle coordinates are exempt (wrapped)."""
        low, high = self.state_bounds
        for i in range(self.state_dim):
            if i not in self.angle_indices and not low[i] <= self.x_eq[i] <= high[i]:
                raise ValueError(
                    f"x_eq[{i}] = {self.x_eq[i]} ({self._coord_name(i)}) must lie inside X = "
                    f"state_bounds[:, {i}] = [{low[i]}, {high[i]}]: the state to stabilise "
                    f"would be a failure"
                )

    def _coord_name(self, i: int) -> str:
        """The name of state coordinate ``i`` if one was given, else ``"x<i>"``."""
        names = self.state_names
        return str(names[i]) if names is not None and len(names) > i else f"x{i}"

    def _probe_f(self) -> None:
        """Evaluate ``f`` once on a small batch: shape ``(B, nx)``, finite; warn off-equilibrium.

        The batch: ``x_eq`` with ``u_eq``, ``u_low`` and ``u_high``; the low and high corners, the
        centre and `N_PROBE_RANDOM` seeded random states of ``train_region``, with those inputs
        in turn. ``f`` is called directly (not through an env): no black-box query is counted.
        """
        nx = self.state_dim
        lo, hi = self.train_region
        rng = np.random.default_rng(0)
        train = np.vstack([lo, hi, 0.5 * (lo + hi), rng.uniform(lo, hi, size=(N_PROBE_RANDOM, nx))])
        x = np.vstack([np.repeat(self.x_eq[None, :], 3, axis=0), train])
        us = np.stack([self.u_eq, self.u_low, self.u_high])
        u = us[np.arange(len(x)) % 3]
        where = (
            ["x_eq"] * 3
            + ["train_region low corner", "train_region high corner", "train_region centre"]
            + ["train_region sample"] * N_PROBE_RANDOM
        )
        try:
            out = self.f(x.copy(), u.copy())
        except Exception as exc:
            raise ValueError(
                f"{self.name}: f(x, u) raised {type(exc).__name__} on the construction-time "
                f"probe batch x of shape {x.shape}, u of shape {u.shape}: {exc}"
            ) from exc
        try:
            out = np.asarray(out, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"{self.name}: f(x, u) must return a float array of shape (B, nx) = "
                f"({len(x)}, {nx}), got {type(out).__name__} ({exc})"
            ) from exc
        if out.shape != (len(x), nx):
            raise ValueError(
                f"{self.name}: f(x, u) must return shape (B, nx) = ({len(x)}, {nx}) for x of "
                f"shape {x.shape} and u of shape {u.shape}, got {out.shape}"
            )
        bad = ~np.isfinite(out).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"{self.name}: f(x, u) returned a non-finite value at x={x[i].tolist()} "
                f"({where[i]}), u={u[i].tolist()}: {out[i].tolist()}; f must be finite on "
                f"train_region x [u_low, u_high]"
            )
        if len(self.error_indices) == nx:  # no exogenous coordinates: x_eq is an equilibrium
            err = list(self.error_indices)
            at_eq = float(np.linalg.norm(out[0, err]))
            scale = float(np.linalg.norm(out[:, err], axis=1).max())
            if at_eq > EQUILIBRIUM_RTOL * scale:
                warnings.warn(
                    f"{self.name}: |f(x_eq, u_eq)| = {at_eq:.3g} is not ~0 (the largest |f| of "
                    f"the construction-time probe is {scale:.3g}): x_eq={self.x_eq.tolist()}, "
                    f"u_eq={self.u_eq.tolist()} is not an equilibrium; f(x_eq, u_eq) = "
                    f"{out[0].tolist()}",
                    EquilibriumWarning,
                    stacklevel=4,
                )

    def _check_exempt(self, sets: Any) -> dict[str, tuple[int, ...]]:
        """``roa_exempt`` as ``{name: sorted tuple of error coordinates}``; at least one error
        coordinate must stay in the convergence test of every variant."""
        out: dict[str, tuple[int, ...]] = {}
        for name, idx in dict(sets or {}).items():
            ids = tuple(sorted({int(i) for i in idx}))
            if not ids or any(i not in self.error_indices for i in ids):
                raise ValueError(f"roa_exempt[{name!r}] must list error coordinates "
                                 f"{self.error_indices}, got {idx!r}")
            if set(ids) >= set(self.error_indices):
                raise ValueError(f"roa_exempt[{name!r}] exempts every error coordinate: no "
                                 "convergence test would be left")
            out[str(name)] = ids
        return out

    @staticmethod
    def _check_pd(value: Any, name: str, dim: int) -> np.ndarray:
        mat = np.array(value, dtype=np.float64)
        if mat.ndim == 1:
            mat = np.diag(mat)
        if mat.shape != (dim, dim):
            raise ValueError(f"{name} must be ({dim}, {dim}) (or its diagonal), got {mat.shape}")
        if not np.isfinite(mat).all() or not np.allclose(mat, mat.T):
            raise ValueError(f"{name} must be a finite symmetric matrix")
        if np.linalg.eigvalsh(mat).min() <= 0:
            raise ValueError(
                f"{name} must be positive definite, eigenvalues {np.linalg.eigvalsh(mat)}"
            )
        return mat

    # ------------------------------------------------------------------ black-box helpers
    def dynamics(self, x: Any, u: Any) -> np.ndarray:
        """Validated ``f(x, u)``: accepts (nx,)/(nu,) or (B, nx)/(B, nu); NaN/inf raise."""
        xb, single = as_batch(x, self.state_dim, "x")
        ub, single_u = as_batch(u, self.action_dim, "u")
        if ub.shape[0] != xb.shape[0]:
            if ub.shape[0] == 1:
                ub = np.broadcast_to(ub, (xb.shape[0], self.action_dim))
            else:
                raise ValueError(
                    f"x and u batch sizes differ: x {xb.shape}, u {ub.shape} "
                    f"(expected u of shape ({xb.shape[0]}, {self.action_dim}) "
                    f"or ({self.action_dim},))"
                )
        out = self.checked_f(xb, ub)
        return out[0] if (single and single_u) else out

    def checked_f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``f(x, u)`` for a (B, nx) batch, its output's shape checked: ``f`` that returns
        anything but an array of ``x``'s shape (which numpy would broadcast into the state)
        raises a ValueError naming f and both shapes. One shape comparison per call; no
        validation of ``x`` and ``u``."""
        out = self.f(x, u)
        if getattr(out, "shape", None) != x.shape:
            got = "shape" if hasattr(out, "shape") else f"a {type(out).__name__} of shape"
            raise ValueError(
                f"{self.name}: f(x, u) returned {got} {np.shape(out)} for x of shape {x.shape} "
                f"and u of shape {np.shape(u)}; expected an array of shape {x.shape} (B, nx), "
                f"as at construction"
            )
        return out

    def step(self, x: np.ndarray, u: np.ndarray, dt: float | None = None) -> np.ndarray:
        """One RK4 step over ``dt`` (default ``self.dt``) of a (B, nx) batch, angles wrapped.

        ``u`` is held over the step. No validation of ``x`` and ``u``: callers pass clean 2-D
        float64 arrays; f's output shape is checked (`checked_f`).
        """
        x_next = rk4_step(self.checked_f, x, u, self.dt if dt is None else dt)
        return wrap_angles(x_next, self.angle_indices)

    def error(self, x: np.ndarray) -> np.ndarray:
        """Error coordinates ``(x - x_eq)[..., error_indices]`` (angles wrapped)."""
        e = np.asarray(x, dtype=np.float64) - self.x_eq
        idx = list(self.error_indices)
        e = e[..., idx]
        ang = [k for k, i in enumerate(self.error_indices) if i in self.angle_indices]
        if ang:
            e[..., ang] = wrap_to_pi(e[..., ang])
        return e

    def lyapunov(self, x: np.ndarray) -> np.ndarray:
        """``V(x) = e^T Q e`` for a (B, nx) batch (or one state)."""
        e = self.error(x)
        return np.einsum("...i,ij,...j->...", e, self.Q, e)

    def in_bounds(self, x: np.ndarray) -> np.ndarray:
        """Boolean (B,): state finite and inside X (angle coordinates exempt)."""
        x = np.atleast_2d(x)
        low, high = self.state_bounds
        inside = (x >= low) & (x <= high)
        if self.angle_indices:
            inside[:, list(self.angle_indices)] = True
        return inside.all(axis=1) & np.isfinite(x).all(axis=1)

    def bounded_box(self) -> tuple[list[int], np.ndarray, np.ndarray]:
        """``(indices, centres, half-widths)`` of X's bounded coordinates (angles exempt): the
        part of X a state can leave."""
        low, high = self.state_bounds
        idx = [i for i in range(self.state_dim)
               if i not in set(self.angle_indices) and np.isfinite(low[i]) and np.isfinite(high[i])]
        return idx, 0.5 * (low[idx] + high[idx]), 0.5 * (high[idx] - low[idx])

    def sample(self, rng: np.random.Generator, n: int, region: str = "train") -> np.ndarray:
        """``n`` states uniform in ``train_region`` ("train") or ``roa_region`` ("roa")."""
        box = self.region(region)
        return rng.uniform(box[0], box[1], size=(n, self.state_dim))

    def region(self, region: str) -> np.ndarray:
        """The (2, nx) box named ``"train"``, ``"roa"`` or ``"X"``."""
        boxes = {"train": self.train_region, "roa": self.roa_region, "X": self.state_bounds}
        if region not in boxes:
            raise ValueError(f"region must be one of {sorted(boxes)}, got {region!r}")
        return boxes[region]

    def clip_action(self, u: np.ndarray) -> np.ndarray:
        """Clip actions to ``[u_low, u_high]``."""
        return np.clip(u, self.u_low, self.u_high)

    def worst_step_cost(self) -> float:
        """Largest per-second running cost ``e^T Q e + du^T R du`` over X x U (box vertices).

        A quadratic form with PSD weight is convex, so its maximum over a box is at a vertex.
        For coordinates with no finite bound the worst is taken at the train region's edge x 10.
        """
        low, high = self.state_bounds.copy()
        for i in range(self.state_dim):
            if i in self.angle_indices:
                low[i], high[i] = self.x_eq[i] - np.pi, self.x_eq[i] + np.pi
            elif not (np.isfinite(low[i]) and np.isfinite(high[i])):
                span = 10.0 * np.abs(self.train_region[:, i] - self.x_eq[i]).max()
                low[i], high[i] = self.x_eq[i] - span, self.x_eq[i] + span
        ext_e = np.maximum(np.abs(low - self.x_eq), np.abs(high - self.x_eq))[
            list(self.error_indices)
        ]
        ext_u = np.maximum(np.abs(self.u_low - self.u_eq), np.abs(self.u_high - self.u_eq))
        return _max_quadratic_on_box(self.Q, ext_e) + _max_quadratic_on_box(self.R, ext_u)


def _max_quadratic_on_box(M: np.ndarray, half_width: np.ndarray) -> float:
    """max of v^T M v over |v_i| <= half_width_i (PSD M): at a vertex; exact for dim <= 12."""
    dim = len(half_width)
    if np.allclose(M, np.diag(np.diag(M))):
        return float(np.sum(np.diag(M) * half_width**2))
    if dim > 12:  # bound by the spectral norm: still an upper bound, never below the max
        return float(np.linalg.eigvalsh(M).max() * np.sum(half_width**2))
    signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * dim)).reshape(dim, -1).T
    v = signs * half_width
    return float(np.einsum("ki,ij,kj->k", v, M, v).max())
