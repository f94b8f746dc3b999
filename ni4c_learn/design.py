"""A black-box linear design at x_eq: linearisation, an LQR gain, its Riccati V and a decay rate.

NI4C uses it to choose α when a plant gives none, to seed its policy and to fit its Lyapunov
function to the plant. Everything comes from ``2 (nx + nu)`` black-box queries of
``env.unwrapped.f`` (counted in the design's ``queries``), plus, for a tracking task's reference
phase, the queries of a feed-forward table (`feedforward_table`, shared with the LQR baseline):

1. ``A = ∂f/∂x``, ``B = ∂f/∂u`` at ``(x_eq, u_eq)`` by central differences
   (`ni4c_learn.judge.linearize.linearize`), restricted to the error coordinates;
2. ``K = lqr(A_e, B_e, Q, R)`` with the system's ``Q`` and ``R = r · diag(1/ū²)`` (``ū`` the
   half-range of the bound); ``r`` is the value of a log grid (1e-6 … 1e3) whose largest
   sublevel set of ``V_S`` that lies inside both the saturation-free set ``|K e| ≤ ū`` and the
   training region has the largest volume: the classical certified region of a saturated LQR
   loop, computed from the linearisation alone (the LQR baseline instead tunes ``r`` by
   simulated ROA, which costs plant rollouts; NI4C's ``gain_choice="model"`` does that on its
   learned model, `ni4c_learn.design_search`, and `redesign` gives the design of the chosen r).
   Only gains whose loop stays stable with the input held over dt count
   (`held_input_radius`);
3. ``S``: the Riccati solution, so ``V_S = eᵀSe`` is a Lyapunov function of the linear closed
   loop with ``V̇_S = −eᵀ(Q + KᵀRK)e ≤ −λ V_S``, ``λ = λ_min(S^{-1/2}(Q + KᵀRK)S^{-1/2})``;
   ``decay_rate`` is that λ.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.linalg import eigvalsh, expm

from ni4c_learn.judge.linearize import feedforward_table, linearize, lqr, phase_lookup

__all__ = [
    "LinearDesign",
    "linear_design",
    "redesign",
    "design_weight",
    "held_input_radius",
    "decay_alpha",
    "decide_design",
    "linear_region_level",
    "R_SCALES",
]

R_SCALES = tuple(10.0**k for k in np.arange(-6.0, 3.01, 0.5))


@dataclass
class LinearDesign:
    """Outcome of `linear_design` (all matrices over the error coordinates).

    Attributes
    ----------
    A, B : numpy.ndarray
        ``(ne, ne)`` and ``(ne, nu)`` linearisation of the black box at ``(x_eq, u_eq)``.
    K : numpy.ndarray, shape (nu, ne)
        LQR gain, ``u = u_eq − K e``.
    S : numpy.ndarray, shape (ne, ne)
        Riccati solution (``V_S = eᵀSe``).
    r : float
        The chosen input-weight scale (``R = r · diag(1/ū²)``).
    decay_rate : float
        ``λ`` with ``V̇_S ≤ −λ V_S`` on the linear closed loop.
    closed_loop_eigenvalues : numpy.ndarray
    queries : int
        Black-box queries spent (the feed-forward table's included).
    ff_index, ff_table : int and numpy.ndarray, or None
        A tracking task's phase coordinate and its feed-forward table (`feedforward_table`):
        the design is then made at ``u_ff(φ_eq)`` and π holds the error at zero along the
        reference with it.
    """

    A: np.ndarray
    B: np.ndarray
    K: np.ndarray
    S: np.ndarray
    r: float
    decay_rate: float
    closed_loop_eigenvalues: np.ndarray
    queries: int
    ff_index: int | None = None
    ff_table: np.ndarray | None = None


def linear_region_level(system, S: np.ndarray, K: np.ndarray, region: str) -> float:
    """The largest ``c`` with ``{eᵀSe ≤ c}`` inside both the saturation-free set ``|K e| ≤ ū``
    and the box ``region`` (its half-widths around x_eq)."""
    ubar = 0.5 * (system.u_high - system.u_low)
    box = system.region(region)
    err = list(system.error_indices)
    half = np.minimum(box[1] - system.x_eq, system.x_eq - box[0])[err]
    Si = np.linalg.inv(S)
    c_sat = min(ubar[i] ** 2 / float(K[i] @ Si @ K[i]) for i in range(len(ubar)))
    c_box = min(half[j] ** 2 / Si[j, j] for j in range(len(err)))
    return float(min(c_sat, c_box))


def linear_design(env, Q=None, region: str = "train", fd_step: float | None = None,
                  source: str = "derivatives", obs_noise: float = 0.0,
                  feedforward: bool = True) -> LinearDesign:
    """The black-box LQR design of ``env``'s plant at x_eq (see the module docstring).

    Parameters
    ----------
    env : gymnasium.Env
        An ni4c env (``env.unwrapped.f`` is queried, ``env.unwrapped.system`` read).
    Q : array_like, optional
        State weight (default ``system.Q``).
    region : str
        The box the saturation-free ellipsoid must stay in (where the data are).
    fd_step : float, optional
        Relative finite-difference step (default 1e-5 for derivatives, 2e-2 for transitions).
    source : {"derivatives", "transitions"}
        Query ``f`` directly, or estimate it from held-input env steps as the data do
        (`ni4c_learn.data`, counted as env steps) for a plant whose derivatives are not
        observable.
    obs_noise : float
        Observation noise of the transitions (as in `ni4c_learn.data.collect`).
    feedforward : bool
        For a plant with a reference phase (`phase_coordinate`), also solve the phase
        feed-forward table (``n_phase · (1 + 2 nu)`` queries per Newton step, at most 6).

    Returns
    -------
    LinearDesign

    Raises
    ------
    ValueError
        If the error block is not stabilisable for any input weight of the grid.
    """
    base = env.unwrapped
    system = base.system
    err = list(system.error_indices)
    used: list[int] = []
    if source == "transitions":
        from ni4c_learn.data import transition_derivatives

        rng = np.random.default_rng(0)

        def f(x, u):
            f_hat, _, steps = transition_derivatives(env, x, u, rng, obs_noise)
            used.append(steps)
            return f_hat

        # a wider step than for exact derivatives: the estimates carry O(dt²) and noise errors
        step = 2e-2 if fd_step is None else fd_step
    else:

        def f(x, u):
            used.append(len(x))
            return base.f(x, u)

        step = 1e-5 if fd_step is None else fd_step
    ff_index, ff_table, _ = feedforward_table(f, system, fd_step=step) if feedforward else (
        None, None, 0)
    u_lin = system.u_eq if ff_table is None else phase_lookup(
        ff_table, system.x_eq[None, ff_index])[0]
    A, B, _ = linearize(f, system.x_eq, u_lin, step)
    queries = int(sum(used))
    Ae, Be = A[np.ix_(err, err)], B[err]
    Q = system.Q if Q is None else np.asarray(Q, dtype=np.float64)
    ubar = 0.5 * (system.u_high - system.u_low)
    best_r, best = None, -np.inf
    for r in R_SCALES:
        solved = _lqr(Ae, Be, Q, ubar, r)
        if solved is None:
            continue
        S, K = solved
        if held_input_radius(Ae, Be, K, system.dt) >= 1.0:
            continue  # the continuous design is unstable once its input is held over dt
        # log volume of the largest V_S-ellipsoid free of saturation inside the region: a set
        # the saturated loop provably keeps and shrinks (the linear loop decreases V_S in it)
        c = linear_region_level(system, S, K, region)
        log_volume = 0.5 * len(err) * np.log(c) - 0.5 * np.linalg.slogdet(S)[1]
        if log_volume > best:
            best_r, best = r, log_volume
    if best_r is None:
        raise ValueError(f"{system.name}: no LQR design found (is (A, B) stabilisable at x_eq?)")
    found = LinearDesign(Ae, Be, None, None, 0.0, 0.0, None, queries, ff_index, ff_table)
    return redesign(found, system, best_r, Q)


def _lqr(Ae, Be, Q, ubar, r) -> tuple[np.ndarray, np.ndarray] | None:
    """``(S, K)`` of the LQR problem with ``R = r · diag(1/ū²)``, or None where it has none."""
    R = r * np.diag(1.0 / ubar**2)
    try:
        K, S = lqr(Ae, Be, Q, R)
    except (np.linalg.LinAlgError, ValueError):
        return None
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(S))):
        return None
    return 0.5 * (S + S.T), K


def held_input_radius(A: np.ndarray, B: np.ndarray, K: np.ndarray, dt: float) -> float:
    """Spectral radius of the sampled linear loop ``x⁺ = (A_d − B_d K) x``, ``A_d = e^{A dt}``,
    ``B_d = ∫₀^dt e^{As} ds B``: the input held over each control period as the plant runs it
    (< 1: the sampled loop is stable; a high-gain LQR design can be stable in continuous time
    and unstable sampled)."""
    ne, nu = B.shape
    M = np.zeros((ne + nu, ne + nu))
    M[:ne, :ne], M[:ne, ne:] = A, B
    E = expm(M * float(dt))
    return float(np.abs(np.linalg.eigvals(E[:ne, :ne] - E[:ne, ne:] @ K)).max())


def redesign(design: LinearDesign, system, r: float, Q=None) -> LinearDesign:
    """``design``'s linearisation with the LQR gain, Riccati V and decay rate of input weight
    ``r`` (no new queries: ``queries`` is kept). Raises ValueError if ``r`` has no solution."""
    Q = system.Q if Q is None else np.asarray(Q, dtype=np.float64)
    ubar = 0.5 * (system.u_high - system.u_low)
    solved = _lqr(design.A, design.B, Q, ubar, r)
    if solved is None:
        raise ValueError(f"{system.name}: no LQR solution for input weight r={r}")
    S, K = solved
    R = r * np.diag(1.0 / ubar**2)
    Li = np.linalg.inv(np.linalg.cholesky(S))
    decay = float(eigvalsh(Li @ (Q + K.T @ R @ K) @ Li.T).min())
    return dataclasses.replace(design, K=K, S=S, r=float(r), decay_rate=decay,
                               closed_loop_eigenvalues=np.linalg.eigvals(design.A - design.B @ K))


def design_weight(system, gain_q=None) -> np.ndarray:
    """The LQR state cost of weights ``gain_q`` (one per error coordinate): ``D Q D`` with
    ``D = diag(√gain_q)`` and the system's Q (Q itself for None)."""
    Q = np.asarray(system.Q, dtype=np.float64)
    if gain_q is None:
        return Q
    d = np.sqrt(np.asarray(gain_q, dtype=np.float64))
    if d.shape != (Q.shape[0],):
        raise ValueError(f"gain_q must have one weight per error coordinate ({Q.shape[0]}), "
                         f"got {len(d)}")
    return d[:, None] * Q * d[None, :]


def decay_alpha(design: LinearDesign, Q) -> float:
    """An α for ``V = eᵀQe`` that the linear closed loop ``A − BK`` of ``design`` can meet.

    Half the slowest decay rate of V along that loop, ``λ = λ_min(Q^{-1/2}(−A_clᵀQ − QA_cl)
    Q^{-1/2})``, when V is a Lyapunov function of it (λ > 0); otherwise (a V the loop does not
    decrease everywhere, e.g. a diagonal Q on a cart-pole) the loop's slowest eigenvalue rate
    ``−max Re λ(A_cl)``, half of V's asymptotic decay rate along it.
    """
    Q = np.asarray(Q, dtype=np.float64)
    acl = design.A - design.B @ design.K
    lam = float(eigvalsh(-(acl.T @ Q + Q @ acl), Q).min())
    if lam > 0:
        return 0.5 * lam
    return float(-np.max(design.closed_loop_eigenvalues.real))


def decide_design(env, system, given, fitted, design: LinearDesign | None
                  ) -> tuple[LinearDesign | None, int]:
    """The black-box linear design where the options ``given`` (an `NI4CConfig`) ask for it —
    a Riccati V (``lyapunov="riccati"``), an LQR-seeded policy (``policy="lqr"``), or an α for
    a plant that gives none — and what it decides, written into ``fitted`` (a `FitRecord`):
    r (and q) of the design, V's Q (the Riccati solution scaled to the system Q's trace) and
    α (`decay_alpha`). ``design``: the design made before (None: linearise now, ``2(nx + nu)``
    counted queries plus a tracking task's feed-forward table); ``fitted.gain_r`` /
    ``gain_q`` once chosen select its gain. Returns ``(design, queries spent)``."""
    from ni4c_learn.model import lyapunov_weight

    lyap, dopt = given.lyapunov, given.design
    fitted_v = lyap.lyapunov in ("riccati", "neural")
    riccati = fitted_v and lyap.Q is None
    auto_alpha = lyap.alpha is None and (system.alpha is None or fitted_v)
    if not (riccati or auto_alpha or dopt.policy == "lqr"):
        return design, 0
    queries = 0
    if design is None:
        design = linear_design(env, region=given.data.region, source=given.data.data,
                               obs_noise=given.data.obs_noise,
                               feedforward=dopt.feedforward and dopt.policy == "lqr")
        queries = design.queries
    if fitted.gain_r is not None and (fitted.gain_r != design.r or fitted.gain_q):
        design = redesign(design, system, float(fitted.gain_r),
                          Q=design_weight(system, fitted.gain_q))
    fitted.gain_r = float(design.r)
    if riccati:
        fitted.Q = (design.S * np.trace(system.Q) / np.trace(design.S)).tolist()
    if auto_alpha:
        Q = lyapunov_weight(system, given.replace(Q=fitted.Q))
        fitted.alpha = decay_alpha(design, Q)
    return design, queries
