"""How one bench cell is judged (`evaluate`): the ROA rule and its variants, the 2-D map, the
certificate, the closed-loop field and response.

Every cell is judged on the shared uniform starts of its `benchmarks.cells.EvalSettings` with
`ni4c_learn.judge.roa.estimate_roa` (the paper's rule, V̄ <= 1e-3), and on the *same trajectories*:

* ``roa_loose``: the looser threshold V̄ <= ``EvalSettings.v_loose`` (5e-2 by default), a
  re-judgement of the final V̄ (`ni4c_learn.judge.roa.ROAResult.judge`), not a second simulation;
* ``roa_exempt[name]``: each rule variant the plant names in ``ControlSystem.roa_exempt`` (the
  cart-pole's ``"pole_only"``: cart position and velocity exempt from the convergence test),
  its V̄ kept during the same run;
* ``certified``: a sampled-mode certificate `ni4c_learn.judge.certify.certify_roa` of the
  method's own V (`certify_budget` sizes it per budget level), scored on the shared starts
  (`ni4c_learn.judge.certify.classify`); its plant queries and its confidence statement are
  recorded.
  A failing certificate is recorded as ``{"error": ...}`` and never fails the cell.

The map's slice is ``EvalSettings.slice``: `paper_slice` gives the paper's per plant,
`select_slice` resolves a named one (``"paper"``, ``"contrast"``, two state names).
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = [
    "evaluate", "roa_summary", "rejudged", "certify_budget", "CERTIFY_BUDGETS", "paper_slice",
    "select_slice", "CONTRAST_SLICES", "response_start", "simulate", "closed_loop_field",
    "grid_from_slice", "error_record",
]

# Sampled-mode certificates per budget level (kwargs of `ni4c_learn.judge.certify.certify_roa`; the
# seed is the eval seed). "paper": the certify_suite's N = 20,000 final check (a few seconds per
# cell on the shipped plants); "tiny": a smoke test of the bookkeeping, the numbers mean little.
_CERT_COMMON = {"mode": "sampled", "condition": "discrete", "beta": 1e-3, "gamma": 0.01}
CERTIFY_BUDGETS: dict[str, dict[str, Any]] = {
    "paper": {**_CERT_COMMON, "n": 20_000, "n_search": 20_000, "n_volume": 10_000},
    "quick": {**_CERT_COMMON, "n": 5_000, "n_search": 5_000, "restarts": 16, "n_volume": 5_000},
    "tiny": {**_CERT_COMMON, "n": 300, "n_search": 300, "restarts": 2, "search_steps": 3,
             "n_local": 16, "n_volume": 500},
}

# The slice where the methods' maps differ most (`select_slice(..., "contrast")`), per plant.
# 2-link (`python -m benchmarks.experiments.slice_contrast`, paper-budget seed-0 LQR and NI4C,
# 15 x 15 grid per pair, benchmarks/results/slices_2link.json): (θ2, ω2) 99.1% / 99.1% green,
# 0% disagreement;
# (θ1, θ2) and (θ1, ω2) all green for both; (θ1, ω1) LQR 96.4%, NI4C 92.9%, 3.6% disagreement
# (the most); (θ2, ω1) 1.8%.
# Keyed by (env id, state dimension): the 3-link shares the id and was not checked.
CONTRAST_SLICES: dict[tuple[str, int], tuple[str, str]] = {
    ("NLinkPendulum-v0", 4): ("theta1", "omega1"),
}


def error_record(exc: BaseException, phase: str) -> dict[str, Any]:
    """An exception as a JSON-able record (type, message, phase, traceback)."""
    return {
        "type": type(exc).__name__,
        "message": str(exc),
        "phase": phase,
        "traceback": "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)),
    }


# --------------------------------------------------------------------------------- slices
def paper_slice(env_id: str, system: Any) -> tuple[int, int] | None:
    """The paper's 2-D slice ``(i, j)`` for ROA maps and phase portraits, or ``None`` if nx < 2.

    n-link pendulum (and its tracking variant): the last link's (θ, ω); cart-pole: the pole's
    (θ, ω); vehicle: (d_e, θ_e). Other plants: the first angle and the velocity named after it
    when the state names say so, else coordinates (0, 1).
    """
    nx = int(system.state_dim)
    if nx < 2:
        return None
    names = [str(s).lower() for s in system.state_names]
    base = env_id.split(":")[-1]
    if base.startswith("NLinkPendulum"):
        thetas = [k for k, s in enumerate(names) if "theta" in s or "θ" in s]
        omegas = [k for k, s in enumerate(names) if "omega" in s or "ω" in s]
        if thetas and omegas:
            return (thetas[-1], omegas[-1])
        n = len(system.angle_indices) or nx // 2
        return (n - 1, 2 * n - 1) if 2 * n <= nx else (0, 1)
    for a, b in (("theta", "omega"), ("θ", "ω"), ("d_e", "theta_e"), ("q", "dq")):
        if a in names and b in names:
            return (names.index(a), names.index(b))
    if base.startswith("VehiclePath"):
        return (0, 1)
    if system.angle_indices:
        i = system.angle_indices[0]
        cand = f"omega{names[i][5:]}" if names[i].startswith("theta") else None
        if cand and cand in names:
            return (i, names.index(cand))
    return (0, 1)


def select_slice(env_id: str, system: Any, spec: Any = "paper") -> tuple[int, int] | None:
    """The map slice named by ``spec``, for ``EvalSettings(slice=...)``.

    ``"paper"`` (or None): `paper_slice`; ``"contrast"``: the plant's entry of
    `CONTRAST_SLICES` (the paper's slice where it has none: only the 2-link was checked); two
    state names (``"theta1,theta2"`` or a pair of str) or two indices: that pair. Raises
    ValueError for unknown names.
    """
    if spec is None or spec == "paper":
        return paper_slice(env_id, system)
    if spec == "contrast":
        names = CONTRAST_SLICES.get((env_id.split(":")[-1], int(system.state_dim)))
        return paper_slice(env_id, system) if names is None else select_slice(env_id, system,
                                                                             names)
    parts = spec.split(",") if isinstance(spec, str) else list(spec)
    if len(parts) != 2:
        raise ValueError(f"a slice is 'paper', 'contrast' or two coordinates, got {spec!r}")
    state_names = [str(s) for s in system.state_names]
    out = []
    for p in parts:
        if isinstance(p, (int, np.integer)):
            out.append(int(p))
        elif str(p).strip() in state_names:
            out.append(state_names.index(str(p).strip()))
        else:
            raise ValueError(f"{p!r} is not a state of {env_id} (states: {state_names})")
    i, j = out
    if i == j or not (0 <= i < system.state_dim and 0 <= j < system.state_dim):
        raise ValueError(f"a slice needs two different coordinates of {env_id}, got {spec!r}")
    return (i, j)


def response_start(system: Any, sl: tuple[int, int] | None) -> np.ndarray:
    """The common start of the closed-loop response figure: x_eq moved 60% of the way to the edge
    of the training region in the slice's first coordinate (its second at x_eq)."""
    x0 = np.array(system.x_eq, dtype=np.float64).copy()
    i = sl[0] if sl is not None else int(system.error_indices[0])
    x0[i] = system.x_eq[i] + 0.6 * (system.train_region[1, i] - system.x_eq[i])
    return x0


# ---------------------------------------------------------------------------- ROA numbers
def roa_summary(res: Any) -> dict[str, Any]:
    """The numbers of an `estimate_roa` result that go into the tables (the estimator's own)."""
    vals, counts = np.unique(np.asarray(res.fail_reason).astype(str), return_counts=True)
    reasons = {(str(v) or "success"): int(c) for v, c in zip(vals, counts, strict=True)}
    return {
        "fraction": float(res.fraction),
        "ci95": [float(c) for c in res.ci95],
        "n": int(res.n),
        "successes": int(res.n_success),
        "fraction_inside_train": float(res.fraction_inside_train),
        "ci95_inside_train": [float(c) for c in res.ci95_inside_train],
        "n_inside_train": int(res.n_inside_train),
        "fraction_outside_train": float(res.fraction_outside_train),
        "ci95_outside_train": [float(c) for c in res.ci95_outside_train],
        "n_outside_train": int(res.n_outside_train),
        "fail_reasons": reasons,
        "estimator": res.to_dict(),
    }


def rejudged(res: Any, v_threshold: float | None = None, exempt: str | None = None
             ) -> dict[str, Any]:
    """Fraction (Wilson 95%) of ``res``'s starts that succeed under another threshold and / or
    exempt set, judged on the same trajectories (`ROAResult.judge`)."""
    from ni4c_learn.judge.roa import wilson_interval

    ok = res.judge(v_threshold, exempt)
    k, n = int(ok.sum()), int(ok.size)
    thr = res.settings["v_threshold"] if v_threshold is None else v_threshold
    return {"v_threshold": float(thr), "exempt": exempt,
            "exempt_indices": list(res.exempt_sets.get(exempt, ())) if exempt else [],
            "fraction": k / n if n else None, "ci95": [float(c) for c in wilson_interval(k, n)],
            "successes": k, "n": n}


def certify_budget(name: str, level: str) -> dict[str, Any] | None:
    """`certify_roa` kwargs of ``EvalSettings.certify`` = ``name`` at budget ``level``:
    ``"auto"`` follows the level (an unknown level gets ``"quick"``), ``"none"`` is None."""
    if name == "none":
        return None
    key = level if name == "auto" else name
    if key not in CERTIFY_BUDGETS:
        if name != "auto":
            raise ValueError(f"certify must be 'auto', 'none' or one of {sorted(CERTIFY_BUDGETS)},"
                             f" got {name!r}")
        key = "quick"
    return dict(CERTIFY_BUDGETS[key])


def grid_from_slice(res: Any, sl: tuple[int, int], values: Any = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arrange per-start ``values`` (default ``res.success``) of a slice evaluation on its grid:
    axes ``xi``, ``xj`` and a ``(len(xj), len(xi))`` map (rows along x_j, as
    `matplotlib.pyplot.imshow` wants)."""
    x0 = np.asarray(res.x0, dtype=np.float64)
    succ = np.asarray(res.success if values is None else values, dtype=bool)
    shape = getattr(res, "grid_shape", None)
    if shape is not None and int(np.prod(shape)) == succ.size:
        gi, gj = int(shape[0]), int(shape[1])  # meshgrid(indexing="ij") order
        xi = x0[:, sl[0]].reshape(gi, gj)[:, 0]
        xj = x0[:, sl[1]].reshape(gi, gj)[0, :]
        return xi, xj, succ.reshape(gi, gj).T.astype(np.float64)
    xi = np.unique(x0[:, sl[0]])
    xj = np.unique(x0[:, sl[1]])
    grid = np.full((xj.size, xi.size), np.nan)
    grid[np.searchsorted(xj, x0[:, sl[1]]), np.searchsorted(xi, x0[:, sl[0]])] = succ
    return xi, xj, grid


# ------------------------------------------------------------------------ simulation helpers
def simulate(system: Any, policy: Callable[[np.ndarray], np.ndarray], x0: np.ndarray,
             steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Closed loop from one start ``x0`` with the project's simulator
    `ni4c_learn.judge.rollout.rollout`.

    Returns states ``(steps + 1, nx)`` and clipped actions ``(steps, nu)``; after the state
    leaves X (or becomes non-finite) the rest is NaN.
    """
    from ni4c_learn.judge.rollout import rollout, wrap_starts

    res = rollout(system, policy, wrap_starts(system, x0), int(steps), record=True)
    return res.states[:, 0, :], res.actions[:, 0, :]


def closed_loop_field(system: Any, policy: Callable[[np.ndarray], np.ndarray],
                      sl: tuple[int, int], n: int = 25) -> dict[str, np.ndarray]:
    """True closed-loop vector field ``f(x, π(x))`` on an ``n x n`` grid of the slice (ROA box),
    other coordinates at x_eq (one evaluation of f, no simulation)."""
    box = system.roa_region
    gi = np.linspace(box[0, sl[0]], box[1, sl[0]], n)
    gj = np.linspace(box[0, sl[1]], box[1, sl[1]], n)
    mi, mj = np.meshgrid(gi, gj)
    x = np.tile(system.x_eq, (mi.size, 1))
    x[:, sl[0]] = mi.ravel()
    x[:, sl[1]] = mj.ravel()
    u = system.clip_action(np.asarray(policy(x), dtype=np.float64).reshape(x.shape[0], -1))
    with np.errstate(all="ignore"):
        f = system.f(x, u)
    return {"field_xi": gi, "field_xj": gj, "field_ui": f[:, sl[0]].reshape(mi.shape),
            "field_uj": f[:, sl[1]].reshape(mi.shape)}


# ------------------------------------------------------------------------------- the cell
def _certify(env: Any, method: Any, res: Any, res_map: Any, sl: Sequence[int] | None,
             kw: dict[str, Any], rec: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    """The cell's certificate into ``rec["certified"]`` (and ``arrays["map_certified"]``);
    any failure is recorded there, never raised."""
    from ni4c_learn.judge.certify import certificate_summary, certify_roa

    t0 = time.perf_counter()
    try:
        cert = certify_roa(env, method, **kw)
        rec["certified"] = {**certificate_summary(cert, res), "budget": kw}
        if res_map is not None:
            inside = cert.contains(np.asarray(res_map.x0, dtype=np.float64))
            arrays["map_certified"] = grid_from_slice(res_map, sl, inside)[2]
            rec["certified"]["slice_fraction"] = float(inside.mean())
    except Exception as exc:  # noqa: BLE001 - a certificate failure must not fail the cell
        rec["certified"] = {"error": error_record(exc, "certify"), "budget": kw}
    rec["certify_seconds"] = time.perf_counter() - t0


def evaluate(env: Any, system: Any, method: Any, ev: Any, rec: dict[str, Any],
             level: str = "paper") -> dict[str, np.ndarray]:
    """Judge one fitted ``method`` (an object with ``.policy``) by the settings ``ev``
    (`benchmarks.cells.EvalSettings`) at budget ``level``; fills ``rec`` and returns the cell's
    arrays (``x0``, ``success``, ``v_bar``, ``v_bar_<variant>``, ``map_*``, ``field_*``,
    ``resp_*``)."""
    from ni4c_learn.judge.roa import estimate_roa

    policy = method.policy
    variants = list(getattr(system, "roa_exempt", {}) or {})
    t0 = time.perf_counter()
    res = estimate_roa(env, policy, n=ev.n, seed=ev.seed, horizon=ev.horizon,
                       also_exempt=variants)
    rec["roa"] = roa_summary(res)
    v_loose = float(getattr(ev, "v_loose", 5e-2))
    rec["roa_loose"] = rejudged(res, v_loose)
    rec["roa_exempt"] = {name: {**rejudged(res, None, name),
                                "fraction_loose": rejudged(res, v_loose, name)["fraction"]}
                         for name in variants}
    rec["eval_seconds"] = time.perf_counter() - t0
    arrays: dict[str, np.ndarray] = {
        "x0": np.asarray(res.x0, dtype=np.float64),
        "success": np.asarray(res.success, dtype=bool),
        "v_bar": np.asarray(res.v_bar, dtype=np.float64),
    }
    for name in variants:
        arrays[f"v_bar_{name}"] = np.asarray(res.v_bar_exempt[name], dtype=np.float64)
    res_map, sl = None, None
    if ev.slice is not None:
        sl = (int(ev.slice[0]), int(ev.slice[1]))
        res_map = estimate_roa(env, policy, seed=ev.seed, horizon=ev.horizon, slice=sl,
                               grid=ev.grid)
        xi, xj, grid = grid_from_slice(res_map, sl)
        arrays.update(map_xi=xi, map_xj=xj, map_success=grid)
        rec["roa_slice"] = {"slice": list(sl), "grid": ev.grid,
                            "fraction": float(res_map.fraction)}
        arrays.update(closed_loop_field(system, policy, sl))
    kw = certify_budget(str(getattr(ev, "certify", "auto")), level)
    if kw is not None:
        _certify(env, method, res, res_map, sl, {**kw, "seed": int(ev.seed)}, rec, arrays)
    steps = max(1, int(round(ev.response_seconds / system.dt)))
    xs, us = simulate(system, policy, np.asarray(ev.response_x0), steps)
    arrays.update(resp_t=np.arange(steps + 1) * system.dt, resp_x=xs, resp_u=us)
    return arrays
