"""Defaults a problem that declares none gets, derived from the problem itself.

``derived_step(problem)``: the collocation interval length h [s] from the fastest time scale of
the linearisation at the target, ``rate = max |eig(df/dx)|`` at ``(x_target, u_d)`` [1/s]:
``h = clip(STEP_FACTOR / rate, T / MAX_INTERVALS, T / MIN_INTERVALS)`` (``T / MIN_INTERVALS`` when
``rate`` is (near) zero).

The convergence-in-N check is in :mod:`factory.solver.convergence`.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from factory.solver.compiled import compiled
from factory.problems import Problem

#: h = STEP_FACTOR / rate [s]: the interval length as a fraction of the fastest linear time
#: scale 1 / rate (4 intervals per time scale).
STEP_FACTOR = 0.25
#: Bounds of the derived N = T / h.  The floor resolves the horizon itself, for the control and
#: costate written on the output grid, not only J, also when the linearisation has only slow
#: time scales.  The cap bounds the cost (the convergence check of generate then names a
#: larger N).
MIN_INTERVALS, MAX_INTERVALS = 20, 200
#: rate * T below this: no time scale in the linearisation (h = T / MIN_INTERVALS).
RATE_FLOOR = 1e-6

_STEPS: dict[str, float] = {}  # problem.key() -> derived h


def linear_rate(problem: Problem) -> float:
    """The largest |eigenvalue| (complex included) of A = df/dx at (x_target, u_d) [1/s]."""
    cp = compiled(problem)
    x, u = ca.SX.sym("x", cp.n), ca.SX.sym("u", cp.m)
    jac = ca.Function("A", [x, u], [ca.jacobian(cp.f(x, u), x)])
    A = np.array(jac(np.asarray(problem.x_target, float), np.asarray(problem.u_d, float)), float)
    if not np.all(np.isfinite(A)):
        raise ValueError(f"{problem.name}: df/dx is not finite at the target")
    return float(np.max(np.abs(np.linalg.eigvals(A)))) if A.size else 0.0


def derived_step(problem: Problem) -> float:
    """Collocation interval length h [s] for a problem that declares none (see the module doc)."""
    key = problem.key()
    if key not in _STEPS:
        T = float(problem.T)
        rate = linear_rate(problem)
        if rate * T < RATE_FLOOR:
            _STEPS[key] = T / MIN_INTERVALS
        else:
            _STEPS[key] = min(max(STEP_FACTOR / rate, T / MAX_INTERVALS), T / MIN_INTERVALS)
    return _STEPS[key]
