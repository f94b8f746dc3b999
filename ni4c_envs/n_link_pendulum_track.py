"""``NLinkPendulumTrack-v0``: the 2-link pendulum following smooth reference trajectories.

The tracking task is made autonomous by putting the reference's phase into the state:

* reference phase ``phi`` in [-pi, pi) with ``dphi/dt = w0`` (wrapped like an angle);
* reference angle of link i (upright-relative, like the pendulum's ``theta_i``)
  ``r_i(phi) = sum_k a_ik sin(k phi + c_ik)``, ``k = 1..n_harmonics``, and by the chain rule
  ``r_i' = w0 sum_k k a_ik cos(k phi + c_ik)``, ``r_i'' = -w0^2 sum_k k^2 a_ik sin(k phi + c_ik)``;
* state ``[e_theta_1, e_theta_2, e_omega_1, e_omega_2, phi]`` with link angle
  ``theta = r(phi) + e_theta`` and velocity ``omega = r'(phi) + e_omega``;
* error dynamics ``e_theta' = e_omega``, ``e_omega' = omega'(theta, omega, u) - r''(phi)``,
  ``phi' = w0``, where ``omega'`` is the pendulum's own batched vector field (reused from
  :mod:`ni4c_envs.n_link_pendulum`, not re-derived).

The error coordinates (``error_indices = (0, 1, 2, 3)``) are what ``V = e^T Q e`` weighs; ``phi``
is exogenous (policies see it, V ignores it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ni4c_envs.env import PlantEnv, PlantVectorEnv
from ni4c_envs.n_link_pendulum import (
    OMEGA_MAX,
    TRAIN_OMEGA,
    TRAIN_THETA,
    _finite,
    _setup_axes,
    default_Q,
    draw_links,
    make_n_link_pendulum_system,
)
from ni4c_envs.system import ControlSystem

__all__ = [
    "Reference",
    "TrackingDynamics",
    "make_n_link_pendulum_track_system",
    "NLinkPendulumTrackEnv",
    "NLinkPendulumTrackVectorEnv",
]

DEFAULT_W0 = 2.0  # rad/s: reference period pi s
DEFAULT_AMPLITUDE = 0.3  # rad: |r_i| <= 0.3
DEFAULT_HARMONICS = 2


class Reference:
    """Sum-of-sinusoids reference ``r_i(phi) = sum_k a_ik sin(k phi + c_ik)``.

    Parameters
    ----------
    amplitudes, phases : array_like, shape (n, K)
        ``a_ik`` and ``c_ik`` (harmonic ``k = 1..K`` in column ``k - 1``).
    w0 : float
        Phase rate ``dphi/dt`` in rad/s.
    """

    def __init__(self, amplitudes: Any, phases: Any, w0: float) -> None:
        self.amplitudes = np.array(amplitudes, dtype=np.float64)
        self.phases = np.array(phases, dtype=np.float64)
        if self.amplitudes.ndim != 2 or self.amplitudes.shape != self.phases.shape:
            raise ValueError("amplitudes and phases must be (n, K) arrays of one shape")
        self.w0 = float(w0)
        self.n, self.K = self.amplitudes.shape
        # One (3n, 2K) matrix W maps the harmonics H = [sin phi, cos phi, sin 2phi, cos 2phi, ..]
        # to [r; r'; r''] (sin(k phi + c) = sin(k phi) cos c + cos(k phi) sin c).
        k = np.arange(1, self.K + 1, dtype=np.float64)[None, :]
        a, ca, sa = self.amplitudes, np.cos(self.phases), np.sin(self.phases)
        w = self.w0
        n, K = self.n, self.K
        W = np.zeros((3 * n, 2 * K))
        W[:n, 0::2], W[:n, 1::2] = a * ca, a * sa
        W[n : 2 * n, 0::2], W[n : 2 * n, 1::2] = -w * k * a * sa, w * k * a * ca
        W[2 * n :, 0::2], W[2 * n :, 1::2] = -(w * w) * k * k * a * ca, -(w * w) * k * k * a * sa
        self.W = W

    @classmethod
    def random(
        cls, n: int, n_harmonics: int, amplitude: float, w0: float, seed: int | None
    ) -> Reference:
        """Draw a reference from ``seed``.

        Per link, raw weights ``U(0.5, 1) / k`` for harmonic ``k`` are scaled so that
        ``sum_k a_ik = amplitude`` (hence ``|r_i| <= amplitude``, higher harmonics smaller);
        phases ``c_ik ~ U(-pi, pi)``.
        """
        rng = np.random.default_rng(seed)
        k = np.arange(1, n_harmonics + 1, dtype=np.float64)
        raw = rng.uniform(0.5, 1.0, (n, n_harmonics)) / k
        a = amplitude * raw / raw.sum(axis=1, keepdims=True)
        c = rng.uniform(-np.pi, np.pi, (n, n_harmonics))
        return cls(a, c, w0)

    def rows(self, phi: np.ndarray) -> np.ndarray:
        """``[r; r'; r'']`` as a (3n, B) array (contiguous rows) for phases ``phi`` (B,)."""
        B = phi.shape[0]
        H = np.empty((2 * self.K, B))
        s1, c1 = H[0], H[1]
        # sin and cos from t = tan(phi/2) (numpy's float64 tan is vectorised, sin/cos are not)
        np.multiply(phi, 0.5, out=s1)
        np.tan(s1, out=s1)
        np.multiply(s1, s1, out=c1)
        c1 += 1.0
        np.divide(2.0, c1, out=c1)
        s1 *= c1
        c1 -= 1.0
        tmp = np.empty(B)
        for j in range(1, self.K):  # angle addition: (j+1) phi = j phi + phi
            sp, cp, sn, cn = H[2 * j - 2], H[2 * j - 1], H[2 * j], H[2 * j + 1]
            np.multiply(sp, c1, out=sn)
            np.multiply(cp, s1, out=tmp)
            sn += tmp
            np.multiply(cp, c1, out=cn)
            np.multiply(sp, s1, out=tmp)
            cn -= tmp
        # einsum's own loop: a BLAS matmul of this thin shape is slower, and much slower
        # when OpenBLAS threads compete with other work
        return np.einsum("ij,jb->ib", self.W, H)

    def __call__(self, phi: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(r, r', r'')`` at phases ``phi`` (shape (B,)), each of shape (B, n)."""
        phi = np.ascontiguousarray(phi, dtype=np.float64).reshape(-1)
        R = self.rows(phi).T
        n = self.n
        return R[:, :n].copy(), R[:, n : 2 * n].copy(), R[:, 2 * n :].copy()


class TrackingDynamics:
    """Batched error dynamics of the tracking task (see the module docstring).

    Parameters
    ----------
    pendulum : callable
        The pendulum's batched vector field ``f(x, u)`` over ``[theta, omega]``.
    reference : Reference
    """

    def __init__(self, pendulum: Any, reference: Reference) -> None:
        self.pendulum = pendulum
        self.reference = reference
        self.n = reference.n

    def __call__(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        n = self.n
        B = x.shape[0]
        if B == 1:  # one state: float arithmetic, no small-array overhead
            return self._single(x, u)
        R = self.reference.rows(x[:, 2 * n])  # (3n, B): r, r', r''
        XT = np.empty((2 * n, B))  # pendulum state [theta; omega], rows contiguous
        for i in range(2 * n):
            np.add(x[:, i], R[i], out=XT[i])
        fp = self.pendulum(XT.T, u)
        out = np.empty_like(x)
        out[:, :n] = x[:, n : 2 * n]
        for i in range(n):
            np.subtract(fp[:, n + i], R[2 * n + i], out=out[:, n + i])
        out[:, 2 * n] = self.reference.w0
        return out

    def _single(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        n, ref = self.n, self.reference
        phi = float(x[0, 2 * n])
        h = [math.sin(k * phi) for k in range(1, ref.K + 1)]
        c = [math.cos(k * phi) for k in range(1, ref.K + 1)]
        H = [v for pair in zip(h, c, strict=True) for v in pair]
        R = [sum(wij * hj for wij, hj in zip(row, H, strict=True)) for row in ref.W.tolist()]
        xs = x[0].tolist()
        xp = np.array([[xs[i] + R[i] for i in range(2 * n)]])
        fp = self.pendulum(xp, u)[0].tolist()
        out = np.empty_like(x)
        out[0, : 2 * n] = xs[n : 2 * n] + [fp[n + i] - R[2 * n + i] for i in range(n)]
        out[0, 2 * n] = ref.w0
        return out

    def feedforward(self, phi: Any) -> np.ndarray:
        """Torques ``u_ff(phi)`` that keep a zero error at zero (exact inverse dynamics).

        Computed from the vector field alone: with ``a(u) = omega'(r, r', u)`` affine in ``u``,
        ``u_ff`` solves ``a(u_ff) = r''``. For documentation and tests: it shows the reference
        is trackable inside the torque bound. Shape (B, n).
        """
        phi = np.atleast_1d(np.asarray(phi, dtype=np.float64))
        n, B = self.n, phi.shape[0]
        r, rd, rdd = self.reference(phi)
        xp = np.hstack([r, rd])
        a0 = self.pendulum(xp, np.zeros((B, n)))[:, n:]
        Minv = np.empty((B, n, n))
        for j in range(n):
            e = np.zeros((B, n))
            e[:, j] = 1.0
            Minv[:, :, j] = self.pendulum(xp, e)[:, n:] - a0
        return np.linalg.solve(Minv, (rdd - a0)[:, :, None])[:, :, 0]


def make_n_link_pendulum_track_system(
    n: int = 2,
    w0: float = DEFAULT_W0,
    amplitude: float = DEFAULT_AMPLITUDE,
    n_harmonics: int = DEFAULT_HARMONICS,
    reference_seed: int | None = 0,
    masses: float | Sequence[float] | None = None,
    lengths: float | Sequence[float] | None = None,
    g: float = 9.81,
    damping: float = 0.0,
    dt: float = 0.01,
    u_max: float = 10.0,
    Q: Any = None,
    alpha: float = 0.5,
) -> ControlSystem:
    """The tracking task as a :class:`~ni4c_envs.ControlSystem`.

    Parameters
    ----------
    n : int
        Number of links (the registered task uses 2), ``1 <= n <= MAX_LINKS`` (8) as for the
        pendulum (`make_n_link_pendulum_system`).
    w0 : float
        Reference phase rate in rad/s, ``> 0`` (default 2: period pi s).
    amplitude : float
        ``sum_k |a_ik|`` per link in rad, ``0 <= amplitude <= pi/2`` (default 0.3).
    n_harmonics : int
        Harmonics per link, ``>= 1`` (default 2).
    reference_seed : int or None
        Seed of the amplitudes and phases (see `Reference.random`); one seed, one reference.
        With the defaults and seeds 0..9 the feed-forward torque stays below 4.6 N m (bound 10,
        link 1; link 2 below 2.6 N m).
    masses, lengths, g, damping, dt, u_max :
        The pendulum's, see `make_n_link_pendulum_system`.
    Q : array_like, optional
        Weight over the 2n error coordinates; default the pendulum's `default_Q` (n=2:
        ``diag(0.60, 0.32, 0.045, 0.035)``).
    alpha : float
        Lyapunov decay rate, ``> 0``.

    Returns
    -------
    ControlSystem
        State ``[e_theta_1..e_theta_n, e_omega_1..e_omega_n, phi]``, ``error_indices = 0..2n-1``,
        ``angle_indices = (0..n-1, 2n)``, ``x_eq = 0``, ``u_eq = 0``. Note that ``u_eq = 0`` is
        nominal: zero error is kept by the state-dependent feed-forward ``u_ff(phi)``
        (`TrackingDynamics.feedforward`), not by ``u = 0``; a controller has to supply it.
    """
    pend = make_n_link_pendulum_system(
        n=n,
        masses=masses,
        lengths=lengths,
        g=g,
        damping=damping,
        dt=dt,
        u_max=u_max,
        Q=default_Q(n) if Q is None else Q,
        alpha=alpha,
    )
    n = pend.params["n"]
    w0 = _finite(w0, "w0", positive=True)
    amplitude = _finite(amplitude, "amplitude", nonneg=True)
    if amplitude > np.pi / 2:
        raise ValueError(f"amplitude must be <= pi/2 rad, got {amplitude}")
    if isinstance(n_harmonics, bool) or not isinstance(n_harmonics, (int, np.integer)):
        raise ValueError(f"n_harmonics must be an integer >= 1, got {n_harmonics!r}")
    if n_harmonics < 1:
        raise ValueError(f"n_harmonics must be an integer >= 1, got {n_harmonics!r}")
    if reference_seed is not None and (
        isinstance(reference_seed, bool) or not isinstance(reference_seed, (int, np.integer))
    ):
        raise ValueError(f"reference_seed must be an int or None, got {reference_seed!r}")
    ref = Reference.random(n, int(n_harmonics), amplitude, w0, reference_seed)
    f = TrackingDynamics(pend.f, ref)

    inf = np.inf
    state_bounds = [[-inf] * n + [-OMEGA_MAX] * n + [-np.pi], [inf] * n + [OMEGA_MAX] * n + [np.pi]]
    train = [
        [-TRAIN_THETA] * n + [-TRAIN_OMEGA] * n + [-np.pi],
        [TRAIN_THETA] * n + [TRAIN_OMEGA] * n + [np.pi],
    ]
    params = dict(pend.params)
    params.update(
        w0=w0,
        amplitude=amplitude,
        n_harmonics=int(n_harmonics),
        reference_seed=reference_seed,
        reference_amplitudes=ref.amplitudes.tolist(),
        reference_phases=ref.phases.tolist(),
    )
    return ControlSystem(
        name=f"{n}-link pendulum tracking",
        state_dim=2 * n + 1,
        action_dim=n,
        dt=pend.dt,
        f=f,
        state_bounds=state_bounds,
        train_region=train,
        Q=pend.Q,
        alpha=pend.alpha,
        u_low=pend.u_low,
        u_high=pend.u_high,
        angle_indices=(*range(n), 2 * n),
        error_indices=tuple(range(2 * n)),
        state_names=[f"e_theta{i + 1}" for i in range(n)]
        + [f"e_omega{i + 1}" for i in range(n)]
        + ["phi"],
        action_names=pend.action_names,
        params=params,
    )


class NLinkPendulumTrackEnv(PlantEnv):
    """Make both links of a 2-link pendulum follow smooth reference trajectories.

    ## Description
    The plant of ``NLinkPendulum-v0`` (two point masses of 1 kg on massless links of 0.5 m,
    absolute angles, one torque per link) must track the references
    ``r_i(phi) = sum_k a_ik sin(k phi + c_ik)`` (upright-relative link angles, two harmonics,
    amplitudes and phases drawn from ``reference_seed``) whose phase ``phi`` advances at
    ``w0 = 2`` rad/s and is part of the state, so the task is autonomous. The error dynamics
    reuse the pendulum's vector field: ``e_theta' = e_omega``,
    ``e_omega' = omega'(r + e_theta, r' + e_omega, u) - r''``, ``phi' = w0``. The goal is zero
    error; keeping it needs the state-dependent feed-forward torque ``u_ff(phi)`` (so
    ``u_eq = 0`` is only nominal).

    ## Action Space
    ``Box(-10, 10, (2,), float32)``: link torques in N m, clipped to the bound.

    | Num | Action              | Min | Max |
    |-----|---------------------|-----|-----|
    | 0   | torque on link 1    | -10 | 10  |
    | 1   | torque on link 2    | -10 | 10  |

    ## Observation Space
    ``Box((5,), float32)``:

    | Num | Observation                                    | Min | Max | Kind      |
    |-----|------------------------------------------------|-----|-----|-----------|
    | 0   | ``e_theta1 = theta1 - r1(phi)`` (rad, wrapped) | -pi | pi  | error     |
    | 1   | ``e_theta2 = theta2 - r2(phi)`` (rad, wrapped) | -pi | pi  | error     |
    | 2   | ``e_omega1 = omega1 - r1'(phi)`` (rad/s)       | -10 | 10  | error     |
    | 3   | ``e_omega2 = omega2 - r2'(phi)`` (rad/s)       | -10 | 10  | error     |
    | 4   | ``phi``: reference phase (rad, wrapped)        | -pi | pi  | exogenous |

    ## Rewards
    ``-(e^T Q e + u^T R u) * dt`` over the error coordinates, ``Q = diag(0.60, 0.32, 0.045,
    0.035)`` (the 2-link Q), ``R = diag(1e-3 / 100)``; leaving X adds the terminal penalty of
    `ControlEnv`.

    ## Starting State
    Errors uniform in ``|e_theta| <= pi/3``, ``|e_omega| <= 10/3``, phase uniform in
    [-pi, pi); ``options={"region": "roa"}`` uses X, ``options={"state": x0}`` starts at x0.

    ## Episode End
    Terminated when some ``|e_omega_i| > 10``; truncated after 200 steps.

    ## Arguments
    ``gym.make("NLinkPendulumTrack-v0", w0=2.0, amplitude=0.3, n_harmonics=2,
    reference_seed=0, masses=None, lengths=None, g=9.81, damping=0.0, dt=0.01, u_max=10.0,
    Q=None, alpha=0.5, n=2, render_mode=None, penalty_horizon=200)``; see
    `make_n_link_pendulum_track_system` (``n`` other than 2 works too: state
    ``[e_theta (n), e_omega (n), phi]``; ``1 <= n <= 8``, the pendulum's ``MAX_LINKS``, because
    the equations are derived symbolically at ``gym.make``; a larger n raises ``ValueError``).
    ``render_mode="rgb_array"`` draws the links and a grey ghost of the reference.

    ## Version History
    * v0: initial version.
    """

    make_system = staticmethod(make_n_link_pendulum_track_system)

    @property
    def reference(self) -> Reference:
        """The reference trajectory (exogenous, not a plant secret)."""
        return self.system.f.reference

    def draw(self, ax: Any, state: np.ndarray) -> None:
        """Draw the links at ``r(phi) + e_theta`` and the reference configuration as a ghost."""
        p = self.system.params
        n = p["n"]
        r, _, _ = self.reference(np.array([state[2 * n]]))
        _setup_axes(ax, sum(p["lengths"]), self.system.name)
        draw_links(ax, r[0], p["lengths"], p["masses"], color="0.6", alpha=0.6, label="reference")
        draw_links(ax, r[0] + state[:n], p["lengths"], p["masses"], label="pendulum")
        ax.legend(loc="lower right", fontsize=8)


class NLinkPendulumTrackVectorEnv(PlantVectorEnv):
    """``num_envs`` tracking tasks stepped in one numpy call (see `NLinkPendulumTrackEnv`)."""

    make_system = staticmethod(make_n_link_pendulum_track_system)
