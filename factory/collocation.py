"""Direct collocation (Legendre or Radau, degree d, N intervals) with IPOPT.

The NLP is built once per (problem, N, d, scheme) with the initial state x0 and the start time
t0 as parameters and re-solved for many x0; a solve can be warm-started from a previous one
(primal and dual).  Per interval k of length h = (T - t0) / N the state is a degree-d polynomial
through X_k (at tau=0) and X_kj (at the collocation points tau_j), the control a degree-(d-1)
polynomial through U_kj (values at the collocation points, never piecewise constant).

Costate: with IPOPT's Lagrangian J + lam_g^T g and the collocation defect written as
g_kj = h f(X_kj, U_kj) - sum_r C_rj X_kr, the costate at a collocation point is
lambda_kj = lam_g[kj] / w_j (w_j the quadrature weights), and at an interval boundary
lambda_k = -lam_g[continuity_k] (the sensitivity dJ*/dx(t_k)); so lambda = dV/dx and
u* satisfies dH/du = L_u + lambda^T f_u = 0 with H = L + lambda^T f.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import casadi as ca
import numpy as np

from .problems import Problem, get_problem


STATUS_OK = "ok"


@dataclass
class SolverOptions:
    """Every setting of the open-loop solver (all recorded in dataset files).

    N: collocation intervals (None: T / default step of the problem, at least 10).
    degree: collocation degree d (points per interval).
    scheme: "legendre" or "radau".
    tol: IPOPT convergence tolerance.
    max_iter: IPOPT iteration limit per NLP solve.
    marching: "auto" (direct solve, then space- and time-marching as fallbacks), "none",
        "space" (always march from the target state), "time" (always grow the horizon).
    march_steps: initial number of marching steps (halved adaptively on failure).
    restarts: extra solves (at most 100 IPOPT iterations each) from initial guesses bent by
        random smooth detours; the best cost is kept.
    verify: re-simulate the control with a tight adaptive integrator, compare states and cost.
    verify_rtol: tolerance of that re-simulation.
    verify_method: "cvodes" (compiled SUNDIALS, default) or "scipy" (solve_ivp DOP853).
    defect_tol: largest accepted verification defect (relative cost / scaled state error).
    seed: seed of the restart perturbations.
    refine: on a failed verification, re-solve up to this many times with 2x the intervals,
        starting from the coarse solution's polynomials (the result keeps the finer grid).
    ipopt: extra IPOPT options (override the defaults below, e.g. {"mumps_pivot_order": 7}).
    """

    N: int | None = None
    degree: int = 4
    scheme: str = "legendre"
    tol: float = 1e-9
    max_iter: int = 500
    marching: str = "auto"
    march_steps: int = 4
    restarts: int = 0
    verify: bool = True
    verify_rtol: float = 1e-10
    verify_method: str = "cvodes"
    defect_tol: float = 1e-5
    seed: int = 0
    refine: int = 1
    ipopt: dict = field(default_factory=dict)

    def validate(self) -> "SolverOptions":
        if self.N is not None and self.N < 1:
            raise ValueError(f"N must be >= 1, got {self.N}")
        if not 1 <= self.degree <= 9:
            raise ValueError(f"degree must be in 1..9, got {self.degree}")
        if self.scheme not in ("legendre", "radau"):
            raise ValueError(f"scheme must be legendre or radau, got {self.scheme!r}")
        if self.marching not in ("auto", "none", "space", "time"):
            raise ValueError(f"marching must be auto, none, space or time, got {self.marching!r}")
        if self.verify_method not in ("cvodes", "scipy"):
            raise ValueError(f"verify_method must be cvodes or scipy, got {self.verify_method!r}")
        if self.restarts < 0 or self.march_steps < 1 or self.refine < 0:
            raise ValueError("restarts and refine must be >= 0 and march_steps >= 1")
        return self

    def intervals(self, problem: Problem) -> int:
        if self.N is not None:
            return int(self.N)
        h = problem.defaults("solver").get("h", problem.T / 50)
        return max(10, int(math.ceil(problem.T / h - 1e-9)))

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)


@dataclass
class Solution:
    """One open-loop solution on the node grid (interval boundaries and collocation points).

    t: (K,) times [s] from t0 to T.  x: (K, n) states.  u: (K, m) controls.
    lam: (K, n) costate dV/dx.  V: (K,) optimal cost-to-go.  J: total cost (= V[0]).
    status: "ok" or a failure reason.  success: status == "ok".
    ipopt_status: IPOPT's return status of the last NLP solve.  iterations: IPOPT iterations
    summed over all NLP solves (marching included).  solve_time: wall time [s].
    defect: verification defect (max of relative cost error and scaled state error).
    method: "direct", "warm", "space-march", "time-march" (what produced the result).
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
    method: str = "direct"
    # primal-dual NLP vectors, for warm starts
    _w: np.ndarray | None = field(default=None, repr=False)
    _lam_x: np.ndarray | None = field(default=None, repr=False)
    _lam_g: np.ndarray | None = field(default=None, repr=False)
    _key: tuple | None = field(default=None, repr=False)

    @property
    def success(self) -> bool:
        return self.status == STATUS_OK

    def control(self, t) -> np.ndarray:
        """The collocation control u(t) (piecewise polynomial) at times t: (k,) -> (k, m)."""
        return get_transcription(self.problem, self._key).control_at(self._w, self.t0, np.atleast_1d(t))

    def resample(self, K: int) -> dict:
        """Values on K equally spaced times (t0..T): dict of t (K,), x, u, lam, V.

        x, u and V come from the collocation polynomials; lam is linearly interpolated."""
        tr = get_transcription(self.problem, self._key)
        tk = np.linspace(self.t0, self.problem.T, K)
        x = tr.state_at(self._w, self.t0, tk)
        u = tr.control_at(self._w, self.t0, tk)
        lam = np.stack([np.interp(tk, self.t, self.lam[:, i]) for i in range(self.problem.n)], axis=1)
        V = np.interp(tk, self.t, self.V)
        return {"t": tk, "x": x, "u": u, "lam": lam, "V": V}


