"""The learner's Lyapunov functions V(e) over the error coordinates (Theorem 1's V).

Theorem 1 holds for any V that is positive definite, radially unbounded and has ``∇V ≠ 0`` away
from x_eq. Two families, both with those properties by construction:

* `QuadraticV`: ``V = eᵀQe``. Fixed (``Q`` a buffer: the system's Q or the Riccati solution of the
  black-box design) or trained jointly with NN_P and π in stage 2 as ``Q = LLᵀ + εI`` (L lower
  triangular, initialised so that Q starts at the given matrix; ``ε = 1e-2 λ_min`` of it keeps Q
  positive definite whatever L becomes).
* `ConvexV`: ``V = eᵀ(LLᵀ + εI)e + s·(c(ẽ) − c(0) − ∇c(0)ᵀẽ)`` with c an input-convex network of
  ``ẽ = e/h`` (h: the training box's half-widths). The bracket is convex, zero with zero gradient
  at 0, so V is strictly convex with its only critical point at x_eq. ``∇V`` of the batch comes
  from autograd.

``value_grad(e)`` returns ``(V, ∇V)`` with shapes ``(B, 1)`` and ``(B, ne)``; ``matrix()`` the
quadratic part's Q.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import nn
from torch.nn.functional import softplus

__all__ = ["QuadraticV", "ConvexV", "make_lyapunov", "numpy_lyapunov"]


class QuadraticV(nn.Module):
    """``V(e) = eᵀQe``, Q fixed (buffer ``Q``) or trained (``Q = LLᵀ + εI``, parameter ``L``)."""

    def __init__(self, Q, trainable: bool = False):
        super().__init__()
        Q = torch.as_tensor(Q, dtype=torch.float64)
        self.trainable = bool(trainable)
        if self.trainable:
            eps = 1e-2 * float(torch.linalg.eigvalsh(Q).min())
            self.register_buffer("eps", torch.tensor(eps, dtype=torch.float32))
            L = torch.linalg.cholesky(Q - eps * torch.eye(len(Q), dtype=torch.float64))
            self.L = nn.Parameter(L.float())
        else:
            self.register_buffer("Q", Q.float())

    def matrix(self) -> torch.Tensor:
        if not self.trainable:
            return self.Q
        L = torch.tril(self.L)
        return L @ L.T + self.eps * torch.eye(L.shape[0], dtype=L.dtype, device=L.device)

    def value_grad(self, e: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        Qe = e @ self.matrix()  # Q symmetric
        return (e * Qe).sum(-1, keepdim=True), 2.0 * Qe

    def forward(self, e: torch.Tensor) -> torch.Tensor:
        return self.value_grad(e)[0].squeeze(-1)


class _ConvexNet(nn.Module):
    """Input-convex network ``c(y)``: softplus layers, non-negative weights on the hidden path
    (``softplus`` of the raw ones), direct linear passthrough of the input to every layer."""

    def __init__(self, n: int, hidden: int, depth: int):
        super().__init__()
        self.first = nn.Linear(n, hidden)
        self.hidden = nn.ModuleList(nn.Linear(hidden, hidden, bias=False) for _ in range(depth - 1))
        self.skip = nn.ModuleList(nn.Linear(n, hidden) for _ in range(depth - 1))
        # softplus(-3) ≈ 0.05: V starts close to its quadratic part
        self.out = nn.Parameter(torch.full((hidden,), -3.0))

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        z = softplus(self.first(y))
        for lin, skip in zip(self.hidden, self.skip, strict=True):
            z = softplus(z @ softplus(lin.weight).T + skip(y))
        return z @ softplus(self.out)


class ConvexV(nn.Module):
    """``V(e) = eᵀ(LLᵀ + εI)e + s·(c(e/h) − c(0) − ∇c(0)ᵀ e/h)`` (see the module docstring).

    Parameters
    ----------
    Q : (ne, ne) array
        The quadratic part's starting matrix (the Riccati solution or the system's Q).
    half : (ne,) array
        Half-widths h of the training box over the error coordinates.
    hidden, depth : int
        The convex network's width and number of layers.
    """

    def __init__(self, Q, half, hidden: int = 64, depth: int = 2):
        super().__init__()
        self.quad = QuadraticV(Q, trainable=True)
        half = torch.as_tensor(half, dtype=torch.float32)
        self.register_buffer("box_half", half)
        # s: the quadratic part's value at the box corner per coordinate, so both parts start
        # commensurate
        corner = float(half @ torch.as_tensor(Q, dtype=torch.float32) @ half)
        self.register_buffer("scale", torch.tensor(corner / half.numel()))
        self.c = _ConvexNet(len(half), int(hidden), max(1, int(depth)))

    def matrix(self) -> torch.Tensor:
        return self.quad.matrix()

    def _value(self, e: torch.Tensor) -> torch.Tensor:
        zero = torch.zeros(1, e.shape[-1], dtype=e.dtype, device=e.device, requires_grad=True)
        c0 = self.c(zero)
        (dc0,) = torch.autograd.grad(c0.sum(), zero, create_graph=True)
        y = e / self.box_half
        bowl = self.c(y) - c0 - (y * dc0).sum(-1)
        return self.quad(e) + self.scale * bowl

    def value_grad(self, e: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.enable_grad():
            e_in = e if e.requires_grad else e.detach().requires_grad_(True)
            v = self._value(e_in)
            (grad,) = torch.autograd.grad(v.sum(), e_in, create_graph=True)
        return v.unsqueeze(-1), grad

    def forward(self, e: torch.Tensor) -> torch.Tensor:
        return self.value_grad(e)[0].squeeze(-1)


def make_lyapunov(kind: str, Q, trained: bool, half, hidden: int = 64) -> nn.Module:
    """The V of a model config: ``kind`` "neural" → `ConvexV`, else `QuadraticV` (``trained``:
    its L is a stage-2 parameter)."""
    if kind == "neural":
        return ConvexV(Q, half, hidden=hidden)
    return QuadraticV(Q, trainable=trained)


def numpy_lyapunov(V_net: nn.Module, system) -> Callable[[np.ndarray], np.ndarray]:
    """``V_net`` as a batched numpy callable of states ``(B, nx) -> (B,)`` (error coordinates
    taken with ``system.error``); a quadratic V is evaluated in float64 from its Q, which the
    callable carries as attribute ``S``."""
    if isinstance(V_net, QuadraticV):
        S = V_net.matrix().detach().double().numpy().copy()

        def V(x: np.ndarray) -> np.ndarray:
            e = system.error(np.asarray(x, dtype=np.float64))
            return np.einsum("...i,ij,...j->...", e, S, e)

        V.S = S
        return V

    def V(x: np.ndarray) -> np.ndarray:
        e = system.error(np.asarray(x, dtype=np.float64))
        with torch.no_grad():
            return V_net(torch.as_tensor(e, dtype=torch.float32)).double().numpy()

    return V
