"""Networks of NI4C (paper sec. III): MLP, input effect ĝ, NN_P, stable f_s, bounded policy.

All networks take *physical* states and inputs and normalise internally with constants stored as
buffers, so a saved state dict is self-contained. Coordinates:

* ``x`` (B, nx): the whole state. NN_P and the policy see all of it (normalised to [-1, 1] over the
  training box).
* ``e`` (B, ne): error coordinates ``(x - x_eq)[error_indices]`` with angles wrapped. V, Q, the
  stable hypothesis and the stage-2 loss act on them.
"""

from __future__ import annotations

import torch
from torch import nn

from ni4c_envs.system import wrap_to_pi

__all__ = [
    "MLP",
    "InputEffectNet",
    "DriftNet",
    "PNet",
    "StableHypothesis",
    "ErrorMap",
]


class MLP(nn.Module):
    """ReLU multilayer perceptron (paper: 3 hidden layers of 64).

    Parameters
    ----------
    n_in, n_out : int
        Input and output widths.
    hidden : int
        Width of every hidden layer.
    depth : int
        Number of hidden layers (>= 1).
    dropout : float
        Dropout probability after every hidden ReLU (0 disables; used for MC dropout).
    """

    def __init__(
        self, n_in: int, n_out: int, hidden: int = 64, depth: int = 3, dropout: float = 0.0
    ):
        super().__init__()
        if depth < 1 or hidden < 1:
            raise ValueError(f"depth and hidden must be >= 1, got {depth} and {hidden}")
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {dropout}")
        widths = [n_in] + [hidden] * depth
        self.hidden = nn.ModuleList(
            nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:], strict=True)
        )
        self.out = nn.Linear(hidden, n_out)
        self.dropout = float(dropout)

    def forward(self, x: torch.Tensor, masks: list[torch.Tensor] | None = None) -> torch.Tensor:
        """Forward pass.

        ``masks`` (optional): one tensor per hidden layer, broadcastable to that layer's output,
        already scaled by ``1 / (1 - p)``; used instead of random dropout (fixed MC samples).
        """
        for k, layer in enumerate(self.hidden):
            x = layer(x).relu_()  # in place: the linear output is not needed again
            if masks is not None:
                x = x * masks[k]
            elif self.dropout > 0.0 and self.training:
                x = nn.functional.dropout(x, self.dropout, True)
        return self.out(x)

    def sample_masks(self, n: int, generator: torch.Generator | None = None) -> list[torch.Tensor]:
        """``n`` fixed dropout masks per hidden layer, shape (n, 1, hidden), scaled by 1/(1-p)."""
        keep = 1.0 - self.dropout
        masks = []
        for layer in self.hidden:
            m = torch.rand(n, 1, layer.out_features, generator=generator) < keep
            masks.append(m.to(torch.float32) / keep)
        return masks


class ErrorMap(nn.Module):
    """Maps states to normalised states and to error coordinates (buffers only, no weights).

    Parameters
    ----------
    x_eq : (nx,) tensor
    x_center, x_scale : (nx,) tensors
        Normalisation ``(x - center) / scale`` (the training box mapped to [-1, 1]).
    error_indices : sequence of int
    angle_indices : sequence of int
        State coordinates that are angles; their errors are wrapped to [-pi, pi).
    """

    def __init__(self, x_eq, x_center, x_scale, error_indices, angle_indices):
        super().__init__()
        self.register_buffer("x_eq", torch.as_tensor(x_eq, dtype=torch.float32))
        self.register_buffer("x_center", torch.as_tensor(x_center, dtype=torch.float32))
        self.register_buffer("x_scale", torch.as_tensor(x_scale, dtype=torch.float32))
        self.register_buffer("err_idx", torch.as_tensor(list(error_indices), dtype=torch.long))
        ang = [k for k, i in enumerate(error_indices) if i in set(angle_indices)]
        self.register_buffer("err_ang", torch.as_tensor(ang, dtype=torch.long))

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.x_center) / self.x_scale

    def error(self, x: torch.Tensor) -> torch.Tensor:
        e = (x - self.x_eq).index_select(-1, self.err_idx)
        if self.err_ang.numel():
            ea = e.index_select(-1, self.err_ang)
            ea = wrap_to_pi(ea)
            e = e.index_copy(-1, self.err_ang, ea)
        return e


