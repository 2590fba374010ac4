"""The collocation NLP of one problem: direct collocation (Legendre or Radau, degree d, N intervals) for IPOPT.

The NLP is built once per (problem, mesh, d, scheme) with the initial state x0 and the start time
t0 as parameters and re-solved for many x0 (:func:`transcription` caches it per process).  The
mesh is either N equal intervals (an int) or the interval boundaries as fractions of the horizon
(a tuple 0 = s_0 < s_1 < ... < s_N = 1; :mod:`factory.solver.mesh` makes them).
Per interval k of length h_k = (T - t0) (s_k+1 - s_k) (uniform: (T - t0) / N) the state is a degree-d polynomial through X_k
(at tau=0) and X_kj (at the collocation points tau_j), the control a degree-(d-1) polynomial
through U_kj (values at the collocation points, never piecewise constant; docs/conventions.md).

Scaling: IPOPT sees every variable divided by its scale and every defect, continuity and
initial-condition row divided by its state's scale (:func:`nlp_scales`: a power of ten for a
state or control whose box or bound half-width is more than 100x away from 1, else 1), so that
states given in units 1e6 apart solve like well scaled ones; w,
multipliers and guesses outside the solver are always in the problem's own units.

Costate: with IPOPT's Lagrangian J + lam_g^T g and the collocation defect written as
g_kj = h f(X_kj, U_kj) - sum_r C_rj X_kr, the costate at a collocation point is
lambda_kj = lam_g[kj] / w_j (w_j the quadrature weights), and at an interval boundary
lambda_k = -lam_g[continuity_k] (the sensitivity dJ*/dx(t_k)); so lambda = dV/dx and
u* satisfies dH/du = L_u + lambda^T f_u = 0 with H = L + lambda^T f.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, Sequence

import casadi as ca
import numpy as np

from factory.common import interrupt
from factory.solver import messages
from factory.solver.compiled import compiled
from factory.solver.lagrange import LagrangeBasis, collocation_nodes
from factory.solver.options import SolverOptions
from factory.problems import Problem

__all__ = ["NLPResult", "Transcription", "transcription", "node_times", "grid_of", "mesh_key", "nlp_scales",
           "CALLBACK_STEP"]

#: IPOPT iterations between two calls of the interrupt check (the check converts the iterate to
#: arrays, so it is not run at every iteration; a stop still comes within a few iterations).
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


class Transcription:
    """The collocation NLP of one (problem, mesh, d, scheme), built once, solvable many times.

    ``N``: the number of equal intervals (int), or the mesh's boundaries as fractions of the
    horizon (tuple of N+1 increasing floats from 0 to 1; :func:`mesh_key`).

    Decision vector w, per interval k: X_k (n), then for j = 1..d: X_kj (n), U_kj (m); then X_N
    (index arrays ix_bound (N+1, n), ix_x (N, d, n), ix_u (N, d, m)).  Constraints g: x(t0) = x0
    (n), then per interval d defects (n each) and the continuity (n) (ig_bound, ig_coll); then,
    for a problem with path constraints, the entries of its ``_g`` at every collocation point
    (ng_path <= 0; the state bounds are bounds of the state variables)."""

    def __init__(self, problem: Problem, N: "int | tuple", degree: int, scheme: str):
        self.uniform = not isinstance(N, tuple)
        self.mesh_spec = N  # as given: the first element of the grid tuple
        if self.uniform:
            N = int(N)
            self.frac_bound = np.linspace(0.0, 1.0, N + 1)  # normalised times of the boundaries (N+1,)
        else:
            self.frac_bound = np.asarray(N, float)
            N = len(N) - 1
        self.dfrac = np.diff(self.frac_bound)  # (N,) interval lengths as fractions of the horizon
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
        if self.uniform:  # and of the collocation points (N, d)
            self.frac_coll = (np.arange(N)[:, None] + tau[None, 1:]) / N
        else:
            self.frac_coll = self.frac_bound[:-1, None] + self.dfrac[:, None] * tau[None, 1:]
        self.fns = compiled(problem)
        self._layout()

        self.x_scale, self.u_scale = nlp_scales(problem)  # (n,), (m,): also the verification's units
        self.wscale = np.ones(self.nw)  # (nw,) IPOPT's variable = w / wscale
        self.wscale[self.ix_bound] = self.x_scale
        self.wscale[self.ix_x] = self.x_scale
        self.wscale[self.ix_u] = self.u_scale
        self.gscale = np.ones(self.ng + self.ng_path)  # (ng + ng_path,) IPOPT's constraint = g / gscale
        self.gscale[self.ig_bound] = self.x_scale
        self.gscale[self.ig_coll] = self.x_scale
        self._shared = _shared_nlp(self)
        self.nlp = self._shared["nlp"]
        self.lbx = np.full(self.nw, -np.inf)
        self.ubx = np.full(self.nw, np.inf)
        xlb, xub = problem._state_bounds()  # state bounds: on every state variable (X_k, X_kj)
        for ix in (self.ix_bound[1:], self.ix_x):
            self.lbx[ix] = xlb
            self.ubx[ix] = xub
        # constraints: the equalities of the layout, then the path constraints g_user <= 0
        self.lbg = np.concatenate([np.zeros(self.ng), np.full(self.ng_path, -np.inf)])
        self.ubg = np.zeros(self.ng + self.ng_path)
        if problem.u_lb is not None or problem.u_ub is not None:
            self.lbx[self.ix_u] = -np.inf * np.ones(m) if problem.u_lb is None else problem.u_lb
            self.ubx[self.ix_u] = np.inf * np.ones(m) if problem.u_ub is None else problem.u_ub
        self._solvers: dict[tuple, Any] = self._shared["solvers"]  # shared by every mesh of this N
        self._Lmap = self._shared.setdefault("Lmap", self.fns.L.map(N * d))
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
        gu = self.fns.g_user
        self.n_path = 0 if gu is None else int(gu.size1_out(0))  # path constraints per collocation point
        self.ng_path = N * d * self.n_path  # after the ng equalities, (N, d, n_path) in order

    def solver(self, kind: str, opts: SolverOptions):
        """The IPOPT solver of ``kind`` with the tolerance, iteration limit and extra IPOPT
        options of ``opts``: "cold", "warm" (primal-dual warm start) or "restart" (cold, at most
        100 iterations: a restart that does not converge fast is not worth it)."""
        key = (kind, float(opts.tol), int(opts.max_iter), json.dumps(opts.ipopt, sort_keys=True))
        if key not in self._solvers:
            # exact Hessian; MUMPS with the QAMD ordering (pivot order 6, chosen over IPOPT's
            # automatic choice for speed per iteration); output silenced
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
            stop = interrupt.stop_callback(self.nw, self.ng + self.ng_path,
                                           self.problem.n + 1 + (0 if self.uniform else self.N))
            S = ca.nlpsol("colloc", "ipopt", self.nlp, {"ipopt": ipopt, "print_time": False, "expand": True,
                                                        "iteration_callback": stop, "iteration_callback_step": CALLBACK_STEP})
            self._solvers[key] = (S, stop)  # the callback must live as long as the solver
        return self._solvers[key][0]

    def nlp_solve(self, x0, t0, w0, opts: SolverOptions, kind: str = "cold", lam_x0=None, lam_g0=None) -> NLPResult:
        """One IPOPT solve from w0 (and multipliers for kind "warm"); SIGINT/SIGTERM stop it
        (:mod:`factory.common.interrupt`)."""
        S = self.solver(kind, opts)
        ws, gs = self.wscale, self.gscale  # w, bounds and multipliers to IPOPT's scaled variables and back
        args = dict(x0=np.asarray(w0, float) / ws, p=np.concatenate([x0, [t0]] + ([] if self.uniform else [self.dfrac])),
                    lbg=self.lbg, ubg=self.ubg, lbx=self.lbx / ws, ubx=self.ubx / ws)
        if kind == "warm":
            args.update(lam_x0=np.asarray(lam_x0, float) * ws, lam_g0=np.asarray(lam_g0, float) * gs)
        with interrupt.native(), messages.captured():
            res = S(**args)
        st = S.stats()
        w = np.asarray(res["x"]).ravel() * ws
        return NLPResult(w, np.asarray(res["lam_x"]).ravel() / ws, np.asarray(res["lam_g"]).ravel() / gs,
                         float(res["f"]), bool(st["success"]) and bool(np.all(np.isfinite(w))), st["return_status"],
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
    def steps(self, t0: float) -> np.ndarray:
        """(N,) interval lengths [time unit] on [t0, T]."""
        span = self.problem.T - t0
        return np.full(self.N, span / self.N) if self.uniform else span * self.dfrac

    def starts(self, t0: float) -> np.ndarray:
        """(N,) interval start times on [t0, T]."""
        span = self.problem.T - t0
        return t0 + (np.arange(self.N) * (span / self.N) if self.uniform else span * self.frac_bound[:-1])

    def node_times(self, t0: float) -> np.ndarray:
        """Node grid: each interval's start and its interior collocation points, and T."""
        taus = [0.0] + [t for t in self.tau[1:] if t < 1 - 1e-12]
        if self.uniform:
            h = (self.problem.T - t0) / self.N
            t = [t0 + (k + tk) * h for k in range(self.N) for tk in taus] + [self.problem.T]
        else:
            a, h = self.starts(t0), self.steps(t0)
            t = [a[k] + tk * h[k] for k in range(self.N) for tk in taus] + [self.problem.T]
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
        if not self.uniform:
            span = self.problem.T - t0
            return t0 + span * self.frac_bound, (t0 + span * self.frac_coll).ravel()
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
        """(interval index (K,), local time tau in [0, 1] (K,)) of times t (K,)."""
        if not self.uniform:
            s = (np.asarray(t, float) - t0) / (self.problem.T - t0)
            k = np.clip(np.searchsorted(self.frac_bound, s, side="right") - 1, 0, self.N - 1)
            return k, (s - self.frac_bound[k]) / self.dfrac[k]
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
        h = (p.T - t0) / N if self.uniform else self.steps(t0)  # scalar, or (N,)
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
        int_k = (h * Lc @ self.w) if self.uniform else (h[:, None] * Lc) @ self.w  # (N,)
        Vb = Mval + np.concatenate([np.cumsum(int_k[::-1])[::-1], [0.0]])  # (N+1,)
        V = []
        for k in range(N):
            V.append(Vb[k])
            V.extend(Vb[k] - (h if self.uniform else h[k]) * (self._Aint @ Lc[k]))
        V.append(Mval)
        return t, x, u, lam, np.array(V)


