"""NI4C networks: Theorem 1 with random weights, bounded policy, ĝ(x, 0) = 0, normalisation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_ni4c_plants import double_integrator, inverted_pendulum, tracking_integrator

from ni4c_envs import ControlEnv, ControlSystem
from ni4c_learn import NI4C
from ni4c_learn.data import collect
from ni4c_learn.model import compute_scales

torch.set_num_threads(1)


def _four_state_env(Q=(0.6, 0.32, 0.045, 0.035)):
    """A 4-state plant with Q weights spanning 1e-3..1 (as the n-link pendulum's)."""

    def f(x, u):
        return np.concatenate([x[:, 2:], np.sin(x[:, :2]) * 9.0 + 3.0 * u], axis=1)

    return ControlEnv(
        ControlSystem(
            name="four",
            state_dim=4,
            action_dim=2,
            dt=0.01,
            f=f,
            state_bounds=[[-np.pi] * 2 + [-10] * 2, [np.pi] * 2 + [10] * 2],
            train_region=[[-1, -1, -3, -3], [1, 1, 3, 3]],
            Q=list(Q),
            alpha=0.5,
            u_low=[-10, -10],
            u_high=[10, 10],
            angle_indices=[0, 1],
        )
    )


@pytest.mark.parametrize("Q", [(0.6, 0.32, 0.045, 0.035), (0.5, 0.35, 1e-3, 1e-3)])
def test_theorem1_holds_for_random_weights(Q):
    env = _four_state_env(Q)
    agent = NI4C(env, seed=3)
    m = agent.model
    rng = np.random.default_rng(0)
    x = torch.as_tensor(env.unwrapped.system.sample(rng, 10_000, "X"), dtype=torch.float64)
    m64 = m.double()
    with torch.no_grad():
        fs = m64.fs(x)
        e = m64.emap.error(x)
        Qt = m64.fs.Q
        v = torch.einsum("bi,ij,bj->b", e, Qt, e)
        vdot = (2.0 * e @ Qt * fs).sum(-1)
        p = m64.p(x)
    alpha = env.unwrapped.system.alpha
    # decay bound holds wherever ||grad V||^2 >= eps (everywhere here but a null set)
    assert torch.all(vdot <= -alpha * v + 1e-9 * (1 + v)), float((vdot + alpha * v).max())
    assert float(v.min()) > 0
    sym = 0.5 * (p + p.transpose(-1, -2))
    assert float(torch.linalg.eigvalsh(sym).min()) >= -1e-9
    skew = p - sym
    assert float(skew.abs().max()) > 1e-3  # the skew part B − Bᵀ is really used


def test_random_weight_hypothesis_drives_starts_to_origin():
    """The paper's Fig. 3: f_s with untrained nets is globally stable."""
    env = inverted_pendulum()
    agent = NI4C(env, seed=1)
    m = agent.model.double()
    rng = np.random.default_rng(1)
    x = torch.as_tensor(rng.uniform([-3, -8], [3, 8], size=(200, 2)))
    with torch.no_grad():
        v0 = m.fs.lyapunov(m.emap.error(x))
        dt = 0.01
        for _ in range(1500):  # 15 s of RK4 on the hypothesis (no angle wrap: e = x here)
            k1 = m.fs(x)
            k2 = m.fs(x + 0.5 * dt * k1)
            k3 = m.fs(x + 0.5 * dt * k2)
            k4 = m.fs(x + dt * k3)
            x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        v1 = m.fs.lyapunov(m.emap.error(x))
    # V <= V0 exp(-alpha t) with alpha = 0.5, t = 15: at least 1e-3 of V0 (with slack)
    assert torch.all(v1 <= v0 * np.exp(-0.5 * 15) * 1.05 + 1e-12)


def test_plain_mlp_hypothesis_is_not_stable():
    """Contrast (Fig. 3a): an unconstrained random MLP vector field does not contract V."""
    env = inverted_pendulum()
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(2, 64), torch.nn.ReLU(), torch.nn.Linear(64, 2))
    x = torch.randn(10_000, 2) * 2
    with torch.no_grad():
        vdot = (2.0 * x * torch.tensor([1.0, 0.1]) * net(x)).sum(-1)
    del env
    assert float((vdot > 0).float().mean()) > 0.05