# ------------------------------------------------------------------------------------------
class Transcription:
    """The collocation NLP of one (problem, N, d, scheme), built once, solvable many times."""

    def __init__(self, problem: Problem, N: int, degree: int, scheme: str, tol: float, max_iter: int,
                 ipopt: dict | None = None):
        self.problem, self.N, self.d, self.scheme = problem, N, degree, scheme
        n, m, d = problem.n, problem.m, degree
        tau = np.array([0.0] + list(ca.collocation_points(d, scheme)))
        self.tau = tau
        # C[r, j]: derivative of the r-th Lagrange basis (all d+1 points) at tau_j;
        # D[r]: its value at tau = 1; w[j]: quadrature weights of the d collocation points.
        C = np.zeros((d + 1, d + 1))
        D = np.zeros(d + 1)
        for r in range(d + 1):
            p = np.poly1d([1.0])
            for s in range(d + 1):
                if s != r:
                    p *= np.poly1d([1.0, -tau[s]]) / (tau[r] - tau[s])
            D[r] = p(1.0)
            dp = np.polyder(p)
            C[r] = [dp(tau[j]) for j in range(d + 1)]
        self.C, self.D = C, D
        # Lagrange basis on the d collocation points only (control, running cost).
        self._cbasis = []
        for j in range(1, d + 1):
            p = np.poly1d([1.0])
            for s in range(1, d + 1):
                if s != j:
                    p *= np.poly1d([1.0, -tau[s]]) / (tau[j] - tau[s])
            self._cbasis.append(p)
        self.w = np.array([np.polyint(p)(1.0) for p in self._cbasis])
        # cbasis_coef[p, j]: coefficient of s^p in the j-th control basis polynomial
        self.cbasis_coef = np.array([[b.coeffs[::-1][p] if p < len(b.coeffs) else 0.0 for b in self._cbasis]
                                     for p in range(d)])

        x_sym, u_sym = ca.SX.sym("x", n), ca.SX.sym("u", m)
        self.f_fun = ca.Function("f", [x_sym, u_sym], [problem.f(x_sym, u_sym)])
        self.L_fun = ca.Function("L", [x_sym, u_sym], [problem.L(x_sym, u_sym)])
        self.M_fun = ca.Function("M", [x_sym], [problem.M(x_sym)])
        self.Mx_fun = ca.Function("Mx", [x_sym], [ca.gradient(problem.M(x_sym), x_sym)])

        P = ca.SX.sym("p", n + 1)  # (x0, t0)
        h = (problem.T - P[n]) / N
        # decision vector layout per interval: X_k (n), then for j=1..d: X_kj (n), U_kj (m); then X_N
        stride = n + d * (n + m)
        self.nw = N * stride + n
        self.stride = stride
        W = ca.SX.sym("w", self.nw)
        g, J = [W[0:n] - P[0:n]], 0
        for k in range(N):
            base = k * stride
            Xk = W[base: base + n]
            Xc = [W[base + n + (j - 1) * (n + m): base + n + (j - 1) * (n + m) + n] for j in range(1, d + 1)]
            Uc = [W[base + n + (j - 1) * (n + m) + n: base + n + j * (n + m)] for j in range(1, d + 1)]
            Xend = D[0] * Xk
            for j in range(1, d + 1):
                xp = C[0, j] * Xk
                for r in range(1, d + 1):
                    xp = xp + C[r, j] * Xc[r - 1]
                g.append(h * self.f_fun(Xc[j - 1], Uc[j - 1]) - xp)
                J = J + self.w[j - 1] * h * self.L_fun(Xc[j - 1], Uc[j - 1])
                Xend = Xend + D[j] * Xc[j - 1]
            Xnext = W[(k + 1) * stride: (k + 1) * stride + n]
            g.append(Xnext - Xend)
        J = J + self.M_fun(W[N * stride: N * stride + n])
        self.ng = n + N * (d * n + n)
        self.nlp = {"x": W, "p": P, "f": J, "g": ca.vertcat(*g)}
        self.J_fun = ca.Function("J", [W, P], [J])
        self.lbx = np.full(self.nw, -np.inf)
        self.ubx = np.full(self.nw, np.inf)
        if problem.u_lb is not None or problem.u_ub is not None:
            ulb = -np.inf * np.ones(m) if problem.u_lb is None else problem.u_lb
            uub = np.inf * np.ones(m) if problem.u_ub is None else problem.u_ub
            for k in range(N):
                for j in range(1, d + 1):
                    s = k * stride + n + (j - 1) * (n + m) + n
                    self.lbx[s: s + m], self.ubx[s: s + m] = ulb, uub
        self._opts = {"tol": tol, "max_iter": max_iter, **(ipopt or {})}
        self._solvers: dict[bool, Any] = {}
        self._index()

    # -- index arrays into w / lam_g ----------------------------------------------------------
    def _index(self):
        n, m, d, N, s = self.problem.n, self.problem.m, self.d, self.N, self.stride
        self.ix_bound = np.array([[k * s + i for i in range(n)] for k in range(N + 1)])  # (N+1, n)
        self.ix_x = np.array([[[k * s + n + (j - 1) * (n + m) + i for i in range(n)] for j in range(1, d + 1)]
                              for k in range(N)])  # (N, d, n)
        self.ix_u = self.ix_x[:, :, :1] + n + np.arange(m)  # (N, d, m)
        # g layout: [init (n)] then per interval: d defects (n each), continuity (n)
        per = d * n + n
        self.ig_bound = np.array([list(range(n))] + [[n + k * per + d * n + i for i in range(n)] for k in range(N)])
        self.ig_coll = np.array([[[n + k * per + (j - 1) * n + i for i in range(n)] for j in range(1, d + 1)]
                                 for k in range(N)])  # (N, d, n)

    def solver(self, kind: str):
        """The IPOPT solver of ``kind``: "cold", "warm" (primal-dual warm start) or "restart"
        (cold, at most 100 iterations: a restart that does not converge fast is not worth it)."""
        if kind not in self._solvers:
            # exact Hessian; MUMPS with the QAMD ordering (measured ~25% faster per iteration than
            # IPOPT's automatic choice on the quadrotor NLP); output silenced
            ipopt = {"print_level": 0, "sb": "yes", "linear_solver": "mumps", "hessian_approximation": "exact",
                     "mu_strategy": "adaptive", "mumps_pivot_order": 6, **self._opts}
            if kind == "restart":
                ipopt["max_iter"] = min(int(ipopt["max_iter"]), 100)
            if kind == "warm":
                ipopt.update({"warm_start_init_point": "yes", "warm_start_bound_push": 1e-9,
                              "warm_start_bound_frac": 1e-9, "warm_start_slack_bound_push": 1e-9,
                              "warm_start_slack_bound_frac": 1e-9, "warm_start_mult_bound_push": 1e-9,
                              "mu_init": 1e-6})
            self._solvers[kind] = ca.nlpsol("colloc", "ipopt", self.nlp,
                                            {"ipopt": ipopt, "print_time": False, "expand": True})
        return self._solvers[kind]

    def sim_chain(self, rtol: float):
        """CasADi function (y0 (n+1), U (m*d, N), h) -> Y (n+1, N): CVODES integration of the
        state and the running cost over each interval in turn under the control polynomials."""
        key = ("chain", rtol)
        if key not in self._solvers:
            n, m, d = self.problem.n, self.problem.m, self.d
            s, y, U, h = ca.SX.sym("s"), ca.SX.sym("y", n + 1), ca.SX.sym("U", m, d), ca.SX.sym("h")
            u = 0
            for j in range(d):
                b = 1
                for q in range(d):
                    if q != j:
                        b = b * (s - self.tau[q + 1]) / (self.tau[j + 1] - self.tau[q + 1])
                u = u + b * U[:, j]
            x = y[:n]
            ode = h * ca.vertcat(self.f_fun(x, u), self.L_fun(x, u))
            F = ca.integrator("sim", "cvodes", {"x": y, "t": s, "p": ca.vertcat(ca.vec(U), h), "ode": ode}, 0.0, 1.0,
                              {"abstol": rtol, "reltol": rtol, "max_num_steps": 100000,
                               "linear_multistep_method": "adams", "nonlinear_solver_iteration": "functional"})
            yk, pk = ca.MX.sym("y", n + 1), ca.MX.sym("p", m * d + 1)
            step = ca.Function("step", [yk, pk], [F(x0=yk, p=pk)["xf"]])
            self._solvers[key] = step.mapaccum("chain", self.N)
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
        fr_b = np.linspace(0, 1, self.N + 1)
        fr_c = (np.arange(self.N)[:, None] + self.tau[None, 1:]) / self.N  # (N, d)
        prof = (lambda s: 1 - s) if shape == "linear" else (lambda s: np.where(s < 0.5, 1.0, 2 * (1 - s)))
        w[self.ix_bound] = xt + prof(fr_b)[:, None] * (x0 - xt)
        w[self.ix_x] = xt + prof(fr_c)[:, :, None] * (x0 - xt)
        ud = p.u_d
        if p.u_lb is not None:
            ud = np.maximum(ud, p.u_lb)
        if p.u_ub is not None:
            ud = np.minimum(ud, p.u_ub)
        w[self.ix_u] = ud
        return w

    def guess_from(self, other: "Transcription", w_other: np.ndarray, t0: float) -> np.ndarray:
        """An initial guess on this grid from another transcription's solution polynomials."""
        n, m, N, d = self.problem.n, self.problem.m, self.N, self.d
        h = (self.problem.T - t0) / N
        tb = t0 + np.arange(N + 1) * h
        tc = (t0 + (np.arange(N)[:, None] + self.tau[None, 1:]) * h).ravel()
        w = np.zeros(self.nw)
        w[self.ix_bound] = other.state_at(w_other, t0, tb)
        w[self.ix_bound[N]] = w_other[other.ix_bound[other.N]]
        w[self.ix_x] = other.state_at(w_other, t0, tc).reshape(N, d, n)
        w[self.ix_u] = other.control_at(w_other, t0, tc).reshape(N, d, m)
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
        basis = np.stack([b(tau) for b in self._cbasis], axis=1)  # (K, d)
        u = np.einsum("kd,kdm->km", basis, U)
        if self.problem.u_lb is not None or self.problem.u_ub is not None:
            u = np.clip(u, self.problem.u_lb, self.problem.u_ub)
        return u

    def state_at(self, w, t0, t):
        k, tau = self._locate(t0, t)
        X = np.concatenate([w[self.ix_bound[k]][:, None, :], w[self.ix_x[k]]], axis=1)  # (K, d+1, n)
        basis = []
        for r in range(self.d + 1):
            b = np.ones_like(tau)
            for s_ in range(self.d + 1):
                if s_ != r:
                    b = b * (tau - self.tau[s_]) / (self.tau[r] - self.tau[s_])
            basis.append(b)
        return np.einsum("kd,kdn->kn", np.stack(basis, axis=1), X)

    # -- unpack a primal-dual solution onto the node grid ---------------------------------------
    def unpack(self, w, lam_g, x0, t0):
        p, N, d = self.problem, self.N, self.d
        h = (p.T - t0) / N
        t = self.node_times(t0)
        x = self.state_at(w, t0, t)
        x[-1] = w[self.ix_bound[N]]
        u = self.control_at(w, t0, t)
        u[-1] = self.control_at(w, t0, np.array([p.T - 1e-14]))[0]
        # costate: boundaries from continuity multipliers, collocation points from defect multipliers
        lam_b = -lam_g[self.ig_bound]  # (N+1, n)
        lam_c = lam_g[self.ig_coll] / self.w[None, :, None]  # (N, d, n)
        interior = [j for j in range(d) if self.tau[j + 1] < 1 - 1e-12]
        lam = []
        for k in range(N):
            lam.append(lam_b[k])
            lam.extend(lam_c[k, j] for j in interior)
        lam.append(np.asarray(self.Mx_fun(w[self.ix_bound[N]])).ravel())
        lam = np.array(lam)
        # cost-to-go: V(t_k) from the quadrature; inside intervals the integral of L's interpolant
        if not hasattr(self, "_Lmap"):
            self._Lmap = self.L_fun.map(N * d)
            self._Aint = np.array([[np.polyint(b)(self.tau[j + 1]) for b in self._cbasis] for j in interior])
        Lc = np.array(self._Lmap(w[self.ix_x].reshape(-1, p.n).T, w[self.ix_u].reshape(-1, p.m).T)).reshape(N, d)
        Mval = float(self.M_fun(w[self.ix_bound[N]]))
        int_k = h * Lc @ self.w  # (N,)
        Vb = Mval + np.concatenate([np.cumsum(int_k[::-1])[::-1], [0.0]])  # (N+1,)
        Aint = self._Aint  # (I, d): integrals of the control basis up to the interior nodes
        V = []
        for k in range(N):
            V.append(Vb[k])
            V.extend(Vb[k] - h * (Aint @ Lc[k]))
        V.append(Mval)
        return t, x, u, lam, np.array(V)