def _build(tr: Transcription) -> dict:
    """The symbolic NLP of ``tr``'s layout: parameters (x0, t0) for a uniform mesh, (x0, t0, the
    N interval fractions) otherwise, so that every mesh of N intervals shares one NLP."""
    problem, N, d, n = tr.problem, tr.N, tr.d, tr.problem.n
    P = ca.SX.sym("p", n + 1 + (0 if tr.uniform else N))  # (x0, t0[, dfrac])
    span = problem.T - P[n]
    Ws = ca.SX.sym("w", tr.nw)  # IPOPT's variables: w / wscale
    W = Ws * ca.DM(tr.wscale)
    f, L = tr.fns.f, tr.fns.L
    g, J = [W[tr.ix_bound[0]] - P[0:n]], 0
    for k in range(N):
        h = span / N if tr.uniform else span * P[n + 1 + k]
        Xk = W[tr.ix_bound[k]]
        Xc = [W[tr.ix_x[k, j]] for j in range(d)]
        Uc = [W[tr.ix_u[k, j]] for j in range(d)]
        Xend = tr.D[0] * Xk
        for j in range(1, d + 1):
            xp = tr.C[0, j] * Xk
            for r in range(1, d + 1):
                xp = xp + tr.C[r, j] * Xc[r - 1]
            g.append(h * f(Xc[j - 1], Uc[j - 1]) - xp)
            J = J + tr.w[j - 1] * h * L(Xc[j - 1], Uc[j - 1])
            Xend = Xend + tr.D[j] * Xc[j - 1]
        g.append(W[tr.ix_bound[k + 1]] - Xend)
    J = J + tr.fns.M(W[tr.ix_bound[N]])
    if tr.fns.g_user is not None:  # the path constraints at every collocation point
        g += [tr.fns.g_user(W[tr.ix_x[k, j]], W[tr.ix_u[k, j]]) for k in range(N) for j in range(d)]
    return {"nlp": {"x": Ws, "p": P, "f": J, "g": ca.vertcat(*g) / ca.DM(tr.gscale)}, "solvers": {}}


