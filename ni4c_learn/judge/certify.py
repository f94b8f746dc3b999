"""Certified regions of attraction: the largest sublevel set ``{V <= c}`` on which a Lyapunov
function provably (grid) or with stated confidence (sampled) decreases along the true plant.

``certify_roa(env, method_or_policy, V=None)`` picks V (LQR: its Riccati ``e^T S e``; an object
with ``lyapunov_function()``: that; NI4C without one: ``e^T Q e``; any other policy: a quadratic
fitted to its closed loop's linearisation), then

1. **Containment**: ``c <= c_box``, the largest level whose sublevel set lies in X (exact for a
   quadratic; sampled on the faces of X otherwise). Angle coordinates are bounded by ±π.
2. **Local argument** (inner ball): with ``J`` the Jacobian of the one-step map ``x -> step(x,
   clip(pi(x)))`` (or of the vector field, continuous condition) at ``x_eq`` and ``W = e^T P e``
   (``P = S`` when V's own quadratic decreases under J, else the Lyapunov equation of J with
   ``Q``), the W-ball of radius ``r`` is invariant and contracting when ``|F(0)|_P + sqrt(1 - mu)
   r + M r^2 <= sqrt(1 - gamma dt) r`` (continuous: ``|f(0)|_P + M r^2 <= (mu - gamma) r / 2``).
   **Assumed**: ``|F(e) - F(0) - J e|_P <= M |e|_P^2`` in the ball, with M twice the largest
   ratio seen on sampled shells. ``rho_in``/``rho_out`` are the V-levels inscribed in / containing
   that ball; a certificate needs ``c >= rho_out`` (else it certifies nothing, ``c = 0``).
3. **Decrease on the annulus** ``{rho_in <= V <= c}``: ``g(x) = V(x+) - (1 - gamma dt) V(x) <= 0``
   with ``x+`` one RK4 step of ``system.dt`` with the clipped action held (continuous condition:
   ``g = grad V . f(x, clip(pi(x))) + gamma V``). ``x+`` leaving X is a violation.
4. **Counterexample search** (random pool, projected finite-difference gradient ascent of g
   inside the level set, random restarts around the worst rays); each violator is bisected along
   its ray from ``x_eq`` and c shrinks to the first violating level (bisection on the level).
5. **Final check**: ``"sampled"``: N fresh i.i.d. uniform points of the annulus, zero violations
   give the scenario bound ``P(violation) <= ln(1/beta)/N`` with confidence ``1 - beta`` (a
   violator sends c back to step 4's ray bisection and a fresh sample is drawn); ``"grid"``:
   cells of spacing delta, a cell certified when ``-g(centre) > L delta sqrt(n) / 2`` with the
   user's Lipschitz constant L of g.

Every true-plant evaluation (``system.f`` calls, 4 per RK4 step) is counted in
``Certificate.plant_queries``.

This module holds the public API and the mode logic; `ni4c_learn.judge.certify_checks` evaluates
V and the decrease condition, `ni4c_learn.judge.certify_levels` does steps 1 to 4 on V's sublevel
sets (and the grid mode's cells).
"""

from __future__ import annotations

import math
import numbers
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ni4c_envs.env import control_env
from ni4c_learn.judge.certify_checks import Checker
from ni4c_learn.judge.certify_levels import (
    Level,
    Search,
    containment_level,
    grid_check,
    local_ball,
)
from ni4c_learn.judge.certify_v import choose_V, lqr_riccati, policy_of
from ni4c_learn.judge.roa_result import wilson_interval

__all__ = ["Certificate", "certify_roa", "classify", "certified_summary", "certificate_summary",
           "lqr_riccati"]


