"""The NI4C model: the three networks, V and f_s, the data scales, and the two losses.

Stage 1 fits ĝ (eq. 7) on ``f(x, u) − f(x, 0)`` in per-row normalised units. Stage 2 fits NN_P
and π (eq. 11) on the error rows, ``f(x, 0) + ĝ(x, π(x)) − f_s(x)``, with ĝ frozen. Each loss is
written once, in torch, on per-sample tensors that do not depend on trained weights and are
built once per stage (`stage1_tensors`, `stage2_tensors`); autograd differentiates it.
`NI4CModel.closed_loop_residual` is the plain reference of the stage-2 residual (a test checks
that the loss on the precomputed tensors equals it).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch
from torch import nn

from ni4c_learn.config import NI4CConfig
from ni4c_learn.data import Dataset
from ni4c_learn.judge.linearize import phase_coordinate
from ni4c_learn.lyapunov import make_lyapunov
from ni4c_learn.nets import (
    DriftNet,
    ErrorMap,
    InputEffectNet,
    PNet,
    StableHypothesis,
)
from ni4c_learn.policy import BoundedPolicy
from ni4c_learn.training import Stage, frozen

__all__ = [
    "NI4CModel",
    "compute_scales",
    "lyapunov_weight",
    "stage1_tensors",
    "stage1_loss",
    "stage2_tensors",
    "stage2_loss",
    "squared_residual",
    "stage1",
    "stage2",
    "frozen_input_effect",
]

ResidualLoss = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def lyapunov_weight(system, cfg: NI4CConfig) -> np.ndarray:
    """The learner's Q: ``cfg.lyapunov.Q`` (a matrix or its diagonal) or the system's;
    validated."""
    ne = len(system.error_indices)
    Q = system.Q if cfg.lyapunov.Q is None else np.asarray(cfg.lyapunov.Q, dtype=np.float64)
    if Q.ndim == 1:
        Q = np.diag(Q)
    if Q.shape != (ne, ne) or not np.allclose(Q, Q.T) or np.linalg.eigvalsh(Q).min() <= 0:
        raise ValueError(f"Q must be a symmetric positive-definite ({ne}, {ne}) matrix")
    return Q


def _half_widths(system, region: str) -> tuple[np.ndarray, np.ndarray]:
    box = system.region(region)
    half = 0.5 * (box[1] - box[0])
    return 0.5 * (box[0] + box[1]), np.where(half > 0, half, 1.0)


class NI4CModel(nn.Module):
    """The three NI4C networks plus all normalisation constants (buffers).

    Parameters
    ----------
    system : ControlSystem
        Plant description (facts only).
    cfg : NI4CConfig
        The structural options (with what the fit decided).
    scales : dict of arrays, optional
        ``g_scale`` (nx,), ``res_scale`` (ne,), ``v_mean``, ``d_mean`` from the data
        (`compute_scales`); unit defaults.
    """

    def __init__(self, system, cfg: NI4CConfig, scales: dict[str, Any] | None = None):
        super().__init__()
        nx, nu = system.state_dim, system.action_dim
        ne = len(system.error_indices)
        center, half = _half_widths(system, cfg.data.region)
        self.emap = ErrorMap(system.x_eq, center, half, system.error_indices, system.angle_indices)
        uc = 0.5 * (system.u_low + system.u_high)
        us = 0.5 * (system.u_high - system.u_low)
        scales = scales or {}
        net, lyap, des = cfg.networks, cfg.lyapunov, cfg.design
        kw = dict(hidden=net.hidden, depth=net.depth, dropout=net.dropout)
        self.g = InputEffectNet(self.emap, nx, nu, uc, us, scales.get("g_scale", np.ones(nx)), **kw)
        Q = lyapunov_weight(system, cfg)
        d = None
        if net.p_precondition == "balanced":
            # D_i = sqrt(s_i / (2 Q_ii h_i)): −P∇V of order s_i (the row's spread) for e_i ~ h_i
            s_res = np.asarray(scales.get("res_scale", np.ones(ne)), dtype=np.float64)
            d = np.sqrt(s_res / (2.0 * np.diag(Q) * half[list(system.error_indices)]))
        self.p = PNet(self.emap, nx, ne, net.p_rank, d=d, **kw)
        alpha = lyap.alpha if lyap.alpha is not None else system.alpha
        # a plant without α and no choice made yet (an unfitted agent): a placeholder that
        # `NI4C.fit` replaces by its black-box choice before training
        alpha = 1.0 if alpha is None else float(alpha)
        err_half = half[list(system.error_indices)]
        V = make_lyapunov(lyap.lyapunov, Q, lyap.lyapunov_trained, err_half, net.hidden)
        self.fs = StableHypothesis(self.p, V, alpha, net.eps)
        self.pi = BoundedPolicy(self.emap, nx, nu, system.u_low, system.u_high, system.u_eq, **kw,
                                seeded=des.policy == "lqr", ne=ne,
                                phase_index=phase_coordinate(system) if des.feedforward else None)
        # the learned drift f̂₀, only where a design is judged on the learned model
        self.f0 = None
        if des.gain_choice == "model" and des.policy == "lqr":
            self.f0 = DriftNet(self.emap, nx, scales.get("f0_scale", np.ones(nx)), net.hidden,
                               net.depth)
        res_scale = torch.as_tensor(scales.get("res_scale", np.ones(ne)), dtype=torch.float32)
        self.register_buffer("res_scale", res_scale)
        self.register_buffer("v_mean", torch.as_tensor(float(scales.get("v_mean", 1.0))))
        self.register_buffer("d_mean", torch.as_tensor(float(scales.get("d_mean", 1.0))))

    def weight_distance(self, x: torch.Tensor) -> torch.Tensor:
        """The loss weighting's distance to x_eq: ``V(x)/mean V`` over the data (mean 1)."""
        return self.fs.lyapunov(self.emap.error(x)) / self.v_mean

    def closed_loop_residual(self, x: torch.Tensor, f0e: torch.Tensor) -> torch.Tensor:
        """Eq. 11 residual ``f(x,0) + ĝ(x, π(x)) − f_s(x)`` on error rows, divided by res_scale."""
        u = self.pi(x)
        g = self.g(x, u).index_select(-1, self.emap.err_idx)
        return (f0e + g - self.fs(x)) / self.res_scale