#: :func:`nlp_scales`: a state or control is rescaled when half its box (bounds) width is more than
#: this factor away from 1.
SCALE_RANGE = 100.0


def nlp_scales(problem: Problem) -> tuple[np.ndarray, np.ndarray]:
    """(x_scale (n,), u_scale (m,)): the units IPOPT measures states and controls in.  Per state
    (control), w = half the width of its initial-state box (of its bounds); where w is more than
    SCALE_RANGE away from 1 the scale is w's nearest power of ten, elsewhere 1 (as is where w is
    zero or not finite: a state fixed in the box, an unbounded control), so that well scaled
    problems are solved exactly as written."""
    def scale(lb, ub, k):
        if lb is None or ub is None:
            return np.ones(k)
        w = 0.5 * (np.asarray(ub, float).reshape(-1) - np.asarray(lb, float).reshape(-1))
        w = np.where(np.isfinite(w) & (w > 0), w, 1.0)
        far = (w > SCALE_RANGE) | (w < 1.0 / SCALE_RANGE)
        return np.where(far, 10.0 ** np.round(np.log10(w)), 1.0)
    return scale(problem.x0_lb, problem.x0_ub, problem.n), scale(problem.u_lb, problem.u_ub, problem.m)


_SHARED: dict[tuple, dict] = {}
#: Compiled NLPs of non-uniform meshes kept per process (one per interval count; the least
#: recently used is dropped: compiled solvers of large meshes take memory).
SHARED_CACHE = 24


