"""Certified ROA (`ni4c_learn.judge.certify`): analytic levels, soundness, failures, CLI."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

import ni4c_envs  # noqa: F401
from baselines.lqr import LQR
from ni4c_envs import ControlEnv, ControlSystem
from ni4c_learn.judge.certify import certified_summary, certify_roa, classify, lqr_riccati
from ni4c_learn.judge.roa import estimate_roa
from ni4c_learn.judge.rollout import rollout

FAST = dict(n=4000, n_search=4000, restarts=16, search_steps=15, n_volume=4000)


def _di(x, u):
    return np.stack([x[:, 1], u[:, 0]], axis=1)


def _double_integrator(bound: float, umax: float = 1.0) -> ControlEnv:
    return ControlEnv(ControlSystem(
        name="di", state_dim=2, action_dim=1, dt=0.01, f=_di, u_low=[-umax], u_high=[umax],
        state_bounds=[[-bound, -bound], [bound, bound]],
        train_region=[[-0.2, -0.2], [0.2, 0.2]], Q=np.diag([1.0, 1.0]), alpha=0.5))


def _levels(lqr: LQR, bound: float, umax: float = 1.0) -> tuple[float, float]:
    S = lqr_riccati(lqr)
    Si = np.linalg.inv(S)
    c_x = bound**2 / np.diag(Si).max()
    c_sat = umax**2 / float((lqr.K @ Si @ lqr.K.T)[0, 0])
    return c_x, c_sat


@pytest.fixture(scope="module")
def di_wide():
    env = _double_integrator(3.0)
    return env, LQR(env, R=1.0).fit()


def _converge(env, cert, policy, n=1000, seed=3):
    """States drawn uniformly from the certified set, simulated by the ROA rule for 20 s."""
    s = env.unwrapped.system
    x = cert.sample(n, seed=seed)
    assert len(x) == n and cert.contains(x).all()
    return rollout(s, policy, x, n_steps=2000).success


def test_lqr_linear_plant_saturation_free_level_is_analytic(di_wide):
    env, lqr = di_wide
    c_x, c_sat = _levels(lqr, 3.0)
    assert c_sat < c_x
    cert = certify_roa(env, lqr, avoid_saturation=True, **FAST)
    assert cert.v_source.startswith("LQR Riccati")
    assert abs(cert.c / min(c_x, c_sat) - 1.0) < 0.01
    assert cert.plant_queries > 0 and cert.confidence == pytest.approx(0.999)
    assert cert.violation_bound == pytest.approx(np.log(1e3) / cert.n_checked)
    assert cert.recheck(20_000, seed=5) == (20_000, 0)
    # the continuous-time variant finds the same saturation-free level
    cont = certify_roa(env, lqr, avoid_saturation=True, condition="continuous", **FAST)
    assert abs(cont.c / c_sat - 1.0) < 0.01


def test_lqr_linear_plant_box_level_is_analytic_and_sampled_states_converge():
    env = _double_integrator(0.4)
    lqr = LQR(env, R=1.0).fit()
    c_x, c_sat = _levels(lqr, 0.4)
    assert c_x < c_sat
    cert = certify_roa(env, lqr, **FAST)
    assert abs(cert.c / c_x - 1.0) < 0.01
    assert _converge(env, cert, lqr.policy).all()


def test_saturated_lqr_certifies_beyond_the_linear_region_and_stays_sound(di_wide):
    env, lqr = di_wide
    _, c_sat = _levels(lqr, 3.0)
    cert = certify_roa(env, lqr, **FAST)
    assert cert.c > c_sat  # saturated LQR still decreases e^T S e past |Kx| = 1
    assert 0 < cert.fraction < 1 and cert.fraction_ci95[0] <= cert.fraction
    assert _converge(env, cert, lqr.policy).all()
    roa = estimate_roa(env, lqr.policy, n=1000, seed=0, horizon=20.0)
    cls = classify(cert, roa)
    assert cls["sound"] and cls["contained"] > 0 and cls["contained_failed"] == 0
    # grid mode: a Lipschitz constant of g from central differences on X (times 2)
    sysm = env.unwrapped.system
    x = sysm.sample(np.random.default_rng(0), 20_000, "X")

    def g(z):
        return cert.V(sysm.step(z, lqr.policy(z))) - (1 - 0.01 * sysm.dt) * cert.V(z)

    grad = [(g(x + 1e-6 * d) - g(x - 1e-6 * d)) / 2e-6 for d in np.eye(2)]
    L = 2.0 * np.linalg.norm(np.stack(grad, axis=1), axis=1).max()
    grid = certify_roa(env, lqr, mode="grid", lipschitz=L, grid_spacing=0.005, **FAST)
    assert c_sat < grid.c <= cert.c * 1.001 and grid.confidence == 1.0
    assert _converge(env, grid, lqr.policy).all()
    summ = certified_summary(env, lqr, roa, **FAST)
    json.dumps(summ)
    assert summ["classifier"]["contained_failed"] == 0


def _cubic_env() -> ControlEnv:
    def f(x, u):
        return -x + x**3 + 0.0 * u

    return ControlEnv(ControlSystem(
        name="cubic", state_dim=1, action_dim=1, dt=0.01, f=f, u_low=[-1.0], u_high=[1.0],
        state_bounds=[[-2.0], [2.0]], train_region=[[-0.5], [0.5]], Q=[[1.0]], alpha=0.5))


def _zero(x):
    return np.zeros((x.shape[0], 1))


def test_cubic_sampled_and_grid_stay_inside_the_unit_interval():
    env = _cubic_env()
    cert = certify_roa(env, _zero, **FAST)
    assert cert.c > 0 and "fitted" in cert.v_source
    xs = np.linspace(-2, 2, 4001)[:, None]
    inside = xs[cert.contains(xs), 0]
    assert np.abs(inside).max() < 1.0 and np.abs(inside).max() > 0.9
    assert _converge(env, cert, _zero).all()
    # grid mode with a Lipschitz constant of g (bounded from |g'| on the box, times 2)
    xg = np.linspace(-2, 2, 2001)[:, None]
    g = cert.V(env.unwrapped.system.step(xg, _zero(xg))) - (1 - 0.01 * 0.01) * cert.V(xg)
    L = 2.0 * np.abs(np.diff(g) / np.diff(xg[:, 0])).max()
    grid = certify_roa(env, _zero, mode="grid", lipschitz=L, grid_spacing=1e-4, **FAST)
    assert grid.confidence == 1.0 and 0 < grid.c <= cert.c * 1.001
    inside = xs[grid.contains(xs), 0]
    assert np.abs(inside).max() < 1.0


def test_unstable_loop_and_wrong_V_certify_nothing(di_wide):
    env, lqr = di_wide
    unstable = certify_roa(env, lambda x: x[:, :1] + x[:, 1:], **FAST)  # positive feedback
    assert unstable.c == 0 and not unstable.contains(np.zeros((1, 2))).any()
    assert "certifies nothing" in unstable.statement

    def wrong(x):  # positive definite, but the loop raises it near the origin
        return x[..., 0] ** 2 + 0.01 * x[..., 1] ** 2

    bad = certify_roa(env, lqr, V=wrong, **FAST)
    assert bad.c == 0 and len(bad.counterexamples) > 0
    neg = certify_roa(env, lqr, V=lambda x: -(x[:, 0] ** 2 + x[:, 1] ** 2), **FAST)
    assert neg.c == 0


def test_torch_V_and_duck_typed_lyapunov_function(di_wide):
    torch = pytest.importorskip("torch")
    env, lqr = di_wide
    S = torch.tensor(lqr_riccati(lqr))

    def v_torch(x):
        x = torch.as_tensor(x)
        return torch.einsum("bi,ij,bj->b", x, S, x)

    class WithV:
        policy = staticmethod(lqr.policy)

        def lyapunov_function(self):
            return v_torch

    a = certify_roa(env, WithV(), avoid_saturation=True, condition="continuous", **FAST)
    _, c_sat = _levels(lqr, 3.0)
    assert a.v_source.startswith("method's lyapunov_function") and abs(a.c / c_sat - 1) < 0.02

    class NI4C:  # the learner before it grows a lyapunov_function()
        policy = staticmethod(lqr.policy)

    b = certify_roa(env, NI4C(), **FAST)
    assert "fallback" in b.v_source and any("falls back" in n for n in b.notes)


def test_cli_certifies_a_saved_lqr(tmp_path, capsys):
    from ni4c_learn.judge.certify_cli import main

    env = gym.make("VehiclePath-v0")
    lqr = LQR(env, R=1e-2).fit()
    lqr.save(tmp_path / "m")
    out = tmp_path / "cert.json"
    rc = main(["--model", str(tmp_path / "m"), "--method", "lqr", "--env", "VehiclePath-v0",
               "--mode", "sampled", "--n", "3000", "--beta", "0.01", "--out", str(out)])
    assert rc == 0
    d = json.loads(out.read_text())
    assert d["c"] > 0 and d["confidence"] == pytest.approx(0.99) and d["plant_queries"] > 0
    cert = certify_roa(env, lqr, n=3000, beta=0.01)
    assert _converge(env, cert, lqr.policy, n=1000).all()
    assert '"statement"' in capsys.readouterr().out