def _row_scale(*arrays: np.ndarray, floor: float) -> np.ndarray:
    s = np.max(np.stack([a.std(axis=0) for a in arrays]), axis=0)
    top = s.max() if s.size and np.isfinite(s).all() and s.max() > 0 else 1.0
    return np.maximum(s, floor * top)


def compute_scales(system, data: Dataset, cfg: NI4CConfig) -> dict[str, Any]:
    """Per-row output scales and the mean V of the data (see `StageOptions.scale_floor`)."""
    g = data.fu - data.f0
    err = list(system.error_indices)
    g_scale = _row_scale(g, floor=cfg.stages.scale_floor)
    if cfg.stages.normalise_residual:
        res_scale = _row_scale(data.f0[:, err], g[:, err], floor=cfg.stages.scale_floor)
    else:
        res_scale = np.ones(len(err))
    Q = lyapunov_weight(system, cfg)
    e = system.error(data.x)
    v_mean = float(np.einsum("bi,ij,bj->b", e, Q, e).mean())
    half = _half_widths(system, cfg.data.region)[1][err]
    d_mean = float(((e / half) ** 2).sum(axis=1).mean())
    return {
        "f0_scale": _row_scale(data.f0, floor=cfg.stages.scale_floor),
        "g_scale": g_scale,
        "res_scale": res_scale,
        "v_mean": max(v_mean, 1e-12),
        "d_mean": max(d_mean, 1e-12),
    }


# ----------------------------------------------------------------------------- stage 1 (eq. 7)
def stage1_tensors(m: NI4CModel, data: Dataset) -> list[torch.Tensor]:
    """[(N, 2, nx+nu) stacked inputs (x̃, ũ) and (x̃, 0̃), (N, nx) normalised targets] and, for
    a model with a drift net, its (N, nx) normalised targets ``(f(x, 0) − f(x_eq, 0)) / s₀``."""
    g = m.g
    dt = m.emap.x_eq.dtype  # the model's float type
    x = torch.as_tensor(data.x, dtype=dt)
    u = torch.as_tensor(data.u, dtype=dt)
    with torch.no_grad():
        gn = torch.as_tensor(data.fu - data.f0, dtype=dt) / g.out_scale
        xn = m.emap.normalise(x)
        un = (u - g.u_center) / g.u_scale
        u0 = (-g.u_center / g.u_scale).expand_as(un)
        inp = torch.stack([torch.cat([xn, un], -1), torch.cat([xn, u0], -1)], 1).contiguous()
        if m.f0 is None:
            return [inp, gn]
        f0n = (torch.as_tensor(data.f0, dtype=dt) - m.f0.f_eq) / m.f0.out_scale
    return [inp, gn, f0n]


def stage1_loss(m: NI4CModel) -> Callable[..., torch.Tensor]:
    """Eq. 7 in normalised output units: ``mean ‖(h(x̃,ũ) − h(x̃,0̃)) − (f(x,u) − f(x,0))/s‖²``,
    plus, for a model with a drift net, the drift's ``mean ‖f̂₀(x)/s₀ − f(x,0)/s₀‖²``."""
    h, f0 = m.g.h, m.f0
    nx = m.emap.x_eq.shape[0]

    def loss(inp: torch.Tensor, gn: torch.Tensor, f0n: torch.Tensor | None = None) -> torch.Tensor:
        b, _, k = inp.shape
        out = h(inp.reshape(2 * b, k)).reshape(b, 2, -1)
        value = ((out[:, 0] - out[:, 1] - gn) ** 2).sum(-1).mean()
        if f0n is not None:
            value = value + ((f0.normalised(inp[:, 1, :nx]) - f0n) ** 2).sum(-1).mean()
        return value

    return loss


