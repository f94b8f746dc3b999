"""The learner's Lyapunov functions: Theorem 1's properties by construction, training, files."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import ni4c_envs  # noqa: F401
from ni4c_learn import NI4C
from ni4c_learn.lyapunov import ConvexV, QuadraticV
from ni4c_learn.nets import ErrorMap, PNet, StableHypothesis


def _spd(n, seed):
    a = np.random.default_rng(seed).normal(size=(n, n))
    return a @ a.T + 0.5 * np.eye(n)


@pytest.mark.parametrize("make", [
    lambda Q: QuadraticV(Q),
    lambda Q: QuadraticV(Q, trainable=True),
    lambda Q: ConvexV(Q, np.array([1.0, 2.0, 0.5])),
])
def test_v_is_positive_definite_with_the_autograd_gradient(make):
    torch.manual_seed(0)
    Q = _spd(3, 0)
    V = make(Q)
    for p in V.parameters():  # any weights, not only the starting ones
        p.data.add_(0.5 * torch.randn_like(p))
    e = torch.randn(256, 3) * 2.0
    v, grad = V.value_grad(e)
    assert v.shape == (256, 1) and grad.shape == (256, 3)
    lam = float(torch.linalg.eigvalsh(V.matrix().detach().double()).min())
    assert lam > 0
    assert torch.all(v.squeeze(-1) >= 0.999 * lam * (e * e).sum(-1))  # V ≥ λ_min ‖e‖²
    v0, g0 = V.value_grad(torch.zeros(1, 3))
    assert float(v0.detach()) == pytest.approx(0.0, abs=1e-6)
    assert float(g0.detach().abs().max()) < 1e-5
    # the gradient is V's: a central difference along a random direction agrees
    d = torch.randn(256, 3, dtype=torch.float64)
    Vd = make(Q).double()
    Vd.load_state_dict({k: t.double() for k, t in V.state_dict().items()})
    ed = e.double()
    h = 1e-5
    fd = (Vd(ed + h * d) - Vd(ed - h * d)) / (2 * h)
    _, gd = Vd.value_grad(ed)
    np.testing.assert_allclose(fd.detach().numpy(), (gd * d).sum(-1).detach().numpy(),
                               rtol=1e-5, atol=1e-7)
    # strictly convex ⇒ ∇V ≠ 0 away from 0: ∇V·e ≥ 2λ_min‖e‖² > 0 (Theorem 1's condition)
    assert torch.all((grad * e).sum(-1) > 0)


def test_convex_v_theorem1_decrease_holds_for_random_weights():
    torch.manual_seed(1)
    ne = 4
    emap = ErrorMap(torch.zeros(ne), torch.zeros(ne), torch.ones(ne), range(ne), ())
    V = ConvexV(_spd(ne, 1), np.ones(ne))
    for p in V.parameters():
        p.data.add_(torch.randn_like(p))
    fs = StableHypothesis(PNet(emap, ne, ne), V, alpha=0.7)
    x = torch.randn(512, ne) * 3
    v, grad = V.value_grad(x)
    vdot = (grad * fs(x)).sum(-1)
    assert torch.all(vdot <= -0.7 * v.squeeze(-1) * (1 - 1e-4) + 1e-6)


@pytest.mark.parametrize("opts", [{"lyapunov_trained": True}, {"lyapunov": "neural"}])
def test_trained_v_moves_in_stage2_and_survives_save_load(tmp_path, opts):
    env = gym.make("NLinkPendulum-v0", n=2)
    agent = NI4C(env, seed=0, **opts)
    agent.fit(n_train=300, n_val=150, epochs=2, quiet=True)
    Q_start = np.asarray(agent.fitted_.Q)
    V = agent.model.fs.V
    assert any(p.requires_grad for p in V.parameters())
    moved = float(np.abs(V.matrix().detach().numpy() - Q_start).max())
    assert moved > 1e-6  # the quadratic part was trained, not left at the Riccati start
    x = np.random.default_rng(0).uniform(-0.5, 0.5, size=(16, 4))
    fn = agent.lyapunov_function()
    agent.save(tmp_path / "m")
    back = NI4C.load(tmp_path / "m", env)
    np.testing.assert_allclose(back.lyapunov_function()(x), fn(x), rtol=1e-6)
    np.testing.assert_allclose(back.policy(x), agent.policy(x), rtol=1e-6, atol=1e-7)
    assert (hasattr(fn, "S")) == (opts.get("lyapunov") != "neural")