class InputEffectNet(nn.Module):
    """``ĝ(x, u) = s ⊙ (h(x̃, ũ) − h(x̃, 0̃))``: the learned input effect, ``ĝ(x, 0) = 0`` exactly.

    ``x̃``, ``ũ`` are the normalised state and input (``0̃`` the normalised zero input) and ``s`` a
    per-row output scale. Rows where ``u == 0`` are set to exactly zero as well, so the property
    does not depend on floating-point reproducibility of the two forward passes.

    Parameters
    ----------
    emap : ErrorMap
        Shared state normalisation.
    nu, nx : int
    u_center, u_scale : (nu,) tensors
        Input normalisation (the action box mapped to [-1, 1]).
    out_scale : (nx,) tensor
        Output scale ``s`` (per-row spread of ``f(x, u) − f(x, 0)`` in the data, floored).
    hidden, depth, dropout : see `MLP`.
    """

    def __init__(self, emap, nx, nu, u_center, u_scale, out_scale, hidden=64, depth=3, dropout=0.0):
        super().__init__()
        self.emap = emap
        self.register_buffer("u_center", torch.as_tensor(u_center, dtype=torch.float32))
        self.register_buffer("u_scale", torch.as_tensor(u_scale, dtype=torch.float32))
        self.register_buffer("out_scale", torch.as_tensor(out_scale, dtype=torch.float32))
        self.h = MLP(nx + nu, nx, hidden, depth, dropout)

    def normalised(self, x: torch.Tensor, u: torch.Tensor, masks=None) -> torch.Tensor:
        """``ĝ / s``: the input effect in normalised output units."""
        xn = self.emap.normalise(x)
        un = (u - self.u_center) / self.u_scale
        u0 = (-self.u_center / self.u_scale).expand_as(un)
        both = torch.cat([torch.cat([xn, un], -1), torch.cat([xn, u0], -1)], 0)
        if masks is not None:
            masks = [torch.cat([m, m], 0) if m.shape[0] == x.shape[0] else m for m in masks]
        out = self.h(both, masks)
        b = x.shape[0]
        diff = out[:b] - out[b:]
        zero_u = (u == 0).all(-1, keepdim=True)
        return torch.where(zero_u, torch.zeros_like(diff), diff)

    def state_part(self, xn: torch.Tensor) -> torch.Tensor:
        """The state part ``W_x x̃ + b`` of h's first layer (a constant per sample while ĝ is
        frozen: stage 2 computes it once)."""
        first = self.h.hidden[0]
        return xn @ first.weight[:, : xn.shape[1]].T + first.bias

    def rows_given_state_part(self, hx: torch.Tensor, un: torch.Tensor,
                              rows: torch.Tensor) -> torch.Tensor:
        """``h(x̃, ũ)`` on output ``rows`` from the first layer's state part ``hx``
        (`state_part`) and the normalised input ``un``; h in evaluation mode (no dropout)."""
        first = self.h.hidden[0]
        hid = torch.relu(torch.addmm(hx, un, first.weight[:, -un.shape[1]:].T))
        for layer in list(self.h.hidden)[1:]:
            hid = torch.relu(layer(hid))
        out = self.h.out
        return torch.addmm(out.bias.index_select(0, rows), hid,
                           out.weight.index_select(0, rows).T)

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.normalised(x, u) * self.out_scale


