"""NI4C on every shipped env: after a short fit the *true* closed loop is Hurwitz at x_eq.

The cart-pole is the exception, and the reason is Theorem 1 itself, not the training: with the
paper's diagonal Q, ``∇Vᵀ f_s ≤ −αV`` on the cart-velocity axis ``e = (0, 0, v, 0)`` reads
``f_s,v · v ≤ −(α/2) v²`` for *any* P, while every stabilising linear feedback of this plant
pushes the cart along its own velocity (closed-loop ``∂v̇/∂v > 0``). Eq. 11 therefore prefers
unstable gains; the paper reports the same ("the pendulum attains the desired posture, but the
state of cart does not go to the origin"). `test_cartpole_theorem1_forbids_the_stabilising_sign`
checks both halves of that argument; ``benchmarks/cartpole_study.py`` measures 20 variants.
"""

from __future__ import annotations

import control
import gymnasium as gym
import numpy as np
import pytest
import torch

import ni4c_envs  # noqa: F401
from ni4c_learn import NI4C
from ni4c_learn.judge.linearize import closed_loop_jacobian

torch.set_num_threads(1)

SHIPPED = [
    ("NLinkPendulum-v0", {"n": 2}),
    ("NLinkPendulum-v0", {"n": 3}),
    ("VehiclePath-v0", {}),
    ("NLinkPendulumTrack-v0", {}),
]
SHORT_FIT = dict(n_train=2000, n_val=500, epochs=20, progress=False)


@pytest.mark.parametrize("env_id,kwargs", SHIPPED, ids=["2link", "3link", "vehicle", "track"])
def test_short_fit_true_closed_loop_is_hurwitz(env_id, kwargs):
    env = gym.make(env_id, **kwargs)
    agent = NI4C(env, seed=0, preset="near-eq").fit(**SHORT_FIT)
    J = closed_loop_jacobian(env, agent.policy)
    eig = np.linalg.eigvals(J)
    assert eig.real.max() < 0, f"{env_id}: closed-loop eigenvalues {np.round(eig, 3)}"
    sys_ = env.unwrapped.system
    assert np.array_equal(agent.policy(sys_.x_eq[None])[0], sys_.u_eq)


def _black_box_linearisation(env, h=1e-6):
    base, system = env.unwrapped, env.unwrapped.system
    x0, u0 = system.x_eq, system.u_eq
    A = np.stack([(base.f(x0 + h * e, u0) - base.f(x0 - h * e, u0)) / (2 * h)
                  for e in np.eye(system.state_dim)], axis=1)
    B = np.stack([(base.f(x0, u0 + h * e) - base.f(x0, u0 - h * e)) / (2 * h)
                  for e in np.eye(system.action_dim)], axis=1)
    return A, B


def test_cartpole_theorem1_forbids_the_stabilising_sign():
    env = gym.make("CartPole-NI4C-v0")
    system = env.unwrapped.system
    A, B = _black_box_linearisation(env)
    # (1) every stabilising linear feedback pushes the cart along its velocity: of 200,000 random
    # gains, the Hurwitz ones all have closed-loop dv'/dv > 0, and so does LQR with the system's Q
    rng = np.random.default_rng(0)
    K = rng.uniform(-60.0, 60.0, size=(200_000, 1, 4))
    A_cl = A[None] + B[None] @ K
    hurwitz = np.linalg.eigvals(A_cl).real.max(axis=1) < 0
    assert hurwitz.sum() > 100
    assert (A_cl[hurwitz, 2, 2] > 0).all()
    K_lqr, _, eig = control.lqr(A, B, system.Q, np.eye(1))
    assert np.real(eig).max() < 0 and (A - B @ K_lqr)[2, 2] > 0
    # (2) the trained hypothesis (any P) decays the cart velocity: f_s,v * v <= -(alpha/2) v^2
    # (with the system's diagonal Q, i.e. the paper's V; the default "seeded" learner fits V)
    agent = NI4C(env, seed=0, preset="near-eq").fit(**SHORT_FIT)
    v = np.linspace(-1.0, 1.0, 41)
    x = np.zeros((v.size, 4))
    x[:, 2] = v
    with torch.no_grad():
        fs = agent.model.fs(torch.as_tensor(x, dtype=torch.float32)).double().numpy()
    assert (fs[:, 2] * v <= -(system.alpha / 2) * v**2 + 1e-6).all()


@pytest.mark.parametrize(
    "env_id,kwargs",
    [*SHIPPED, ("CartPole-NI4C-v0", {}), ("VehiclePath-v0", {"curvature": 0.1})],
    ids=["2link", "3link", "vehicle", "track", "cartpole", "vehicle-curved"],
)
def test_default_learner_true_closed_loop_is_hurwitz_on_every_plant(env_id, kwargs):
    """The default ("seeded") learner: π's linear part is the black-box LQR gain, so the true
    closed loop at x_eq is Hurwitz on every plant, the cart-pole included."""
    env = gym.make(env_id, **kwargs)
    agent = NI4C(env, seed=1).fit(n_train=600, n_val=200, epochs=3, quiet=True)
    J = closed_loop_jacobian(env, agent.policy)
    assert np.linalg.eigvals(J).real.max() < 0
