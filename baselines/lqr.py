"""LQR baseline: linearise the black box at the equilibrium, solve the Riccati equation, clip.

Design
------
1. **Linearisation.** ``A = df/dx`` and ``B = df/du`` at ``(x_eq, u_eq)`` (``u_ff`` at x_eq's
   phase with the tracking feed-forward below) by central finite differences of the black-box
   vector field ``env.unwrapped.f`` (`ni4c_learn.judge.linearize.linearize`): one batched query
   of ``2 * (nx + nu)`` points (counted in ``samples_used``), step
   ``h_i = fd_step * max(1, |z_i|)``.
2. **Gain.** ``K`` of `ni4c_learn.judge.linearize.lqr` ``(A_e, B_e, Q, R)`` (python-control's
   ``control.lqr``) with the system's Lyapunov weight ``Q``. For a plant whose V weighs only
   some coordinates (``system.error_indices``, e.g. the tracking env, whose reference phase is
   exogenous and uncontrollable), the design is done on the error sub-block
   ``A_e = A[e][:, e]``, ``B_e = B[e]`` and the exogenous columns of the full gain are zero (the
   coupling of the reference into the error dynamics is ignored). With all coordinates weighted
   (every stabilisation task) this is plain LQR on the full state.
3. **Control law.** ``u = clip(u_eq - K (x - x_eq))`` with angle coordinates of ``x - x_eq``
   wrapped to [-pi, pi).
   *Tracking feed-forward.* When the exogenous coordinates are a single phase angle (the
   tracking env's reference phase), holding the error at zero needs a phase-dependent input, so
   ``u_eq`` is replaced by a feed-forward table ``u_ff(phi)``: on ``n_phase`` (128) phases, with
   the error coordinates at ``x_eq``, Newton iterations on ``f_e(x, u) = 0`` (least squares,
   finite-difference input Jacobian, all black-box queries counted in ``samples_used``;
   `ni4c_learn.judge.linearize.feedforward_table`), then periodic linear interpolation in ``phi``
   (`ni4c_learn.judge.linearize.phase_lookup`). ``feedforward=False`` turns it off (plain
   regulation about ``u_eq``, which cannot hold a moving reference).
4. **Choice of R.** If ``R`` is not given, ``R = r I`` for each ``r`` of a log grid (default
   ``1e-5 ... 1e2``, 8 points) and the ``r`` with the largest ROA fraction
   (`ni4c_learn.judge.roa.estimate_roa` on ``n_select`` uniform starts in ``roa_region`` drawn
   with seed ``seed + SELECT_SEED_OFFSET``, i.e. a sample separate from the evaluation's
   ``seed=0`` sample, horizon ``horizon`` seconds; `baselines.common.selection_roa`) wins; ties
   go to the smaller ``r``. This makes the baseline as strong as an LQR with a scalar input
   weight can be. The simulated closed-loop steps of this search are recorded as
   ``tuning_steps`` (a tuning cost like a hyper-parameter search, not part of ``samples_used``;
   ``plant_samples`` is their sum).

Files: ``lqr.json`` (settings, the plant's signature, counts, curves, the arrays' sha256) and
``lqr.npz`` (numeric arrays only, read with ``allow_pickle=False``), written as one unit, see
`baselines.lqr_files`; a missing, truncated, corrupt or ill-typed file, a half-replaced folder
or a model made for another plant raises ValueError.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from baselines.common import SELECT_SEED_OFFSET, reject_unknown, selection_roa
from baselines.lqr_files import FORMAT_VERSION, read_lqr, write_lqr  # noqa: F401  (re-exported)
from ni4c_envs.env import control_env
from ni4c_envs.system import as_batch, wrap_to_pi
from ni4c_learn.judge.linearize import feedforward_table, linearize, lqr, phase_lookup

__all__ = ["LQR", "R_GRID", "SELECT_SEED_OFFSET"]

R_GRID = tuple(10.0**k for k in range(-5, 3))  # 1e-5 ... 1e2
# Constructor options and their defaults (see the class docstring).
_OPTIONS: dict[str, Any] = {
    "R": None,
    "r_grid": None,
    "n_select": 2000,
    "horizon": 10.0,
    "fd_step": 1e-5,
    "feedforward": True,
    "n_phase": 128,
}
_FIT_BUDGET = ("r_grid", "n_select", "horizon", "R")


class LQR:
    """Linear-quadratic regulator from a finite-difference linearisation of the black box.

    Parameters
    ----------
    env : gymnasium.Env
        An ni4c env; only ``env.unwrapped.system`` facts (dims, bounds, x_eq, u_eq, Q, angle and
        error indices) and black-box queries ``env.unwrapped.f`` are used.
    seed : int
        Offsets the seed of the sample that chooses R (``seed + SELECT_SEED_OFFSET``).
    **options
        Any of `option_names` (unknown names raise ValueError), namely:
    R : array_like, optional
        Input weight (``(nu, nu)``, its diagonal, or a scalar times I). None: chosen by ROA.
    r_grid : sequence of float, optional
        Candidate scalars ``r`` for ``R = r I`` (default `R_GRID`, 1e-5 ... 1e2).
    n_select : int
        ROA starts per candidate.
    horizon : float
        Seconds simulated per start when choosing R.
    fd_step : float
        Relative finite-difference step.
    feedforward : bool
        Use a phase feed-forward table when the exogenous coordinates are one phase angle.
    n_phase : int
        Phases in that table.

    Attributes (after `fit`)
    ------------------------
    A, B : numpy.ndarray
        Full linearisation (nx x nx, nx x nu).
    K : numpy.ndarray, shape (nu, nx)
        Gain on the full state (zero on exogenous columns).
    R : numpy.ndarray, shape (nu, nu)
        The R used.
    eigenvalues : numpy.ndarray
        Closed-loop eigenvalues of ``A_e - B_e K_e`` (the designed block).
    samples_used : int
        Black-box queries of the linearisation (and of the feed-forward table).
    tuning_steps : int
        Closed-loop plant steps simulated while choosing R.
    plant_samples : int
        Every true-plant sample used: ``samples_used + tuning_steps``.
    learning_curves : dict
        ``{"select/r": [...], "select/roa": [...]}`` over the R grid (empty with a given R).
    fit_seconds : float
    ff_index, ff_u : int or None, numpy.ndarray or None
        Phase coordinate and ``(n_phase, nu)`` table of the tracking feed-forward (None if unused).

    Raises
    ------
    ValueError
        ``env`` is not an ni4c env (`ni4c_envs.env.control_env`), an unknown option, or a bad
        ``R``, ``r_grid``, ``n_select`` or ``n_phase``.
    """

    def __init__(self, env: Any, seed: int = 0, **options: Any) -> None:
        reject_unknown(options, self.option_names(), "LQR option(s)")
        opts = {**_OPTIONS, **options}
        self.env = env
        try:
            _, self.system = control_env(env)
        except ValueError as exc:
            raise ValueError(f"LQR: {exc}") from None
        self.seed = int(seed)
        R, r_grid = opts["R"], opts["r_grid"]
        self._R_given = None if R is None else self._as_R(R)
        self.r_grid = tuple(R_GRID if r_grid is None else self._check_grid(r_grid))
        self.n_select = self._check_n(opts["n_select"])
        self.horizon = float(opts["horizon"])
        self.fd_step = float(opts["fd_step"])
        self.feedforward = bool(opts["feedforward"])
        self.n_phase = int(opts["n_phase"])
        if self.n_phase < 4:
            raise ValueError(f"n_phase must be >= 4, got {opts['n_phase']}")
        self.ff_index: int | None = None  # exogenous phase coordinate of the feed-forward table
        self.ff_u: np.ndarray | None = None  # (n_phase, nu) on linspace(-pi, pi, endpoint=False)
        self.A: np.ndarray | None = None
        self.B: np.ndarray | None = None
        self.K: np.ndarray | None = None
        self.R: np.ndarray | None = None
        self.eigenvalues: np.ndarray | None = None
        self.samples_used = 0
        self.tuning_steps = 0
        self.learning_curves: dict[str, list[float]] = {}
        self.fit_seconds = 0.0

    @classmethod
    def option_names(cls) -> set[str]:
        """The keyword options the constructor accepts (besides ``env`` and ``seed``).

        Returns
        -------
        set of str
            ``R``, ``r_grid``, ``n_select``, ``horizon``, ``fd_step``, ``feedforward``,
            ``n_phase``.
        """
        return set(_OPTIONS)

    @property
    def plant_samples(self) -> int:
        """Every true-plant sample used: the linearisation's queries (``samples_used``) plus the
        closed-loop steps simulated while choosing R (``tuning_steps``)."""
        return int(self.samples_used) + int(self.tuning_steps)

    # ------------------------------------------------------------------ validation helpers
    def _as_R(self, R: Any) -> np.ndarray:
        nu = self.system.action_dim
        arr = np.array(R, dtype=np.float64)
        if arr.ndim == 0:
            arr = float(arr) * np.eye(nu)
        elif arr.ndim == 1:
            arr = np.diag(arr)
        if arr.shape != (nu, nu) or not np.isfinite(arr).all() or not np.allclose(arr, arr.T):
            raise ValueError(
                f"R must be a scalar, a length-{nu} diagonal or a symmetric ({nu}, {nu}) matrix"
            )
        if np.linalg.eigvalsh(arr).min() <= 0:
            raise ValueError("R must be positive definite")
        return arr

    @staticmethod
    def _check_grid(r_grid: Any) -> list[float]:
        vals = [float(r) for r in r_grid]
        if not vals or any(not (np.isfinite(r) and r > 0) for r in vals):
            raise ValueError(
                f"r_grid must be a non-empty sequence of positive numbers, got {r_grid}"
            )
        return vals

    @staticmethod
    def _check_n(n: Any) -> int:
        if int(n) < 1:
            raise ValueError(f"n_select must be >= 1, got {n}")
        return int(n)

    # ------------------------------------------------------------------ fitting
    def _design(self, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sysm = self.system
        e = list(sysm.error_indices)
        Ae, Be = self.A[np.ix_(e, e)], self.B[e]
        Ke, _ = lqr(Ae, Be, sysm.Q, R)
        K = np.zeros((sysm.action_dim, sysm.state_dim))
        K[:, e] = Ke
        return K, np.linalg.eigvals(Ae - Be @ Ke)

    def _feedforward_table(self, f: Any) -> tuple[int | None, np.ndarray | None, int]:
        """`ni4c_learn.judge.linearize.feedforward_table` of this plant (none when turned off)."""
        if not self.feedforward:
            return None, None, 0
        return feedforward_table(f, self.system, self.n_phase, self.fd_step)

    def _u_ref(self, x: np.ndarray) -> np.ndarray:
        """``u_eq``, or the feed-forward table interpolated at each state's phase."""
        if self.ff_u is None:
            return self.system.u_eq
        return phase_lookup(self.ff_u, x[:, self.ff_index])

    def fit(self, *, log_dir: str | None = None, quiet: bool = False, **budget: Any) -> LQR:
        """Linearise, choose R (unless given) and compute the gain.

        Parameters
        ----------
        log_dir : str, optional
            TensorBoard folder: the R search is logged there (``select/roa`` and
            ``select/log10_r`` per grid point, tagged under ``lqr``).
        quiet : bool
            Accepted for the common method interface; LQR prints nothing either way.
        **budget
            Any of ``r_grid``, ``n_select``, ``horizon``, ``R``: override the constructor's
            values.

        Returns
        -------
        LQR
            ``self``.
        """
        reject_unknown(budget, _FIT_BUDGET, "LQR.fit budget key(s)")
        r_grid, n_select = budget.get("r_grid"), budget.get("n_select")
        horizon, R = budget.get("horizon"), budget.get("R")

        t0 = time.perf_counter()
        if r_grid is not None:
            self.r_grid = tuple(self._check_grid(r_grid))
        if n_select is not None:
            self.n_select = self._check_n(n_select)
        if horizon is not None:
            self.horizon = float(horizon)
        if R is not None:
            self._R_given = self._as_R(R)
        base = self.env.unwrapped
        sysm = self.system
        q0 = int(getattr(base, "query_count", 0))
        self.ff_index, self.ff_u, n_ff = self._feedforward_table(base.f)
        u_lin = self._u_ref(sysm.x_eq[None, :]).reshape(-1)  # u_eq, or u_ff at x_eq's phase
        self.A, self.B, n_q = linearize(base.f, sysm.x_eq, u_lin, self.fd_step)
        n_q += n_ff
        q1 = int(getattr(base, "query_count", q0 + n_q))
        self.samples_used = q1 - q0 if q1 > q0 else n_q
        self.learning_curves = {}
        self.tuning_steps = 0

        if self._R_given is not None:
            self.R = self._R_given
            self.K, self.eigenvalues = self._design(self.R)
        else:
            nu = sysm.action_dim
            best = None
            rs, roas = [], []
            for r in self.r_grid:
                Rr = r * np.eye(nu)
                try:
                    K, eig = self._design(Rr)
                except Exception:  # Riccati failure for this r: not a candidate
                    rs.append(r)
                    roas.append(float("nan"))
                    continue
                self.K = K
                res, steps = selection_roa(
                    self.env, self.policy, self.n_select, self.seed + SELECT_SEED_OFFSET,
                    self.horizon,
                )
                self.tuning_steps += steps
                rs.append(r)
                roas.append(res.fraction)
                if best is None or res.fraction > best[0]:
                    best = (res.fraction, Rr, K, eig)
            if best is None:
                raise ValueError(f"control.lqr failed for every r in {self.r_grid}")
            _, self.R, self.K, self.eigenvalues = best
            self.learning_curves = {"select/r": rs, "select/roa": roas}
            if log_dir is not None:
                self._log_search(log_dir, rs, roas)
        self.fit_seconds = time.perf_counter() - t0
        return self

    @staticmethod
    def _log_search(log_dir: str, rs: list[float], roas: list[float]) -> None:
        """Write the R search to TensorBoard (one step per grid point)."""
        from torch.utils.tensorboard import SummaryWriter

        with SummaryWriter(log_dir=str(Path(log_dir) / "lqr")) as writer:
            for i, (r, roa) in enumerate(zip(rs, roas, strict=True)):
                writer.add_scalar("select/log10_r", float(np.log10(r)), i)
                if np.isfinite(roa):
                    writer.add_scalar("select/roa", float(roa), i)

    # ------------------------------------------------------------------ policy
    def policy(self, x: Any) -> np.ndarray:
        """``u = clip(u_eq - K (x - x_eq))`` (``u_eq`` -> ``u_ff(phase)`` with a feed-forward
        table); (B, nx) -> (B, nu) or (nx,) -> (nu,)."""
        if self.K is None:
            raise RuntimeError("call fit() (or load()) before policy()")
        sysm = self.system
        xb, single = as_batch(x, sysm.state_dim, "x")
        dx = xb - sysm.x_eq
        if sysm.angle_indices:
            idx = list(sysm.angle_indices)
            dx[:, idx] = wrap_to_pi(dx[:, idx])
        u = np.clip(self._u_ref(xb) - dx @ self.K.T, sysm.u_low, sysm.u_high)
        return u[0] if single else u

    __call__ = policy

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike) -> None:
        """Write the folder ``path``: ``lqr.npz`` (A, B, K, R, eigenvalues, feed-forward table)
        and ``lqr.json`` (settings, the plant's signature, counts, the arrays' sha256), as one
        unit: an interrupted save leaves the old folder (`baselines.lqr_files.write_lqr`).

        Raises
        ------
        RuntimeError
            Not fitted.
        ValueError
            ``path`` is a file, or a folder holding files that are not an LQR model's (a save
            replaces the whole folder).
        """
        write_lqr(self, path)

    @classmethod
    def load(cls, path: str | os.PathLike, env: Any) -> LQR:
        """Rebuild a fitted LQR saved by `save` for ``env`` (`baselines.lqr_files.read_lqr`).

        Both files load without unpickling (``np.load(..., allow_pickle=False)``; object arrays
        are refused). The model must have been made for ``env``'s plant: a folder names it
        (``system_signature``) and is refused for a plant with other dimensions, indices,
        equilibrium or bounds, and loaded with a `~ni4c_learn.persist.PlantMismatchWarning` for
        one whose constants, dt, regions, Q or alpha differ. Folders written before the
        signature was stored load wherever their shapes fit.

        Raises
        ------
        ValueError
            Missing, corrupt or truncated files; a field of ``lqr.json`` of the wrong type or out
            of range (named with its file); another plant; non-numeric or non-finite arrays, or
            shapes that do not match ``env``; an ``lqr.npz`` not the one recorded in
            ``lqr.json`` (a folder mixing two saves).
        """
        return read_lqr(cls, path, env)
