"""Closed-form batched numpy code for the n-link pendulum's equations (`ni4c_envs._kane`).

`compile_dynamics(n)` turns the mass matrix ``M(q)`` and the forcing ``F(q, qdot, tau)`` of
`ni4c_envs._kane.derive` into one closed-form Python function (common subexpressions shared,
``exec``-ed once and cached) that works on numpy column arrays of any length *and* on plain
floats. The generated function takes ``sin`` and ``cos`` of the upright-relative angle
``theta = q - pi`` (so ``sin q = -sin theta``); trigonometric functions of angle differences are
expanded into products of these, so a call evaluates only ``2 n`` trigonometric functions. Every
subexpression that depends on parameters only (``(m_1 + m_2) l_1^2`` ...) is hoisted into a
constant vector ``k`` computed once per parameter set
(`ni4c_envs.n_link_pendulum.PendulumDynamics`).

`solve_spd` solves ``M a = F`` for a batch of small symmetric positive-definite matrices held as
column arrays (Gaussian elimination without pivoting, looping over ``n``, vectorised over the
batch).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np
import sympy as sp

from ni4c_envs._kane import derive

__all__ = ["CompiledDynamics", "compile_dynamics", "solve_spd"]


@dataclass(frozen=True)
class CompiledDynamics:
    """Generated code for one ``n``.

    Attributes
    ----------
    n : int
    func : callable
        ``func(s, c, w, u, k) -> (M_upper, F)`` on floats (or arrays): ``s``, ``c``, ``w``, ``u``
        are sequences of ``sin theta_i``, ``cos theta_i``, ``qdot_i``, ``tau_i``; ``k`` the
        constant vector. ``M_upper`` is the mass matrix's upper triangle row by row.
    kernel : callable
        ``kernel(x, u, out, R, k)``: the whole batched vector field as straight-line numpy code,
        every intermediate written into a row of the workspace ``R`` (shape ``(n_work, B)``,
        rows reused by a register allocator), so a call allocates nothing but ``out``. Writes
        ``dx/dt`` of the (B, 2n) state ``x`` under the (B, n) input ``u`` into ``out``.
    n_work : int
        Number of workspace rows ``kernel`` needs.
    constants : callable
        ``constants(m_1.., l_1.., g, b) -> k``.
    source, kernel_source : str
        The generated Python source of ``func`` and ``kernel``.
    """

    n: int
    func: Callable[..., tuple[list, list]]
    kernel: Callable[..., None]
    n_work: int
    constants: Callable[..., tuple]
    source: str
    kernel_source: str


class _Program:
    """Straight-line numpy code with virtual registers, then register allocation.

    Operands are ``("v", id)`` (a batch array in a virtual register), ``("x", name)`` (an
    input array view) or ``("s", name)`` (a Python float). Operations on two floats stay
    Python float arithmetic.
    """

    _UFUNC = {"+": "add", "-": "subtract", "*": "multiply", "/": "divide"}

    def __init__(self) -> None:
        self.lines: list[tuple] = []  # ("ufunc", name, dst_vreg, srcs) | ("scalar", text)
        self.n_vreg = 0
        self.n_scalar = 0

    def scalar(self, text: str) -> tuple[str, str]:
        name = f"z{self.n_scalar}"
        self.n_scalar += 1
        self.lines.append(("scalar", f"{name} = {text}"))
        return ("s", name)

    def op(self, sym: str, a: tuple, b: tuple) -> tuple:
        if a[0] == "s" and b[0] == "s":
            return self.scalar(f"{a[1]} {sym} {b[1]}")
        return self.ufunc(self._UFUNC[sym], a, b)

    def ufunc(self, name: str, *srcs: tuple) -> tuple[str, int]:
        dst = self.n_vreg
        self.n_vreg += 1
        self.lines.append(("ufunc", name, dst, srcs))
        return ("v", dst)

    def render(self, outputs: dict[int, str]) -> tuple[list[str], int]:
        """Allocate rows of ``R`` to virtual registers; ``outputs`` maps vregs to out targets.

        An output register is written straight into (and later read from) its target.
        """
        last: dict[int, int] = {}
        for idx, line in enumerate(self.lines):
            if line[0] == "ufunc":
                for src in line[3]:
                    if src[0] == "v":
                        last[src[1]] = idx
        loc: dict[int, str] = dict(outputs)
        row_of: dict[int, int] = {}
        free: list[int] = []
        n_rows = 0
        code = []

        def name(opnd: tuple) -> str:
            return loc[opnd[1]] if opnd[0] == "v" else opnd[1]

        for idx, line in enumerate(self.lines):
            if line[0] == "scalar":
                code.append(line[1])
                continue
            _, fn, dst, srcs = line
            args = ", ".join(name(s) for s in srcs)
            for s in srcs:  # sources dying here free their rows (ufuncs may write in place)
                if s[0] == "v" and last.get(s[1]) == idx and s[1] in row_of:
                    if row_of[s[1]] not in free:
                        free.append(row_of[s[1]])
            if dst not in loc:
                if free:
                    row_of[dst] = free.pop()
                else:
                    row_of[dst] = n_rows
                    n_rows += 1
                loc[dst] = f"r{row_of[dst]}"
            code.append(f"np.{fn}({args}, out={loc[dst]})")
        return code, n_rows


def _emit_expr(prog: _Program, e: sp.Expr, env: dict, memo: dict) -> tuple:
    """Emit ``e`` into ``prog``; ``env`` maps symbols to operands, ``memo`` shares subtrees."""
    if e in memo:
        return memo[e]
    if e.is_Symbol:
        res = env[e]
    elif e.is_Number:
        res = ("s", repr(float(e)))
    elif e.is_Add:
        pos, neg = [], []
        for t in e.args:
            if t.could_extract_minus_sign():
                neg.append(_emit_expr(prog, -t, env, memo))
            else:
                pos.append(_emit_expr(prog, t, env, memo))
        # arrays first so that float terms fold into one operation at the end
        pos.sort(key=lambda o: o[0] == "s")
        if pos:
            res = pos[0]
            for o in pos[1:]:
                res = prog.op("+", res, o)
        else:
            res = prog.op("*", neg.pop(0), ("s", "-1.0"))
        for o in neg:
            res = prog.op("-", res, o)
    elif e.is_Mul:
        ops = [_emit_expr(prog, a, env, memo) for a in e.args]
        scal = [o for o in ops if o[0] == "s"]
        arrs = [o for o in ops if o[0] != "s"]
        coeff = None
        for o in scal:
            coeff = o if coeff is None else prog.op("*", coeff, o)
        res = arrs[0] if arrs else coeff
        for o in arrs[1:]:
            res = prog.op("*", res, o)
        if arrs and coeff is not None:
            res = prog.op("*", res, coeff)
    elif e.is_Pow and e.exp.is_Integer:
        base = _emit_expr(prog, e.base, env, memo)
        p = int(e.exp)
        if p == 0:
            res = ("s", "1.0")
        else:
            res = base
            for _ in range(abs(p) - 1):
                res = prog.op("*", res, base)
            if p < 0:
                res = prog.op("/", ("s", "1.0"), res)
    else:  # pragma: no cover - the restructured equations are polynomials
        raise RuntimeError(f"cannot emit {e!r}")
    memo[e] = res
    return res


def _upper_rows(M_upper: list, n: int) -> list[list[Any]]:
    """Rows ``A[i][j]`` (``j >= i``; ``None`` below the diagonal) of a row-major upper triangle."""
    A: list[list[Any]] = [[None] * n for _ in range(n)]
    idx = 0
    for i in range(n):
        for j in range(i, n):
            A[i][j] = M_upper[idx]
            idx += 1
    return A


def _emit_solve(prog: _Program, M_upper: list, F: list, n: int) -> list:
    """Emit Gaussian elimination (no pivoting, SPD) of ``M a = F`` on operands."""
    A = _upper_rows(M_upper, n)
    b = list(F)
    inv: list[Any] = [None] * n
    for k in range(n):
        inv[k] = prog.op("/", ("s", "1.0"), A[k][k])
        for i in range(k + 1, n):
            fac = prog.op("*", A[k][i], inv[k])
            for j in range(i, n):
                A[i][j] = prog.op("-", A[i][j], prog.op("*", fac, A[k][j]))
            b[i] = prog.op("-", b[i], prog.op("*", fac, b[k]))
    x: list[Any] = [None] * n
    for i in range(n - 1, -1, -1):
        acc = b[i]
        for j in range(i + 1, n):
            acc = prog.op("-", acc, prog.op("*", A[i][j], x[j]))
        x[i] = prog.op("*", acc, inv[i])
    return x


def _build_kernel(
    n: int,
    s: tuple,
    c: tuple,
    w: tuple,
    u: tuple,
    consts: dict,
    pair_defs: list,
    reps: list,
    out_M: list,
    out_F: list,
) -> tuple[Callable[..., None], int, str]:
    prog = _Program()
    env: dict = {}
    for j, ksym in enumerate(consts.values()):
        env[ksym] = ("s", f"k[{j}]")
    for i in range(n):
        env[w[i]] = ("x", f"x[:, {n + i}]")
        env[u[i]] = ("x", f"u[:, {i}]")
    # sin and cos of theta_i from t = tan(theta_i / 2): s = 2t/(1+t^2), c = 2/(1+t^2) - 1.
    # numpy's tan is vectorised, sin and cos (float64) are not: this is 2-3x cheaper.
    for i in range(n):
        h = prog.ufunc("multiply", ("x", f"x[:, {i}]"), ("s", "0.5"))
        t = prog.ufunc("tan", h)
        t2 = prog.ufunc("multiply", t, t)
        q = prog.ufunc("add", t2, ("s", "1.0"))
        d = prog.ufunc("divide", ("s", "2.0"), q)
        env[s[i]] = prog.ufunc("multiply", t, d)
        env[c[i]] = prog.ufunc("subtract", d, ("s", "1.0"))
    memo: dict = {}
    for sym, d in pair_defs:
        env[sym] = _emit_expr(prog, d, env, memo)
    for sym, e in reps:
        env[sym] = _emit_expr(prog, e, env, memo)
    M_ops = [_emit_expr(prog, e, env, memo) for e in out_M]
    F_ops = [_emit_expr(prog, e, env, memo) for e in out_F]
    acc = _emit_solve(prog, M_ops, F_ops, n)
    outputs = {}
    tail = []
    for i, a in enumerate(acc):
        target = f"out[:, {n + i}]"
        if a[0] == "v" and a[1] not in outputs:
            outputs[a[1]] = target
        else:  # pragma: no cover - an acceleration that is a float or shared
            tail.append((target, a))
    code, n_rows = prog.render(outputs)
    lines = ["def _kernel(x, u, out, R, k):"]
    if n_rows:
        lines.append(f"    {''.join(f'r{j}, ' for j in range(n_rows))}= R")
    lines += [f"    {line}" for line in code]
    for target, a in tail:  # pragma: no cover
        lines.append(f"    {target} = {a[1] if a[0] != 'v' else 'r?'}")
    lines.append(f"    out[:, :{n}] = x[:, {n}:]")
    source = "\n".join(lines) + "\n"
    namespace: dict[str, Any] = {"np": np}
    exec(compile(source, f"<ni4c n_link_pendulum kernel n={n}>", "exec"), namespace)  # noqa: S102
    return namespace["_kernel"], max(n_rows, 1), source


@cache
def compile_dynamics(n: int) -> CompiledDynamics:
    """Generate (once per ``n``) closed-form code for ``M(theta)``, ``F`` and the vector field.

    Parameters
    ----------
    n : int
        Number of links.

    Returns
    -------
    CompiledDynamics
    """
    model = derive(n)
    s = sp.symbols(f"s0:{n}")
    c = sp.symbols(f"c0:{n}")
    w = sp.symbols(f"w0:{n}")
    u = sp.symbols(f"u0:{n}")
    # theta = q - pi: sin q = -sin theta, cos q = -cos theta.
    trig = {}
    for i in range(n):
        trig[sp.sin(model.q[i])] = -s[i]
        trig[sp.cos(model.q[i])] = -c[i]
    speeds = {model.qd[i]: w[i] for i in range(n)}
    taus = {model.tau[i]: u[i] for i in range(n)}

    def clean(e: sp.Expr) -> sp.Expr:
        e = sp.expand_trig(e).xreplace(trig).xreplace(speeds).xreplace(taus)
        return sp.expand(e)

    M = model.mass_matrix
    upper = [clean(M[i, j]) for i in range(n) for j in range(i, n)]
    forcing = [clean(model.forcing[i]) for i in range(n)]
    leftover = set().union(*(e.free_symbols for e in upper + forcing)) - set(
        (*s, *c, *w, *u, *model.params)
    )
    if leftover:  # pragma: no cover - a derivation bug, not a user error
        raise RuntimeError(f"unexpected symbols after substitution: {leftover}")

    params = tuple(model.params)
    trig_syms = (*s, *c)
    state_syms = (*s, *c, *w, *u)
    pair_sym: dict[tuple[int, int], tuple[sp.Symbol, sp.Symbol]] = {}
    for i in range(n):
        for j in range(i + 1, n):
            pair_sym[(i, j)] = (sp.Symbol(f"cd{i}_{j}"), sp.Symbol(f"sd{i}_{j}"))
    consts: dict = {}

    def const(coeff: sp.Expr) -> sp.Expr:
        coeff = sp.factor(coeff)
        if coeff.is_Number:
            return coeff
        sign = 1
        if coeff.could_extract_minus_sign():
            sign, coeff = -1, -coeff
        if coeff not in consts:
            consts[coeff] = sp.Symbol(f"k{len(consts)}")
        return sign * consts[coeff]

    def key(exps: dict[str, int]) -> tuple:
        k = [0] * (2 * n)
        for name, p in exps.items():
            kind, idx = name[0], int(name[1:])
            k[idx if kind == "s" else n + idx] += p
        return tuple(k)

    def restructure(e: sp.Expr) -> sp.Expr:
        """Polynomial in (s, c, w, u) with parameter coefficients -> compact closed form.

        Terms are grouped by their monomial in the speeds and inputs; inside each group the
        products ``c_i c_j + s_i s_j`` and ``s_i c_j - c_i s_j`` become ``cos`` and ``sin`` of
        ``theta_i - theta_j``; each parameter coefficient becomes one constant ``k``.
        """
        poly = sp.Poly(e, *state_syms)
        groups: dict[tuple, dict[tuple, sp.Expr]] = {}
        for monom, coeff in poly.terms():
            trig_part, rest = monom[: 2 * n], monom[2 * n :]
            groups.setdefault(rest, {})
            groups[rest][trig_part] = groups[rest].get(trig_part, 0) + coeff
        total = sp.Integer(0)
        for rest, trig_terms in groups.items():
            factor = sp.Mul(*[sym**p for sym, p in zip(state_syms[2 * n :], rest, strict=True)])
            inner = sp.Integer(0)
            todo = dict(trig_terms)
            for (i, j), (cd, sd) in pair_sym.items():
                ss, cc = key({f"s{i}": 1, f"s{j}": 1}), key({f"c{i}": 1, f"c{j}": 1})
                sc, cs = key({f"s{i}": 1, f"c{j}": 1}), key({f"c{i}": 1, f"s{j}": 1})
                if ss in todo and cc in todo and sp.simplify(todo[ss] - todo[cc]) == 0:
                    inner += const(todo.pop(ss)) * cd
                    todo.pop(cc)
                if sc in todo and cs in todo and sp.simplify(todo[sc] + todo[cs]) == 0:
                    inner += const(todo.pop(sc)) * sd
                    todo.pop(cs)
            for trig_part, coeff in todo.items():
                mono = sp.Mul(*[sym**p for sym, p in zip(trig_syms, trig_part, strict=True)])
                inner += const(coeff) * mono
            total += factor * inner
        return total

    upper = [restructure(e) for e in upper]
    forcing = [restructure(e) for e in forcing]
    used = set().union(*(e.free_symbols for e in upper + forcing))
    pair_defs = []
    for (i, j), (cd, sd) in pair_sym.items():
        if cd in used:
            pair_defs.append((cd, c[i] * c[j] + s[i] * s[j]))
        if sd in used:
            pair_defs.append((sd, s[i] * c[j] - c[i] * s[j]))

    reps, reduced = sp.cse(
        upper + forcing, symbols=sp.numbered_symbols("t"), optimizations="basic", order="none"
    )
    out_M, out_F = list(reduced[: len(upper)]), list(reduced[len(upper) :])

    def pr(e: sp.Expr) -> str:
        return sp.pycode(e, fully_qualified_modules=False)

    lines = ["def _mf(s, c, w, u, k):"]
    lines.append(f"    {', '.join(map(str, s))}, = s")
    lines.append(f"    {', '.join(map(str, c))}, = c")
    lines.append(f"    {', '.join(map(str, w))}, = w")
    lines.append(f"    {', '.join(map(str, u))}, = u")
    if consts:
        lines.append(f"    {', '.join(str(v) for v in consts.values())}, = k")
    for sym, d in pair_defs:
        lines.append(f"    {sym} = {pr(d)}")
    for sym, e in reps:
        lines.append(f"    {sym} = {pr(e)}")
    lines.append(f"    M_upper = [{', '.join(pr(e) for e in out_M)}]")
    lines.append(f"    F = [{', '.join(pr(e) for e in out_F)}]")
    lines.append("    return M_upper, F")
    source = "\n".join(lines) + "\n"
    namespace: dict[str, Any] = {}
    exec(compile(source, f"<ni4c n_link_pendulum n={n}>", "exec"), namespace)  # noqa: S102
    const_fn = sp.lambdify(params, list(consts), modules="math")
    kernel, n_work, kernel_source = _build_kernel(
        n, s, c, w, u, consts, pair_defs, reps, out_M, out_F
    )
    return CompiledDynamics(
        n=n,
        func=namespace["_mf"],
        kernel=kernel,
        n_work=n_work,
        constants=const_fn,
        source=source,
        kernel_source=kernel_source,
    )


def solve_spd(M_upper: Sequence[Any], F: Sequence[Any], n: int) -> list:
    """Solve ``M a = F`` for a batch of symmetric positive-definite ``n x n`` matrices.

    Gaussian elimination without pivoting (stable for SPD matrices) on the upper triangle,
    looping over ``n`` and vectorised over the batch.

    Parameters
    ----------
    M_upper : sequence
        The upper triangle row by row, ``n (n + 1) / 2`` entries, each an array of shape (B,)
        or a float.
    F : sequence
        ``n`` right-hand sides, arrays of shape (B,) (or floats).
    n : int

    Returns
    -------
    list
        ``n`` solution arrays ``a_i``.
    """
    A = _upper_rows(M_upper, n)  # A[i][j] for j >= i
    b = list(F)
    inv = [None] * n
    for k in range(n):
        inv[k] = 1.0 / A[k][k]
        for i in range(k + 1, n):
            fac = A[k][i] * inv[k]
            for j in range(i, n):
                A[i][j] = A[i][j] - fac * A[k][j]
            b[i] = b[i] - fac * b[k]
    x: list[Any] = [None] * n
    for i in range(n - 1, -1, -1):
        acc = b[i]
        for j in range(i + 1, n):
            acc = acc - A[i][j] * x[j]
        x[i] = acc * inv[i]
    return x
