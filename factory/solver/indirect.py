"""Indirect baseline: Pontryagin's two-point boundary value problem with ``scipy.integrate.solve_bvp``.

This is the paper's (Zhao & Han) way of generating data, kept as a reference and a speed
baseline for the direct collocation solver (:mod:`factory.solver.collocation`).  With the Hamiltonian
H(x, lam, u) = L(x, u) + lam^T f(x, u) and u*(x, lam) = argmin_u H, the optimal trajectory solves

    x'   =  f(x, u*),             x(t0) = x0,
    lam' = -dH/dx(x, lam, u*),    lam(T) = dM/dx(x(T)),

with lam = dV/dx, the same costate convention as the collocation solver.  Everything is derived
with CasADi automatic differentiation from the problem's ``f``, ``L`` and ``M``: u* by symbolic
Newton steps on dH/du = 0 from u_d (one step is exact when H is quadratic in u, e.g. control-affine
f and quadratic L, which is detected), then clipped to ``problem.u_lb`` / ``u_ub`` if set (exact
for a diagonal H_uu); the right-hand side and its Jacobian are CasADi Functions evaluated on all
mesh columns at once and handed to solve_bvp as ``fun`` / ``fun_jac`` (``bc_jac`` likewise).

solve_bvp needs a good initial guess, so the solution is found by space-marching: start from the
trivial solution at the target (x = x_target, lam = 0, u = u_d, optimal from x_target) and march
x0_s = x_target + s (x0 - x_target) along s in (0, 1], each step initialised with a secant
prediction from the two previous solutions on the previous mesh; the step grows by 1.5 after a
success and is halved after a failure.  The march runs at a loose tolerance on small meshes (a
bad step then fails fast instead of refining the mesh around a non-converged iterate) and the
final solution is polished at ``tol`` from the converged one.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np
from scipy.integrate import solve_bvp

from factory.solver.compiled import compiled
from factory.problems import Problem, get_problem

STATUS_OK = "ok"
_GAUSS_T, _GAUSS_W = np.polynomial.legendre.leggauss(5)


class _Timeout(Exception):
    pass


@dataclass
class IndirectSolution:
    """One indirect (PMP + solve_bvp) solution on solve_bvp's final mesh.

    t: (K,) mesh times [s] from t0 to T.  x: (K, n) states.  u: (K, m) controls u*(x, lam).
    lam: (K, n) costate dV/dx.  J: cost M(x(T)) + int L dt [problem units] by 5-point Gauss
    quadrature on every mesh interval of solve_bvp's C1 cubic spline.
    status: "ok" or "failed:<reason>" (max_nodes, singular, bc_tol, not_converged, max_bvp_calls,
    timeout).
    steps: successful marching steps.  bvp_calls: solve_bvp calls (failed ones included).
    iterations: solve_bvp mesh-refinement iterations summed over the calls.
    solve_time: wall time [s] (CasADi function building excluded after the first call).
    """

    problem: Problem
    x0: np.ndarray
    t0: float
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    lam: np.ndarray
    J: float
    status: str
    steps: int
    bvp_calls: int
    iterations: int
    solve_time: float
    sol: Any = field(default=None, repr=False)  # scipy's dense solution: sol(t) -> (2n, k)

    @property
    def success(self) -> bool:
        return self.status == STATUS_OK

    def at(self, t) -> dict:
        """States, costates and controls at times t (k,) from the dense solution: dict of (k, .)."""
        y = self.sol(np.atleast_1d(np.asarray(t, float)))
        n = self.problem.n
        return {"x": y[:n].T, "lam": y[n:].T, "u": np.asarray(pmp_functions(self.problem).u(y)).T}


# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PMPFunctions:
    """CasADi Functions of the PMP boundary value problem of one problem, y = (x, lam) (2n,):
    u(y) (m,) the minimiser u*(x, lam); rhs(y) (2n,); jac(y) (2n, 2n) its Jacobian;
    L(y) the running cost at u*; M(x), Mx(x) (n,), Mxx(x) (n, n) the terminal cost and its
    derivatives.  All accept (., k) columns."""

    u: ca.Function
    rhs: ca.Function
    jac: ca.Function
    L: ca.Function
    M: ca.Function
    Mx: ca.Function
    Mxx: ca.Function


_CACHE: dict[tuple, PMPFunctions] = {}


def pmp_functions(problem: Problem, newton_steps: int = 5) -> PMPFunctions:
    """The PMP Functions of ``problem`` from its compiled view (:func:`factory.solver.compiled.compiled`),
    built once per process and cached by (``problem.key()``, newton_steps)."""
    key = (problem.key(), int(newton_steps))
    if key in _CACHE:
        return _CACHE[key]
    n, m = problem.n, problem.m
    cp = compiled(problem)
    x, lam, u = ca.SX.sym("x", n), ca.SX.sym("lam", n), ca.SX.sym("u", m)
    y = ca.vertcat(x, lam)
    f, L, M = cp.f(x, u), cp.L(x, u), cp.M(x)
    H = L + ca.dot(lam, f)
    Hu = ca.gradient(H, u)
    Huu = ca.jacobian(Hu, u)
    steps = newton_steps if ca.depends_on(Huu, u) else 1
    us = ca.DM(problem.u_d)
    for _ in range(steps):  # Newton on dH/du = 0, unrolled symbolically
        us = us - ca.solve(ca.substitute(Huu, u, us), ca.substitute(Hu, u, us))
    if problem.u_lb is not None:
        us = ca.fmax(us, ca.DM(problem.u_lb))
    if problem.u_ub is not None:
        us = ca.fmin(us, ca.DM(problem.u_ub))
    Hx = ca.substitute(ca.gradient(H, x), u, us)  # partial dH/dx at u = u*(x, lam)
    rhs = ca.vertcat(ca.substitute(f, u, us), -Hx)
    Mx = ca.gradient(M, x)
    fns = PMPFunctions(
        u=ca.Function("ustar", [y], [us]),
        rhs=ca.Function("rhs", [y], [rhs]),
        jac=ca.Function("rhs_jac", [y], [ca.jacobian(rhs, y)]),
        L=ca.Function("Ly", [y], [ca.substitute(L, u, us)]),
        M=cp.M,
        Mx=cp.Mx,
        Mxx=ca.Function("Mxx", [x], [ca.jacobian(Mx, x)]),
    )
    _CACHE[key] = fns
    return fns


def _cost(fns: PMPFunctions, sol, mesh: np.ndarray, n: int) -> float:
    """M(x(T)) + int L dt by Gauss quadrature per mesh interval of the dense solution."""
    a, b = mesh[:-1, None], mesh[1:, None]
    tq = (0.5 * (a + b) + 0.5 * (b - a) * _GAUSS_T).ravel()
    Lq = np.asarray(fns.L(sol(tq))).reshape(-1, _GAUSS_T.size)
    integral = float(np.sum(0.5 * (b - a).ravel() * (Lq @ _GAUSS_W)))
    return integral + float(fns.M(sol(mesh[-1:])[:n]))


class _BoundaryValueProblem:
    """solve_bvp's view of the PMP problem: the right-hand side and its Jacobian on mesh columns,
    the boundary conditions x(t0) = xs, lam(T) = dM/dx(x(T)) and their Jacobians; raises
    _Timeout from the right-hand side once ``deadline`` (perf_counter s, or None) has passed."""

    CODES = {1: "failed:max_nodes", 2: "failed:singular", 3: "failed:bc_tol"}

    def __init__(self, fns: PMPFunctions, n: int, deadline: float | None):
        self.fns, self.n, self.deadline = fns, n, deadline
        eye, zero = np.eye(n), np.zeros((n, n))
        self._eye, self._zero = eye, zero
        self._dya = np.block([[eye, zero], [zero, zero]])

    def fun(self, t, y):  # y (2n, k) -> (2n, k)
        if self.deadline is not None and time.perf_counter() > self.deadline:
            raise _Timeout
        return np.asarray(self.fns.rhs(y))

    def fun_jac(self, t, y):  # y (2n, k) -> (2n, 2n, k)
        k = y.shape[1]
        return np.asarray(self.fns.jac(y)).reshape(2 * self.n, k, 2 * self.n).transpose(0, 2, 1)

    def conditions(self, xs: np.ndarray) -> tuple:
        """(bc, bc_jac) for the initial state xs."""
        n, fns, eye, zero = self.n, self.fns, self._eye, self._zero

        def bc(ya, yb):
            return np.concatenate([ya[:n] - xs, yb[n:] - np.asarray(fns.Mx(yb[:n])).ravel()])

        def bc_jac(ya, yb):
            return self._dya, np.block([[zero, zero], [-np.asarray(fns.Mxx(yb[:n])), eye]])
        return bc, bc_jac

    def solve(self, xs: np.ndarray, mesh: np.ndarray, guess: np.ndarray, tol: float, max_nodes: int) -> tuple:
        """One solve_bvp call from x(t0) = xs -> (scipy's result, status "ok" or "failed:<reason>")."""
        with np.errstate(all="ignore"), warnings.catch_warnings():  # diverging Newton steps overflow
            warnings.simplefilter("ignore", RuntimeWarning)
            bc, bc_jac = self.conditions(xs)
            r = solve_bvp(self.fun, bc, mesh, guess, fun_jac=self.fun_jac, bc_jac=bc_jac, tol=tol, max_nodes=max_nodes)
        ok = r.status == 0 and bool(np.all(np.isfinite(r.y)))
        return r, STATUS_OK if ok else self.CODES.get(r.status, "failed:not_converged")


@dataclass
class _Progress:
    """What the solve has done so far: the current mesh (K,) [s], solve_bvp calls and their
    iterations, successful marching steps, the last status and the last converged result."""

    mesh: np.ndarray
    calls: int = 0
    iterations: int = 0
    steps: int = 0
    status: str = "failed:not_converged"
    last: Any = None

    def count(self, r) -> None:
        self.calls += 1
        self.iterations += int(r.niter)


def _predict(prev: list, s_new: float, mesh: np.ndarray, x0: np.ndarray, xt: np.ndarray, T: float,
             t0: float) -> np.ndarray:
    """The initial guess (2n, K) of the step to ``s_new`` on ``mesh``: a secant prediction from
    the two previous solutions ``prev`` [(s, dense solution)], or, on the first step, the trivial
    solution with a linear state profile from x0_s to the target."""
    if len(prev) >= 2:
        (s0, f0), (s1, f1) = prev[-2], prev[-1]
        y1 = f1(mesh)
        return y1 + (s_new - s1) / (s1 - s0) * (y1 - f0(mesh))
    guess = prev[-1][1](mesh)
    guess[:len(x0)] += np.outer(x0 - xt, s_new * (T - mesh) / (T - t0))
    return guess


def _march(bvp: _BoundaryValueProblem, prob: Problem, x0: np.ndarray, t0: float, pr: _Progress, steps: int,
           max_bvp_calls: int, tol: float, max_nodes: int, march_nodes: int) -> bool:
    """Space-march x0_s = x_target + s (x0 - x_target) from s = 0 to 1 at ``tol`` (the step
    grows by 1.5 after a success, halves after a failure; it stops below 1/(64 steps) or at
    ``max_bvp_calls``), recording in ``pr``.  Returns whether it reached s = 1."""
    xt = prob.x_target
    y_t = np.concatenate([xt, np.asarray(bvp.fns.Mx(xt)).ravel()])  # the trivial solution at the target
    prev = [(0.0, lambda tt: np.repeat(y_t[:, None], np.size(tt), axis=1))]
    s, ds = 0.0, 1.0 / steps
    while s < 1.0 - 1e-12:
        if ds < 1.0 / (64 * steps) or pr.calls >= max_bvp_calls:
            return False
        s_new = min(1.0, s + ds)
        guess = _predict(prev, s_new, pr.mesh, x0, xt, prob.T, t0)
        r, pr.status = bvp.solve(xt + s_new * (x0 - xt), pr.mesh, guess, tol,
                                 min(max_nodes, max(march_nodes, 3 * len(pr.mesh))))
        pr.count(r)
        if pr.status == STATUS_OK:
            s, pr.mesh, pr.last = s_new, r.x, r
            prev = [prev[-1], (s_new, r.sol)]
            pr.steps += 1
            ds *= 1.5
        else:
            ds *= 0.5
    return True


def solve_indirect(problem: "str | Problem", x0, T: float | None = None, t0: float = 0.0, tol: float = 1e-6,
                   max_nodes: int = 10000, steps: int = 4, nodes: int = 41, max_bvp_calls: int = 200,
                   time_limit: float | None = None, march_tol: float = 1e-3,
                   march_nodes: int = 500) -> IndirectSolution:
    """Solve the PMP boundary value problem from x0 at t0 on [t0, T] by space-marching.

    problem: a name (see :func:`factory.problems.get_problem`) or a Problem.
    x0: (n,) initial state.  T: final time [s] (None: the problem's).  t0: start time (< T).
    tol: solve_bvp's relative residual tolerance (also its boundary-condition tolerance).
    max_nodes: solve_bvp's mesh limit per call.  steps: initial number of marching steps
    (the step length 1/steps then adapts; the march fails below 1/(64 steps)).
    nodes: initial uniform mesh size.  max_bvp_calls: limit on solve_bvp calls.
    march_tol, march_nodes: tolerance and mesh limit (at least 3x the current mesh) of the
    marching steps; a final solve at ``tol`` (up to ``max_nodes``) follows if march_tol > tol.
    time_limit: wall-clock cap [s], checked on every right-hand-side evaluation ("failed:timeout").
    Returns an IndirectSolution (``success == False`` with a reason on failure).
    Raises ValueError on bad input.
    """
    tstart = time.perf_counter()
    prob = get_problem(problem, T=T) if (T is not None or not isinstance(problem, Problem)) else problem
    x0 = prob.check_x0(x0)
    t0 = float(t0)
    if not np.isfinite(t0) or t0 >= prob.T:
        raise ValueError(f"start time t0={t0} must be finite and < T={prob.T}")
    if not (tol > 0 and march_tol > 0 and steps >= 1 and 2 <= nodes <= max_nodes):
        raise ValueError("need tol, march_tol > 0, steps >= 1 and 2 <= nodes <= max_nodes")
    fns = pmp_functions(prob)
    bvp = _BoundaryValueProblem(fns, prob.n, None if time_limit is None else tstart + float(time_limit))
    pr = _Progress(np.linspace(t0, prob.T, nodes))
    polish = march_tol > tol
    try:
        if not _march(bvp, prob, x0, t0, pr, steps, max_bvp_calls, march_tol if polish else tol, max_nodes,
                      march_nodes):  # stopped: step too small (last failure's reason) or call limit
            pr.status = "failed:max_bvp_calls" if pr.status == STATUS_OK else pr.status
        elif polish:  # converged at march_tol: refine the mesh to tol
            r, pr.status = bvp.solve(x0, pr.last.x, pr.last.y, tol, max_nodes)
            pr.count(r)
            pr.last = r
        else:
            pr.status = STATUS_OK
    except _Timeout:
        pr.status = "failed:timeout"
    return _result(prob, x0, t0, fns, pr, tstart)


def _result(prob: Problem, x0: np.ndarray, t0: float, fns: PMPFunctions, pr: _Progress,
            tstart: float) -> IndirectSolution:
    """The IndirectSolution of a finished solve (NaN arrays on the current mesh if it failed)."""
    n = prob.n
    if pr.status != STATUS_OK:
        K = len(pr.mesh)
        nan = np.full((K, n), np.nan)
        return IndirectSolution(prob, x0, t0, pr.mesh, nan, np.full((K, prob.m), np.nan), nan.copy(), float("nan"),
                                pr.status, pr.steps, pr.calls, pr.iterations, time.perf_counter() - tstart)
    last = pr.last
    y = last.y
    J = _cost(fns, last.sol, last.x, n)
    return IndirectSolution(prob, x0, t0, last.x, y[:n].T.copy(), np.asarray(fns.u(y)).T.copy(), y[n:].T.copy(),
                            J, STATUS_OK, pr.steps, pr.calls, pr.iterations, time.perf_counter() - tstart,
                            sol=last.sol)
