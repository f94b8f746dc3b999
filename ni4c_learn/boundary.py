"""The boundary stage: π's learned part trained on the learned model to keep states inside X.

Where a plant's ROA box reaches the edge of X (the 2-link's box *is* X: |ω| ≤ 10), many of a
saturated LQR law's failures leave X within a few steps of the start: the linear law does not
brake hard enough where a velocity is already near its bound. The data never show that edge
(they cover the training box), but the learned model ``f̂₀ + ĝ`` extrapolates to it, and over a
short horizon its prediction is good enough to act on.

`train_boundary` widens the reach of π's learned part (`ni4c_learn.nets.BoundedPolicy`) from
the data's box to the ROA box and trains only that part, by backpropagation through
``horizon`` seconds of the model (the project's RK4 at the plant's dt) from uniform starts of
the ROA box, on

    loss = mean over starts and steps of  Σ_i relu(|x_i − c_i| / h_i − MARGIN)²
                                        + weight · ‖(π(x) − π_seed(x)) / (u_high − u_low)‖²

(c, h: centre and half-width of X's bounded, non-angle coordinates): a soft barrier just inside
X's bounds, and a pull towards the seed law (the saturated LQR design) everywhere else, so the
stabilising behaviour is kept. The learned part still vanishes to third order at x_eq, so the
closed loop's Jacobian there stays the LQR loop's. The fit then compares the result with the
seed on the learned model (`ni4c_learn.surrogate.keep_better_policy`) and keeps it only if the
model's ROA is strictly larger. No plant samples are spent.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ni4c_envs.system import rk4_step

if TYPE_CHECKING:
    from ni4c_learn.config import TrainConfig
    from ni4c_learn.trainer import NI4C

__all__ = ["finish_policy", "train_boundary", "learned_part_only", "MARGIN", "BATCH", "LR"]

MARGIN = 0.9  # the barrier starts at 90% of each bounded coordinate's half-width
BATCH = 256  # starts per optimiser step (512 took 1.5x as long, no larger ROA)
LR = 1e-3  # Adam's learning rate


def train_boundary(agent: NI4C, steps: int, horizon: float, weight: float,
                   log: Any = None) -> dict[str, Any]:
    """Run the boundary stage on ``agent`` (fitted, seeded policy, model with a drift net).

    Returns ``{"steps", "horizon", "weight", "barrier_first", "barrier_last", "seconds"}``
    (the barrier term's mean over the first and the last 10% of the steps)."""
    m, system = agent.model, agent.system
    if m.f0 is None or not m.pi.seeded:
        raise ValueError("the boundary stage needs policy='lqr' and gain_choice='model'")
    steps, n_steps = int(steps), max(1, int(round(float(horizon) / system.dt)))
    X = np.asarray(system.region("X"), dtype=np.float64)
    bounded = [i for i in range(system.state_dim)
               if i not in set(system.angle_indices) and np.all(np.isfinite(X[:, i]))]
    if not bounded or steps < 1:
        return {"steps": 0, "horizon": float(horizon), "weight": float(weight),
                "barrier_first": None, "barrier_last": None, "seconds": 0.0}
    centre = torch.as_tensor(0.5 * (X[0] + X[1])[bounded], dtype=torch.float32)
    half = torch.as_tensor(0.5 * (X[1] - X[0])[bounded], dtype=torch.float32)
    span = torch.as_tensor(system.u_high - system.u_low, dtype=torch.float32)
    box = torch.as_tensor(system.region("roa"), dtype=torch.float32)
    pi = m.pi
    gen = torch.Generator().manual_seed(agent.seed + 17)
    seed_scale = torch.zeros(BATCH, 1)

    def field(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return m.f0(x) + m.g(x, u)

    barrier_log = []
    t0 = time.perf_counter()
    m.train(False)
    with learned_part_only(agent, box) as trainable:  # it now acts over the whole ROA box
        opt = torch.optim.Adam(trainable, lr=LR)
        for _step in range(steps):
            x = box[0] + (box[1] - box[0]) * torch.rand(BATCH, system.state_dim, generator=gen)
            barrier = deviation = 0.0
            for _ in range(n_steps):
                u = pi(x)
                with torch.no_grad():
                    u_seed = pi(x, learned=seed_scale)
                deviation = deviation + (((u - u_seed) / span) ** 2).sum(-1)
                x = rk4_step(field, x, u, system.dt)
                over = torch.relu((x[:, bounded] - centre).abs() / half - MARGIN)
                barrier = barrier + (over * over).sum(-1)
            loss = (barrier + float(weight) * deviation).mean() / n_steps
            opt.zero_grad()
            loss.backward()
            opt.step()
            barrier_log.append(float(barrier.detach().mean()) / n_steps)
            if log is not None:
                log.point("boundary/loss", loss.item())
    tenth = max(1, steps // 10)
    return {"steps": steps, "horizon": float(horizon), "weight": float(weight),
            "barrier_first": float(np.mean(barrier_log[:tenth])),
            "barrier_last": float(np.mean(barrier_log[-tenth:])),
            "seconds": time.perf_counter() - t0}


@contextlib.contextmanager
def learned_part_only(agent: NI4C, box: Any) -> Iterator[list[torch.nn.Parameter]]:
    """Within the block only π's learned part trains (its parameters are yielded; every other
    parameter of the model is frozen, and restored after), and it acts over ``box`` (a
    ``(2, nx)`` box of states): its reach (`ni4c_learn.nets.BoundedPolicy`) is widened to the
    box's corners for good."""
    m, pi = agent.model, agent.model.pi
    with torch.no_grad():
        corners = m.emap.normalise(torch.as_tensor(box, dtype=torch.float32))
        far = (corners - m.emap.normalise(m.emap.x_eq)).abs().amax(0)
        pi.reach.copy_(torch.maximum(pi.reach, far))
    trainable = list(pi.m.parameters())
    frozen = [p for p in m.parameters() if all(p is not q for q in trainable)]
    was = [p.requires_grad for p in frozen]
    for p in frozen:
        p.requires_grad_(False)
    try:
        yield trainable
    finally:
        for p, r in zip(frozen, was, strict=True):
            p.requires_grad_(r)


def finish_policy(agent: NI4C, tc: TrainConfig, n_data: int, log: Any = None) -> None:
    """After stage 2: keep π's learned part only where the learned model favours it
    (`ni4c_learn.surrogate.keep_better_policy`, recorded as ``design_choice["final"]``), then,
    with boundary steps (``tc.boundary_for(n_data)``), the boundary stage and the same
    comparison once more (``design_choice["boundary_stage"]`` and ``["boundary"]``), then, with
    ``tc.swing_for(n_data)`` steps, the swing stage (`ni4c_learn.swing`; ``["swing_stage"]``,
    ``["swing"]``). A stage's π replaces the one before it only if the model scores it strictly
    above both the seed and that π (the comparisons run on the same starts); else a π before
    it that beat the seed is restored (``kept == "before"``). Last, with a safety filter
    (``safety_filter`` > 0), `ni4c_learn.shield.choose_filter` keeps it only where the model
    favours it (``design_choice["safety_filter"]``)."""
    from ni4c_learn.surrogate import keep_better_policy

    choice = dict(agent.design_choice or {})
    n, horizon = 2 * tc.starts_for(n_data), tc.select_horizon
    t0 = time.perf_counter()
    choice["final"] = keep_better_policy(agent, n, horizon)
    choice["final"]["seconds"] = time.perf_counter() - t0
    # the π now: its model score on the comparisons' starts, and whether it is the seed law
    state = (max(choice["final"]["trained"], choice["final"]["seed"]),
             choice["final"]["kept"] == "seed")
    stages = []
    if tc.boundary_for(n_data):
        stages.append(("boundary", lambda: train_boundary(
            agent, tc.boundary_for(n_data), tc.boundary_horizon, tc.boundary_weight, log)))
    if tc.swing_for(n_data):
        from ni4c_learn.swing import train_swing

        stages.append(("swing", lambda: train_swing(agent, tc.swing_for(n_data), log)))
    for name, run in stages:
        t0 = time.perf_counter()
        before = {k: v.detach().clone() for k, v in agent.model.pi.state_dict().items()}
        choice[f"{name}_stage"] = run()
        choice[name] = keep_better_policy(agent, n, horizon)
        state = _keep_stage(agent, choice[name], before, state)
        choice[name]["seconds"] = time.perf_counter() - t0
    if agent.model_config.safety_filter > 0:
        from ni4c_learn.shield import choose_filter

        t0 = time.perf_counter()
        choice["safety_filter"] = choose_filter(agent, n, horizon)
        choice["safety_filter"]["seconds"] = time.perf_counter() - t0
    agent.design_choice = choice


def _keep_stage(agent: NI4C, compared: dict[str, Any], before: dict[str, torch.Tensor],
                state: tuple[float, bool]) -> tuple[float, bool]:
    """After a stage and its comparison with the seed (``compared``, which left π at the
    better of the two): restore the π before the stage unless the stage's π also beat it.
    ``state``: the π before's ``(score, is the seed law)``; returns the π kept's."""
    score, is_seed = state
    if compared["kept"] == "trained" and compared["trained"] > score:
        return compared["trained"], False
    if not is_seed:  # the π before beat the seed and the stage's π
        agent.model.pi.load_state_dict(before)
        compared["kept"] = "before"
        return score, False
    return max(compared["trained"], compared["seed"]), True  # the seed law, as before