# ---------------------------------------------------------------------------- stage 2 (eq. 11)
def stage2_tensors(m: NI4CModel, data: Dataset, cfg: NI4CConfig) -> list[torch.Tensor]:
    """[x̃, e, ∇V, V, ‖∇V‖² (guarded), loss weight, f(x,0)_err / r, h(x̃, 0̃)_err, ĝ's
    first-layer state part] per sample: everything of eq. 11 the trained weights do not change."""
    g, fs = m.g, m.fs
    err = m.emap.err_idx
    dt = m.emap.x_eq.dtype  # the model's float type
    x = torch.as_tensor(data.x, dtype=dt)
    with torch.no_grad():
        f0e = torch.as_tensor(data.f0, dtype=dt).index_select(-1, err)
        xn = m.emap.normalise(x)
        e = m.emap.error(x)
        v, grad = fs.V.value_grad(e)  # a trained V recomputes both in the loss
        v, grad = v.detach(), grad.detach()
        g2 = fs.guarded_norm2(grad)
        if cfg.stages.weighting == "none":
            w = torch.ones(len(x), dtype=dt)
        else:
            c = float(cfg.stages.weight_c)
            w = (1.0 + c) / (m.weight_distance(x) + c)
        u0 = (-g.u_center / g.u_scale).expand(len(x), -1)
        was = g.h.training
        g.h.eval()
        h0 = g.h(torch.cat([xn, u0], -1)).index_select(-1, err)
        g.h.train(was)
        hx = g.state_part(xn)  # frozen: a constant per sample
    return [xn, e, grad, v, g2, w, f0e / m.res_scale, h0, hx]


def squared_residual(r: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Eq. 11's reduction: ``mean_b w_b ‖r_b‖²`` (the default stage-2 loss of a residual)."""
    return (w * (r * r).sum(-1)).mean()


def stage2_loss(
    m: NI4CModel, reduce: ResidualLoss = squared_residual
) -> Callable[..., torch.Tensor]:
    """Eq. 11 (weighted, row-normalised): ``reduce(r, w)`` of the residual
    ``r = (f0 + ĝ(x, π(x)) − f_s(x)) / res_scale`` (``reduce`` is `squared_residual` unless a
    study passes its own, see `NI4C.fit`'s ``stage2_loss``), with the modules' own ĝ, P and f_s
    on the per-sample constants of `stage2_tensors`."""
    pi, g, p, fs = m.pi, m.g, m.p, m.fs
    err = m.emap.err_idx
    g_fac = (g.out_scale.index_select(-1, err) / m.res_scale).detach()
    inv_r = (1.0 / m.res_scale).detach()
    trained_v = fs.trained_v

    def loss(xn, e, grad, v, g2, w, f0r, h0, hx):
        if trained_v:
            v, grad = fs.V.value_grad(e)
            g2 = fs.guarded_norm2(grad)
        un = (pi.action(pi.logits(xn, e), xn) - g.u_center) / g.u_scale
        gerr = (g.rows_given_state_part(hx, un, err) - h0) * g_fac  # frozen ĝ
        f_s = fs.combine(p.times(p.core(xn), grad), v, grad, g2)
        return reduce(f0r + gerr - f_s * inv_r, w)

    return loss


# ----------------------------------------------------------------------------- the two stages
def stage1(m: NI4CModel, data: Dataset, val: Dataset, cfg: NI4CConfig) -> Stage:
    """Stage 1 (eq. 7): ĝ and, with a drift net, f̂₀ on the data."""
    params = [*m.g.parameters(), *([] if m.f0 is None else m.f0.parameters())]
    o = cfg.optim
    return Stage("stage1", params, stage1_loss(m), stage1_tensors(m, data),
                 stage1_tensors(m, val), [m.g] if m.f0 is None else [m.g, m.f0],
                 cfg.stages.epochs, o.batch_size, o.lr, o.lr_decay, min(o.lr_min, o.lr),
                 o.weight_decay)


def stage2(m: NI4CModel, data: Dataset, val: Dataset, cfg: NI4CConfig,
           reduce: ResidualLoss = squared_residual) -> Stage:
    """Stage 2 (eq. 11): NN_P, π and a trained V; run it inside `frozen_input_effect`."""
    params = [*m.p.parameters(), *m.pi.parameters(), *m.fs.V.parameters()]
    o = cfg.optim
    return Stage("stage2", params, stage2_loss(m, reduce), stage2_tensors(m, data, cfg),
                 stage2_tensors(m, val, cfg), [m.p, m.pi, m.fs.V], cfg.stage2_epochs(),
                 o.batch_size, o.lr, o.lr_decay, min(o.lr_min, o.lr))


@contextlib.contextmanager
def frozen_input_effect(m: NI4CModel) -> Iterator[None]:
    """ĝ in evaluation mode (no dropout) and without gradients within the block (stage 2)."""
    m.g.eval()
    with frozen(m.g):
        yield