_CACHE: dict[tuple, Transcription] = {}


def _key(problem: Problem, opts: SolverOptions) -> tuple:
    bounds = [None if b is None else np.asarray(b, float).tolist() for b in (problem.u_lb, problem.u_ub)]
    return (json.dumps([problem.describe(), bounds], sort_keys=True), opts.intervals(problem), opts.degree,
            opts.scheme, opts.tol, opts.max_iter, json.dumps(opts.ipopt, sort_keys=True))


def get_transcription(problem: Problem, key: tuple) -> Transcription:
    """The cached transcription for ``key`` (built on first use in this process)."""
    if key not in _CACHE:
        _, N, d, scheme, tol, max_iter, ipopt = key
        _CACHE[key] = Transcription(problem, N, d, scheme, tol, max_iter, json.loads(ipopt))
    return _CACHE[key]


# ------------------------------------------------------------------------------------------
def _nlp_solve(tr: Transcription, x0, t0, w0, lam_x0=None, lam_g0=None, kind: str | None = None):
    """One IPOPT solve. Returns (w, lam_x, lam_g, J, ok, status, iters)."""
    warm = lam_g0 is not None
    S = tr.solver(kind or ("warm" if warm else "cold"))
    args = dict(x0=w0, p=np.concatenate([x0, [t0]]), lbg=0.0, ubg=0.0, lbx=tr.lbx, ubx=tr.ubx)
    if warm:
        args.update(lam_x0=lam_x0, lam_g0=lam_g0)
    res = S(**args)
    st = S.stats()
    w = np.asarray(res["x"]).ravel()
    return (w, np.asarray(res["lam_x"]).ravel(), np.asarray(res["lam_g"]).ravel(), float(res["f"]),
            bool(st["success"]) and np.all(np.isfinite(w)), st["return_status"], int(st["iter_count"]))


