"""Defaults a problem that declares none gets, derived from the problem itself.

``derived_step(problem)``: the collocation interval length h [s] from the fastest time scale of
the linearisation at the target, ``rate = max |eig(df/dx)|`` at ``(x_target, u_d)`` [1/s]:
``h = clip(STEP_FACTOR / rate, T / MAX_INTERVALS, T / MIN_INTERVALS)`` (``T / MIN_INTERVALS`` when
``rate`` is (near) zero).

``convergence_check(problem, opts, states)``: J from a few initial states at N and 2N
intervals; the largest relative change says whether J is converged in N.
``warn_if_unconverged``: that check before a :func:`factory.generate.generate` run (first
CHECK_STATES pending states; skipped when ``--N`` is given, the problem declares ``h`` or
``GenerateOptions.check_convergence`` is off), one warning line on stderr, never an error.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from .compiled import compiled
from .options import SolverOptions
from .problems import Problem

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
#: Largest relative change of J between N and 2N that counts as converged.
CONVERGENCE_RTOL = 1e-6
#: Initial states the convergence check solves (the first requested ones).
CHECK_STATES = 3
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


def declares_step(problem: Problem, opts: SolverOptions) -> bool:
    """Whether N is fixed by the user (``opts.N``) or by the problem (a declared ``h``)."""
    return opts.N is not None or "h" in problem.defaults("solver")


@dataclass(frozen=True)
class Convergence:
    """J at N and 2N intervals from a few initial states.

    N: the intervals checked.  change: largest relative change |J(2N) - J(N)| / |J(2N)| over the
    states solved at both (0.0 when none was).  states: how many were compared.
    converged: change <= CONVERGENCE_RTOL.  suggested_N: 4N when not converged, else N.
    """

    N: int
    change: float
    states: int

    @property
    def converged(self) -> bool:
        return self.change <= CONVERGENCE_RTOL

    @property
    def suggested_N(self) -> int:
        return self.N if self.converged else 4 * self.N

    def warning(self, name: str) -> str:
        """The one-line warning for problem ``name``."""
        return (f"warning: J not converged in N for problem {name} ({self.change:.1e} between N={self.N} and "
                f"N={2 * self.N}); pass --N {self.suggested_N}")


def convergence_check(problem: Problem, opts: SolverOptions, states, t0s=None) -> Convergence:
    """Solve ``states`` (B, n) (start times ``t0s`` (B,), default 0) at N = opts.intervals(problem)
    and at 2N (no refinement, no restarts) and compare J."""
    from .collocation import solve  # lazy: collocation imports this module's importers

    N = opts.intervals(problem)
    states = np.atleast_2d(np.asarray(states, float))
    t0s = np.zeros(len(states)) if t0s is None else np.broadcast_to(np.asarray(t0s, float), (len(states),))
    changes = []
    for x0, t0 in zip(states, t0s):
        Js = [solve(problem, x0, t0=float(t0), options=replace(opts, N=k, refine=0, restarts=0)).J for k in (N, 2 * N)]
        if all(np.isfinite(Js)):
            changes.append(abs(Js[1] - Js[0]) / max(abs(Js[1]), 1e-300))
    return Convergence(N=N, change=float(max(changes, default=0.0)), states=len(changes))


def warn_if_unconverged(problem: Problem, opts: SolverOptions, states, t0s=None) -> Convergence | None:
    """Before a run: when neither the user nor the problem fixes N, check the first CHECK_STATES
    of ``states`` and print :meth:`Convergence.warning` on stderr if J is not converged (not an
    error).  Returns the check, or None when skipped."""
    if declares_step(problem, opts) or len(states) == 0:
        return None
    t0s = None if t0s is None else np.asarray(t0s, float)[:CHECK_STATES]
    result = convergence_check(problem, opts, np.asarray(states)[:CHECK_STATES], t0s)
    if not result.converged:
        print(result.warning(problem.name), file=sys.stderr, flush=True)
    return result
