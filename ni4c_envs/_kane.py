"""Symbolic derivation (Kane's method) of the n-link pendulum's equations of motion.

The plant: ``n`` point masses ``m_i`` at the ends of massless links of length ``l_i``, a chain
hanging from a fixed pivot. Angles ``q_i`` are *absolute* (each link's frame is oriented from
the inertial frame about ``z``) and measured from the downward vertical, gravity ``g`` pulls
along ``+x`` (down). Link ``i`` receives a torque ``tau_i`` in the inertial frame with no
reaction on its neighbours, and a viscous torque ``-b * qdot_i`` (damping against the inertial
frame), so the generalized force on ``q_i`` is ``tau_i - b * qdot_i``: the input matrix is the
identity in generalized-force space.

`derive(n)` runs :class:`sympy.physics.mechanics.KanesMethod` once per ``n`` with *symbolic*
masses, lengths, ``g`` and ``b`` (cached), so one derivation serves every parameter value.
`ni4c_envs._codegen` turns the result into batched numpy code.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import sympy as sp

__all__ = ["KaneModel", "derive"]


@dataclass(frozen=True)
class KaneModel:
    """Kane's equations ``M(q) qddot = F(q, qdot, tau)`` of the n-link pendulum (symbolic).

    Attributes
    ----------
    n : int
        Number of links.
    q, qd : tuple of sympy.Function
        Generalized coordinates and speeds (``qd_i = dq_i/dt``), functions of time.
    tau : tuple of sympy.Symbol
        Generalized forces (link torques).
    masses, lengths : tuple of sympy.Symbol
        ``m_i`` and ``l_i``.
    g, b : sympy.Symbol
        Gravity and viscous damping coefficient.
    mass_matrix : sympy.Matrix, (n, n)
    forcing : sympy.Matrix, (n, 1)
    """

    n: int
    q: tuple
    qd: tuple
    tau: tuple
    masses: tuple
    lengths: tuple
    g: sp.Symbol
    b: sp.Symbol
    mass_matrix: sp.Matrix
    forcing: sp.Matrix

    @property
    def params(self) -> tuple:
        """Parameter symbols in the order ``(m_1..m_n, l_1..l_n, g, b)``."""
        return (*self.masses, *self.lengths, self.g, self.b)


@cache
def derive(n: int) -> KaneModel:
    """Derive the n-link pendulum's equations with Kane's method (cached per ``n``).

    Parameters
    ----------
    n : int
        Number of links, ``>= 1``.

    Returns
    -------
    KaneModel
        Mass matrix and forcing in absolute angles measured from the downward vertical.
    """
    from sympy.physics.mechanics import (
        KanesMethod,
        Particle,
        Point,
        ReferenceFrame,
        dynamicsymbols,
    )

    n = int(n)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    q = tuple(dynamicsymbols(f"q0:{n}"))
    w = tuple(dynamicsymbols(f"w0:{n}"))
    m = sp.symbols(f"m0:{n}", positive=True)
    length = sp.symbols(f"l0:{n}", positive=True)
    g, b = sp.symbols("g b", nonnegative=True)
    tau = sp.symbols(f"tau0:{n}")

    N = ReferenceFrame("N")  # N.x points down (along gravity)
    pivot = Point("O")
    pivot.set_vel(N, 0)
    particles, loads = [], []
    prev = pivot
    for i in range(n):
        A = N.orientnew(f"A{i}", "Axis", [q[i], N.z])
        A.set_ang_vel(N, w[i] * N.z)
        P = prev.locatenew(f"P{i}", length[i] * A.x)
        P.v2pt_theory(prev, N, A)
        particles.append(Particle(f"mass{i}", P, m[i]))
        loads.append((P, m[i] * g * N.x))
        loads.append((A, (tau[i] - b * w[i]) * N.z))
        prev = P
    kd = [q[i].diff() - w[i] for i in range(n)]
    km = KanesMethod(N, q_ind=list(q), u_ind=list(w), kd_eqs=kd)
    km.kanes_equations(particles, loads)
    return KaneModel(
        n=n,
        q=q,
        qd=w,
        tau=tuple(tau),
        masses=tuple(m),
        lengths=tuple(length),
        g=g,
        b=b,
        mass_matrix=sp.Matrix(km.mass_matrix),
        forcing=sp.Matrix(km.forcing),
    )
