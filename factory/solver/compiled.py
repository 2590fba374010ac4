"""One compiled CasADi view of a problem: f, L, M (and dM/dx) as CasADi Functions.

Built once per process and problem identity (:meth:`Problem.key`), and shared by the
collocation transcription, the indirect (PMP) solver, the closed-loop evaluation and the LQR
linearisation.  Calling a Function on SX symbols inlines its expression, so derived
expressions (Jacobians, Hamiltonians) are as cheap as from the problem's own methods.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from factory.problems import Problem
from factory.problems.ops import ops_for as problem_ops


@dataclass(frozen=True)
class CompiledProblem:
    """CasADi Functions of one problem.

    f: (x (n,), u (m,)) -> (n,) dynamics.  L: (x, u) -> running cost (scalar).
    M: x -> terminal cost.  Mx: x -> dM/dx (n,).  fL: (x, u) -> [f; L] (n + 1,).
    g: (x, u) -> path constraints (n_g,), None without; g_state: whether g depends on x only.
    g_user: (x, u) -> the entries of the problem's ``_g`` alone (the state bounds are variable
    bounds in the NLP), None without.
    """

    n: int
    m: int
    f: ca.Function
    L: ca.Function
    M: ca.Function
    Mx: ca.Function
    fL: ca.Function
    g: ca.Function | None = None
    g_state: bool = True
    g_user: ca.Function | None = None


_CACHE: dict[str, CompiledProblem] = {}


def compiled(problem: Problem) -> CompiledProblem:
    """The compiled view of ``problem``, cached by ``problem.key()``."""
    key = problem.key()
    if key not in _CACHE:
        n, m = problem.n, problem.m
        x, u = ca.SX.sym("x", n), ca.SX.sym("u", m)
        f, L, M = problem.f(x, u), problem.L(x, u), problem.M(x)
        g = problem.g(x, u) if problem.n_g else None
        ops = problem_ops(x)
        gu = list(problem._g(ops.unpack(x), ops.unpack(u), ops))
        _CACHE[key] = CompiledProblem(
            n=n, m=m,
            f=ca.Function("f", [x, u], [f]),
            L=ca.Function("L", [x, u], [L]),
            M=ca.Function("M", [x], [M]),
            Mx=ca.Function("Mx", [x], [ca.gradient(M, x)]),
            fL=ca.Function("fL", [x, u], [ca.vertcat(f, L)]),
            g=None if g is None else ca.Function("g", [x, u], [g]),
            g_state=g is None or not ca.depends_on(g, u),
            g_user=ca.Function("g_user", [x, u], [ca.vertcat(*gu)]) if gu else None,
        )
    return _CACHE[key]