@dataclass
class Certificate:
    """Outcome of `certify_roa`. The certified set is ``{x in X : V(x) <= c}`` (empty if c = 0)."""

    c: float
    mode: str
    condition: str
    statement: str
    confidence: float | None
    violation_bound: float | None
    n_checked: int
    fraction: float
    fraction_ci95: tuple[float, float]
    n_volume: int
    counterexamples: np.ndarray
    counterexample_levels: np.ndarray
    plant_queries: int
    v_source: str
    rho_in: float
    rho_out: float
    c_box: float
    gamma: float
    notes: list[str] = field(default_factory=list)
    local: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    seconds: float = 0.0
    V: Callable = field(default=None, repr=False)
    system: Any = field(default=None, repr=False)
    level: Any = field(default=None, repr=False)

    def sample(self, n: int, seed: int = 0) -> np.ndarray:
        """``n`` states uniform in the certified set (rejection from X for a non-quadratic V)."""
        if self.c <= 0:
            return np.zeros((0, self.system.state_dim))
        saved, self.level.rng = self.level.rng, np.random.default_rng(seed)
        try:
            return self.level.sample(int(n), 0.0, self.c)
        finally:
            self.level.rng = saved

    def recheck(self, n: int, seed: int = 0) -> tuple[int, int]:
        """Independent check: (points, violations) of the decrease at ``n`` fresh uniform points
        of ``{rho_in <= V <= c}`` (queries added to ``plant_queries``)."""
        if self.c <= 0:
            return 0, 0
        saved, self.level.rng = self.level.rng, np.random.default_rng(seed)
        q0 = self.level.ck.queries
        try:
            x = self.level.sample(int(n), self.rho_in, self.c)
            bad = int((self.level.ck.violation(x, self.V) > 0).sum())
        finally:
            self.level.rng = saved
        self.plant_queries += self.level.ck.queries - q0
        return len(x), bad

    @property
    def certified(self) -> bool:
        return self.c > 0

    def contains(self, x: Any) -> np.ndarray:
        """Boolean (B,): ``x`` in the certified set (batched; a single state gives (1,))."""
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        if self.c <= 0:
            return np.zeros(x.shape[0], dtype=bool)
        return (self.V(x) <= self.c) & self.system.in_bounds(x)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary (counterexamples as lists)."""
        def num(v):
            return None if v is None or not math.isfinite(float(v)) else float(v)
        return {
            "c": num(self.c), "certified": self.certified, "mode": self.mode,
            "condition": self.condition, "statement": self.statement,
            "confidence": num(self.confidence), "violation_bound": num(self.violation_bound),
            "n_checked": int(self.n_checked), "fraction": num(self.fraction),
            "fraction_ci95": [num(v) for v in self.fraction_ci95], "n_volume": int(self.n_volume),
            "n_counterexamples": int(len(self.counterexamples)),
            "counterexamples": self.counterexamples[:20].tolist(),
            "counterexample_levels": [float(v) for v in self.counterexample_levels[:20]],
            "plant_queries": int(self.plant_queries), "v_source": self.v_source,
            "rho_in": num(self.rho_in), "rho_out": num(self.rho_out), "c_box": num(self.c_box),
            "gamma": float(self.gamma), "notes": list(self.notes),
            "local": {k: (num(v) if isinstance(v, float) else v) for k, v in self.local.items()},
            "settings": self.settings, "seconds": float(self.seconds),
        }


def certify_roa(
    env: Any,
    method_or_policy: Any,
    V: Any = None,
    *,
    mode: str = "sampled",
    condition: str = "discrete",
    n: int = 20_000,
    beta: float = 1e-3,
    gamma: float = 0.01,
    lipschitz: float | None = None,
    grid_spacing: float | None = None,
    max_cells: int = 4_000_000,
    grad_V: Callable | None = None,
    avoid_saturation: bool = False,
    c_max: float | None = None,
    n_search: int = 20_000,
    restarts: int = 32,
    search_steps: int = 25,
    n_local: int = 256,
    n_volume: int = 20_000,
    seed: int = 0,
) -> Certificate:
    """Certify a sublevel set ``{V <= c}`` of the closed loop as a region of attraction.

    Parameters
    ----------
    env : gymnasium.Env or ControlSystem
        The plant (its ``system`` is simulated; queries are counted in the result).
    method_or_policy : object or callable
        A fitted method (``.policy``; LQR, PPO, NI4C, ...) or a policy ``(B, nx) -> (B, nu)``.
    V : callable, array or None
        ``V(x) -> (B,)`` over the full state (numpy or torch), or a PD matrix S over the error
        coordinates (``e^T S e``). None: the method's own (see the module docstring).
    mode : {"sampled", "grid"}
    condition : {"discrete", "continuous"}
        One-step decrease of the sampled-data plant, or ``grad V . f <= -gamma V``.
    n, beta : the sampled mode's final check (N points, confidence ``1 - beta``).
    gamma : float
        Decrease margin per second (``V(x+) <= (1 - gamma dt) V(x)``).
    lipschitz, grid_spacing : float
        The grid mode's Lipschitz constant of g and cell spacing delta (both required there).
    grad_V : callable, optional
        ``grad_V(x) -> (B, nx)`` (else torch autograd, else central differences).
    avoid_saturation : bool
        Also require the policy's action to stay strictly inside the bound on the set.
    c_max : float, optional
        Cap on the level.
    n_search, restarts, search_steps : the counterexample search's pool and ascent sizes.
    n_local : points per shell of the local argument.
    n_volume : uniform ROA-box samples of the volume fraction.
    seed : int

    Returns
    -------
    Certificate
    """
    t0 = time.perf_counter()
    if mode not in ("sampled", "grid"):
        raise ValueError(f"mode must be 'sampled' or 'grid', got {mode!r}")
    if condition not in ("discrete", "continuous"):
        raise ValueError(f"condition must be 'discrete' or 'continuous', got {condition!r}")
    if mode == "grid" and (lipschitz is None or grid_spacing is None):
        raise ValueError("mode='grid' needs lipschitz (of the decrease) and grid_spacing")
    for name, value in (("n", n), ("n_search", n_search), ("restarts", restarts),
                        ("search_steps", search_steps), ("n_local", n_local),
                        ("n_volume", n_volume), ("max_cells", max_cells)):
        if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    if not isinstance(seed, numbers.Integral) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    if not (isinstance(beta, numbers.Real) and 0 < beta < 1):
        raise ValueError(f"beta must lie in (0, 1), got {beta!r}")
    s = control_env(env, need_f=False)[1]
    if not (isinstance(gamma, numbers.Real) and 0 <= gamma and gamma * s.dt < 1):
        raise ValueError(f"gamma must be a finite decrease margin per second with 0 <= gamma < "
                         f"1/dt = {1.0 / s.dt:.6g}, got {gamma!r}")
    for name, value in (("lipschitz", lipschitz), ("grid_spacing", grid_spacing),
                        ("c_max", c_max)):
        if value is not None and not (isinstance(value, numbers.Real)
                                      and 0 < value < math.inf):
            raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    rng = np.random.default_rng(seed)
    notes: list[str] = []
    ck = Checker(env, policy_of(method_or_policy), condition, gamma, avoid_saturation)
    Vf = choose_V(env, method_or_policy, V, grad_V, ck, notes)
    lv = Level(ck, Vf, rng)
    settings = {"n": int(n), "beta": float(beta), "gamma": float(gamma), "seed": int(seed),
                "lipschitz": lipschitz, "grid_spacing": grid_spacing, "n_search": int(n_search),
                "restarts": int(restarts), "search_steps": int(search_steps),
                "avoid_saturation": bool(avoid_saturation), "system": s.name, "dt": s.dt}
    c_box = containment_level(lv, notes)
    if c_max is not None:
        c_box = min(c_box, float(c_max))
    local = {} if "none" in Vf.source else local_ball(lv, n_local, 8, notes)
    rho_in, rho_out = local.get("rho_in", 0.0), local.get("rho_out", math.inf)
    search = Search(lv, rho_in, c_box)
    n_checked, conf, bound = 0, None, None
    xe = s.x_eq[None, :]
    pd_ok = True
    if local.get("ok") and rho_out < c_box:
        probe = lv.sample(2000, 0.0, c_box) if Vf.S is None else None
        if probe is not None and len(probe) and Vf(probe).min() <= Vf(xe)[0]:
            pd_ok = False
            notes.append("V is not positive definite on the sampled states: certifies nothing")
    viable = local.get("ok", False) and pd_ok and rho_out < c_box
    if local.get("ok") and rho_out >= c_box:
        notes.append("the local ball does not fit inside X's sublevel set: certifies nothing")
    if viable:
        search.pool(n_search)
        for _ in range(6):
            if search.c < rho_out:
                break
            found = search.ascent(restarts, search_steps)
            search.refine()
            if not found:
                break
        if mode == "sampled":
            for _ in range(4):
                if search.c < rho_out:
                    break
                x = lv.sample(int(n), rho_in, search.c)
                g = ck.violation(x, Vf)
                n_checked = len(x)
                if not (g > 0).any():
                    break
                search.add(x[g > 0][np.argsort(Vf(x[g > 0]))])
                search.refine()
            else:
                notes.append("violations persisted through 4 fresh samples")
                search.c = 0.0
            bound = math.log(1.0 / beta) / max(n_checked, 1)
            conf = 1.0 - beta
        else:
            c_grid, n_checked, fails = grid_check(lv, rho_in, search.c, float(lipschitz),
                                                   float(grid_spacing), int(max_cells))
            if len(fails):
                search.cex.extend(fails[:20])
                search.levels.extend(Vf(fails[:20]).tolist())
            search.c = c_grid
            conf, bound = 1.0, 0.0
    c = search.c if viable and search.c >= rho_out else 0.0
    if viable and c == 0.0:
        notes.append(f"counterexamples at level {search.c:.4g} lie inside the local ball's "
                     f"outer level {rho_out:.4g}: certifies nothing")
    cert = Certificate(
        c=float(c), mode=mode, condition=condition, statement="", confidence=conf,
        violation_bound=bound, n_checked=int(n_checked), fraction=0.0,
        fraction_ci95=(0.0, 0.0), n_volume=int(n_volume),
        counterexamples=np.array(search.cex).reshape(-1, s.state_dim),
        counterexample_levels=np.array(search.levels), plant_queries=0, v_source=Vf.source,
        rho_in=float(rho_in), rho_out=float(rho_out), c_box=float(c_box), gamma=float(gamma),
        notes=notes, local={k: v for k, v in local.items() if k != "P_matrix"},
        settings=settings, V=Vf, system=s, level=lv)
    xs = s.sample(np.random.default_rng(seed + 1), int(n_volume), "roa")
    k = int(cert.contains(xs).sum())
    cert.fraction, cert.fraction_ci95 = k / max(int(n_volume), 1), wilson_interval(k, n_volume)
    cert.statement = _statement(cert, local)
    cert.plant_queries = int(ck.queries)
    cert.seconds = time.perf_counter() - t0
    return cert


def _statement(cert: Certificate, local: dict) -> str:
    if cert.c <= 0:
        return "certifies nothing (c = 0): " + ("; ".join(cert.notes) or "no valid level")
    dec = ("V(x+) <= (1 - gamma dt) V(x) for one RK4 step of the clipped, held action"
           if cert.condition == "discrete"
           else "grad V . f(x, clip(pi(x))) <= -gamma V (continuous-time loop, not the "
           "sampled-data plant)")
    ann = f"on {{{cert.rho_in:.4g} <= V <= {cert.c:.4g}}}"
    if cert.mode == "sampled":
        core = (f"{dec} {ann}: {cert.n_checked} i.i.d. uniform points, 0 violations, so the "
                f"violating fraction of that set is <= ln(1/beta)/N = {cert.violation_bound:.3g} "
                f"with confidence {cert.confidence:.6g} (a probability statement, not a proof)")
    else:
        core = (f"{dec} {ann}: every grid cell of spacing {cert.settings['grid_spacing']} "
                f"meeting it has margin > L delta sqrt(n)/2 with L = "
                f"{cert.settings['lipschitz']} (deterministic if L bounds g's Lipschitz "
                f"constant there)")
    ult = local.get("ultimate_radius", 0.0)
    tail = (f", contracting to e^T P e <= {ult * ult:.3g} (x_eq is not a fixed point)"
            if ult > 0 else "")
    loc = (f"; V < {cert.rho_in:.4g} lies in an invariant contracting ball of the linearisation"
           f"{tail}"
           f" (assumes |F(e) - F(0) - J e|_P <= M |e|_P^2 there, M = {local.get('M', 0):.3g} "
           f"from sampled shells)")
    return core + loc


def classify(cert: Certificate, roa_result: Any) -> dict[str, Any]:
    """Score ``{V <= c}`` as a classifier of the simulated outcomes of shared starts.

    ``roa_result`` is an `ni4c_learn.judge.roa.ROAResult` (its ``x0`` and ``success``). A sound
    certificate contains no start that fails in simulation (``contained_failed == 0``).
    """
    x0, ok = np.asarray(roa_result.x0), np.asarray(roa_result.success, dtype=bool)
    inside = cert.contains(x0)
    n = len(x0)
    tp, fp = int((inside & ok).sum()), int((inside & ~ok).sum())
    tn = int((~inside & ~ok).sum())
    return {
        "n_starts": n, "contained": int(inside.sum()), "contained_failed": fp,
        "sound": fp == 0, "accuracy": (tp + tn) / n if n else None,
        "recall": tp / int(ok.sum()) if ok.any() else None,
        "contained_fraction": float(inside.mean()) if n else None,
        "simulated_fraction": float(ok.mean()) if n else None,
    }


def certificate_summary(cert: Certificate, roa_result: Any) -> dict[str, Any]:
    """``cert.to_dict()`` (without the counterexample states) plus ``classify(cert,
    roa_result)`` under ``"classifier"``: one JSON-able dict."""
    out = cert.to_dict()
    out.pop("counterexamples", None)
    out["classifier"] = classify(cert, roa_result)
    return out


def certified_summary(env: Any, method: Any, roa_result: Any, **kw: Any) -> dict[str, Any]:
    """`certify_roa` plus `classify` on the bench's shared starts, as one JSON-able dict (the
    bench's ``certified`` column: ``summary["fraction"]`` with ``summary["statement"]``)."""
    return certificate_summary(certify_roa(env, method, **kw), roa_result)
