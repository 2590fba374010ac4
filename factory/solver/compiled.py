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


@dataclass(frozen=True)
class CompiledProblem:
    """CasADi Functions of one problem.

    f: (x (n,), u (m,)) -> (n,) dynamics.  L: (x, u) -> running cost (scalar).
    M: x -> terminal cost.  Mx: x -> dM/dx (n,).  fL: (x, u) -> [f; L] (n + 1,).
    """

    n: int
    m: int
    f: ca.Function
    L: ca.Function
    M: ca.Function
    Mx: ca.Function
    fL: ca.Function


_CACHE: dict[str, CompiledProblem] = {}


def compiled(problem: Problem) -> CompiledProblem:
    """The compiled view of ``problem``, cached by ``problem.key()``."""
    key = problem.key()
    if key not in _CACHE:
        n, m = problem.n, problem.m
        x, u = ca.SX.sym("x", n), ca.SX.sym("u", m)
        f, L, M = problem.f(x, u), problem.L(x, u), problem.M(x)
        _CACHE[key] = CompiledProblem(
            n=n, m=m,
            f=ca.Function("f", [x, u], [f]),
            L=ca.Function("L", [x, u], [L]),
            M=ca.Function("M", [x], [M]),
            Mx=ca.Function("Mx", [x], [ca.gradient(M, x)]),
            fL=ca.Function("fL", [x, u], [ca.vertcat(f, L)]),
        )
    return _CACHE[key]