@pytest.mark.parametrize("bounds", [(-1.0, 1.0, 0.0), (-1.0, 3.0, 0.5), (-2.0, 0.5, 0.0)])
def test_policy_bounded_everywhere_and_exact_at_eq(bounds):
    lo, hi, ueq = bounds
    env = double_integrator(u_low=lo, u_high=hi, u_eq=ueq)
    agent = NI4C(env, seed=0, preset="near-eq")  # the paper's MLP policy
    # scale the last layer up so that the tanh saturates on both sides
    with torch.no_grad():
        agent.model.pi.m.out.weight.mul_(200.0)
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-1, 1, (50_000, 2)), rng.uniform(-1e4, 1e4, (50_000, 2))])
    u = agent.policy(x)
    assert u.shape == (100_000, 1)
    assert np.all(u >= lo) and np.all(u <= hi)
    assert u.min() < lo + 0.05 * (hi - lo) and u.max() > hi - 0.05 * (hi - lo)  # both ends used
    assert agent.policy(np.zeros(2))[0] == ueq
    seeded = NI4C(env, seed=0, preset="seeded")  # the LQR-seeded policy: a large linear part
    with torch.no_grad():
        seeded.model.pi.gain.fill_(50.0)
    u = seeded.policy(x)
    assert np.all(u >= lo) and np.all(u <= hi)
    assert u.min() < lo + 0.05 * (hi - lo) and u.max() > hi - 0.05 * (hi - lo)
    assert seeded.policy(np.zeros(2))[0] == ueq
    with torch.no_grad():
        ut = agent.model.pi(torch.zeros(3, 2))
    assert torch.all(ut == torch.tensor(np.float32(ueq)))


def test_input_effect_zero_at_zero_input_exactly():
    env = _four_state_env()
    agent = NI4C(env, seed=0)
    x = torch.as_tensor(np.random.default_rng(0).uniform(-3, 3, (1000, 4)), dtype=torch.float32)
    with torch.no_grad():
        g0 = agent.model.g(x, torch.zeros(1000, 2))
        g1 = agent.model.g(x, torch.ones(1000, 2))
    assert torch.all(g0 == 0)
    assert float(g1.abs().max()) > 0


def test_policy_input_validation():
    agent = NI4C(double_integrator(), seed=0)
    with pytest.raises(ValueError, match=r"\(B, 2\)"):
        agent.policy(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="NaN"):
        agent.policy(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="unknown NI4C options"):
        NI4C(double_integrator(), seed=0, hidden_size=3)


def test_hypothesis_uses_error_coordinates_only():
    env = tracking_integrator()  # error_indices = [0]; phase is exogenous
    agent = NI4C(env, seed=0)
    x = torch.tensor([[0.5, 0.3], [0.5, -2.0]])
    with torch.no_grad():
        fs = agent.model.fs(x)
        p = agent.model.p(x)
    assert fs.shape == (2, 1) and p.shape == (2, 1, 1)
    assert not torch.allclose(p[0], p[1])  # P sees the phase
    assert torch.all(fs * x[:, :1] < 0)  # V = Q e² decays
    assert agent.policy(np.zeros((4, 2))).shape == (4, 1)


def test_normalisation_survives_identically_zero_row():
    from test_ni4c_plants import zero_row_plant

    env = zero_row_plant()
    agent = NI4C(env, seed=0)
    data = collect(env, 500, seed=0)
    assert np.all(data.f0[:, 1] == 0.0)  # heading rate without steering
    sc = compute_scales(env.unwrapped.system, data, agent.config)
    assert np.all(np.isfinite(sc["res_scale"])) and np.all(np.isfinite(sc["g_scale"]))
    # the zero row is scaled by the spread of its input effect, not by ~0
    assert sc["res_scale"][1] > 0.1 * sc["res_scale"].max()
    # a row that is zero everywhere (f0 and g) is floored, never divided by zero
    data.fu[:, 1] = data.f0[:, 1]
    sc = compute_scales(env.unwrapped.system, data, agent.config)
    floor = agent.config.stages.scale_floor
    assert sc["res_scale"][1] == pytest.approx(floor * sc["res_scale"].max())
    agent.fit(n_train=300, n_val=100, epochs=2, progress=False)
    assert all(np.isfinite(c).all() for c in agent.learning_curves.values())