def _shared_nlp(tr: Transcription) -> dict:
    """The NLP and the compiled solvers of ``tr``'s (problem, N, degree, scheme, uniform or
    not), built once per process (non-uniform ones: the SHARED_CACHE most recently used)."""
    key = (tr.problem.key(), tr.N, tr.d, tr.scheme, tr.uniform)
    if key not in _SHARED:
        if not tr.uniform:
            _evict(_SHARED, [k for k in _SHARED if not k[-1]], SHARED_CACHE)
        _SHARED[key] = _build(tr)
    else:
        _SHARED[key] = _SHARED.pop(key)  # most recently used last
    return _SHARED[key]


def _evict(cache: dict, keys: list, keep: int) -> None:
    """Drop the oldest of ``keys`` (in insertion order) from ``cache`` so that a new entry leaves ``keep``."""
    for k in keys[:max(0, len(keys) - keep + 1)]:
        del cache[k]


_CACHE: dict[tuple, Transcription] = {}
#: Transcriptions of non-uniform meshes kept per process (each refined trajectory has its own
#: mesh; they share the NLP of their N, so one is cheap to rebuild while that NLP is kept).
MESH_CACHE = 32


def mesh_key(N: "int | tuple | Sequence[float]") -> "int | tuple":
    """The first element of a grid: N (an int, N equal intervals) as it is, or a mesh given as
    boundaries (fractions of the horizon) as a tuple of floats, checked: N+1 >= 2 values, the
    first 0, the last 1, strictly increasing (ValueError otherwise)."""
    if isinstance(N, (int, np.integer)):
        return int(N)
    s = tuple(float(v) for v in N)
    if len(s) < 2 or s[0] != 0.0 or s[-1] != 1.0 or not all(b > a for a, b in zip(s, s[1:])):
        raise ValueError("a mesh is a list of increasing fractions of the horizon from 0 to 1")
    return s


def transcription(problem: Problem, N: "int | tuple", degree: int, scheme: str) -> Transcription:
    """The cached transcription of (problem, mesh, degree, scheme), built on first use in this
    process (keyed by :meth:`Problem.key`); ``N``: an int (equal intervals) or the mesh's
    boundaries (:func:`mesh_key`)."""
    N = mesh_key(N)
    key = (problem.key(), N, int(degree), str(scheme))
    if key not in _CACHE:
        if isinstance(N, tuple):
            _evict(_CACHE, [k for k in _CACHE if isinstance(k[1], tuple)], MESH_CACHE)
        _CACHE[key] = Transcription(problem, N, int(degree), str(scheme))
    else:
        _CACHE[key] = _CACHE.pop(key)  # most recently used last
    return _CACHE[key]


def node_times(problem: Problem, options: SolverOptions | None = None, t0: float = 0.0) -> np.ndarray:
    """The node times [s] of ``options``' grid on [t0, T] (interval starts, interior collocation
    points, T): where a sampled guess for :func:`factory.solver.collocation.solve_guessed` is
    interpolated exactly."""
    opts = (options or SolverOptions()).validate()
    return transcription(problem, *grid_of(problem, opts)).node_times(float(t0))


def grid_of(problem: Problem, opts: SolverOptions) -> tuple:
    """(N, degree, scheme) of ``opts`` for ``problem``."""
    return (opts.intervals(problem), opts.degree, opts.scheme)

