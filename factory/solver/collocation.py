"""The open-loop solver: direct collocation with IPOPT, its solve strategy and its verification.

The NLP (:mod:`factory.solver.transcription`) is built once per (problem, N, d, scheme) and
re-solved for many x0; a solve can be warm-started from a previous one (primal and dual) or
started from given guesses (e.g. a neighbour's trajectory shifted).

A solve is composed of small strategy objects (the section "strategy" below), run by a
:class:`Plan` on a shared :class:`SolveRun`:

stages, ``stage(run) -> NLPResult | None`` (one way to reach a converged NLP)
    :class:`DirectSolve`, :class:`SpaceMarch`, :class:`TimeMarch`, :class:`WarmStart`,
    :class:`FromGuess`;
improvements, ``improve(run, found) -> found`` (a better optimum than the stages' one)
    :class:`Restarts`;
refinements, ``refine(run, sol, tstart) -> Solution`` (a finer mesh after a failed verification)
    :class:`MeshRefinement` (split where the error is, the default), :class:`Doubling`.

:func:`plan_for` composes them from the options and the arguments of :func:`solve`; a new
strategy is one new object in its place in the plan.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import numpy as np

from factory.common import interrupt
from factory.solver import mesh
from factory.solver.compiled import compiled
from factory.solver.options import SolverOptions
from factory.solver.transcription import NLPResult, Transcription, grid_of, node_times, transcription
from factory.problems import Problem, get_problem

__all__ = ["SolverOptions", "Solution", "Guess", "Attempt", "NLPResult", "Transcription", "transcription", "solve",
           "solve_guarded", "solve_guessed", "node_times", "predicted_cost", "verify", "open_loop_defect", "STATUS_OK",
           "SolveRun", "Plan", "plan_for", "DirectSolve", "SpaceMarch", "TimeMarch", "WarmStart", "FromGuess",
           "Restarts", "Doubling", "MeshRefinement", "MeshConvergence", "interval_errors",
           "constraint_violation", "infeasible_start", "CHECK_POINTS"]

STATUS_OK = "ok"
#: How a guess is combined with the solver's own strategy (GenerateOptions.warm without "off").
GUESS_MODES = ("fallback", "first", "best")


@dataclass(frozen=True)
class Attempt:
    """One stage of a solve's strategy: what was tried, IPOPT's last status, iterations used."""

    method: str
    status: str
    iterations: int


@dataclass(frozen=True)
class Guess:
    """A primal initial guess for :func:`solve`: the decision vector w on the grid (N, degree,
    scheme); ``method`` names the result when it wins; ``max_iter`` caps its IPOPT iterations."""

    w: np.ndarray
    grid: tuple
    method: str = "guess"
    max_iter: int | None = None


@dataclass
class Solution:
    """One open-loop solution on the node grid (interval boundaries and collocation points).

    t: (K,) times [s] from t0 to T.  x: (K, n) states.  u: (K, m) controls.
    lam: (K, n) costate dV/dx.  V: (K,) optimal cost-to-go.  J: total cost (= V[0]).
    status: "ok" or a failure reason.  success: status == "ok".
    ipopt_status: IPOPT's return status of the last NLP solve.  iterations: IPOPT iterations
    summed over all NLP solves (marching, guesses, restarts and refinement included).
    solve_time: wall time [s].  defect: the local verification defect (max of relative cost
    error and scaled state error, every interval integrated from its own start; :func:`verify`).
    open_loop_defect: the open-loop re-simulation figure (NaN unless
    ``SolverOptions.verify_open_loop``; :func:`open_loop_defect`).  violation: the largest value
    of the path constraints g found along the solution (:func:`constraint_violation`; <= 0 where
    every constraint holds, NaN for a problem without constraints).  method: what produced the result: "direct", "warm", "space-march",
    "time-march", "restart<i>", a guess's method (e.g. "warm-neighbour", "guess"), "guess+cold"
    (:func:`solve_guessed` with both solves), "+refined" appended
    after refinement.  intervals: collocation intervals N of the result (refinement doubles
    them).  attempts: every stage tried, in order.  rival_J: :func:`solve_guarded` /
    :func:`solve_guessed` with both a warm (guessed) and a cold solve: the cost of the one not
    kept (NaN otherwise).
    """

    problem: Problem
    x0: np.ndarray
    t0: float
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    lam: np.ndarray
    V: np.ndarray
    J: float
    status: str
    ipopt_status: str
    iterations: int
    solve_time: float
    defect: float = float("nan")
    open_loop_defect: float = float("nan")
    method: str = "direct"
    intervals: int = 0
    attempts: tuple = ()
    grid: tuple = ()  # (N, degree, scheme) of the result's transcription
    rival_J: float = float("nan")  # solve_guarded / solve_guessed: the other solve's cost when both ran
    violation: float = float("nan")  # the largest path-constraint value found (<= 0: kept; NaN: no constraints)
    _violations: np.ndarray | None = field(default=None, repr=False)  # (N,) per interval, for the refinement
    _nlp: NLPResult | None = field(default=None, repr=False)  # primal-dual NLP vectors, for warm starts

    @property
    def success(self) -> bool:
        return self.status == STATUS_OK

    @property
    def converged(self) -> bool:
        """The NLP converged (ok, or only the verification failed: refinement may fix that)."""
        return self._nlp is not None

    @property
    def transcription(self) -> "Transcription":
        return transcription(self.problem, *self.grid)

    @property
    def w(self) -> np.ndarray | None:
        """The NLP decision vector (layout: :class:`Transcription`), None if nothing converged."""
        return None if self._nlp is None else self._nlp.w

    def control(self, t) -> np.ndarray:
        """The collocation control u(t) (piecewise polynomial) at times t: (k,) -> (k, m)."""
        return self.transcription.control_at(self.w, self.t0, np.atleast_1d(t))

    def resample(self, K: int) -> dict:
        """Values on K equally spaced times (t0..T): dict of t (K,), x, u, lam, V.

        x, u and V come from the collocation polynomials; lam is linearly interpolated."""
        tr = self.transcription
        tk = np.linspace(self.t0, self.problem.T, K)
        x = tr.state_at(self.w, self.t0, tk)
        u = tr.control_at(self.w, self.t0, tk)
        lam = np.stack([np.interp(tk, self.t, self.lam[:, i]) for i in range(self.problem.n)], axis=1)
        V = np.interp(tk, self.t, self.V)
        return {"t": tk, "x": x, "u": u, "lam": lam, "V": V}

    def shifted(self, x0, max_iter: int | None = None) -> Guess:
        """A primal guess for a nearby initial state: this trajectory shifted by (x0 - self.x0),
        the shift fading linearly to zero at T (so x(t0) = x0).  No duals: IPOPT starts its
        barrier afresh (duals from a distant neighbour made solves slower)."""
        tr = self.transcription
        w = self.w.copy()
        dx = np.asarray(x0, float) - self.x0
        w[tr.ix_bound] += (1.0 - tr.frac_bound)[:, None] * dx
        w[tr.ix_x] += (1.0 - tr.frac_coll)[:, :, None] * dx
        return Guess(w, self.grid, "warm-neighbour", max_iter)



# ------------------------------------------------------------------------------------------ verification
def verify(problem: Problem, sol: Solution, rtol: float = 1e-10, method: str = "cvodes") -> float:
    """The local defect of a solution: integrate each interval from the collocation state at its
    start with a tight adaptive integrator, under the solution's control polynomial, and compare.

    Returns max(max_k |x_sim,k(t_k+1) - X_k+1| / (1 + |X_k+1|), |J_q - J| / max(|J|, 1e-8)),
    where J_q = sum_k (running cost integrated over interval k) + M(X_N) is a tight quadrature of
    the solution's cost. Each interval starts afresh from the solution's own state, so round-off
    is not amplified over the horizon: the figure means the same for open-loop stable and
    unstable dynamics (an open-loop re-simulation of an unstable system grows its errors
    exponentially). A wrong solution (another control, a state off its dynamics) still shows as a
    large defect. ``method``: "cvodes" (SUNDIALS CVODES through CasADi, the default) or "scipy"
    (``solve_ivp`` DOP853 on the numpy backend, slower). Non-finite results give inf.
    """
    return _resimulate(problem, sol, rtol, method, local=True)


def open_loop_defect(problem: Problem, sol: Solution, rtol: float = 1e-10, method: str = "cvodes") -> float:
    """The open-loop re-simulation figure: the whole horizon integrated from x0 under the control
    polynomials (each interval from the end of the previous one), compared as in :func:`verify`.
    Its cost is the exact cost of a feasible control (an upper bound of the optimum), but on
    open-loop unstable dynamics round-off grows past any tolerance: reported, never a gate
    (``SolverOptions.verify_open_loop``)."""
    return _resimulate(problem, sol, rtol, method, local=False)


def _resimulate(problem: Problem, sol: Solution, rtol: float, method: str, local: bool) -> float:
    """:func:`verify` (``local``: every interval from its own start) or :func:`open_loop_defect`."""
    errs = _interval_errors(problem, sol, rtol, method, local)
    if errs is None:
        return float("inf")
    state_err, cost_err = errs
    return max(float(np.max(state_err)), cost_err)


def interval_errors(problem: Problem, sol: Solution, rtol: float = 1e-10,
                    method: str = "cvodes") -> tuple[np.ndarray, np.ndarray]:
    """The verification's errors per interval: (state (N,), cost (N,)): the scaled state error
    at the interval's end, integrated from its own start as in :func:`verify`, and the
    interval's share of the cost error, |running cost integrated - its quadrature| / max(|J|,
    1e-8); inf everywhere when an integration fails.  What the mesh refinement splits by
    (:mod:`factory.solver.mesh`)."""
    out = _interval_errors(problem, sol, rtol, method, True, per_interval=True)
    if out is None:
        inf = np.full(sol.transcription.N, np.inf)
        return inf, inf
    return out


def _interval_errors(problem: Problem, sol: Solution, rtol: float, method: str, local: bool,
                     per_interval: bool = False):
    """(state error per interval (N,), relative cost error) of a re-simulation, or with
    ``per_interval`` the (N,) errors of :func:`interval_errors`; None when it fails."""
    tr = sol.transcription
    n, N = problem.n, tr.N
    hs = tr.steps(sol.t0)  # (N,)
    w = sol.w
    Xb = w[tr.ix_bound]  # (N+1, n)
    starts = np.hstack([Xb[:-1], np.zeros((N, 1))]) if local else None  # (N, n+1)
    y0 = np.concatenate([sol.x0, [0.0]])
    if method == "cvodes":
        P = np.vstack([w[tr.ix_u].reshape(N, -1).T, hs[None, :]])  # (m*d + 1, N)
        try:
            Y = np.asarray(tr.sim_local(rtol)(starts.T, P) if local else tr.sim_chain(rtol)(y0, P)).T  # (N, n+1)
        except RuntimeError:
            return None
    elif method == "scipy":
        Y = _simulate_scipy(problem, sol, starts if local else None, y0, rtol)
        if Y is None:
            return None
    else:
        raise ValueError(f"unknown verification method {method!r} (cvodes or scipy)")
    if not np.all(np.isfinite(Y)):
        return None
    xs = Y[:, :n]  # (N, n) states at the interval ends
    state_err = np.max(np.abs(xs - Xb[1:]) / (tr.x_scale + np.abs(Xb[1:])), axis=1)  # (N,) vs scale + |x|
    scale = max(abs(sol.J), 1e-8)
    if per_interval:
        Lc = np.array(tr._Lmap(w[tr.ix_x].reshape(-1, n).T, w[tr.ix_u].reshape(-1, problem.m).T)).reshape(N, tr.d)
        quad = (hs[:, None] * Lc) @ tr.w  # (N,) the collocation's quadrature of each interval
        return state_err, np.abs(Y[:, n] - quad) / scale
    running = float(np.sum(Y[:, n])) if local else float(Y[-1, n])
    J_q = running + float(problem.M(Xb[-1] if local else xs[-1]))
    return state_err, abs(J_q - sol.J) / scale


def _simulate_scipy(problem: Problem, sol: Solution, starts: np.ndarray | None, y0: np.ndarray,
                    rtol: float) -> np.ndarray | None:
    """The state and the running-cost integral (N, n+1) at every interval's end, by ``solve_ivp``
    DOP853 under the control polynomials: each interval from ``starts[k]`` (N, n+1), or, without
    ``starts``, from the end of the previous one (the first from y0 (n+1,)).  None when an
    integration fails."""
    from scipy.integrate import solve_ivp

    tr = sol.transcription
    n, N = problem.n, tr.N
    hs, ts = tr.steps(sol.t0), tr.starts(sol.t0)
    # control polynomial coefficients per interval: u(s) = sum_p coef[k, p] s^p
    coef = np.einsum("pj,kjm->kpm", tr.cbasis_coef, sol.w[tr.ix_u])  # (N, d, m)
    powers = np.arange(tr.d)
    f, L = problem.f, problem.L
    Y, y = [], y0
    for k in range(N):
        ta, ck, h = ts[k], coef[k], hs[k]

        def fun(t, yy, ta=ta, ck=ck, h=h):
            u = ((t - ta) / h) ** powers @ ck
            return np.append(f(yy[:n], u), L(yy[:n], u))

        r = solve_ivp(fun, (ta, ta + h), y if starts is None else starts[k], method="DOP853", rtol=rtol, atol=rtol)
        if not r.success:
            return None
        y = r.y[:, -1]
        Y.append(y)
    return np.array(Y)


#: Equally spaced times per interval (both ends included) where the path constraints are checked
#: between the collocation points.
CHECK_POINTS = 8


def constraint_violation(problem: Problem, sol: Solution, rtol: float = 1e-10) -> np.ndarray:
    """(N,): the largest path-constraint value g_j per interval of a converged solution (<= 0:
    every constraint holds there), over CHECK_POINTS equally spaced times of each interval and
    its collocation points (the state and control polynomials, the control clipped to its
    bounds as it is stored), and over the state at the interval's end re-integrated from its
    start (as :func:`verify`; the control's limit from the left there); inf where the
    re-integration fails."""
    tr = sol.transcription
    N, n = tr.N, problem.n
    hs, starts = tr.steps(sol.t0), tr.starts(sol.t0)
    s = np.unique(np.concatenate([np.linspace(0.0, 1.0, CHECK_POINTS), tr.tau[1:]]))
    s = np.clip(s, 0.0, 1.0 - 1e-12)
    t = (starts[:, None] + hs[:, None] * s[None, :]).ravel()  # (N S,)
    x, u = tr.state_at(sol.w, sol.t0, t), tr.control_at(sol.w, sol.t0, t)
    with np.errstate(all="ignore"):
        g = np.asarray(problem.g(x, u), float).reshape(N, len(s), -1).max(axis=(1, 2))  # (N,)
    w = sol.w
    Xb = w[tr.ix_bound]
    P = np.vstack([w[tr.ix_u].reshape(N, -1).T, hs[None, :]])
    try:
        Y = np.asarray(tr.sim_local(rtol)(np.hstack([Xb[:-1], np.zeros((N, 1))]).T, P)).T[:, :n]  # (N, n)
    except RuntimeError:
        return np.full(N, np.inf)
    u_end = tr.control_at(sol.w, sol.t0, starts + hs * (1.0 - 1e-12))
    with np.errstate(all="ignore"):
        g_end = np.asarray(problem.g(Y, u_end), float).max(axis=1)
    out = np.maximum(g, g_end)
    return np.where(np.isfinite(out), out, np.inf)


def infeasible_start(problem: Problem, x0: np.ndarray, tol: float) -> bool:
    """Whether the initial state itself violates a path constraint that depends on the state
    only (by more than ``tol``): no trajectory from it can keep the constraints."""
    fns = compiled(problem)
    if fns.g is None or not fns.g_state:
        return False
    return bool(np.max(np.asarray(problem.g(x0[None, :], np.asarray(problem.u_d, float)[None, :]))) > tol)


# ------------------------------------------------------------------------------------------ strategy
class SolveRun:
    """What the strategy objects of one solve share: the problem, x0, t0, the options and the
    transcription in use (a refinement moves both to a finer grid), every attempt and the IPOPT
    iterations summed."""

    def __init__(self, prob: Problem, x0: np.ndarray, t0: float, opts: SolverOptions):
        self.prob, self.x0, self.t0, self.base = prob, x0, t0, opts
        self.use(opts, transcription(prob, *grid_of(prob, opts)))
        self.attempts: list[Attempt] = []
        self.iterations = 0
        self.guessed = False  # a guess stage ran

    @property
    def grid(self) -> tuple:
        """(N or the mesh's boundaries, degree, scheme) of the transcription in use."""
        return (self.tr.mesh_spec, self.tr.d, self.tr.scheme)

    def use(self, opts: SolverOptions, tr: Transcription) -> None:
        """Solve with ``opts`` on ``tr`` (its grid) from now on."""
        self.opts, self.tr = opts, tr

    def reset_grid(self) -> None:
        """Back to the options' own grid (after a refinement moved to a finer one)."""
        self.use(self.base, transcription(self.prob, *grid_of(self.prob, self.base)))

    def record(self, method: str, r: NLPResult | None, iterations: int | None = None) -> NLPResult | None:
        """Count an attempt (``iterations``: its IPOPT iterations, default r's); r if it converged, else None."""
        it = r.iterations if iterations is None else iterations
        self.iterations += it
        self.attempts.append(Attempt(method, "-" if r is None else r.status, it))
        return r if r is not None and r.converged else None

    def nlp(self, x0, t0, w0, opts=None, kind="cold", lam_x0=None, lam_g0=None) -> NLPResult:
        """One IPOPT solve on the transcription in use (:meth:`Transcription.nlp_solve`)."""
        return self.tr.nlp_solve(x0, t0, w0, opts or self.opts, kind, lam_x0, lam_g0)

    def capped(self, max_iter: int | None) -> SolverOptions:
        """The options with at most ``max_iter`` IPOPT iterations (None: unchanged)."""
        return self.opts if max_iter is None else replace(self.opts, max_iter=min(self.opts.max_iter, int(max_iter)))

    def solution(self, method: str, r: NLPResult | None, tstart: float) -> Solution:
        """The Solution of a converged NLP (verified when the options say so), or a failed one (r None)."""
        prob, tr = self.prob, self.tr
        if r is None:
            t = tr.node_times(self.t0)
            K = len(t)
            nan = lambda *s: np.full(s, np.nan)  # noqa: E731
            infeasible = prob.n_g and any(a.status == "Infeasible_Problem_Detected" for a in self.attempts)
            return Solution(prob, self.x0, self.t0, t, nan(K, prob.n), nan(K, prob.m), nan(K, prob.n), nan(K),
                            float("nan"), "failed:infeasible" if infeasible else "failed:not_converged", "failed",
                            self.iterations,
                            time.perf_counter() - tstart, method=method, intervals=tr.N,
                            attempts=tuple(self.attempts), grid=self.grid)
        t, x, u, lam, V = tr.unpack(r.w, r.lam_g, self.x0, self.t0)
        sol = Solution(prob, self.x0, self.t0, t, x, u, lam, V, r.J, STATUS_OK, r.status, self.iterations, 0.0,
                       method=method, intervals=tr.N, attempts=tuple(self.attempts), grid=self.grid, _nlp=r)
        if self.opts.verify:
            sol.defect = verify(prob, sol, self.opts.verify_rtol, self.opts.verify_method)
            if not sol.defect <= self.opts.defect_tol:
                sol.status = "failed:verification"
            if prob.n_g:
                sol._violations = constraint_violation(prob, sol, self.opts.verify_rtol)
                sol.violation = float(np.max(sol._violations))
                if sol.status == STATUS_OK and not sol.violation <= self.opts.constraint_tol:
                    sol.status = "failed:constraint"
            if self.opts.verify_open_loop:
                sol.open_loop_defect = open_loop_defect(prob, sol, self.opts.verify_rtol, self.opts.verify_method)
        sol.solve_time = time.perf_counter() - tstart
        return sol


#: A stage: one way to reach a converged NLP; records its attempts in the run.
Stage = Callable[[SolveRun], "NLPResult | None"]
#: An improvement of the stages' result ``(method, NLPResult)`` or None.
Improvement = Callable[[SolveRun, "tuple | None"], "tuple | None"]
#: A mesh refinement: (run, solution, start of the solve [perf_counter s]) -> solution.
Refinement = Callable[[SolveRun, Solution, float], Solution]


class DirectSolve:
    """Stage "direct": a cold solve from the straight-line guess x0 -> target, u = u_d."""

    def __call__(self, run: SolveRun) -> NLPResult | None:
        return run.record("direct", run.nlp(run.x0, run.t0, run.tr.initial_guess(run.x0, run.t0)))


def march(run: SolveRun, start: tuple, kind: str) -> tuple[NLPResult | None, int]:
    """Continuation from a solved ``start`` = (x0_s, t0_s, NLPResult) to (run.x0, run.t0).

    Space: x0_s -> x0 along a straight line.  Time: t0_s -> t0 (the horizon grows).  Each step
    is a primal-dual warm start from the previous one; step lengths grow by 1.5 after a success
    and halve after a failure; the march gives up below 1 / (64 march_steps) or after 20
    max_iter iterations.  Returns (result or None, iterations)."""
    xs, ts, r = start
    steps, budget = run.opts.march_steps, 20 * run.opts.max_iter
    s, ds, iters = 0.0, 1.0 / steps, 0
    while s < 1.0 - 1e-12:
        if ds < 1.0 / (steps * 64) or iters > budget:
            return None, iters
        s_new = min(1.0, s + ds)
        xi = xs + s_new * (run.x0 - xs) if kind == "space" else run.x0
        ti = run.t0 if kind == "space" else ts + s_new * (run.t0 - ts)
        step = run.nlp(xi, ti, r.w, kind="warm", lam_x0=r.lam_x, lam_g0=r.lam_g)
        iters += step.iterations
        if step.converged:
            s, r = s_new, step
            ds *= 1.5
        else:
            ds *= 0.5
    return r, iters


def marched(run: SolveRun, method: str, start: tuple | None, kind: str, start_iters: int) -> NLPResult | None:
    """A :func:`march` from ``start`` recorded as ``method`` (with the start's own iterations);
    a start that did not converge (None) is recorded as "failed:start"."""
    if start is None:
        run.iterations += start_iters
        run.attempts.append(Attempt(method, "failed:start", start_iters))
        return None
    r, it = march(run, start, kind)
    return run.record(method, r, start_iters + it)


class SpaceMarch:
    """Stage "space-march": solve at the target state, then march the initial state to x0."""

    def __call__(self, run: SolveRun) -> NLPResult | None:
        xt = run.prob.x_target
        r0 = run.nlp(xt, run.t0, run.tr.initial_guess(xt, run.t0))
        return marched(run, "space-march", (xt, run.t0, r0) if r0.converged else None, "space", r0.iterations)


class TimeMarch:
    """Stage "time-march": solve on a short horizon near T, then grow it back to t0."""

    def __call__(self, run: SolveRun) -> NLPResult | None:
        ts = run.prob.T - (run.prob.T - run.t0) / (4 * run.opts.march_steps)
        r0 = run.nlp(run.x0, ts, run.tr.initial_guess(run.x0, ts))
        return marched(run, "time-march", (run.x0, ts, r0) if r0.converged else None, "time", r0.iterations)


@dataclass(frozen=True, eq=False)
class WarmStart:
    """Stage "warm": a primal-dual warm start from a converged solution on the same grid.  On
    failure: without ``max_iter`` (marching "auto") a space-march from the solution's initial
    state; with ``max_iter`` (a capped attempt) nothing more here: the solver's own stages follow."""

    solution: Solution
    max_iter: int | None = None

    @staticmethod
    def usable(ws: Solution | None, run: SolveRun) -> bool:
        """Whether ``ws`` can start this run (converged, same problem and grid; not with marching "space")."""
        return (ws is not None and ws.converged and ws.grid == run.grid and ws.problem.key() == run.prob.key()
                and run.opts.marching != "space")

    def __call__(self, run: SolveRun) -> NLPResult | None:
        ws = self.solution
        r = run.record("warm", run.nlp(run.x0, run.t0, ws.w, run.capped(self.max_iter), kind="warm",
                                       lam_x0=ws._nlp.lam_x, lam_g0=ws._nlp.lam_g))
        if r is None and self.max_iter is None and run.opts.marching == "auto":
            r = marched(run, "space-march", (ws.x0, ws.t0, ws._nlp), "space", 0)
        return r


@dataclass(frozen=True, eq=False)
class FromGuess:
    """Stage named by the guess's method: a cold solve from a primal guess (moved onto the run's
    grid if needed), at most ``guess.max_iter`` IPOPT iterations."""

    guess: Guess

    def __call__(self, run: SolveRun) -> NLPResult | None:
        g = self.guess
        run.guessed = True
        w0 = g.w if g.grid == run.grid else run.tr.guess_from(transcription(run.prob, *g.grid), g.w, run.t0)
        return run.record(g.method, run.nlp(run.x0, run.t0, w0, run.capped(g.max_iter)))


@dataclass(frozen=True)
class Restarts:
    """Improvement: ``count`` solves (kind "restart", methods "restart<i>") from the cold guess
    bent by smooth random detours (seeded by ``SolverOptions.seed``); the lowest cost kept."""

    count: int

    def __call__(self, run: SolveRun, best: tuple | None) -> tuple | None:
        prob, tr = run.prob, run.tr
        rng = np.random.default_rng(run.opts.seed)
        scale = np.maximum(np.abs(prob.x0_ub - prob.x0_lb), 1e-3)
        fc, fb = tr.frac_coll, tr.frac_bound
        for i in range(self.count):
            # a smooth detour: the state guess bent by 4 s (1 - s) * 0.3 * width * z, z ~ N(0, I)
            w0 = tr.initial_guess(run.x0, run.t0, shape="hold" if i % 2 == 0 else "linear")
            z = 0.3 * rng.standard_normal(prob.n) * scale
            w0[tr.ix_x] += (4 * fc * (1 - fc))[:, :, None] * z
            w0[tr.ix_bound] += (4 * fb * (1 - fb))[:, None] * z
            r = run.record(f"restart{i + 1}", run.nlp(run.x0, run.t0, w0, kind="restart"))
            if r is not None and (best is None or r.J < best[1].J - 1e-9 * abs(best[1].J)):
                best = (f"restart{i + 1}", r)
        return best


def resolve_finer(run: SolveRun, opts: SolverOptions, tr: Transcription, sol: Solution, tstart: float,
                  attempt: str, suffix: str) -> Solution | None:
    """A re-solve on the finer ``tr`` with ``opts`` from ``sol``'s polynomials (an attempt named
    ``attempt``; the method gets ``suffix`` once): its Solution, or None when the NLP did not
    converge (the run back on ``sol``'s options and transcription, ``sol``'s counts updated)."""
    coarse = (run.opts, run.tr)
    run.use(opts, tr)
    r = run.record(attempt, run.nlp(run.x0, run.t0, run.tr.guess_from(coarse[1], sol.w, run.t0)))
    if r is None:
        run.use(*coarse)
        sol.iterations, sol.attempts = run.iterations, tuple(run.attempts)
        return None
    return run.solution(sol.method if sol.method.endswith(suffix) else sol.method + suffix, r, tstart)


@dataclass(frozen=True)
class Doubling:
    """Refinement: while the verification fails, up to ``times`` re-solves with 2x the intervals,
    each from the coarser solution's polynomials (attempts "refine", method suffix "+refined");
    the run keeps the finer grid.  A re-solve that does not converge ends it (the coarser result
    kept)."""

    times: int

    def __call__(self, run: SolveRun, sol: Solution, tstart: float) -> Solution:
        for _ in range(self.times):
            if sol.status != "failed:verification":
                break
            fine = replace(run.opts, N=2 * run.tr.N)
            new = resolve_finer(run, fine, transcription(run.prob, *grid_of(run.prob, fine)), sol, tstart, "refine",
                                "+refined")
            if new is None:
                break
            sol = new
        return sol


@dataclass(frozen=True)
class MeshRefinement:
    """Refinement (h-adaptive, :mod:`factory.solver.mesh`): while the verification (or the path
    constraints' check, whose violations count as errors of the same ratio to their tolerance) fails, up to
    ``times`` passes that split the failing intervals (by their errors, :func:`interval_errors`)
    and re-solve from the coarser solution's polynomials (attempts "refine", method suffix
    "+refined"); the run keeps the finer mesh.  A pass whose re-solve does not converge, or
    whose mesh would exceed :func:`factory.solver.mesh.budget` intervals, ends it (the coarser result
    kept)."""

    times: int

    def __call__(self, run: SolveRun, sol: Solution, tstart: float) -> Solution:
        limit = mesh.budget(run.base.intervals(run.prob))
        for _ in range(self.times):
            if sol.status not in ("failed:verification", "failed:constraint"):
                break
            opts = run.opts
            state, cost = interval_errors(run.prob, sol, opts.verify_rtol, opts.verify_method)
            if run.prob.n_g:  # a violated constraint counts like a state error of the same ratio
                viol = sol._violations if sol._violations is not None else constraint_violation(run.prob, sol,
                                                                                                   opts.verify_rtol)
                state = np.maximum(state, np.maximum(viol, 0.0) * (opts.defect_tol / opts.constraint_tol))
            new = mesh.refined_mesh(run.tr.frac_bound, state, cost, opts.defect_tol, run.tr.d, limit)
            if new is None:
                break
            finer = resolve_finer(run, opts, transcription(run.prob, new, run.tr.d, run.tr.scheme), sol, tstart,
                                  "refine", "+refined")
            if finer is None:
                break
            sol = finer
        return sol


@dataclass(frozen=True)
class MeshConvergence:
    """The cost's convergence in the mesh (:mod:`factory.solver.mesh`): a verified solution is
    re-solved on finer meshes, each from the previous solution's polynomials, until J is
    converged: a re-solve with every interval halved changes J by at most ``cost_tol``
    (relative).  Where a halving changes J by more, the next meshes halve only the intervals
    where the last two solutions differ most (:func:`factory.solver.mesh.changed`) until J
    settles, and a halving of every interval confirms it.  The finest solution is kept
    (attempts "converge", method suffix "+converged").  After ``times`` re-solves
    (``CONVERGE_PASSES``), or when the mesh would exceed :func:`factory.solver.mesh.budget` intervals, the
    status is "failed:mesh_convergence"; a finer solve that fails its verification is refined
    first (``refinement``); one that does not converge, or is not verified, ends the check with
    the status "failed:mesh_convergence" and the coarser result."""

    times: int
    refinement: "Refinement"

    def __call__(self, run: SolveRun, sol: Solution, tstart: float) -> Solution:
        if not sol.success:
            return sol
        limit = mesh.budget(run.base.intervals(run.prob))
        tol = run.opts.cost_tol
        flags = np.ones(run.tr.N, bool)
        for _ in range(max(self.times, 1)):
            full = bool(flags.all())
            new = mesh.split(run.tr.frac_bound, flags, pad=not full)
            if len(new) - 1 > limit:
                break
            coarse_tr, coarse = run.tr, sol
            fine = resolve_finer(run, run.opts, transcription(run.prob, new, run.tr.d, run.tr.scheme), sol, tstart,
                                 "converge", "+converged")
            if fine is None:
                break
            fine = self.refinement(run, fine, tstart)
            if not fine.success:
                run.use(run.opts, coarse_tr)
                break
            sol = fine
            settled = abs(fine.J - coarse.J) <= tol * max(abs(fine.J), 1e-8)
            if settled and full:
                sol.iterations, sol.attempts = run.iterations, tuple(run.attempts)
                return sol
            flags = (np.ones(run.tr.N, bool) if settled
                     else mesh.changed(run.tr, fine.w, coarse_tr, coarse.w, run.t0, run.prob))
        sol.status = "failed:mesh_convergence"
        sol.iterations, sol.attempts = run.iterations, tuple(run.attempts)
        return sol


def first_converged(run: SolveRun, stages: Sequence[Stage]) -> tuple | None:
    """Run stages in order up to the first converged one -> (method, NLPResult) or None."""
    for stage in stages:
        r = stage(run)
        if r is not None:
            return run.attempts[-1].method, r
    return None


def _rank(s: Solution) -> tuple:
    return (not s.success, not s.converged, s.J if np.isfinite(s.J) else np.inf)


def better(a: Solution, b: Solution) -> bool:
    """Whether ``a`` beats ``b``: verified before unverified, converged before not, then the lower
    cost, by more than 1e-9 relative when both have the same status (``b`` wins a tie)."""
    return _rank(a) < _rank(b) and not (a.success == b.success and a.J >= b.J - 1e-9 * abs(b.J))


@dataclass(eq=False)
class Plan:
    """The strategy of one solve: ``stages`` in order up to the first that converges, each of
    ``improvements`` on their result, the ``fallback`` stages when still nothing converged, then
    ``rescue`` restarts (:class:`Restarts`) when still nothing converged, the ``refinement`` of
    the solution; then ``rivals`` (unless a guess stage already ran): stages
    tried on the options' own grid, their refined result kept when it is :func:`better`."""

    stages: list
    improvements: list = field(default_factory=list)
    fallback: list = field(default_factory=list)
    refinement: Refinement = Doubling(0)
    rivals: list = field(default_factory=list)
    convergence: "MeshConvergence | None" = None
    rescue: int = 0

    def __call__(self, run: SolveRun, tstart: float) -> Solution:
        found = first_converged(run, self.stages)
        for improve in self.improvements:
            found = improve(run, found)
        if found is None:
            found = first_converged(run, self.fallback)
        if found is None and self.rescue:
            found = Restarts(self.rescue)(run, None)
        method = found[0] if found else (run.attempts[-1].method if run.attempts else "direct")
        sol = self.refinement(run, run.solution(method, found[1] if found else None, tstart), tstart)
        if self.rivals and not run.guessed:
            sol = self.best_of_rivals(run, sol, tstart)
        if self.convergence is not None:
            sol = self.convergence(run, sol, tstart)
        sol.solve_time = time.perf_counter() - tstart
        return sol

    def best_of_rivals(self, run: SolveRun, sol: Solution, tstart: float) -> Solution:
        """``sol`` or the rivals' converged result when it is :func:`better`."""
        run.reset_grid()
        found = first_converged(run, self.rivals)
        other = None if found is None else self.refinement(run, run.solution(found[0], found[1], tstart), tstart)
        if other is not None and other.converged and better(other, sol):
            return other
        sol.iterations, sol.attempts = run.iterations, tuple(run.attempts)
        return sol


#: The solver's own stages per ``SolverOptions.marching``, in order.
OWN_STAGES = {"auto": (DirectSolve, SpaceMarch, TimeMarch), "none": (DirectSolve,), "space": (SpaceMarch,),
              "time": (TimeMarch,)}


def plan_for(run: SolveRun, warm_start: Solution | None = None, guesses: Sequence[Guess] = (),
             guess_mode: str = "fallback", warm_max_iter: int | None = None) -> Plan:
    """The strategy of :func:`solve` for the run's options and the given warm start and guesses
    (the order is spelled out in :func:`solve`)."""
    opts = run.opts
    plain = opts.marching == "auto" and opts.restarts == 0
    tried = [FromGuess(g) for g in guesses]
    own = [stage() for stage in OWN_STAGES[opts.marching]]
    stages: list = [WarmStart(warm_start, warm_max_iter)] if WarmStart.usable(warm_start, run) else []
    if guess_mode == "first":
        stages += tried + own
    elif plain:
        stages += own[:1] + tried + own[1:]
    else:
        stages += own
    refinement = (MeshRefinement if opts.mesh == "adaptive" else Doubling)(opts.refine if opts.verify else 0)
    return Plan(stages, improvements=[Restarts(opts.restarts)] if opts.restarts else [],
                fallback=tried if guess_mode != "first" and not plain else [], refinement=refinement,
                rivals=tried if guess_mode == "best" else [],
                convergence=MeshConvergence(mesh.CONVERGE_PASSES, refinement) if opts.checks_convergence(run.prob) else None,
                rescue=opts.rescue)


def _check_arguments(prob: Problem, t0: float, guess_mode: str, warm_max_iter) -> None:
    if not (0.0 <= t0 < prob.T):
        raise ValueError(f"start time t0={t0} must be in [0, T={prob.T:g})")
    if guess_mode not in GUESS_MODES:
        raise ValueError(f"guess_mode must be one of {', '.join(GUESS_MODES)}, got {guess_mode!r}")
    if warm_max_iter is not None and (isinstance(warm_max_iter, bool) or int(warm_max_iter) != warm_max_iter
                                      or warm_max_iter < 1):
        raise ValueError(f"warm_max_iter must be an integer >= 1, got {warm_max_iter!r}")


def solve(problem: "str | Problem", x0, T: float | None = None, t0: float = 0.0,
          warm_start: Solution | None = None, options: SolverOptions | None = None,
          guesses: Sequence[Guess] = (), guess_mode: str = "fallback", warm_max_iter: int | None = None,
          **kw) -> Solution:
    """Solve one open-loop optimal control problem from x0 at t0 on [t0, T].

    problem: a name (see :func:`factory.problems.get_problem`) or a Problem.
    x0: (n,) initial state.  T: final time (None: the problem's).  t0: start time (< T).
    warm_start: a Solution of the same problem and grid to start from (primal + dual); if it
    fails (marching "auto"), a space-march from its initial state follows.  warm_max_iter: cap
    the warm start's IPOPT iterations; a capped warm start that fails is followed by the
    solver's own strategy (direct solve, marching from the target), not by a march from it.
    options: SolverOptions; keyword arguments override its fields (e.g. ``N=80``).
    guesses: primal guesses (e.g. a neighbour's :meth:`Solution.shifted`), each tried once;
    guess_mode: where: "fallback" after a failed direct solve (before marching), "first"
    before it, "best" after the whole strategy, the lower verified cost kept.  With
    ``marching`` other than "auto" or with restarts, "fallback" tries them last.

    The strategy (the solver's own, in order, up to the first NLP that converges): the warm
    start, the direct solve, space-marching from the target, time-marching; then ``restarts``
    (the lowest cost kept); then verification and, on a failed verification, refinement
    (:func:`plan_for` composes it).
    Returns a Solution that says in ``method``, ``intervals`` and ``attempts`` what it used; a
    failed solve has ``success == False`` and ``status`` says why.  Raises ValueError on bad
    input; :class:`factory.common.interrupt.Interrupted` on SIGINT/SIGTERM inside
    :func:`factory.common.interrupt.handled`.
    """
    tstart = time.perf_counter()
    prob = get_problem(problem, T=T) if (T is not None or not isinstance(problem, Problem)) else problem
    opts = replace(options or SolverOptions(), **kw).validate()
    x0 = prob.check_x0(x0)
    t0 = float(t0)
    _check_arguments(prob, t0, guess_mode, warm_max_iter)
    with interrupt.handled():
        run = SolveRun(prob, x0, t0, opts)
        if prob.n_g and infeasible_start(prob, x0, opts.constraint_tol):
            sol = run.solution("direct", None, tstart)
            sol.status = "failed:infeasible"
            return sol
        return plan_for(run, warm_start, list(guesses), guess_mode, warm_max_iter)(run, tstart)


def predicted_cost(neighbour: Solution, sol: Solution) -> float:
    """The cost at ``sol.x0`` predicted from a solved ``neighbour`` by the trapezoidal rule on
    the value function along the segment between their initial states (same t0):
    J_nb + (lam_nb(t0) + lam(t0)) / 2 . (x0 - x0_nb), lam(t0) = dV/dx at t0 (the costates of
    both solutions, (n,) each).  Exact to second order inside one smooth branch of V; a cost
    well above it says that ``sol`` left the neighbour's branch (another local minimum)."""
    dx = np.asarray(sol.x0, float) - np.asarray(neighbour.x0, float)
    return float(neighbour.J + 0.5 * (np.asarray(neighbour.lam[0]) + np.asarray(sol.lam[0])) @ dx)


def solve_guarded(problem: "str | Problem", x0, neighbour: Solution | None, t0: float = 0.0,
                  options: SolverOptions | None = None, warm_max_iter: int | None = None, guard: float = 0.02,
                  check: bool = False) -> Solution:
    """A neighbour warm start with a guard against another local minimum.

    First a primal-dual warm start from ``neighbour`` (a converged Solution on the same grid;
    at most ``warm_max_iter`` IPOPT iterations; a warm start that fails is followed by the
    solver's own strategy inside :func:`solve`).  The warm solution is accepted when it is
    verified and its cost is at most ``(1 + guard)`` x :func:`predicted_cost` (relative
    tolerance, 0 <= guard), the neighbour has the same t0, and ``check`` is false (a
    "checkpoint").  Otherwise a cold solve (:func:`solve` without warm start) follows and the
    better result is kept (a verified one first, then the lower cost; the warm one on a tie to
    1e-9 relative).  The returned Solution's ``iterations`` and ``attempts`` count both solves.
    Without a usable neighbour this is :func:`solve`.
    """
    if not (np.isfinite(guard) and guard >= 0):
        raise ValueError(f"guard must be a finite number >= 0, got {guard}")
    tstart = time.perf_counter()
    if neighbour is None or not neighbour.converged:
        return solve(problem, x0, t0=t0, options=options)
    warm = solve(problem, x0, t0=t0, options=options, warm_start=neighbour, warm_max_iter=warm_max_iter)
    if not (warm.success and warm.method.startswith("warm")):
        return warm  # the warm start was not used or failed: the result of the cold strategy
    pred = predicted_cost(neighbour, warm)
    if not check and abs(float(neighbour.t0) - float(warm.t0)) <= 1e-12 and \
            warm.J <= pred + guard * max(abs(pred), 1e-8):
        return warm
    return _checked(warm, solve(problem, x0, t0=t0, options=options), tstart)


def _checked(first: Solution, cold: Solution, tstart: float) -> Solution:
    """The better of a warm / guessed solution and a cold one (a verified one first, then the
    lower cost; ``first`` on a tie to 1e-9 relative), with ``rival_J`` the other's cost and the
    iterations and attempts of both."""
    best = cold if better(cold, first) else first
    other = first if best is cold else cold
    best.rival_J = float(other.J) if other.success else float("inf")
    best.iterations = first.iterations + cold.iterations
    best.attempts = tuple(first.attempts) + tuple(cold.attempts)
    best.solve_time = time.perf_counter() - tstart
    return best


def solve_guessed(problem: "str | Problem", x0, guess: tuple, t0: float = 0.0, options: SolverOptions | None = None,
                  max_iter: int | None = None, guard: float = 0.02) -> Solution:
    """A solve from a sampled trajectory (e.g. a policy's closed loop from x0) with a cost guard.

    guess: (t (K,), x (K, n), u (K, m), J) on [t0, T] (times [s]; J the trajectory's own cost,
    NaN if unknown).  The trajectory, interpolated onto the grid (:meth:`Transcription.
    guess_from_samples`), starts a cold IPOPT solve (at most ``max_iter`` iterations; if it does
    not converge, the solver's own strategy follows inside :func:`solve`).  Its solution is
    accepted when it is verified and its cost and the trajectory's differ by at most ``guard``
    relative (|J_guess - J| <= guard |J|).  Otherwise a cold solve follows and the better result
    is kept, with method "guess+cold" and ``rival_J`` the other's cost: a trajectory far above
    its solution was far from optimal, so the solution may be another local minimum; one below
    it (a feasible trajectory cheaper than the "optimum") proves that IPOPT went elsewhere; a
    solution that converged but failed verification gets the cold strategy's chance.
    ``iterations`` and ``attempts`` count both solves.
    """
    if not (np.isfinite(guard) and guard >= 0):
        raise ValueError(f"guard must be a finite number >= 0, got {guard}")
    tstart = time.perf_counter()
    prob = problem if isinstance(problem, Problem) else get_problem(problem)
    opts = (options or SolverOptions()).validate()
    t, x, u, J_guess = guess
    grid = grid_of(prob, opts)
    w = transcription(prob, *grid).guess_from_samples(float(t0), t, x, u)
    sol = solve(prob, x0, t0=t0, options=opts, guesses=[Guess(w, grid, "guess", max_iter)], guess_mode="first")
    if not sol.method.startswith("guess"):
        return sol  # the guess did not converge: the result of the solver's own strategy after it
    if sol.success and np.isfinite(J_guess) and abs(float(J_guess) - sol.J) <= guard * max(abs(sol.J), 1e-8):
        return sol
    best = _checked(sol, solve(prob, x0, t0=t0, options=opts), tstart)
    if not best.method.endswith("+refined"):
        best.method = "guess+cold"
    return best

