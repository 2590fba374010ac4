"""The convergence-in-N check of the collocation.

``convergence_check(problem, opts, states)``: J from a few initial states at N and 2N
intervals; the largest relative change says whether J is converged in N.
``resolve_intervals``: that check before a :func:`factory.run.generate.generate` run, with N
doubled until J is converged (skipped when ``--N`` is given, the problem declares ``h`` or
``GenerateOptions.check_convergence`` is off).  ``warn_if_unconverged``: the check alone, one
warning line on stderr.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, replace

import numpy as np

from factory.problems import Problem
from factory.solver.collocation import solve
from factory.solver.options import DEFAULT_COST_TOL, SolverOptions

#: Largest relative change of J between N and 2N that counts as converged.
CONVERGENCE_RTOL = DEFAULT_COST_TOL
#: Initial states the convergence checks solve (:func:`resolve_intervals`: states of the box, seed 0).
CHECK_STATES = 3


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
    and at 2N (no refinement, no restarts, no per-row convergence check) and compare J."""

    N = opts.intervals(problem)
    states = np.atleast_2d(np.asarray(states, float))
    t0s = np.zeros(len(states)) if t0s is None else np.broadcast_to(np.asarray(t0s, float), (len(states),))
    changes = []
    for x0, t0 in zip(states, t0s):
        Js = [solve(problem, x0, t0=float(t0), options=replace(opts, N=k, refine=0, restarts=0,
                                                                           converge="off")).J for k in (N, 2 * N)]
        if all(np.isfinite(Js)):
            changes.append(abs(Js[1] - Js[0]) / max(abs(Js[1]), 1e-300))
    return Convergence(N=N, change=float(max(changes, default=0.0)), states=len(changes))


@dataclass(frozen=True)
class Resolution:
    """The N that :func:`resolve_intervals` chose: ``N`` (None: the options' own, kept), the
    checks made (one :class:`Convergence` per N tried, in order), whether J is converged at the
    chosen N, and the note that says what was done ("" when nothing changed)."""

    N: int | None
    checks: tuple[Convergence, ...]
    converged: bool
    note: str


#: doublings of N that :func:`resolve_intervals` tries beyond the default
MAX_DOUBLINGS = 3
_RESOLVED: dict[str, Resolution] = {}  # (problem key, options) -> resolution, once per process


def resolve_intervals(problem: Problem, opts: SolverOptions) -> Resolution:
    """Automatic resolution in N for a problem that declares no step and options without N:
    J from CHECK_STATES states of the box (seed 0, the same for every file of the problem, so
    that files made apart can be merged and resumed) at N, 2N, 4N, ... (each N solved once), N
    doubled (at most :data:`MAX_DOUBLINGS` times) until J changes by at most CONVERGENCE_RTOL to
    the next.  A check where no state solved at both N and 2N tells nothing: N is kept, with a
    warning.  Once per problem and solver settings in a process."""
    if declares_step(problem, opts):
        return Resolution(None, (), True, "")
    # what the check solves with: the initial mesh itself (no refinement, no per-row check)
    base = replace(opts, refine=0, restarts=0, seed=0, converge="off")
    rows_checked = opts.checks_convergence(problem)
    key = problem.key() + base.to_json() + str(rows_checked)
    if key not in _RESOLVED:
        _RESOLVED[key] = _resolve(problem, base, rows_checked)
    return _RESOLVED[key]


def _costs(problem: Problem, opts: SolverOptions, states: np.ndarray, N: int) -> np.ndarray:
    """J (B,) of ``states`` (B, n) at N intervals (NaN where the solve failed)."""
    return np.array([solve(problem, x0, options=replace(opts, N=N)).J for x0 in states], dtype=float)


def _resolve(problem: Problem, opts: SolverOptions, rows_checked: bool = False) -> Resolution:
    """The resolution (see :func:`resolve_intervals`); ``rows_checked``: every row's cost is then
    checked on finer meshes, so an N at which J is not converged is a note, not a warning."""
    states = problem.sample_x0(CHECK_STATES, 0)
    N0 = N = opts.intervals(problem)
    J = _costs(problem, opts, states, N)
    checks = []
    for k in range(MAX_DOUBLINGS + 1):
        J2 = _costs(problem, opts, states, 2 * N)
        both = np.isfinite(J) & np.isfinite(J2)
        change = float(np.max(np.abs(J2[both] - J[both]) / np.maximum(np.abs(J2[both]), 1e-300), initial=0.0))
        checks.append(Convergence(N=N, change=change, states=int(both.sum())))
        if not both.any() or checks[-1].converged or k == MAX_DOUBLINGS:
            break
        N, J = 2 * N, J2
    last, first = checks[-1], checks[0]
    if not last.states:
        note = (f"warning: could not check whether J is converged in N for problem {problem.name}: none of the "
                f"{CHECK_STATES} states of the check solved at both N={last.N} and N={2 * last.N}; solving at N={N0}")
        return Resolution(None, tuple(checks), True, note)
    if first.converged:
        return Resolution(None, tuple(checks), True, "")
    if last.converged:
        note = (f"note: J not converged in N for problem {problem.name} at the default N={N0} ({first.change:.1e} to "
                f"N={2 * N0}); solving at N={N} ({last.change:.1e} to N={2 * N}); --N fixes it yourself")
    elif rows_checked:
        note = (f"note: J not converged in N for problem {problem.name} even at N={N} ({last.change:.1e} to "
                f"N={2 * N}); starting every solve at N={N}, each row's mesh refined until its J is converged")
    else:
        note = (f"warning: J not converged in N for problem {problem.name} even at N={N} ({last.change:.1e} to "
                f"N={2 * N}, {CONVERGENCE_RTOL:g} asked); solving at N={N}: pass --N, or give the problem a step h")
    return Resolution(N, tuple(checks), last.converged, note)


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
