"""``NLinkPendulum-v0``: n point masses on massless links, each link torqued, balanced upright.

The equations of motion are derived once per ``n`` with Kane's method
(:mod:`sympy.physics.mechanics`, symbolic masses, lengths, gravity and damping) and turned into
closed-form batched numpy code (:mod:`ni4c_envs._kane`, :mod:`ni4c_envs._codegen`)
that `PendulumDynamics` evaluates for one parameter set.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from typing import Any

import numpy as np

from ni4c_envs import _codegen
from ni4c_envs.env import PlantEnv, PlantVectorEnv
from ni4c_envs.system import ControlSystem

__all__ = [
    "make_n_link_pendulum_system",
    "default_Q",
    "NLinkPendulumEnv",
    "NLinkPendulumVectorEnv",
    "OMEGA_MAX",
    "MAX_LINKS",
    "PendulumDynamics",
]

OMEGA_MAX = 10.0  # |omega_i| <= 10 rad/s defines X
# Largest n: the symbolic (Kane) derivation grows fast with n. Measured on one busy 2-core
# machine: n = 4 about 1 s, 6 about 2 s, 8 about 6 s, 10 about 16 s, 12 about 27 s (n = 1000
# would never finish), so n <= 8 keeps ``gym.make`` under about 10 s.
MAX_LINKS = 8
TRAIN_THETA = np.pi / 3
TRAIN_OMEGA = 10.0 / 3


def default_Q(n: int) -> np.ndarray:
    """The Lyapunov weight ``Q`` used for ``n`` links (diagonal, over ``[theta.., omega..]``).

    * ``n = 2``: ``diag(0.60, 0.32, 0.045, 0.035)`` (the original NI4C code).
    * ``n = 3``: ``diag(0.50, 0.35, 0.20, 0.001, 0.001, 0.001)`` (the paper).
    * ``n = 1``: ``diag(0.60, 0.045)`` (the 2-link weights of the first link).
    * ``n >= 4``: angle weights decreasing linearly from 0.50 to 0.20 (the 3-link rule,
      ``linspace(0.5, 0.2, n)``), velocity weights 0.001.

    Parameters
    ----------
    n : int
        Number of links, ``>= 1``.

    Returns
    -------
    numpy.ndarray, shape (2n, 2n)
    """
    n = int(n)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if n == 1:
        diag = [0.60, 0.045]
    elif n == 2:
        diag = [0.60, 0.32, 0.045, 0.035]
    else:
        diag = [*np.linspace(0.5, 0.2, n), *([0.001] * n)]
    return np.diag(np.asarray(diag, dtype=np.float64))


def _per_link(value: Any, n: int, name: str, default: float) -> tuple[float, ...]:
    if value is None:
        vals = np.full(n, default, dtype=np.float64)
    else:
        arr = np.asarray(value, dtype=np.float64)
        if arr.ndim == 0:
            arr = np.full(n, float(arr))
        if arr.shape != (n,):
            raise ValueError(f"{name} must be a float or a sequence of n={n} floats, got {value!r}")
        vals = arr
    if not (np.isfinite(vals).all() and (vals > 0).all()):
        raise ValueError(f"{name} must be finite and > 0, got {vals.tolist()}")
    return tuple(float(v) for v in vals)


def _finite(value: Any, name: str, *, positive: bool = False, nonneg: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {value!r}") from None
    if not np.isfinite(v) or (positive and v <= 0) or (nonneg and v < 0):
        kind = "> 0" if positive else ">= 0" if nonneg else "finite"
        raise ValueError(f"{name} must be finite and {kind}, got {value!r}")
    return v


class PendulumDynamics:
    """Batched vector field of the n-link pendulum for one parameter set.

    State ``x = [theta_1..theta_n, omega_1..omega_n]`` with ``theta = q - pi`` (0 = upright),
    ``omega = qdot``; input ``u = tau`` (generalized forces). Calls with a single state use
    plain float arithmetic; batches run the generated straight-line kernel in a workspace
    that is kept between calls of the same batch size (one per thread).

    Parameters
    ----------
    n : int
    masses, lengths : sequence of float
    g, damping : float
    """

    def __init__(
        self,
        n: int,
        masses: Sequence[float],
        lengths: Sequence[float],
        g: float,
        damping: float,
    ) -> None:
        self.n = int(n)
        self.code = _codegen.compile_dynamics(self.n)
        self.k = tuple(
            float(v) for v in self.code.constants(*masses, *lengths, float(g), float(damping))
        )
        self._local = threading.local()

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.pop("_local")
        state.pop("code")
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.code = _codegen.compile_dynamics(self.n)
        self._local = threading.local()

    def mass_matrix_and_forcing(
        self, theta: Sequence[float], omega: Sequence[float], u: Sequence[float]
    ) -> tuple[list, list]:
        """``(M_upper, F)`` at one state (floats), from the generated closed form."""
        s = [math.sin(t) for t in theta]
        c = [math.cos(t) for t in theta]
        return self.code.func(s, c, list(omega), list(u), self.k)

    def _workspace(self) -> np.ndarray:
        ws = getattr(self._local, "ws", None)
        if ws is None:
            ws = np.empty((self.code.n_work, self.chunk))
            self._local.ws = ws
        return ws

    @property
    def chunk(self) -> int:
        """Rows per kernel call: the workspace (n_work x chunk floats) stays in L2 cache."""
        target = 100_000 // self.code.n_work
        return int(min(16384, max(1024, 2 ** int(math.log2(max(target, 1))))))

    def __call__(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``dx/dt`` for a (B, 2n) float64 state batch and a (B, n) input batch."""
        n = self.n
        B = x.shape[0]
        out = np.empty((B, 2 * n))
        if B == 1:  # scalar fast path: plain float arithmetic
            xs = x[0].tolist()
            M_upper, F = self.mass_matrix_and_forcing(xs[:n], xs[n:], u[0].tolist())
            out[0, :n] = xs[n:]
            out[0, n:] = _codegen.solve_spd(M_upper, F, n)
            return out
        ws = self._workspace()
        chunk = ws.shape[1]
        kernel, k = self.code.kernel, self.k
        if B <= chunk:
            kernel(x, u, out, ws[:, :B], k)
            return out
        for i in range(0, B, chunk):  # blocks that keep the workspace in cache
            j = min(i + chunk, B)
            kernel(x[i:j], u[i:j], out[i:j], ws[:, : j - i], k)
        return out