class DriftNet(nn.Module):
    """``f̂₀(x) = f(x_eq, 0) + s ⊙ (n(x̃) − n(x̃_eq))``: the learned drift, exact at x_eq.

    With ĝ it makes a full learned model ``f̂(x, u) = f̂₀(x) + ĝ(x, u)`` of the plant, on which
    NI4C judges candidate designs by simulation instead of spending plant rollouts
    (`ni4c_learn.design_search`). ``f(x_eq, 0)`` (buffer ``f_eq``, one black-box query) anchors it,
    so ``f̂(x_eq, 0) = f(x_eq, 0)`` exactly (with ``u_eq = 0`` the learned model keeps the plant's
    equilibrium; otherwise ĝ's fit error at ``(x_eq, u_eq)`` remains)

    Parameters
    ----------
    emap : ErrorMap
    nx : int
    out_scale : (nx,) array
        Per-row spread of ``f(x, 0)`` in the data (floored).
    hidden, depth : see `MLP`.
    """

    def __init__(self, emap, nx, out_scale, hidden=64, depth=3):
        super().__init__()
        self.emap = emap
        self.register_buffer("out_scale", torch.as_tensor(out_scale, dtype=torch.float32))
        self.register_buffer("f_eq", torch.zeros(nx))
        self.n = MLP(nx, nx, hidden, depth)

    def normalised(self, xn: torch.Tensor) -> torch.Tensor:
        """``n(x̃) − n(x̃_eq)`` for normalised states (the anchored drift over ``out_scale``)."""
        flat = xn.reshape(-1, xn.shape[-1])
        out = self.n(torch.cat([flat, self.emap.normalise(self.emap.x_eq)[None]]))
        return (out[:-1] - out[-1:]).reshape(*xn.shape[:-1], -1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.f_eq + self.normalised(self.emap.normalise(x)) * self.out_scale


class PNet(nn.Module):
    """NN_P: ``P(x) = A(x)ᵀA(x) + B(x) − B(x)ᵀ`` with A (l × ne), B (ne × ne) from one MLP of x̃.

    A fixed positive diagonal preconditioner D (buffer ``d``, default ones) is folded in:
    ``P = D (ÃᵀÃ + B̃ − B̃ᵀ) D = AᵀA + B − Bᵀ`` with ``A = ÃD``, ``B = DB̃D`` — still exactly
    Theorem 1's form, so the stability guarantee is unchanged. It lets network outputs of order 1
    represent the P of order 1/Q that coordinates with Q weights of 1e-4 need.
    """

    def __init__(self, emap, nx, ne, rank=None, hidden=64, depth=3, dropout=0.0, d=None):
        super().__init__()
        self.emap = emap
        self.ne = int(ne)
        self.rank = int(rank or ne)
        self.mlp = MLP(nx, self.rank * self.ne + self.ne * self.ne, hidden, depth, dropout)
        d = torch.ones(self.ne) if d is None else torch.as_tensor(d, dtype=torch.float32)
        if d.shape != (self.ne,) or not bool(torch.all(d > 0)):
            raise ValueError(f"P preconditioner must be {self.ne} positive numbers")
        self.register_buffer("d", d.clone())

    def core(self, xn: torch.Tensor, masks=None) -> torch.Tensor:
        """``ÃᵀÃ + B̃ − B̃ᵀ`` at normalised states ``xn`` (P without the preconditioner)."""
        out = self.mlp(xn, masks)
        lead = out.shape[:-1]
        a = out[..., : self.rank * self.ne].reshape(*lead, self.rank, self.ne)
        b = out[..., self.rank * self.ne :].reshape(*lead, self.ne, self.ne)
        return a.transpose(-1, -2) @ a + b - b.transpose(-1, -2)

    def times(self, core: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """``P v = D core D v`` for a `core` and vectors ``v`` (…, ne)."""
        return self.d * (core @ (self.d * v).unsqueeze(-1)).squeeze(-1)

    def forward(self, x: torch.Tensor, masks=None) -> torch.Tensor:
        """The matrix ``P(x)`` (…, ne, ne)."""
        return self.d.unsqueeze(-1) * self.core(self.emap.normalise(x), masks) * self.d


class StableHypothesis(nn.Module):
    """Theorem 1: ``f_s = −P∇V − ReLU(−W + αV) / max(‖∇V‖², ε') ∇V`` over error coordinates.

    ``V`` is the learner's Lyapunov function (`ni4c_learn.lyapunov`: ``eᵀQe`` with a fixed or
    trained Q, or a convex neural V), ``W = ∇Vᵀ P ∇V``. The guard ``ε' = ε · 4 λ_min(Q)²`` is
    relative to V's (starting) quadratic part: since ``‖∇V‖² ≥ 4 λ_min(Q)² ‖e‖²`` it is active only
    where ``‖e‖² < ε`` (ε = 1e-9: within 3e-5 of x_eq), and elsewhere f_s is exactly Theorem 1's,
    so ``∇Vᵀ f_s ≤ −αV``. (An absolute ε would, with Q weights of 1e-4, weaken the decay over a
    visible part of the box.)
    """

    def __init__(self, pnet: PNet, V: nn.Module, alpha: float, eps: float = 1e-9):
        super().__init__()
        self.pnet = pnet
        self.emap = pnet.emap
        self.V = V
        self.alpha = float(alpha)
        Q = V.matrix().detach().double()
        lam_min = float(torch.linalg.eigvalsh(0.5 * (Q + Q.T)).min())
        # ‖∇V‖² ≥ 4 λ_min(Q)² ‖e‖²: the clamp below acts only where ‖e‖² < eps
        self.register_buffer("g2_min", torch.tensor(float(eps) * 4.0 * lam_min**2))

    @property
    def Q(self) -> torch.Tensor:
        """The quadratic part of V (all of it for a quadratic V)."""
        return self.V.matrix()

    @property
    def trained_v(self) -> bool:
        """Whether V has weights of its own (trained with NN_P and π in stage 2)."""
        return any(True for _ in self.V.parameters())

    def lyapunov(self, e: torch.Tensor) -> torch.Tensor:
        return self.V(e)

    def guarded_norm2(self, grad: torch.Tensor) -> torch.Tensor:
        """``max(‖∇V‖², ε')`` (…, 1)."""
        return torch.maximum((grad * grad).sum(-1, keepdim=True), self.g2_min)

    def combine(self, pg: torch.Tensor, v: torch.Tensor, grad: torch.Tensor,
                g2: torch.Tensor) -> torch.Tensor:
        """Theorem 1's f_s from ``P∇V``, V, ∇V and the guarded ``‖∇V‖²``: the one formula."""
        w = (grad * pg).sum(-1, keepdim=True)
        return -pg - torch.relu(self.alpha * v - w) / g2 * grad

    def forward(self, x: torch.Tensor, masks=None) -> torch.Tensor:
        e = self.emap.error(x)
        v, grad = self.V.value_grad(e)
        pg = self.pnet.times(self.pnet.core(self.emap.normalise(x), masks), grad)
        return self.combine(pg, v, grad, self.guarded_norm2(grad))
