"""Study (issue 3): can any Theorem-1-preserving change make the short-fit cart-pole Hurwitz?

Every variant fits NI4C with the test's budget (2000 / 500 samples, 20 epochs) on
``CartPole-NI4C-v0`` and, as a control, on the 2-link pendulum, for 3 seeds, and reports

* ``max_re``: max real eigenvalue of `ni4c_learn.judge.linearize.closed_loop_jacobian` (the test's
  metric: central differences with its default step, through the float32 policy);
* ``max_re64``: the same Jacobian through a float64 copy of the policy (the float32 policy's
  output is quantised to ~1e-7, which at a step of 1e-5 puts noise of ~0.1 on the gains);
* ``K``: the policy's linear gains at x_eq (float64 copy), so the sign pattern can be read off
  (the cart-pole needs ``k1 > 0`` and ``k3 > 0``, see below);
* ``roa``: `ni4c_learn.judge.roa.estimate_roa` fraction (n = 2000, horizon 10 s).

Variants only change the loss, the data or fixed factors (never f_s's Theorem-1 form), using the
public ``NI4C(env, seed, preset=None, **options)`` API; where the options have no knob, the
variant uses `NI4C.fit`'s extension points: a ``stage2_loss`` hook that maps eq. 11's
row-normalised residual by ``r -> M r`` before `ni4c_learn.model.squared_residual` (row weights,
or a weight on the part of the residual that the input can not change, both estimated from the
training data only), or an ``on_stage_end`` callback that warm-starts π at a black-box LQR law
after stage 1 (``warm_lqr``). The black-box linearisation is `ni4c_learn.judge.linearize.linearize`.
Nothing in ``ni4c_learn`` is edited or patched.

Why the cart-pole fails (derivation in the report; the numbers here confirm it): with a
*diagonal* Q, on the cart-velocity axis ``e = (0, 0, v, 0)`` Theorem 1 gives
``∇Vᵀf_s = 2 q_3 v f_s,v ≤ −α q_3 v²``, i.e. the hypothesis's ``v̇ ≤ −(α/2) v``. The true plant
there has ``v̇ = u/M`` and ``v̇ + l ω̇ = 0`` for every input, so a residual-free fit needs
``π(0,0,v,0) ≈ −(αM/2) v`` (``k3 < 0``). But the linearised cart-pole under ``u = Kx`` has
characteristic polynomial ``s⁴ + (k4−k3)s³ + (k2−k1−10.79)s² + 9.81 k3 s + 9.81 k1``: Hurwitz
needs ``k3 > 0``. So every stabilising policy leaves a residual of at least ``(k3 + α/2)|v|``
in the actuated ``v̇`` row, and every loss that rewards fitting prefers the unstable gains;
equivalently, ``V = eᵀQe`` with diagonal Q is not a Lyapunov function of *any* stabilising
linear feedback (``V̇ = 2 q_3 k3 v² > 0`` on that axis). The last variant (``lqr_q``, outside
the brief's constraints since it replaces the system's Q) checks that a V that *is* a Lyapunov
function of a stabilising loop (Q from a Riccati solution of a black-box finite-difference
linearisation) removes the failure.

Result (3 seeds, trainer at f4747f7; full table in ``benchmarks/results/cartpole_study.json``):
no variant that keeps the system's Q and α makes the cart-pole Hurwitz on more than 1 of 3
seeds, and the lucky seeds have margins of ≤ 0.02 and ROA ≤ 0.1; a π warm-started at a
stabilising LQR gain is driven back to unstable gains by stage 2 on 3/3 seeds. Only ``lqr_q``
(a non-diagonal Q, i.e. a different V) is Hurwitz on 3/3 (ROA ≈ 0.43), but it lowers the 2-link's
ROA from ≈ 0.80 to ≈ 0.55, so it is no general default. ``max_re`` (float32 policy, h = 1e-5)
and ``max_re64`` differ by up to 0.15, several times the cart-pole margins.

Usage::

    python -m benchmarks.experiments.cartpole_study [--seeds 0 1 2] \
        [--variants default rows_kin0 ...]
        [--envs cartpole 2link] [--roa-n 2000] [--out benchmarks/results/cartpole_study.json]
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

RESULTS = Path(__file__).resolve().parents[1] / "results" / "cartpole_study.json"
ENVS = {
    "cartpole": ("CartPole-NI4C-v0", {}),
    "2link": ("NLinkPendulum-v0", {"n": 2}),
}
BUDGET = dict(n_train=2000, n_val=500, epochs=20)


# ------------------------------------------------------------------ residual transforms
def _raw_input_effect(agent, data) -> np.ndarray:
    """(N, ne) input effect f(x,u) − f(x,0) on the error rows, in residual units."""
    err = list(agent.system.error_indices)
    rs = agent.model.res_scale.double().numpy()
    return (data.fu - data.f0)[:, err] / rs


def kinematic_row_weights(agent, data, w_kin: float) -> np.ndarray:
    """Row weights: ``w_kin`` for rows the input never moves (``f(x,u) − f(x,0)`` spread below
    1e-6 of the largest row's, i.e. kinematic rows such as ẋ = v), 1 elsewhere. Data only."""
    g = _raw_input_effect(agent, data)
    s = g.std(axis=0)
    kin = s < 1e-6 * s.max()
    return np.where(kin, w_kin, 1.0)


def actuated_projector(agent, data) -> np.ndarray:
    """Projector onto the residual directions the input can move, from a least-squares fit
    ``f(x,u) − f(x,0) ≈ B̂ (u − 0)`` over the data (residual units; black-box data only)."""
    g = _raw_input_effect(agent, data)
    u = data.u - 0.0
    b_hat, *_ = np.linalg.lstsq(u, g, rcond=None)  # (nu, ne)
    b = b_hat.T  # (ne, nu)
    return b @ np.linalg.pinv(b)


def make_transform(kind: str, lam: float) -> Callable:
    """Builds ``M`` (ne, ne) for ``r -> M r`` from the agent and its training data."""

    def build(agent, data) -> np.ndarray:
        ne = len(agent.system.error_indices)
        if kind == "rows_kin":
            return np.diag(np.sqrt(kinematic_row_weights(agent, data, lam)))
        if kind == "unactuated":
            pi_ = actuated_projector(agent, data)
            return pi_ + np.sqrt(lam) * (np.eye(ne) - pi_)
        if kind == "unactuated_dyn":
            # only the input-free combination of the *dynamic* rows is down-weighted;
            # kinematic rows (no input effect) keep weight 1
            pi_ = actuated_projector(agent, data)
            dyn = np.diag(kinematic_row_weights(agent, data, 0.0))
            return pi_ + np.sqrt(lam) * (dyn - pi_) + (np.eye(ne) - dyn)
        raise ValueError(kind)

    return build


def transformed_stage2_loss(agent, build_M: Callable) -> Callable:
    """A ``fit(stage2_loss=...)`` hook: eq. 11's reduction of the residual mapped by ``M``,
    ``squared_residual(r @ Mᵀ, w)``. ``M = build_M(agent, agent.dataset)`` is built on the first
    call of each fit (`NI4C.fit` sets ``agent.dataset`` and the model's scales before stage 2),
    so it sees the training data and the residual scales of that fit only."""
    from ni4c_learn.model import squared_residual

    cache: dict = {}

    def loss(r: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        if cache.get("data") is not agent.dataset or cache.get("dtype") != r.dtype:
            M = build_M(agent, agent.dataset)
            cache.update(data=agent.dataset, dtype=r.dtype,
                         Mt=torch.as_tensor(M, dtype=r.dtype).T.contiguous())
        return squared_residual(r @ cache["Mt"], w)

    return loss


# ------------------------------------------------------------------ black-box LQR weight
def blackbox_lqr_Q(env, h: float = 1e-5) -> np.ndarray:
    """Q = Riccati solution of a finite-difference linearisation of the black-box f at x_eq
    (LQR with identity state and input costs), normalised to max eig 1. V = eᵀQe is
    then a Lyapunov function of the LQR loop. Uses only f queries. (Changes the system's Q!)"""
    from ni4c_learn.judge.linearize import lqr

    sys_ = env.unwrapped.system
    nx, nu = sys_.state_dim, sys_.action_dim
    A, B = blackbox_linearisation(env, h)
    # R = I: moderate gains that stay inside the bound over most of the train box (with
    # R = 1/u_max² the cart-pole gains reach ~700 and saturate, and the fit fails again)
    R = np.eye(nu)
    # prescribed degree of stability beta > alpha/2: (A + beta I - BK)ᵀP + P(...) < 0 gives
    # V̇ <= -2 beta V under the LQR loop, so Theorem 1's decay alpha is attainable
    beta = float(sys_.alpha)
    P = lqr(A + beta * np.eye(nx), B, np.eye(nx), R)[1]
    return P / np.linalg.eigvalsh(P).max()


def blackbox_lqr_gain(env, h: float = 1e-5) -> np.ndarray:
    """LQR gain (u = u_eq + K e, identity costs) of the black-box finite-difference
    linearisation at x_eq (f queries only)."""
    from ni4c_learn.judge.linearize import lqr

    A, B = blackbox_linearisation(env, h)
    return -lqr(A, B, np.eye(len(A)), np.eye(B.shape[1]))[0]


def blackbox_linearisation(env, h: float = 1e-5) -> tuple[np.ndarray, np.ndarray]:
    """Central differences of the black-box f at (x_eq, u_eq)
    (`ni4c_learn.judge.linearize.linearize`, relative step ``h``; f queries only)."""
    from ni4c_learn.judge.linearize import linearize

    sys_ = env.unwrapped.system
    A, B, _ = linearize(env.unwrapped.f, sys_.x_eq, sys_.u_eq, fd_step=h)
    return A, B


def lqr_warm_start(env, record: dict, steps: int = 1500) -> Callable:
    """A ``fit(on_stage_end=...)`` callback: after stage 1, fit π by MSE to a stabilising linear
    law (black-box LQR gain, clipped) on the training states, so stage 2 starts from a
    stabilising π. Tests whether the eq.-11 loss keeps a stabilising solution once it has one
    (it does not, see the report). The warm-started π's gains go to ``record["K_warm_start"]``."""
    K = torch.as_tensor(blackbox_lqr_gain(env), dtype=torch.float32)

    def on_stage_end(stage: str, agent) -> None:
        if stage != "stage1":
            return
        sys_ = agent.system
        m = agent.model
        x = torch.as_tensor(agent.dataset.x, dtype=torch.float32)
        lo = torch.as_tensor(sys_.u_low, dtype=torch.float32)
        hi = torch.as_tensor(sys_.u_high, dtype=torch.float32)
        with torch.no_grad():
            target = torch.clamp(m.pi.u_eq + m.emap.error(x) @ K.T, lo * 0.95, hi * 0.95)
        opt = torch.optim.Adam(m.pi.parameters(), lr=1e-3)
        g = torch.Generator().manual_seed(agent.seed)
        for _ in range(steps):
            idx = torch.randint(len(x), (128,), generator=g)
            loss = (((m.pi(x[idx]) - target[idx]) / m.pi.span) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        record["K_warm_start"] = policy_gains(agent)[0]

    return on_stage_end


# ------------------------------------------------------------------ variants
# name -> (NI4C config overrides, residual transform builder or None, extra)
VARIANTS: dict[str, tuple[dict, Callable | None, dict]] = {
    "default": ({}, None, {}),
    "paper": (dict(preset="paper"), None, {}),
    "w_distance": (dict(weighting="distance"), None, {}),
    "w_none": (dict(weighting="none"), None, {}),
    "w_c0.01": (dict(weight_c=0.01), None, {}),
    "near0.5": (dict(near_eq_fraction=0.5), None, {}),
    "near0.5_scaled0.1": (
        dict(near_eq_fraction=0.5, near_eq_shape="scaled", near_eq_scale=0.1),
        None,
        {},
    ),
    "p_none": (dict(p_precondition="none"), None, {}),
    "s2_100ep": (dict(epochs_stage2=100), None, {}),
    "rows_kin0.01": ({}, make_transform("rows_kin", 0.01), {}),
    "rows_kin0": ({}, make_transform("rows_kin", 0.0), {}),
    "unact0.1": ({}, make_transform("unactuated", 0.1), {}),
    "unact0.01": ({}, make_transform("unactuated", 0.01), {}),
    "unact0": ({}, make_transform("unactuated", 0.0), {}),
    "unactdyn0.1": ({}, make_transform("unactuated_dyn", 0.1), {}),
    "unactdyn0.01": ({}, make_transform("unactuated_dyn", 0.01), {}),
    "unactdyn0": ({}, make_transform("unactuated_dyn", 0.0), {}),
    "alpha0.1": (dict(alpha=0.1), None, {"changes_system_spec": True}),
    "alg2": ({}, None, {"iterative": True}),
    "warm_lqr": ({}, None, {"warm": True}),
    "lqr_q": ({}, None, {"lqr_q": True, "changes_system_spec": True}),
}


def policy_gains(agent, h: float = 1e-5) -> tuple[np.ndarray, Callable]:
    """Linear gains of π at x_eq through a float64 copy of the policy net; also returns it."""
    sys_ = agent.system
    pi64 = copy.deepcopy(agent.model.pi).double().eval()

    def pol(x):
        with torch.no_grad():
            u = pi64(torch.as_tensor(np.asarray(x, dtype=np.float64))).numpy()
        return sys_.clip_action(u)

    nx = sys_.state_dim
    K = np.stack(
        [
            (pol((sys_.x_eq + h * e)[None]) - pol((sys_.x_eq - h * e)[None]))[0] / (2 * h)
            for e in np.eye(nx)
        ],
        axis=1,
    )
    return K, pol


def axis_slopes(agent, env, t: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Per error axis i: ``(f_s(x_eq + t e_i))_i / t`` of the learned hypothesis and the same
    row of the *true* closed loop ``f(x, π(x))``. Theorem 1 makes the first ≤ −α/2 on every axis
    (there ∇V ∝ e_i, so ∇Vᵀf_s = 2 Q_ii t (f_s)_i ≤ −α Q_ii t²); a true loop that needs a
    positive slope on some axis (the cart-pole's velocity axis: k3 > 0) can not be fitted."""
    sys_ = agent.system
    base = env.unwrapped
    err = list(sys_.error_indices)
    hyp, true = [], []
    for k, i in enumerate(err):
        x = sys_.x_eq.copy()
        x[i] += t
        with torch.no_grad():
            fs = agent.model.fs(torch.as_tensor(x[None], dtype=torch.float32)).double().numpy()
        hyp.append(fs[0, k] / t)
        true.append(base.f(x[None], sys_.clip_action(agent.policy(x[None])))[0, i] / t)
    return np.array(hyp), np.array(true)


def run_one(env_name: str, variant: str, seed: int, roa_n: int, horizon: float) -> dict:
    import gymnasium as gym

    import ni4c_envs  # noqa: F401
    from ni4c_learn import NI4C
    from ni4c_learn.judge.linearize import closed_loop_jacobian
    from ni4c_learn.judge.roa import estimate_roa

    env_id, kw = ENVS[env_name]
    env = gym.make(env_id, **kw)
    overrides, build_M, extra = VARIANTS[variant]
    overrides = dict(overrides)
    if extra.get("lqr_q"):
        overrides["Q"] = blackbox_lqr_Q(env)
    t0 = time.perf_counter()
    agent = NI4C(env, seed=seed, **overrides)
    record: dict = {}
    hooks: dict = {"quiet": True}
    if build_M is not None:
        hooks["stage2_loss"] = transformed_stage2_loss(agent, build_M)
    if extra.get("warm"):
        hooks["on_stage_end"] = lqr_warm_start(env, record)
    if extra.get("iterative"):
        # Algorithm 2 on a budget like the test's: 2 rounds x 1000 samples, 20 epochs
        agent.fit_iterative(
            rounds=2, n_per_round=1000, n_val=500, epochs=20, roa_n=500, roa_horizon=5.0, **hooks
        )
    else:
        agent.fit(**BUDGET, **hooks)
    fit_s = time.perf_counter() - t0
    eig = np.linalg.eigvals(closed_loop_jacobian(env, agent.policy))
    K, pol64 = policy_gains(agent)
    eig64 = np.linalg.eigvals(closed_loop_jacobian(env, pol64))
    roa = estimate_roa(env, agent.policy, n=roa_n, seed=100 + seed, horizon=horizon)
    hyp, true = axis_slopes(agent, env)
    row = {
        "env": env_name,
        "variant": variant,
        "seed": seed,
        "max_re": float(eig.real.max()),
        "max_re64": float(eig64.real.max()),
        "hurwitz": bool(eig.real.max() < 0),
        "K": np.round(K[0] if K.shape[0] == 1 else K, 3).tolist(),
        "roa": float(roa.fraction),
        "axis_slope_hyp": np.round(hyp, 3).tolist(),
        "axis_slope_true": np.round(true, 3).tolist(),
        "stage2_val": float(min(agent.learning_curves.get("stage2/val_loss", [np.nan]))),
        "fit_s": round(fit_s, 2),
        "K_warm_start": (
            np.round(record["K_warm_start"], 3).tolist() if "K_warm_start" in record else None
        ),
        "changes_system_spec": bool(extra.get("changes_system_spec", False)),
    }
    return row


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--variants", nargs="+", default=list(VARIANTS))
    p.add_argument("--envs", nargs="+", default=["cartpole", "2link"])
    p.add_argument("--roa-n", type=int, default=2000)
    p.add_argument("--horizon", type=float, default=10.0)
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args(argv)
    from ni4c_learn.io import atomic_write_json

    torch.set_num_threads(1)
    rows = []
    for variant in args.variants:
        for env_name in args.envs:
            for seed in args.seeds:
                row = run_one(env_name, variant, seed, args.roa_n, args.horizon)
                rows.append(row)
                print(json.dumps(row), flush=True)
                atomic_write_json(args.out, {"args": vars(args), "rows": rows})
    summarise(rows)
    print(f"wrote {args.out}")
    return rows


def summarise(rows: list[dict]) -> None:
    """One line per (variant, env): Hurwitz count, max_re per seed, mean ROA."""
    keys = sorted({(r["variant"], r["env"]) for r in rows}, key=lambda k: (k[0], k[1]))
    print(
        f"{'variant':20s} {'env':9s} hurwitz  max_re (per seed)          max_re64 (per seed)"
        "         roa"
    )
    for v, e in keys:
        rs = [r for r in rows if r["variant"] == v and r["env"] == e]
        mr = " ".join(f"{r['max_re']:+.3f}" for r in rs)
        mr64 = " ".join(f"{r['max_re64']:+.3f}" for r in rs)
        roa = np.mean([r["roa"] for r in rs])
        nh = sum(r["max_re"] < 0 for r in rs)
        print(f"{v:20s} {e:9s} {nh}/{len(rs)}      {mr:26s} {mr64:26s} {roa:.3f}")


if __name__ == "__main__":
    main()
