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

#: h = STEP_FACTOR / rate: intervals per unit of the fastest linear time scale (4 intervals per
#: 1 / rate: J converged to <= 1.3e-7 on the smooth examples, see below).
STEP_FACTOR = 0.25
#: Bounds of the derived N = T / h.  The floor resolves the horizon itself, for the control and
#: costate written on the output grid, not only J: on the LQ toy (T * rate = 3) N = 12 gives
#: J to 1e-13 but u and lambda only to 6e-6 / 5e-6 (Radau); N = 20: 8e-7 / 7e-7.  The cap
#: bounds the cost (the check in generate then names a larger N).
MIN_INTERVALS, MAX_INTERVALS = 20, 200
#: rate * T below this: no time scale in the linearisation (h = T / MIN_INTERVALS).
RATE_FLOOR = 1e-6
#: The measured accuracy (5 random states each, J at N vs at 4N, degree-4 Legendre), STEP_FACTOR
#: 1 / 0.5 / 0.25 / 0.125: LQ toy 1e-12 / 1e-12 / 1e-13 / 6e-13; cart-pole 2e-3 / 8e-5 / 1.3e-7 /
#: 1.1e-6; spring chain (before its spring-sign fix) 6e-4 / 3e-6 / 4e-8 / 3e-10; Van der Pol
#: (bound active, kinks) 6e-4 / 3e-4 / 4e-5 / 1.3e-6.  After the fix, the spring chain at 0.5 /
#: 0.25: 4.0e-8 / 3.7e-10 (benchmarks/results/derived_step.md).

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