def test_theorem1_holds_with_preconditioned_P_after_scales():
    """The balanced preconditioner D is data-dependent; P = D(ÃᵀÃ + B̃ − B̃ᵀ)D keeps Theorem 1."""
    from ni4c_learn.model import NI4CModel

    env = _four_state_env((0.5, 0.35, 1e-3, 1e-3))
    sys_ = env.unwrapped.system
    agent = NI4C(env, seed=0)
    sc = compute_scales(sys_, collect(env, 500, seed=0), agent.config)
    m = NI4CModel(sys_, agent.config, sc).double()
    assert float(m.p.d.max() / m.p.d.min()) > 5  # Q 1e-3 coordinates get a larger D
    x = torch.as_tensor(sys_.sample(np.random.default_rng(1), 10_000, "X"))
    with torch.no_grad():
        e = m.emap.error(x)
        v = m.fs.lyapunov(e)
        vdot = (2.0 * e @ m.fs.Q * m.fs(x)).sum(-1)
        p = m.p(x)
    assert torch.all(vdot <= -sys_.alpha * v + 1e-9 * (1 + v))
    sym = 0.5 * (p + p.transpose(-1, -2))
    assert float(torch.linalg.eigvalsh(sym).min()) >= -1e-9


def test_near_eq_box_is_v_balanced_and_inside_the_box():
    from ni4c_learn.data import near_eq_box, sample_states

    env = _four_state_env((0.5, 0.35, 1e-3, 1e-3))
    sys_ = env.unwrapped.system
    box = near_eq_box(sys_, "train", 1.0, "lyapunov")
    h = box[1] - sys_.x_eq
    corner_v = np.diag(sys_.Q) * h**2
    assert np.allclose(corner_v, corner_v[0])  # equal V contribution per coordinate
    assert np.all(box[0] >= sys_.train_region[0] - 1e-12)
    assert np.all(box[1] <= sys_.train_region[1] + 1e-12)
    x = sample_states(sys_, np.random.default_rng(0), 1000, "train", 0.3, 1.0, "lyapunov")
    inside = np.all((x >= box[0]) & (x <= box[1]), axis=1)
    assert 0.3 <= inside.mean() < 0.45  # 30% from the small box plus the few uniform ones in it


@pytest.mark.parametrize("weighting", ["none", "lyapunov"])
def test_training_losses_match_the_reference_modules(weighting):
    """The losses on precomputed per-sample tensors equal the plain modules' eq. 7 / eq. 11."""
    from ni4c_learn.model import (
        NI4CModel,
        stage1_loss,
        stage1_tensors,
        stage2_loss,
        stage2_tensors,
    )

    env = tracking_integrator()
    sys_ = env.unwrapped.system
    agent = NI4C(env, seed=0, weighting=weighting)
    tc = agent.config.stages
    data = collect(env, 256, seed=0)
    m = NI4CModel(sys_, agent.config, compute_scales(sys_, data, agent.config))
    m = m.double()
    m.eval()
    x, u = torch.as_tensor(data.x), torch.as_tensor(data.u)
    gn = torch.as_tensor(data.fu - data.f0) / m.g.out_scale
    f0e = torch.as_tensor(data.f0)[:, list(sys_.error_indices)]
    with torch.no_grad():
        ref1 = ((m.g.normalised(x, u) - gn) ** 2).sum(-1).mean()
        if m.f0 is not None:  # the drift of the learned model, trained in stage 1 as well
            f0 = torch.as_tensor(data.f0)
            ref1 = ref1 + (((m.f0(x) - f0) / m.f0.out_scale) ** 2).sum(-1).mean()
        fast1 = stage1_loss(m)(*stage1_tensors(m, data))
        r2 = (m.closed_loop_residual(x, f0e) ** 2).sum(-1)
        if weighting == "none":
            ref2 = r2.mean()
        else:
            c = tc.weight_c
            ref2 = (r2 * (1 + c) / (m.weight_distance(x) + c)).mean()
        fast2 = stage2_loss(m)(*stage2_tensors(m, data, agent.config))
    assert float(fast1) == pytest.approx(float(ref1), rel=1e-9)
    assert float(fast2) == pytest.approx(float(ref2), rel=1e-9)