def make_n_link_pendulum_system(
    n: int = 2,
    masses: float | Sequence[float] | None = None,
    lengths: float | Sequence[float] | None = None,
    g: float = 9.81,
    damping: float = 0.0,
    dt: float = 0.01,
    u_max: float = 10.0,
    Q: Any = None,
    alpha: float = 0.5,
) -> ControlSystem:
    """The n-link pendulum as a :class:`~ni4c_envs.ControlSystem`.

    Parameters
    ----------
    n : int
        Number of links, ``1 <= n <= MAX_LINKS`` (8: the symbolic derivation takes seconds at
        n = 8 and grows fast beyond).
    masses : float or sequence of n floats, optional
        Point masses ``m_i`` at the link ends in kg (default 1 each).
    lengths : float or sequence of n floats, optional
        Link lengths ``l_i`` in m (default ``1/n`` each: total length 1 m).
    g : float
        Gravity in m/s^2, ``>= 0``.
    damping : float
        Viscous damping ``b >= 0``: every link feels a torque ``-b * omega_i`` (against the
        inertial frame, like its input torque).
    dt : float
        Control period in s.
    u_max : float
        Torque bound: ``|u_i| <= u_max`` N m.
    Q : array_like, optional
        Lyapunov weight over the full state (matrix or diagonal); default `default_Q`.
    alpha : float
        Lyapunov decay rate, ``> 0``.

    Returns
    -------
    ControlSystem
        State ``[theta_1..theta_n, omega_1..omega_n]``: ``theta_i = wrap(q_i - pi)`` is link i's
        absolute angle measured from the upright (``q_i`` is measured from the downward
        vertical), ``omega_i = dq_i/dt``; input ``u_i`` is link i's generalized torque.

    Raises
    ------
    ValueError
        For ``n < 1`` or ``n > MAX_LINKS``, non-positive or wrongly sized masses/lengths,
        negative damping or gravity, non-positive ``dt``/``u_max``/``alpha``, or a ``Q`` that
        is not positive definite.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) < 1:
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    n = int(n)
    if n > MAX_LINKS:
        raise ValueError(
            f"n must be an integer <= {MAX_LINKS} (MAX_LINKS), got {n}: the symbolic derivation "
            f"of the equations of motion grows too fast beyond {MAX_LINKS} links"
        )
    m = _per_link(masses, n, "masses", 1.0)
    lengths_ = _per_link(lengths, n, "lengths", 1.0 / n)
    g = _finite(g, "g", nonneg=True)
    damping = _finite(damping, "damping", nonneg=True)
    dt = _finite(dt, "dt", positive=True)
    u_max = _finite(u_max, "u_max", positive=True)
    alpha = _finite(alpha, "alpha", positive=True)
    Q = default_Q(n) if Q is None else Q

    f = PendulumDynamics(n, m, lengths_, g, damping)
    inf = np.inf
    state_bounds = [[-inf] * n + [-OMEGA_MAX] * n, [inf] * n + [OMEGA_MAX] * n]
    train = [[-TRAIN_THETA] * n + [-TRAIN_OMEGA] * n, [TRAIN_THETA] * n + [TRAIN_OMEGA] * n]
    return ControlSystem(
        name=f"{n}-link pendulum",
        state_dim=2 * n,
        action_dim=n,
        dt=dt,
        f=f,
        state_bounds=state_bounds,
        train_region=train,
        Q=Q,
        alpha=alpha,
        u_low=np.full(n, -u_max),
        u_high=np.full(n, u_max),
        angle_indices=tuple(range(n)),
        state_names=[f"theta{i + 1}" for i in range(n)] + [f"omega{i + 1}" for i in range(n)],
        action_names=[f"tau{i + 1}" for i in range(n)],
        params={"n": n, "masses": m, "lengths": lengths_, "g": g, "damping": damping},
    )


def link_points(theta: np.ndarray, lengths: Sequence[float]) -> np.ndarray:
    """World positions ``(n + 1, 2)`` of the pivot and the masses (x right, y up).

    ``theta`` are the upright-relative absolute angles: ``q = theta + pi`` from the downward
    vertical, so the mass offset of link i is ``l_i (sin q_i, -cos q_i)``.
    """
    q = np.asarray(theta, dtype=np.float64) + np.pi
    steps = np.stack([np.sin(q), -np.cos(q)], axis=-1) * np.asarray(lengths)[:, None]
    return np.vstack([np.zeros(2), np.cumsum(steps, axis=0)])


def draw_links(
    ax: Any,
    theta: np.ndarray,
    lengths: Sequence[float],
    masses: Sequence[float],
    color: str = "tab:blue",
    alpha: float = 1.0,
    label: str | None = None,
) -> None:
    """Draw the chain (links as lines, masses as discs sized by mass) on a matplotlib axes."""
    pts = link_points(theta, lengths)
    ax.plot(pts[:, 0], pts[:, 1], "-", color=color, lw=3, alpha=alpha, label=label)
    m = np.asarray(masses, dtype=np.float64)
    ax.scatter(pts[1:, 0], pts[1:, 1], s=80 * m / m.max(), color=color, alpha=alpha, zorder=3)


def _setup_axes(ax: Any, total_length: float, title: str) -> None:
    lim = 1.15 * total_length
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.axhline(0.0, color="0.8", lw=0.8)
    ax.plot([0.0], [0.0], "ks", ms=6)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.text(0.02, 0.98, title, transform=ax.transAxes, va="top", ha="left")


class NLinkPendulumEnv(PlantEnv):
    """Balance an n-link pendulum upright with one torque per link.

    ## Description
    ``n`` point masses ``m_i`` hang at the ends of massless links of length ``l_i`` in a chain
    from a fixed pivot (defaults: ``m_i = 1`` kg, ``l_i = 1/n`` m, ``g = 9.81`` m/s^2, no
    friction; the NI4C configuration). Angles are absolute (each link's angle from the
    vertical, not relative to the previous link). Link ``i`` receives its own torque ``u_i``
    in the inertial frame with no reaction on its neighbours, so the generalized force on
    link i's angle is ``u_i`` (fully actuated; input matrix the identity in generalized-force
    space; the accelerations see ``M(q)^-1 u``). The equations ``M(q) q'' = F(q, q', u)`` come
    from Kane's method (sympy) and run as generated batched numpy code. The goal is the
    upright equilibrium ``theta = 0, omega = 0`` with ``u = 0``.

    ## Action Space
    ``Box(-u_max, u_max, (n,), float32)``, ``u_max = 10`` N m; actions outside are clipped.

    | Num | Action                       | Min  | Max |
    |-----|------------------------------|------|-----|
    | i   | torque on link i+1 (N m)     | -10  | 10  |

    ## Observation Space
    ``Box((2n,), float32)``: the state ``[theta_1..theta_n, omega_1..omega_n]``.

    | Num   | Observation                                        | Min  | Max |
    |-------|----------------------------------------------------|------|-----|
    | i     | ``theta_{i+1}``: link angle from upright (rad)     | -pi  | pi  |
    | n + i | ``omega_{i+1}``: link angular velocity (rad/s)     | -10  | 10  |

    ``theta_i = wrap(q_i - pi)`` with ``q_i`` measured from the downward vertical; angles are
    wrapped to [-pi, pi) after every step. The exact float64 state is ``info["state"]``.

    ## Rewards
    ``-(x^T Q x + u^T R u) * dt`` with ``Q = default_Q(n)`` (n=2: ``diag(0.60, 0.32, 0.045,
    0.035)``, n=3: ``diag(0.50, 0.35, 0.20, 0.001, 0.001, 0.001)``) and ``R = diag(1e-3 /
    u_max^2)``; leaving X adds a terminal penalty (the cost of a whole episode at X's worst
    state with the worst input), so failing early never pays.

    ## Starting State
    Uniform in the training region ``|theta_i| <= pi/3``, ``|omega_i| <= 10/3``;
    ``options={"region": "roa"}`` draws from X (``|theta_i| <= pi``, ``|omega_i| <= 10``),
    ``options={"state": x0}`` starts at ``x0``.

    ## Episode End
    Terminated when some ``|omega_i| > 10`` (leaving X); truncated after 200 steps (2 s).

    ## Arguments
    ``gym.make("NLinkPendulum-v0", n=2, masses=None, lengths=None, g=9.81, damping=0.0,
    dt=0.01, u_max=10.0, Q=None, alpha=0.5, render_mode=None, penalty_horizon=200)``; see
    `make_n_link_pendulum_system` (``penalty_horizon`` sizes the terminal penalty, see
    `ControlEnv`). Invalid values raise ``ValueError`` at ``gym.make``.
    ``render_mode="rgb_array"`` draws the links and masses.

    ``n`` is limited to ``1 <= n <= 8`` (``MAX_LINKS``): the equations are derived symbolically
    at ``gym.make`` (once per n and process), which takes about 6 s at n = 8 on a busy 2-core
    machine and grows fast (about 16 s at n = 10); a larger n raises ``ValueError``.

    ## Version History
    * v0: initial version (NI4C 2-link/3-link configuration; any n up to 8).
    """

    make_system = staticmethod(make_n_link_pendulum_system)

    def draw(self, ax: Any, state: np.ndarray) -> None:
        """Draw the links (lines) and masses (discs) of ``state`` on a matplotlib axes."""
        p = self.system.params
        n = p["n"]
        _setup_axes(ax, sum(p["lengths"]), self.system.name)
        draw_links(ax, state[:n], p["lengths"], p["masses"])


class NLinkPendulumVectorEnv(PlantVectorEnv):
    """``num_envs`` n-link pendulums stepped in one numpy call (see `NLinkPendulumEnv`)."""

    make_system = staticmethod(make_n_link_pendulum_system)
