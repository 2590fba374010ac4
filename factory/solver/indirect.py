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
    n = prob.n
    deadline = None if time_limit is None else tstart + float(time_limit)

    def fun(t, y):
        if deadline is not None and time.perf_counter() > deadline:
            raise _Timeout
        return np.asarray(fns.rhs(y))

    def fun_jac(t, y):
        k = y.shape[1]
        return np.asarray(fns.jac(y)).reshape(2 * n, k, 2 * n).transpose(0, 2, 1)

    eye, zero = np.eye(n), np.zeros((n, n))
    dya = np.block([[eye, zero], [zero, zero]])

    def make_bc(xs):
        def bc(ya, yb):
            return np.concatenate([ya[:n] - xs, yb[n:] - np.asarray(fns.Mx(yb[:n])).ravel()])

        def bc_jac(ya, yb):
            return dya, np.block([[zero, zero], [-np.asarray(fns.Mxx(yb[:n])), eye]])
        return bc, bc_jac

    xt = prob.x_target
    mesh = np.linspace(t0, prob.T, nodes)
    # trivial solution at the target, as a "dense solution" callable
    y_t = np.concatenate([xt, np.asarray(fns.Mx(xt)).ravel()])
    prev = [(0.0, lambda tt: np.repeat(y_t[:, None], np.size(tt), axis=1))]
    s, ds, calls, iters, nsteps, status, last = 0.0, 1.0 / steps, 0, 0, 0, "failed:not_converged", None
    codes = {1: "failed:max_nodes", 2: "failed:singular", 3: "failed:bc_tol"}
    polish = march_tol > tol

    def bvp(xs, mesh, guess, tol_, max_nodes_):
        with np.errstate(all="ignore"), warnings.catch_warnings():  # diverging Newton steps overflow
            warnings.simplefilter("ignore", RuntimeWarning)
            bc, bc_jac = make_bc(xs)
            r = solve_bvp(fun, bc, mesh, guess, fun_jac=fun_jac, bc_jac=bc_jac, tol=tol_, max_nodes=max_nodes_)
        ok = r.status == 0 and bool(np.all(np.isfinite(r.y)))
        return r, ok, STATUS_OK if ok else codes.get(r.status, "failed:not_converged")

    try:
        while s < 1.0 - 1e-12:
            if ds < 1.0 / (64 * steps) or calls >= max_bvp_calls:
                break
            s_new = min(1.0, s + ds)
            if len(prev) >= 2:  # secant predictor on the last mesh
                (s0, f0), (s1, f1) = prev[-2], prev[-1]
                y1 = f1(mesh)
                guess = y1 + (s_new - s1) / (s1 - s0) * (y1 - f0(mesh))
            else:  # first step: linear state profile from x0_s to the target, lam = lam_target
                guess = prev[-1][1](mesh)
                guess[:n] += np.outer(x0 - xt, s_new * (prob.T - mesh) / (prob.T - t0))
            r, ok, status = bvp(xt + s_new * (x0 - xt), mesh, guess, march_tol if polish else tol,
                                min(max_nodes, max(march_nodes, 3 * len(mesh))))
            calls += 1
            iters += int(r.niter)
            if ok:
                s, mesh, last = s_new, r.x, r
                prev = [prev[-1], (s_new, r.sol)]
                nsteps += 1
                ds *= 1.5
            else:
                ds *= 0.5
        if s < 1.0 - 1e-12:  # march stopped: step too small (last failure's reason) or call limit
            status = "failed:max_bvp_calls" if status == STATUS_OK else status
        elif polish:  # converged at march_tol: refine the mesh to tol
            r, ok, status = bvp(x0, last.x, last.y, tol, max_nodes)
            calls += 1
            iters += int(r.niter)
            last = r
        else:
            status = STATUS_OK
    except _Timeout:
        status = "failed:timeout"
    elapsed = time.perf_counter() - tstart
    if status != STATUS_OK:
        K = len(mesh)
        nan = np.full((K, n), np.nan)
        return IndirectSolution(prob, x0, t0, mesh, nan, np.full((K, prob.m), np.nan), nan.copy(), float("nan"),
                                status, nsteps, calls, iters, elapsed)
    y = last.y
    J = _cost(fns, last.sol, last.x, n)
    return IndirectSolution(prob, x0, t0, last.x, y[:n].T.copy(), np.asarray(fns.u(y)).T.copy(), y[n:].T.copy(),
                            J, STATUS_OK, nsteps, calls, iters, time.perf_counter() - tstart, sol=last.sol)
