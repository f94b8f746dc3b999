"""The swing stage: π's learned part trained on the learned model over seconds, towards x_eq.

A saturated linear law catches what it can reach directly; on the cart-pole that is ~0.58 of the
ROA box, because pushing hard to catch a falling pole drives the cart out of X within ~0.2 s,
while letting the pole swing through the hanging position and catching it on the other side
brings nearly every start home (PPO does). Such a policy must be optimised over whole
trajectories. `train_swing` does it on the learned model ``f̂₀ + ĝ``, for no plant samples:

* π's learned part (`ni4c_learn.nets.BoundedPolicy`) is widened to X with whole turns of the
  angles (`ni4c_learn.data.full_state_box`) and trained alone, from `BATCH` uniform ROA-box
  starts a step, by backpropagation through `HORIZON` seconds of the model (the project's RK4
  with steps of `SUBSTEPS` plant dt, the input held over each), the gradient truncated every
  `TRUNCATE` model steps; the first steps see 30% of the horizon, growing to all of it at
  `CURRICULUM` of the steps; Adam with a cosine decay to a tenth, gradient norm clipped at 1.
* Cost per model step: ``log(1 + V(e)/C)`` with V the learner's own Lyapunov function (the
  Riccati V of the default preset; the plant's Q, with its 1e-4 cart weights, let the cart
  drift away), plus a barrier ``Σ relu(|x_i − c_i|/h_i − 0.8)²`` near X's bounds, weighted by
  a soft survival ``Π sigmoid((1 − max_i |x_i − c_i|/h_i) / 0.05)`` (the ROA rule fails a start
  that leaves X); a start that has left X pays a fixed cost above the worst running cost, so
  leaving is never cheaper than struggling. A terminal term (weight 5) adds the last step's.
* Every `EVAL_EVERY` steps π is scored by its ROA on the model (`EVAL_STARTS` starts), and the
  best snapshot (the π before the stage included) is what the stage returns. A score of 1 ends
  the stage: no later snapshot could replace it. So does the first evaluation after a step on
  the whole horizon that scores no higher than the π before the stage: the whole-horizon cost
  has then led π below where it started, and the steps left, at a decaying rate, refine that.
  Where the stage helps (the cart-pole) it is ahead by then; where it never did (the pendulums,
  tracking and the vehicle, 15 of the record's 18 fits) the steps after it cost ~35% of the
  stage and none of their snapshots was kept in the end.

The fit then compares it with the π before it on the model (`ni4c_learn.surrogate`) and keeps it
only if it scores strictly higher. It needs data where the swings go (``x_box_fraction``): on
the training box and the ROA box alone the cart-pole's model is 38% off in ω̇ past |θ| ≈ 2 and
the stage's policies, good on the model, fail on the plant.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ni4c_envs.system import rk4_step
from ni4c_learn.boundary import learned_part_only
from ni4c_learn.data import full_state_box

if TYPE_CHECKING:
    from ni4c_learn.trainer import NI4C

__all__ = ["train_swing", "HORIZON", "SUBSTEPS", "TRUNCATE", "BATCH", "LR", "C", "CURRICULUM",
           "EVAL_EVERY", "EVAL_STARTS"]

HORIZON = 3.0  # seconds of the model per start
SUBSTEPS = 5  # plant dt per model step
TRUNCATE = 20  # model steps between gradient truncations
BATCH = 128
LR = 3e-3
C = 0.01  # the log cost's scale, in units of V
BARRIER_FROM = 0.8  # fraction of each bounded half-width where the barrier starts
BARRIER_WEIGHT = 10.0
TERMINAL_WEIGHT = 5.0
SURVIVAL_WIDTH = 0.05
DEAD_EXTRA = 5.0  # a start that left X pays this above the worst running log cost
CURRICULUM = 0.6  # fraction of the steps over which the horizon grows from 30% to all of it
EVAL_EVERY = 25
EVAL_STARTS = 200
EVAL_HORIZON = 10.0


def train_swing(agent: NI4C, steps: int, log: Any = None) -> dict[str, Any]:
    """Run the swing stage on ``agent`` (fitted, seeded policy, model with a drift net); leaves
    π at the best snapshot by model ROA. Returns ``{"steps", "steps_run", "best_model_roa",
    "best_step", "start_model_roa", "scores", "stopped", "seconds"}`` (``best_step`` -1: the π
    before the stage; ``scores``: ``[step, model ROA]`` of every evaluation; ``stopped``: why it
    ended before ``steps``, ``"perfect"`` or ``"behind"``, else None)."""
    from ni4c_learn.surrogate import SETTLE, learned_plant, model_roa

    m, system = agent.model, agent.system
    if m.f0 is None or not m.pi.seeded:
        raise ValueError("the swing stage needs policy='lqr' and gain_choice='model'")
    steps = int(steps)
    dt = system.dt * SUBSTEPS
    n_total = max(1, int(round(HORIZON / dt)))
    X = np.asarray(system.region("X"), dtype=np.float64)
    angles = list(system.angle_indices)
    bounded = [i for i in range(system.state_dim)
               if i not in set(angles) and np.all(np.isfinite(X[:, i]))]
    centre = torch.as_tensor(0.5 * (X[0] + X[1])[bounded], dtype=torch.float32)
    half = torch.as_tensor(0.5 * (X[1] - X[0])[bounded], dtype=torch.float32)
    box = torch.as_tensor(system.region("roa"), dtype=torch.float32)
    dead_cost = float(np.log1p(np.max(np.diag(system.Q)) * np.pi**2 / C)) + DEAD_EXTRA
    pi = m.pi
    plant = learned_plant(m, system)
    gen = torch.Generator().manual_seed(agent.seed + 17)

    def field(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return m.f0(x) + m.g(x, u)

    def score() -> float:
        return model_roa(plant, lambda x: agent.policy(x, safety=False), EVAL_STARTS,
                         EVAL_HORIZON, agent.seed + 5, settle=SETTLE)

    t0 = time.perf_counter()
    m.train(False)
    with learned_part_only(agent, full_state_box(system)) as trainable:  # it acts over all of X
        start = score()
        best = (start, {k: v.detach().clone() for k, v in pi.m.state_dict().items()}, -1)
        scores, run_steps = [[0, start]], 0
        if log is not None:
            log.point("swing/model_roa", start)
        opt = torch.optim.Adam(trainable, lr=LR)
        whole_from = int(math.ceil(CURRICULUM * steps))  # the first step with the whole horizon
        stopped = None
        for step in range(steps):
            if best[0] >= 1.0:
                stopped = "perfect"
                break
            if step > whole_from and scores[-1][0] == step and scores[-1][1] <= start:
                stopped = "behind"  # trained on the whole horizon, and no better than the start
                break
            run_steps = step + 1
            for group in opt.param_groups:  # cosine decay to a tenth
                group["lr"] = LR * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * step / steps)))
            grown = min(1.0, 0.3 + 0.7 * step / (CURRICULUM * steps))
            n_steps = max(2, int(round(grown * n_total)))
            x = box[0] + (box[1] - box[0]) * torch.rand(BATCH, system.state_dim, generator=gen)
            run = torch.zeros(BATCH)
            alive = torch.ones(BATCH)
            for k in range(n_steps):
                if k and k % TRUNCATE == 0:
                    x, alive = x.detach(), alive.detach()
                x = rk4_step(field, x, pi(x), dt)
                if angles:
                    wrapped = torch.remainder(x[:, angles] + math.pi, 2 * math.pi) - math.pi
                    x = x.index_copy(1, torch.as_tensor(angles), wrapped)
                reach = (x[:, bounded] - centre).abs() / half
                alive = alive * torch.sigmoid((1.0 - reach.amax(-1)) / SURVIVAL_WIDTH)
                over = torch.relu(reach - BARRIER_FROM)
                cost = torch.log1p(m.fs.lyapunov(m.emap.error(x)) / C)
                step_cost = cost + BARRIER_WEIGHT * (over * over).sum(-1)
                run = run + alive * step_cost + (1 - alive) * dead_cost
                # keep the model's inputs finite far outside X (no gradient through the clamp)
                held = torch.maximum(torch.minimum(x[:, bounded], centre + 1.5 * half),
                                     centre - 1.5 * half)
                x = x.index_copy(1, torch.as_tensor(bounded), held)
                x = torch.where((alive < 1e-4)[:, None], x.detach(), x)
            terminal = alive * cost + (1 - alive) * dead_cost
            loss = (run / n_steps + TERMINAL_WEIGHT * terminal).mean()
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(trainable, 1.0)
            opt.step()
            if log is not None:
                log.point("swing/loss", loss.item())
            if (step + 1) % EVAL_EVERY == 0 or step == steps - 1:
                now = score()
                scores.append([step + 1, now])
                if log is not None:
                    log.point("swing/model_roa", now)
                if now > best[0]:
                    best = (now, {k: v.detach().clone() for k, v in pi.m.state_dict().items()},
                            step + 1)
    pi.m.load_state_dict(best[1])
    return {"steps": steps, "steps_run": run_steps, "best_model_roa": best[0],
            "best_step": best[2], "start_model_roa": start, "scores": scores,
            "stopped": stopped, "seconds": time.perf_counter() - t0}