def _march(tr, x0, t0, start, kind, steps, budget):
    """Continuation from a solved ``start`` = (x0_s, t0_s, w, lam_x, lam_g) to (x0, t0).

    Space: x0_s -> x0 along a straight line.  Time: t0_s -> t0 (horizon grows).  Step lengths
    halve on failure.  Returns (result tuple or None, iterations used)."""
    xs, ts, w, lx, lg = start
    s, ds, iters = 0.0, 1.0 / steps, 0
    while s < 1.0 - 1e-12:
        if ds < 1.0 / (steps * 64) or iters > budget:
            return None, iters
        s_new = min(1.0, s + ds)
        xi = xs + s_new * (x0 - xs) if kind == "space" else x0
        ti = t0 if kind == "space" else ts + s_new * (t0 - ts)
        r = _nlp_solve(tr, xi, ti, w, lx, lg)
        iters += r[6]
        if r[4]:
            s, (w, lx, lg) = s_new, r[:3]
            ds *= 1.5
        else:
            ds *= 0.5
    return r, iters


def verify(problem: Problem, sol: Solution, rtol: float = 1e-10, method: str = "cvodes") -> float:
    """Re-simulate the collocation control with a tight adaptive integrator; return the defect.

    The state and the running cost are integrated under the piecewise-polynomial control u(t)
    of the solution, restarted at each interval boundary where u may jump.  ``method``:
    "cvodes" (SUNDIALS CVODES through CasADi, compiled, the default) or "scipy" (scipy's
    ``solve_ivp`` DOP853 on the problem's numpy backend, ~10x slower).  The defect is
    max(|J_sim - J| / max(|J|, 1e-8), max_k |x_sim(t_k) - X_k| / (1 + |X_k|)) over the interval
    boundaries t_k, where collocation is most accurate; J_sim is the exact cost of a feasible
    control, hence an upper bound of the true optimum.
    """
    tr = get_transcription(problem, sol._key)
    n, N = problem.n, tr.N
    h = (problem.T - sol.t0) / N
    Xb = sol._w[tr.ix_bound]  # (N+1, n)
    y0 = np.concatenate([sol.x0, [0.0]])
    if method == "cvodes":
        P = np.vstack([sol._w[tr.ix_u].reshape(N, -1).T, np.full((1, N), h)])  # (m*d + 1, N)
        try:
            Y = np.asarray(tr.sim_chain(rtol)(y0, P))  # (n+1, N)
        except RuntimeError:
            return float("inf")
        ys = np.vstack([y0, Y.T])
    elif method == "scipy":
        from scipy.integrate import solve_ivp

        # control polynomial coefficients per interval: u(s) = sum_p coef[k, p] s^p
        coef = np.einsum("pj,kjm->kpm", tr.cbasis_coef, sol._w[tr.ix_u])  # (N, d, m)
        powers = np.arange(tr.d)
        f, L = problem.f, problem.L
        ys = [y0]
        for k in range(N):
            ta, ck = sol.t0 + k * h, coef[k]

            def fun(t, yy):
                u = ((t - ta) / h) ** powers @ ck
                return np.append(f(yy[:n], u), L(yy[:n], u))

            r = solve_ivp(fun, (ta, ta + h), ys[-1], method="DOP853", rtol=rtol, atol=rtol)
            if not r.success:
                return float("inf")
            ys.append(r.y[:, -1])
        ys = np.array(ys)
    else:
        raise ValueError(f"unknown verification method {method!r} (cvodes or scipy)")
    if not np.all(np.isfinite(ys)):
        return float("inf")
    xs = ys[:, :n]
    state_err = float(np.max(np.abs(xs - Xb) / (1 + np.abs(Xb))))
    J_sim = ys[-1, n] + float(problem.M(xs[-1]))
    cost_err = abs(J_sim - sol.J) / max(abs(sol.J), 1e-8)
    return max(state_err, cost_err)


