"""Direct collocation (Legendre or Radau, degree d, N intervals) with IPOPT.

The NLP is built once per (problem, N, d, scheme) with the initial state x0 and the start time
t0 as parameters and re-solved for many x0; a solve can be warm-started from a previous one
(primal and dual) or started from given guesses (e.g. a neighbour's trajectory shifted).
Per interval k of length h = (T - t0) / N the state is a degree-d polynomial through X_k
(at tau=0) and X_kj (at the collocation points tau_j), the control a degree-(d-1) polynomial
through U_kj (values at the collocation points, never piecewise constant; docs/conventions.md).

Costate: with IPOPT's Lagrangian J + lam_g^T g and the collocation defect written as
g_kj = h f(X_kj, U_kj) - sum_r C_rj X_kr, the costate at a collocation point is
lambda_kj = lam_g[kj] / w_j (w_j the quadrature weights), and at an interval boundary
lambda_k = -lam_g[continuity_k] (the sensitivity dJ*/dx(t_k)); so lambda = dV/dx and
u* satisfies dH/du = L_u + lambda^T f_u = 0 with H = L + lambda^T f.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from typing import Any, Sequence

import casadi as ca
import numpy as np

from factory.common import interrupt
from factory.solver.compiled import compiled
from factory.solver.lagrange import LagrangeBasis, collocation_nodes
from factory.solver.options import SolverOptions
from factory.problems import Problem, get_problem

__all__ = ["SolverOptions", "Solution", "Guess", "Attempt", "NLPResult", "Transcription", "transcription", "solve",
           "solve_guarded", "solve_guessed", "node_times", "predicted_cost", "verify", "open_loop_defect", "STATUS_OK"]

STATUS_OK = "ok"
#: How a guess is combined with the solver's own strategy (GenerateOptions.warm without "off").
GUESS_MODES = ("fallback", "first", "best")
#: IPOPT iterations between two calls of the interrupt check (each call costs ~0.4 ms of array
#: conversions: every iteration would add ~3 % to a quadrotor solve; a stop still comes within ms).
CALLBACK_STEP = 5


@dataclass(frozen=True)
class NLPResult:
    """One IPOPT solve: primal w (nw,), multipliers lam_x (nw,) and lam_g (ng,), cost J,
    converged (IPOPT success and finite w), IPOPT's return status, its iterations."""

    w: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    J: float
    converged: bool
    status: str
    iterations: int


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
    ``SolverOptions.verify_open_loop``; :func:`open_loop_defect`).  method: what produced the result: "direct", "warm", "space-march",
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


