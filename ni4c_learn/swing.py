"""The swing stage: π's learned part trained on the learned model over seconds, towards x_eq.

A saturated linear law catches what it can reach directly; on the cart-pole that is ~0.58 of the
ROA box, because pushing hard to catch a falling pole drives the cart out of X within ~0.2 s,
while letting the pole swing through the hanging position and catching it on the other side
brings nearly every start home (PPO does). Such a policy must be optimised over whole
trajectories. `train_swing` does it on the learned model ``f̂₀ + ĝ``, for no plant samples:

* π's learned part (`ni4c_learn.policy.BoundedPolicy`) is widened to X with whole turns of the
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

The fit then compares it with the π before it on the model (`ni4c_learn.refine`) and keeps it
only if it scores strictly higher. It needs data where the swings go (``x_box_fraction``): on
the training box and the ROA box alone the cart-pole's model is 38% off in ω̇ past |θ| ≈ 2 and
the stage's policies, good on the model, fail on the plant.
"""

from __future__ import annotations

import copy
import math
import time
from typing import Any

import numpy as np
import torch

from ni4c_envs.system import wrap_angles
from ni4c_learn.data import full_state_box
from ni4c_learn.judge.rollout import closed_loop
from ni4c_learn.learned_plant import SETTLE
from ni4c_learn.policy import PolicyFunction
from ni4c_learn.training import frozen

__all__ = ["SwingStage", "frozen", "widen_reach", "HORIZON", "SUBSTEPS", "TRUNCATE", "BATCH",
           "LR", "C", "CURRICULUM", "EVAL_EVERY", "EVAL_STARTS"]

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


class SwingStage:
    """The swing stage as a refinement (`ni4c_learn.refine`): ``propose`` trains a copy of the
    incumbent π's learned part for ``steps`` optimiser steps (see the module docstring) and
    returns the best snapshot by model ROA as the candidate; the keep rule then judges it."""

    name = "swing"
    judge_seed = 13  # the comparison's starts (shared with stage 2's): seed + 13

    def __init__(self, steps: int):
        self.steps = int(steps)

    def propose(self, plant, pi, seed: int, log: Any = None) -> dict[str, Any]:
        """``{"pi": the candidate π's state dict, "record": {...}}`` with the record
        ``{"steps", "steps_run", "best_model_roa", "best_step", "start_model_roa", "scores",
        "stopped", "seconds"}`` (``best_step`` -1: the π before the stage; ``scores``:
        ``[step, model ROA]`` of every evaluation; ``stopped``: why it ended before ``steps``,
        ``"perfect"`` or ``"behind"``, else None)."""
        if not pi.seeded:
            raise ValueError("the swing stage needs a seeded policy (policy='lqr')")
        pi = copy.deepcopy(pi)
        with frozen(plant.model):
            record = _train(plant, pi, self.steps, seed, log)
        return {"pi": {k: v.detach().clone() for k, v in pi.state_dict().items()},
                "record": record}


def widen_reach(pi, box: Any) -> None:
    """Widen the reach of π's learned part (`ni4c_learn.policy.BoundedPolicy`) to the corners of
    ``box`` (a ``(2, nx)`` box of states), so it acts over the whole box."""
    emap = pi.emap
    with torch.no_grad():
        corners = emap.normalise(torch.as_tensor(box, dtype=torch.float32))
        far = (corners - emap.normalise(emap.x_eq)).abs().amax(0)
        pi.reach.copy_(torch.maximum(pi.reach, far))


def _train(plant, pi, steps: int, seed: int, log: Any = None) -> dict[str, Any]:
    """Train ``pi``'s learned part in place on ``plant``; leaves it at the best snapshot."""
    model, system = plant.model, plant.system
    dt = system.dt * SUBSTEPS
    n_total = max(1, int(round(HORIZON / dt)))
    angles = list(system.angle_indices)
    bounded, centre, half = system.bounded_box()
    centre = torch.as_tensor(centre, dtype=torch.float32)
    half = torch.as_tensor(half, dtype=torch.float32)
    box = torch.as_tensor(system.region("roa"), dtype=torch.float32)
    dead_cost = float(np.log1p(np.max(np.diag(system.Q)) * np.pi**2 / C)) + DEAD_EXTRA
    gen = torch.Generator().manual_seed(seed + 17)
    policy = PolicyFunction(pi, system)
    lyapunov, error = model.fs.lyapunov, model.emap.error

    def score() -> float:
        return plant.roa(policy, EVAL_STARTS, EVAL_HORIZON, seed + 5, settle=SETTLE)

    t0 = time.perf_counter()
    model.train(False)
    pi.train(False)
    widen_reach(pi, full_state_box(system))  # the learned part acts over all of X
    trainable = list(pi.m.parameters())
    for p in pi.parameters():
        p.requires_grad_(False)
    for p in trainable:
        p.requires_grad_(True)
    start = score()
    best = (start, {k: v.detach().clone() for k, v in pi.m.state_dict().items()}, -1)
    scores, run_steps = [[0, start]], 0
    if log is not None:
        log.point("swing/model_roa", start)
    acc: dict[str, Any] = {}  # one optimiser step's running cost, survival, last cost

    def act(k: int, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if k > 1 and (k - 1) % TRUNCATE == 0:  # truncated backpropagation through time
            s = s.detach()
            acc["alive"] = acc["alive"].detach()
        return s, pi(s)

    def after(k: int, s: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        s = wrap_angles(s, angles)
        reach = (s[:, bounded] - centre).abs() / half
        alive = acc["alive"] * torch.sigmoid((1.0 - reach.amax(-1)) / SURVIVAL_WIDTH)
        over = torch.relu(reach - BARRIER_FROM)
        cost = torch.log1p(lyapunov(error(s)) / C)
        step_cost = cost + BARRIER_WEIGHT * (over * over).sum(-1)
        acc["run"] = acc["run"] + alive * step_cost + (1 - alive) * dead_cost
        acc["alive"], acc["last"] = alive, cost
        # keep the model's inputs finite far outside X (no gradient through the clamp)
        held = torch.maximum(torch.minimum(s[:, bounded], centre + 1.5 * half),
                             centre - 1.5 * half)
        s = s.index_copy(1, torch.as_tensor(bounded), held)
        return torch.where((alive < 1e-4)[:, None], s.detach(), s)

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
        acc.update(run=torch.zeros(BATCH), alive=torch.ones(BATCH), last=None)
        closed_loop(x, n_steps, act, lambda s, u: plant.step(s, u, dt), after)
        alive = acc["alive"]
        terminal = alive * acc["last"] + (1 - alive) * dead_cost
        loss = (acc["run"] / n_steps + TERMINAL_WEIGHT * terminal).mean()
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
    for p in pi.parameters():
        p.requires_grad_(False)
    return {"steps": steps, "steps_run": run_steps, "best_model_roa": best[0],
            "best_step": best[2], "start_model_roa": start, "scores": scores,
            "stopped": stopped, "seconds": time.perf_counter() - t0}