def solve(problem: "str | Problem", x0, T: float | None = None, t0: float = 0.0,
          warm_start: Solution | None = None, options: SolverOptions | None = None, **kw) -> Solution:
    """Solve one open-loop optimal control problem from x0 at t0 on [t0, T].

    problem: a name (see :func:`factory.problems.get_problem`) or a Problem.
    x0: (n,) initial state.  T: final time (None: the problem's).  t0: start time (< T).
    warm_start: a Solution of the same problem/discretisation to start from (primal + dual).
    options: SolverOptions; keyword arguments override its fields (e.g. ``N=80``).
    Returns a Solution; a failed solve has ``success == False`` and ``status`` says why.
    Raises ValueError on bad input.
    """
    tstart = time.perf_counter()
    prob = get_problem(problem, T=T) if (T is not None or not isinstance(problem, Problem)) else problem
    opts = replace(options or SolverOptions(), **kw).validate()
    x0 = prob.check_x0(x0)
    t0 = float(t0)
    if not np.isfinite(t0) or t0 >= prob.T:
        raise ValueError(f"start time t0={t0} must be finite and < T={prob.T}")
    key = _key(prob, opts)
    tr = get_transcription(prob, key)
    iters, result, method = 0, None, "direct"

    def accept(r):
        return r if r is not None and r[4] else None

    if warm_start is not None and warm_start._key == key and opts.marching != "space":
        r = _nlp_solve(tr, x0, t0, warm_start._w, warm_start._lam_x, warm_start._lam_g)
        iters += r[6]
        result, method = accept(r), "warm"
        if result is None and opts.marching == "auto":
            # march from the neighbour's initial state
            r2, it = _march(tr, x0, t0, (warm_start.x0, warm_start.t0, warm_start._w, warm_start._lam_x,
                                          warm_start._lam_g), "space", opts.march_steps, 20 * opts.max_iter)
            iters += it
            result, method = accept(r2), "space-march"
    if result is None and opts.marching in ("auto", "none"):
        r = _nlp_solve(tr, x0, t0, tr.initial_guess(x0, t0))
        iters += r[6]
        result, method = accept(r), "direct"
    if result is None and opts.marching in ("auto", "space"):
        xt = prob.x_target
        w0 = tr.initial_guess(xt, t0)
        r0 = _nlp_solve(tr, xt, t0, w0)
        iters += r0[6]
        if r0[4]:
            r, it = _march(tr, x0, t0, (xt, t0, *r0[:3]), "space", opts.march_steps, 20 * opts.max_iter)
            iters += it
            result, method = accept(r), "space-march"
    if result is None and opts.marching in ("auto", "time"):
        ts = prob.T - (prob.T - t0) / (4 * opts.march_steps)
        r0 = _nlp_solve(tr, x0, ts, tr.initial_guess(x0, ts))
        iters += r0[6]
        if r0[4]:
            r, it = _march(tr, x0, t0, (x0, ts, *r0[:3]), "time", opts.march_steps, 20 * opts.max_iter)
            iters += it
            result, method = accept(r), "time-march"
    best = result
    if opts.restarts:
        rng = np.random.default_rng(opts.seed)
        scale = np.maximum(np.abs(prob.x0_ub - prob.x0_lb), 1e-3)
        fc = (np.arange(tr.N)[:, None] + tr.tau[None, 1:]) / tr.N  # (N, d) normalised times
        fb = np.linspace(0.0, 1.0, tr.N + 1)
        for i in range(opts.restarts):
            # a smooth detour: the state guess bent by 4 s (1 - s) * 0.3 * width * z, z ~ N(0, I)
            w0 = tr.initial_guess(x0, t0, shape="hold" if i % 2 == 0 else "linear")
            z = 0.3 * rng.standard_normal(prob.n) * scale
            w0[tr.ix_x] += (4 * fc * (1 - fc))[:, :, None] * z
            w0[tr.ix_bound] += (4 * fb * (1 - fb))[:, None] * z
            r = _nlp_solve(tr, x0, t0, w0, kind="restart")
            iters += r[6]
            if r[4] and (best is None or r[3] < best[3] - 1e-9 * abs(best[3])):
                best, method = r, f"restart{i + 1}"
    if best is None:
        t = tr.node_times(t0)
        nanK = np.full(len(t), np.nan)
        return Solution(prob, x0, t0, t, np.full((len(t), prob.n), np.nan), np.full((len(t), prob.m), np.nan),
                        np.full((len(t), prob.n), np.nan), nanK, float("nan"), "failed:not_converged",
                        "failed", iters, time.perf_counter() - tstart, method=method, _key=key)
    sol = _make_solution(prob, tr, key, best, x0, t0, iters, method, opts)
    for _ in range(opts.refine if opts.verify else 0):
        if sol.status != "failed:verification":
            break
        fine = replace(opts, N=2 * tr.N)
        key2 = _key(prob, fine)
        tr2 = get_transcription(prob, key2)
        r = _nlp_solve(tr2, x0, t0, tr2.guess_from(tr, sol._w, t0))
        iters += r[6]
        if not r[4]:
            break
        tr, key = tr2, key2
        sol = _make_solution(prob, tr, key, r, x0, t0, iters, method + "+refined", opts)
    sol.solve_time = time.perf_counter() - tstart
    return sol


def _make_solution(prob, tr, key, res, x0, t0, iters, method, opts) -> Solution:
    w, lam_x, lam_g, J = res[:4]
    t, x, u, lam, V = tr.unpack(w, lam_g, x0, t0)
    sol = Solution(prob, x0, t0, t, x, u, lam, V, J, STATUS_OK, res[5], iters, 0.0, method=method,
                   _w=w, _lam_x=lam_x, _lam_g=lam_g, _key=key)
    if opts.verify:
        sol.defect = verify(prob, sol, opts.verify_rtol, opts.verify_method)
        if not sol.defect <= opts.defect_tol:
            sol.status = "failed:verification"
    return sol