# ------------------------------------------------------------------------------------------
class Transcription:
    """The collocation NLP of one (problem, N, d, scheme), built once, solvable many times.

    Decision vector w, per interval k: X_k (n), then for j = 1..d: X_kj (n), U_kj (m); then X_N
    (index arrays ix_bound (N+1, n), ix_x (N, d, n), ix_u (N, d, m)).  Constraints g: x(t0) = x0
    (n), then per interval d defects (n each) and the continuity (n) (ig_bound, ig_coll)."""

    def __init__(self, problem: Problem, N: int, degree: int, scheme: str):
        self.problem, self.N, self.d, self.scheme = problem, N, degree, scheme
        n, m, d = problem.n, problem.m, degree
        tau = collocation_nodes(d, scheme)
        self.tau = tau
        self.state_basis = LagrangeBasis(tau)  # all d+1 points (state)
        self.control_basis = LagrangeBasis(tau[1:])  # the d collocation points (control, running cost)
        # C[r, j]: derivative of the r-th state basis polynomial at tau_j; D[r]: its value at 1;
        # w[j]: quadrature weights of the d collocation points
        self.C = self.state_basis.derivatives(tau)
        self.D = self.state_basis.values([1.0])[0]
        self.w = self.control_basis.integrals([1.0])[:, 0]
        self.cbasis_coef = self.control_basis.coefficients()  # [p, j]: coefficient of s^p
        self.frac_bound = np.linspace(0.0, 1.0, N + 1)  # normalised times of the boundaries (N+1,)
        self.frac_coll = (np.arange(N)[:, None] + tau[None, 1:]) / N  # and of the collocation points (N, d)
        self._layout()
        self.fns = compiled(problem)

        P = ca.SX.sym("p", n + 1)  # (x0, t0)
        h = (problem.T - P[n]) / N
        W = ca.SX.sym("w", self.nw)
        f, L = self.fns.f, self.fns.L
        g, J = [W[self.ix_bound[0]] - P[0:n]], 0
        for k in range(N):
            Xk = W[self.ix_bound[k]]
            Xc = [W[self.ix_x[k, j]] for j in range(d)]
            Uc = [W[self.ix_u[k, j]] for j in range(d)]
            Xend = self.D[0] * Xk
            for j in range(1, d + 1):
                xp = self.C[0, j] * Xk
                for r in range(1, d + 1):
                    xp = xp + self.C[r, j] * Xc[r - 1]
                g.append(h * f(Xc[j - 1], Uc[j - 1]) - xp)
                J = J + self.w[j - 1] * h * L(Xc[j - 1], Uc[j - 1])
                Xend = Xend + self.D[j] * Xc[j - 1]
            g.append(W[self.ix_bound[k + 1]] - Xend)
        J = J + self.fns.M(W[self.ix_bound[N]])
        self.nlp = {"x": W, "p": P, "f": J, "g": ca.vertcat(*g)}
        self.lbx = np.full(self.nw, -np.inf)
        self.ubx = np.full(self.nw, np.inf)
        if problem.u_lb is not None or problem.u_ub is not None:
            self.lbx[self.ix_u] = -np.inf * np.ones(m) if problem.u_lb is None else problem.u_lb
            self.ubx[self.ix_u] = np.inf * np.ones(m) if problem.u_ub is None else problem.u_ub
        self._solvers: dict[tuple, Any] = {}
        self._Lmap = self.fns.L.map(N * d)
        self._interior = [j for j in range(d) if tau[j + 1] < 1 - 1e-12]
        # integrals of the control basis up to the interior nodes (I, d)
        self._Aint = self.control_basis.integrals(tau[1:][self._interior]).T

    # -- the layout of w and g, spelled once ---------------------------------------------------
    def _layout(self):
        n, m, d, N = self.problem.n, self.problem.m, self.d, self.N
        s = n + d * (n + m)  # stride of one interval in w
        self.nw = N * s + n
        self.ix_bound = np.arange(N + 1)[:, None] * s + np.arange(n)[None, :]  # (N+1, n)
        first = np.arange(N)[:, None] * s + n + np.arange(d)[None, :] * (n + m)  # (N, d): start of X_kj
        self.ix_x = first[:, :, None] + np.arange(n)  # (N, d, n)
        self.ix_u = first[:, :, None] + n + np.arange(m)  # (N, d, m)
        per = d * n + n  # constraints per interval
        self.ng = n + N * per
        self.ig_bound = np.concatenate([np.arange(n)[None, :], n + np.arange(N)[:, None] * per + d * n
                                        + np.arange(n)[None, :]])  # (N+1, n)
        self.ig_coll = (n + np.arange(N)[:, None, None] * per + np.arange(d)[None, :, None] * n
                        + np.arange(n)[None, None, :])  # (N, d, n)

    def solver(self, kind: str, opts: SolverOptions):
        """The IPOPT solver of ``kind`` with the tolerance, iteration limit and extra IPOPT
        options of ``opts``: "cold", "warm" (primal-dual warm start) or "restart" (cold, at most
        100 iterations: a restart that does not converge fast is not worth it)."""
        key = (kind, float(opts.tol), int(opts.max_iter), json.dumps(opts.ipopt, sort_keys=True))
        if key not in self._solvers:
            # exact Hessian; MUMPS with the QAMD ordering (measured ~25% faster per iteration than
            # IPOPT's automatic choice on the quadrotor NLP); output silenced
            ipopt = {"print_level": 0, "sb": "yes", "linear_solver": "mumps", "hessian_approximation": "exact",
                     "mu_strategy": "adaptive", "mumps_pivot_order": 6, "tol": opts.tol, "max_iter": opts.max_iter,
                     **opts.ipopt}
            if kind == "restart":
                ipopt["max_iter"] = min(int(ipopt["max_iter"]), 100)
            if kind == "warm":
                ipopt.update({"warm_start_init_point": "yes", "warm_start_bound_push": 1e-9,
                              "warm_start_bound_frac": 1e-9, "warm_start_slack_bound_push": 1e-9,
                              "warm_start_slack_bound_frac": 1e-9, "warm_start_mult_bound_push": 1e-9,
                              "mu_init": 1e-6})
            stop = interrupt.stop_callback(self.nw, self.ng, self.problem.n + 1)
            S = ca.nlpsol("colloc", "ipopt", self.nlp, {"ipopt": ipopt, "print_time": False, "expand": True,
                                                        "iteration_callback": stop, "iteration_callback_step": CALLBACK_STEP})
            self._solvers[key] = (S, stop)  # the callback must live as long as the solver
        return self._solvers[key][0]

    def nlp_solve(self, x0, t0, w0, opts: SolverOptions, kind: str = "cold", lam_x0=None, lam_g0=None) -> NLPResult:
        """One IPOPT solve from w0 (and multipliers for kind "warm"); SIGINT/SIGTERM stop it
        (:mod:`factory.common.interrupt`)."""
        S = self.solver(kind, opts)
        args = dict(x0=w0, p=np.concatenate([x0, [t0]]), lbg=0.0, ubg=0.0, lbx=self.lbx, ubx=self.ubx)
        if kind == "warm":
            args.update(lam_x0=lam_x0, lam_g0=lam_g0)
        with interrupt.native():
            res = S(**args)
        st = S.stats()
        w = np.asarray(res["x"]).ravel()
        return NLPResult(w, np.asarray(res["lam_x"]).ravel(), np.asarray(res["lam_g"]).ravel(), float(res["f"]),
                         bool(st["success"]) and bool(np.all(np.isfinite(w))), st["return_status"],
                         int(st["iter_count"]))

    def sim_step(self, rtol: float):
        """CasADi function (y (n+1), p (m*d + 1)) -> y(end): CVODES integration of the state and
        the running cost over one interval under its control polynomial (p = its control values
        at the collocation points, then h)."""
        key = ("step", rtol)
        if key not in self._solvers:
            n, m, d = self.problem.n, self.problem.m, self.d
            s, y, U, h = ca.SX.sym("s"), ca.SX.sym("y", n + 1), ca.SX.sym("U", m, d), ca.SX.sym("h")
            u = 0
            for j, b in enumerate(self.control_basis.at(s)):
                u = u + b * U[:, j]
            ode = h * self.fns.fL(y[:n], u)
            F = ca.integrator("sim", "cvodes", {"x": y, "t": s, "p": ca.vertcat(ca.vec(U), h), "ode": ode}, 0.0, 1.0,
                              {"abstol": rtol, "reltol": rtol, "max_num_steps": 100000,
                               "linear_multistep_method": "adams", "nonlinear_solver_iteration": "functional",
                               # a diverging open-loop re-simulation is a result (inf), not a message
                               "show_eval_warnings": False, "disable_internal_warnings": True})
            yk, pk = ca.MX.sym("y", n + 1), ca.MX.sym("p", m * d + 1)
            self._solvers[key] = ca.Function("step", [yk, pk], [F(x0=yk, p=pk)["xf"]])
        return self._solvers[key]

    def sim_chain(self, rtol: float):
        """(y0 (n+1), P (m*d + 1, N)) -> Y (n+1, N): the intervals in turn, each from the end of
        the previous one (the open-loop re-simulation of the whole horizon)."""
        key = ("chain", rtol)
        if key not in self._solvers:
            self._solvers[key] = self.sim_step(rtol).mapaccum("chain", self.N)
        return self._solvers[key]

    def sim_local(self, rtol: float):
        """(Y0 (n+1, N), P (m*d + 1, N)) -> Y (n+1, N): every interval from its own start."""
        key = ("local", rtol)
        if key not in self._solvers:
            self._solvers[key] = self.sim_step(rtol).map(self.N)
        return self._solvers[key]

    # -- grids ------------------------------------------------------------------------------
    def node_times(self, t0: float) -> np.ndarray:
        """Node grid: each interval's start and its interior collocation points, and T."""
        h = (self.problem.T - t0) / self.N
        taus = [0.0] + [t for t in self.tau[1:] if t < 1 - 1e-12]
        t = [t0 + (k + tk) * h for k in range(self.N) for tk in taus] + [self.problem.T]
        return np.array(t)

    def initial_guess(self, x0: np.ndarray, t0: float, shape: str = "linear") -> np.ndarray:
        """Cold-start guess: states from x0 to the target (``linear`` or ``hold``), u = u_d."""
        p = self.problem
        w = np.zeros(self.nw)
        xt = p.x_target
        prof = (lambda s: 1 - s) if shape == "linear" else (lambda s: np.where(s < 0.5, 1.0, 2 * (1 - s)))
        w[self.ix_bound] = xt + prof(self.frac_bound)[:, None] * (x0 - xt)
        w[self.ix_x] = xt + prof(self.frac_coll)[:, :, None] * (x0 - xt)
        ud = p.u_d
        if p.u_lb is not None:
            ud = np.maximum(ud, p.u_lb)
        if p.u_ub is not None:
            ud = np.minimum(ud, p.u_ub)
        w[self.ix_u] = ud
        return w

    def _grid_times(self, t0: float) -> tuple[np.ndarray, np.ndarray]:
        """(tb (N+1,), tc (N*d,)): the interval boundaries and the collocation points on [t0, T]."""
        h = (self.problem.T - t0) / self.N
        return (t0 + np.arange(self.N + 1) * h,
                (t0 + (np.arange(self.N)[:, None] + self.tau[None, 1:]) * h).ravel())

    def guess_from(self, other: "Transcription", w_other: np.ndarray, t0: float) -> np.ndarray:
        """An initial guess on this grid from another transcription's solution polynomials."""
        n, m, N, d = self.problem.n, self.problem.m, self.N, self.d
        tb, tc = self._grid_times(t0)
        w = np.zeros(self.nw)
        w[self.ix_bound] = other.state_at(w_other, t0, tb)
        w[self.ix_bound[N]] = w_other[other.ix_bound[other.N]]
        w[self.ix_x] = other.state_at(w_other, t0, tc).reshape(N, d, n)
        w[self.ix_u] = other.control_at(w_other, t0, tc).reshape(N, d, m)
        return w

    def guess_from_samples(self, t0: float, t: np.ndarray, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """An initial guess on this grid from a sampled trajectory (e.g. a closed loop): t (K,)
        increasing times [s] covering [t0, T], x (K, n) states, u (K, m) controls, linearly
        interpolated onto the nodes (exact where t holds :meth:`node_times`, except, for the
        Radau scheme, the control at an interval's last point, which shares its time with the
        next interval's start: the guess takes the value sampled there)."""
        n, m, N = self.problem.n, self.problem.m, self.N
        tb, tc = self._grid_times(t0)
        t, x, u = np.asarray(t, float), np.asarray(x, float), np.asarray(u, float)

        def at(ts, v):  # (len(ts), cols)
            return np.stack([np.interp(ts, t, v[:, j]) for j in range(v.shape[1])], axis=1)

        w = np.zeros(self.nw)
        w[self.ix_bound] = at(tb, x)
        w[self.ix_x] = at(tc, x).reshape(N, self.d, n)
        w[self.ix_u] = at(tc, u).reshape(N, self.d, m)
        return w

    # -- evaluation of the polynomials --------------------------------------------------------
    def _locate(self, t0, t):
        h = (self.problem.T - t0) / self.N
        s = (np.asarray(t, float) - t0) / h
        k = np.clip(np.floor(s).astype(int), 0, self.N - 1)
        return k, s - k

    def control_at(self, w, t0, t):
        """Control polynomials at times t (K,) -> (K, m), clipped to the control bounds (bounds
        hold exactly at the collocation points; between them the polynomial may overshoot)."""
        k, tau = self._locate(t0, t)
        U = w[self.ix_u[k]]  # (K, d, m)
        u = np.einsum("kd,kdm->km", self.control_basis.values(tau), U)
        if self.problem.u_lb is not None or self.problem.u_ub is not None:
            u = np.clip(u, self.problem.u_lb, self.problem.u_ub)
        return u

    def state_at(self, w, t0, t):
        """State polynomials at times t (K,) -> (K, n)."""
        k, tau = self._locate(t0, t)
        X = np.concatenate([w[self.ix_bound[k]][:, None, :], w[self.ix_x[k]]], axis=1)  # (K, d+1, n)
        return np.einsum("kd,kdn->kn", self.state_basis.at(tau), X)

    # -- unpack a primal-dual solution onto the node grid ---------------------------------------
    def unpack(self, w, lam_g, x0, t0):
        """(t, x, u, lam, V) on the node grid from a primal-dual NLP solution."""
        p, N = self.problem, self.N
        h = (p.T - t0) / N
        t = self.node_times(t0)
        x = self.state_at(w, t0, t)
        x[-1] = w[self.ix_bound[N]]
        u = self.control_at(w, t0, t)
        u[-1] = self.control_at(w, t0, np.array([p.T - 1e-14]))[0]
        # costate: boundaries from continuity multipliers, collocation points from defect multipliers
        lam_b = -lam_g[self.ig_bound]  # (N+1, n)
        lam_c = lam_g[self.ig_coll] / self.w[None, :, None]  # (N, d, n)
        lam = []
        for k in range(N):
            lam.append(lam_b[k])
            lam.extend(lam_c[k, j] for j in self._interior)
        lam.append(np.asarray(self.fns.Mx(w[self.ix_bound[N]])).ravel())
        lam = np.array(lam)
        # cost-to-go: V(t_k) from the quadrature; inside intervals the integral of L's interpolant
        Lc = np.array(self._Lmap(w[self.ix_x].reshape(-1, p.n).T, w[self.ix_u].reshape(-1, p.m).T)).reshape(N, self.d)
        Mval = float(self.fns.M(w[self.ix_bound[N]]))
        int_k = h * Lc @ self.w  # (N,)
        Vb = Mval + np.concatenate([np.cumsum(int_k[::-1])[::-1], [0.0]])  # (N+1,)
        V = []
        for k in range(N):
            V.append(Vb[k])
            V.extend(Vb[k] - h * (self._Aint @ Lc[k]))
        V.append(Mval)
        return t, x, u, lam, np.array(V)


_CACHE: dict[tuple, Transcription] = {}


def transcription(problem: Problem, N: int, degree: int, scheme: str) -> Transcription:
    """The cached transcription of (problem, N, degree, scheme), built on first use in this
    process (keyed by :meth:`Problem.key`)."""
    key = (problem.key(), int(N), int(degree), str(scheme))
    if key not in _CACHE:
        _CACHE[key] = Transcription(problem, int(N), int(degree), str(scheme))
    return _CACHE[key]


def node_times(problem: Problem, options: SolverOptions | None = None, t0: float = 0.0) -> np.ndarray:
    """The node times [s] of ``options``' grid on [t0, T] (interval starts, interior collocation
    points, T): where a sampled guess for :func:`solve_guessed` is interpolated exactly."""
    opts = (options or SolverOptions()).validate()
    return transcription(problem, *grid_of(problem, opts)).node_times(float(t0))


def grid_of(problem: Problem, opts: SolverOptions) -> tuple:
    """(N, degree, scheme) of ``opts`` for ``problem``."""
    return (opts.intervals(problem), opts.degree, opts.scheme)


# ------------------------------------------------------------------------------------------
def verify(problem: Problem, sol: Solution, rtol: float = 1e-10, method: str = "cvodes") -> float:
    """The local defect of a solution: integrate each interval from the collocation state at its
    start with a tight adaptive integrator, under the solution's control polynomial, and compare.

    Returns max(max_k |x_sim,k(t_k+1) - X_k+1| / (1 + |X_k+1|), |J_q - J| / max(|J|, 1e-8)),
    where J_q = sum_k (running cost integrated over interval k) + M(X_N) is a tight quadrature of
    the solution's cost. Each interval starts afresh from the solution's own state, so round-off
    is not amplified over the horizon: the figure means the same for open-loop stable and
    unstable dynamics (an inverted pendulum re-simulated open loop over 5 s grows errors by
    exp(4.6 t)). A wrong solution (another control, a state off its dynamics) still shows as a
    large defect. ``method``: "cvodes" (SUNDIALS CVODES through CasADi, the default) or "scipy"
    (``solve_ivp`` DOP853 on the numpy backend, ~10x slower). Non-finite results give inf.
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
    tr = sol.transcription
    n, N = problem.n, tr.N
    h = (problem.T - sol.t0) / N
    w = sol.w
    Xb = w[tr.ix_bound]  # (N+1, n)
    starts = np.hstack([Xb[:-1], np.zeros((N, 1))]) if local else None  # (N, n+1)
    y0 = np.concatenate([sol.x0, [0.0]])
    if method == "cvodes":
        P = np.vstack([w[tr.ix_u].reshape(N, -1).T, np.full((1, N), h)])  # (m*d + 1, N)
        try:
            Y = np.asarray(tr.sim_local(rtol)(starts.T, P) if local else tr.sim_chain(rtol)(y0, P)).T  # (N, n+1)
        except RuntimeError:
            return float("inf")
    elif method == "scipy":
        from scipy.integrate import solve_ivp

        # control polynomial coefficients per interval: u(s) = sum_p coef[k, p] s^p
        coef = np.einsum("pj,kjm->kpm", tr.cbasis_coef, w[tr.ix_u])  # (N, d, m)
        powers = np.arange(tr.d)
        f, L = problem.f, problem.L
        Y, y = [], y0
        for k in range(N):
            ta, ck = sol.t0 + k * h, coef[k]

            def fun(t, yy):
                u = ((t - ta) / h) ** powers @ ck
                return np.append(f(yy[:n], u), L(yy[:n], u))

            r = solve_ivp(fun, (ta, ta + h), starts[k] if local else y, method="DOP853", rtol=rtol, atol=rtol)
            if not r.success:
                return float("inf")
            y = r.y[:, -1]
            Y.append(y)
        Y = np.array(Y)
    else:
        raise ValueError(f"unknown verification method {method!r} (cvodes or scipy)")
    if not np.all(np.isfinite(Y)):
        return float("inf")
    xs = Y[:, :n]  # (N, n) states at the interval ends
    state_err = float(np.max(np.abs(xs - Xb[1:]) / (1 + np.abs(Xb[1:]))))
    running = float(np.sum(Y[:, n])) if local else float(Y[-1, n])
    J_q = running + float(problem.M(Xb[-1] if local else xs[-1]))
    cost_err = abs(J_q - sol.J) / max(abs(sol.J), 1e-8)
    return max(state_err, cost_err)


# ------------------------------------------------------------------------------------------ strategy
class _Run:
    """The bookkeeping of one solve: the stages tried, iterations summed."""

    def __init__(self, prob: Problem, x0: np.ndarray, t0: float, opts: SolverOptions):
        self.prob, self.x0, self.t0, self.opts, self.base = prob, x0, t0, opts, opts
        self.tr = transcription(prob, *grid_of(prob, opts))
        self.attempts: list[Attempt] = []
        self.iterations = 0
        self.guessed = False  # a guess stage ran

    def reset_grid(self) -> None:
        """Back to the options' own grid (after a refinement moved to a finer one)."""
        self.opts = self.base
        self.tr = transcription(self.prob, *grid_of(self.prob, self.base))

    def record(self, method: str, r: NLPResult | None, iterations: int | None = None) -> NLPResult | None:
        it = r.iterations if iterations is None else iterations
        self.iterations += it
        self.attempts.append(Attempt(method, "-" if r is None else r.status, it))
        return r if r is not None and r.converged else None

    def nlp(self, x0, t0, w0, opts=None, kind="cold", lam_x0=None, lam_g0=None) -> NLPResult:
        return self.tr.nlp_solve(x0, t0, w0, opts or self.opts, kind, lam_x0, lam_g0)

    # -- stages: each returns a converged NLPResult or None -------------------------------
    def direct(self):
        return self.record("direct", self.nlp(self.x0, self.t0, self.tr.initial_guess(self.x0, self.t0)))

    def march(self, start: tuple, kind: str) -> tuple[NLPResult | None, int]:
        """Continuation from a solved ``start`` = (x0_s, t0_s, NLPResult) to (x0, t0).

        Space: x0_s -> x0 along a straight line.  Time: t0_s -> t0 (the horizon grows).  Step
        lengths grow by 1.5 after a success and halve after a failure; the march gives up below
        1 / (64 steps) or after 20 max_iter iterations.  Returns (result or None, iterations)."""
        xs, ts, r = start
        steps, budget = self.opts.march_steps, 20 * self.opts.max_iter
        s, ds, iters = 0.0, 1.0 / steps, 0
        while s < 1.0 - 1e-12:
            if ds < 1.0 / (steps * 64) or iters > budget:
                return None, iters
            s_new = min(1.0, s + ds)
            xi = xs + s_new * (self.x0 - xs) if kind == "space" else self.x0
            ti = self.t0 if kind == "space" else ts + s_new * (self.t0 - ts)
            step = self.nlp(xi, ti, r.w, kind="warm", lam_x0=r.lam_x, lam_g0=r.lam_g)
            iters += step.iterations
            if step.converged:
                s, r = s_new, step
                ds *= 1.5
            else:
                ds *= 0.5
        return r, iters

    def marched(self, method: str, start: tuple | None, kind: str, start_iters: int):
        if start is None:
            self.iterations += start_iters
            self.attempts.append(Attempt(method, "failed:start", start_iters))
            return None
        r, it = self.march(start, kind)
        return self.record(method, r, start_iters + it)

    def space(self):
        xt = self.prob.x_target
        r0 = self.nlp(xt, self.t0, self.tr.initial_guess(xt, self.t0))
        return self.marched("space-march", (xt, self.t0, r0) if r0.converged else None, "space", r0.iterations)

    def time_march(self):
        ts = self.prob.T - (self.prob.T - self.t0) / (4 * self.opts.march_steps)
        r0 = self.nlp(self.x0, ts, self.tr.initial_guess(self.x0, ts))
        return self.marched("time-march", (self.x0, ts, r0) if r0.converged else None, "time", r0.iterations)

    def warm(self, ws: Solution, max_iter: int | None = None):
        """Primal-dual warm start from a solution on the same grid.  On failure: without
        ``max_iter`` (marching "auto") space-march from its initial state; with ``max_iter`` (a
        capped attempt) nothing more here: the solver's own stages follow."""
        opts = None if max_iter is None else replace(self.opts, max_iter=min(self.opts.max_iter, int(max_iter)))
        r = self.record("warm", self.nlp(self.x0, self.t0, ws.w, opts, kind="warm", lam_x0=ws._nlp.lam_x,
                                         lam_g0=ws._nlp.lam_g))
        if r is None and max_iter is None and self.opts.marching == "auto":
            r = self.marched("space-march", (ws.x0, ws.t0, ws._nlp), "space", 0)
        return r

    def guess(self, g: Guess):
        """A capped cold solve from a primal guess (moved onto this grid if needed)."""
        self.guessed = True
        w0 = g.w if g.grid == self.tr_grid else self.tr.guess_from(transcription(self.prob, *g.grid), g.w, self.t0)
        opts = self.opts if g.max_iter is None else replace(self.opts, max_iter=min(self.opts.max_iter, g.max_iter))
        return self.record(g.method, self.nlp(self.x0, self.t0, w0, opts))

    @property
    def tr_grid(self) -> tuple:
        return (self.tr.N, self.tr.d, self.tr.scheme)

    def restarts(self, best: tuple | None) -> tuple | None:
        """``restarts`` solves from smooth random detours; the lowest cost kept (method, r)."""
        prob, tr, opts = self.prob, self.tr, self.opts
        rng = np.random.default_rng(opts.seed)
        scale = np.maximum(np.abs(prob.x0_ub - prob.x0_lb), 1e-3)
        fc, fb = tr.frac_coll, tr.frac_bound
        for i in range(opts.restarts):
            # a smooth detour: the state guess bent by 4 s (1 - s) * 0.3 * width * z, z ~ N(0, I)
            w0 = tr.initial_guess(self.x0, self.t0, shape="hold" if i % 2 == 0 else "linear")
            z = 0.3 * rng.standard_normal(prob.n) * scale
            w0[tr.ix_x] += (4 * fc * (1 - fc))[:, :, None] * z
            w0[tr.ix_bound] += (4 * fb * (1 - fb))[:, None] * z
            r = self.record(f"restart{i + 1}", self.nlp(self.x0, self.t0, w0, kind="restart"))
            if r is not None and (best is None or r.J < best[1].J - 1e-9 * abs(best[1].J)):
                best = (f"restart{i + 1}", r)
        return best

    # -- results ------------------------------------------------------------------------------
    def solution(self, method: str, r: NLPResult | None, tstart: float) -> Solution:
        prob, tr = self.prob, self.tr
        grid = (tr.N, tr.d, tr.scheme)
        if r is None:
            t = tr.node_times(self.t0)
            K = len(t)
            nan = lambda *s: np.full(s, np.nan)  # noqa: E731
            return Solution(prob, self.x0, self.t0, t, nan(K, prob.n), nan(K, prob.m), nan(K, prob.n), nan(K),
                            float("nan"), "failed:not_converged", "failed", self.iterations,
                            time.perf_counter() - tstart, method=method, intervals=tr.N,
                            attempts=tuple(self.attempts), grid=grid)
        t, x, u, lam, V = tr.unpack(r.w, r.lam_g, self.x0, self.t0)
        sol = Solution(prob, self.x0, self.t0, t, x, u, lam, V, r.J, STATUS_OK, r.status, self.iterations, 0.0,
                       method=method, intervals=tr.N, attempts=tuple(self.attempts), grid=grid, _nlp=r)
        if self.opts.verify:
            sol.defect = verify(prob, sol, self.opts.verify_rtol, self.opts.verify_method)
            if not sol.defect <= self.opts.defect_tol:
                sol.status = "failed:verification"
            if self.opts.verify_open_loop:
                sol.open_loop_defect = open_loop_defect(prob, sol, self.opts.verify_rtol, self.opts.verify_method)
        sol.solve_time = time.perf_counter() - tstart
        return sol

    def refined(self, sol: Solution, tstart: float) -> Solution:
        """Up to ``refine`` re-solves with 2x the intervals while the verification fails."""
        for _ in range(self.opts.refine if self.opts.verify else 0):
            if sol.status != "failed:verification":
                break
            coarse = self.tr
            self.opts = replace(self.opts, N=2 * coarse.N)
            self.tr = transcription(self.prob, *grid_of(self.prob, self.opts))
            r = self.record("refine", self.nlp(self.x0, self.t0, self.tr.guess_from(coarse, sol.w, self.t0)))
            if r is None:
                self.opts, self.tr = replace(self.opts, N=coarse.N), coarse
                sol.iterations, sol.attempts = self.iterations, tuple(self.attempts)
                break
            sol = self.solution(sol.method if sol.method.endswith("+refined") else sol.method + "+refined", r, tstart)
        return sol


def _base_stages(run: _Run, marching: str) -> list:
    """The solver's own stages for ``marching``, in order, as (method, callable)."""
    return {"auto": [run.direct, run.space, run.time_march], "none": [run.direct], "space": [run.space],
            "time": [run.time_march]}[marching]


def _chain(run: _Run, stages: list) -> tuple | None:
    """Run stages in order up to the first converged one -> (method, NLPResult) or None."""
    for stage in stages:
        r = stage()
        if r is not None:
            return run.attempts[-1].method, r
    return None


def _rank(s: Solution) -> tuple:
    return (not s.success, not s.converged, s.J if np.isfinite(s.J) else np.inf)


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
    (the lowest cost kept); then verification and, on a failed verification, refinement.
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
    if not (0.0 <= t0 < prob.T):
        raise ValueError(f"start time t0={t0} must be in [0, T={prob.T:g})")
    if guess_mode not in GUESS_MODES:
        raise ValueError(f"guess_mode must be one of {', '.join(GUESS_MODES)}, got {guess_mode!r}")
    if warm_max_iter is not None and (isinstance(warm_max_iter, bool) or int(warm_max_iter) != warm_max_iter
                                      or warm_max_iter < 1):
        raise ValueError(f"warm_max_iter must be an integer >= 1, got {warm_max_iter!r}")
    with interrupt.handled():
        return _strategy(_Run(prob, x0, t0, opts), warm_start, list(guesses), guess_mode, tstart, warm_max_iter)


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
    best = cold if _rank(cold) < _rank(first) and not (
        cold.success == first.success and cold.J >= first.J - 1e-9 * abs(first.J)) else first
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


def _strategy(run: _Run, warm_start: Solution | None, guesses: list, mode: str, tstart: float,
              warm_max_iter: int | None = None) -> Solution:
    opts = run.opts
    plain = opts.marching == "auto" and opts.restarts == 0
    tried = [lambda g=g: run.guess(g) for g in guesses]
    stages = []
    if warm_start is not None and warm_start.converged and warm_start.grid == run.tr_grid \
            and warm_start.problem.key() == run.prob.key() and opts.marching != "space":
        stages.append(lambda: run.warm(warm_start, warm_max_iter))
    if mode == "first":
        stages += tried
    base = _base_stages(run, opts.marching)
    stages += base[:1] + tried + base[1:] if mode != "first" and plain else base
    found = _chain(run, stages)
    if opts.restarts:
        found = run.restarts(found)
    if found is None and mode != "first" and not plain:
        found = _chain(run, tried)
    method = found[0] if found else (run.attempts[-1].method if run.attempts else "direct")
    sol = run.refined(run.solution(method, found[1] if found else None, tstart), tstart)
    if mode == "best" and tried and not run.guessed:
        sol = _best_of(run, sol, tried, tstart)
    sol.solve_time = time.perf_counter() - tstart
    return sol


def _best_of(run: _Run, sol: Solution, tried: list, tstart: float) -> Solution:
    """The guesses after the strategy's result: a converged guess with a lower verified cost wins."""
    run.reset_grid()
    found = _chain(run, tried)
    other = None if found is None else run.refined(run.solution(found[0], found[1], tstart), tstart)
    if other is not None and other.converged and _rank(other) < _rank(sol) and not (
            other.success == sol.success and other.J >= sol.J - 1e-9 * abs(sol.J)):
        return other
    sol.iterations, sol.attempts = run.iterations, tuple(run.attempts)
    return sol
