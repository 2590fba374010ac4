"""A safety filter at deployment: the control of any controller projected, state by state, onto
the controls that keep the problem's path constraints (control barrier functions).

Each constraint entry g_j(x, u) <= 0 of :meth:`factory.problems.Problem.g` becomes a barrier
h = -g_j >= 0, and the filter asks the control to satisfy one condition psi_j(x, u) >= 0 whose
form follows the entry's relative degree (found from the expressions: the first time
derivative of h along f(x, u) that depends on u):

- degree 0 (g depends on u itself):   psi = h;
- degree 1 (h' depends on u):         psi = h' + a h                 (Ames et al., "Control
  barrier functions: theory and applications", ECC 2019);
- degree 2 (h'' depends on u):        psi = h'' + 2 a h' + a^2 h     (the high-order barrier with
  both class-K functions a s: Xiao & Belta, "Control barrier functions for systems with high
  relative degree", CDC 2019);

a [1/s] is the filter's ``rate`` (how late it may brake: larger is less conservative and needs
more control authority); a relative degree above 2 is refused.  At each call the conditions are
linearised in u at the controller's (saturated) control u0, psi(x, u0) + psi_u (u - u0) >= 0 (exact
for dynamics affine in u, and for degree 0 a g affine in u), and u is the nearest control to u0 that meets them inside the control
bounds: min sum_i ((u_i - u0_i) / s_i)^2, s_i the half width of the bound on u_i (1 where
unbounded).  One condition: the exact projection onto the box and the half space (the
multiplier found exactly between the kinks of the clipped path); several: the exact QP (its
active sets enumerated up to 4 controls, CasADi's qrqp beyond).  Where no control of the box meets the conditions, the projection onto
the one broken most is applied (for a single condition the control that does the most for it;
the state is counted in ``infeasible``).  Conditions that already hold leave u0 untouched, so the
filter changes the policy only near the constraint boundary.

In continuous time with the exact model a feasible filter keeps h >= 0 forward invariant from
every state where h >= 0 and (degree 2) h' + a h >= 0; the closed-loop evaluation measures what
it reaches (the violation columns of ``oclearn evaluate --safety-filter``).
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from factory.solver.compiled import compiled

__all__ = ["SafetyFilter", "DEFAULT_RATE", "barrier_degrees"]

DEFAULT_RATE = 20.0  # [1/s], the barrier's class-K slope a (docs/results.md, Path constraints: how it was chosen)


def _barriers(problem, rate: float) -> tuple[ca.Function, list[int]]:
    """CasADi Function (x (n,), u (m,)) -> (psi (k,), dpsi/du (k, m)) and each entry's degree."""
    cp = compiled(problem)
    x, u = ca.SX.sym("x", problem.n), ca.SX.sym("u", problem.m)
    f, g = cp.f(x, u), cp.g(x, u)
    labels = problem.constraint_labels()
    psis, degrees = [], []
    for j in range(problem.n_g):
        h = -g[j]
        if ca.depends_on(h, u):
            psi, deg = h, 0
        else:
            hd = ca.jtimes(h, x, f)
            if ca.depends_on(hd, u):
                psi, deg = hd + rate * h, 1
            else:
                hdd = ca.jtimes(hd, x, f)
                if not ca.depends_on(hdd, u):
                    raise ValueError(f"constraint {labels[j]!r} of {problem.name} has relative degree above 2 "
                                     "(its second time derivative does not depend on u): the safety filter "
                                     "handles degrees 0, 1 and 2")
                psi, deg = hdd + 2 * rate * hd + rate * rate * h, 2
        psis.append(psi)
        degrees.append(deg)
    psi = ca.vertcat(*psis)
    return ca.Function("cbf", [x, u], [psi, ca.jacobian(psi, u)]), degrees


def barrier_degrees(problem) -> list[int]:
    """The relative degree (0, 1 or 2) of each entry of ``problem.g``; ValueError above 2."""
    return _barriers(problem, 1.0)[1]


def _project(v: np.ndarray, a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Euclidean projection of v (R, m) onto {lo <= w <= hi, a . w >= b} (a (R, m), b (R,)), and
    which rows have no such w (those get the box point maximising a . w).

    w(lam) = clip(v + lam a, lo, hi) is the projection for the multiplier lam >= 0 at which
    a . w(lam) = b; phi(lam) = a . w(lam) is piecewise linear and does not decrease, with kinks
    where a component reaches its bound, so lam is found exactly between two kinks."""
    w = np.clip(v, lo, hi)
    need = (w * a).sum(axis=1) < b
    infeasible = np.zeros(len(v), bool)
    if not need.any():
        return w, infeasible
    vi, ai, bi = v[need], a[need], b[need]
    with np.errstate(divide="ignore", invalid="ignore"):  # where a component meets either bound
        kinks = np.concatenate([(lo - vi) / ai, (hi - vi) / ai], axis=1)
    kinks = np.sort(np.where(np.isfinite(kinks) & (kinks > 0), kinks, np.inf), axis=1)  # (R, 2m)
    lam = np.concatenate([np.zeros((len(vi), 1)), kinks], axis=1)  # (R, 2m + 1), inf: no kink
    fin = np.isfinite(lam)
    ws = np.clip(vi[:, None, :] + np.where(fin, lam, 0.0)[:, :, None] * ai[:, None, :], lo, hi)
    phi = np.where(fin, (ws * ai[:, None, :]).sum(axis=2), -np.inf)  # (R, 2m + 1) at the kinks
    j = np.argmax(phi >= bi[:, None], axis=1)  # the first kink meeting the condition
    reached = phi[np.arange(len(vi)), j] >= bi
    rows = np.arange(len(vi))
    last = np.sum(fin, axis=1) - 1  # the last finite kink
    out = np.empty_like(vi)
    # between kinks j - 1 and j: linear
    r = rows[reached & (j > 0)]
    if len(r):
        l0, l1, p0, p1 = lam[r, j[r] - 1], lam[r, j[r]], phi[r, j[r] - 1], phi[r, j[r]]
        t = np.where(p1 > p0, (bi[r] - p0) / np.where(p1 > p0, p1 - p0, 1.0), 1.0)
        out[r] = np.clip(vi[r] + (l0 + t * (l1 - l0))[:, None] * ai[r], lo, hi)
    r = rows[reached & (j == 0)]  # already met at lam = 0 (v outside the box)
    out[r] = np.clip(vi[r], lo, hi)
    # beyond the last kink: the free (unbounded) components still move, at slope sum of a_i^2 there
    r = rows[~reached]
    if len(r):
        lL, pL = lam[r, last[r]], phi[r, last[r]]
        with np.errstate(divide="ignore", invalid="ignore"):  # where each component stops moving
            exit_ = np.where(ai[r] > 0, (hi - vi[r]) / ai[r], np.where(ai[r] < 0, (lo - vi[r]) / ai[r], -np.inf))
        free = exit_ > lL[:, None]  # still moving after the last kink: an unbounded side
        slope = np.where(free, ai[r] ** 2, 0.0).sum(axis=1)
        ok = slope > 0
        lam_end = lL + np.where(ok, (bi[r] - pL) / np.where(ok, slope, 1.0), 0.0)
        best = np.where(ai[r] > 0, hi, np.where(ai[r] < 0, lo, vi[r]))  # maximises a . w over the box
        out[r] = np.where(ok[:, None], np.clip(vi[r] + lam_end[:, None] * ai[r], lo, hi), np.clip(best, lo, hi))
        infeasible[np.flatnonzero(need)[r[~ok]]] = True
    w[need] = out
    return w, infeasible


_ENUMERATE = 4  # the most controls whose projection QP is solved by enumerating active sets


def _qp_by_active_sets(v0: np.ndarray, a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray
                       ) -> tuple[np.ndarray, bool]:
    """The projection of v0 (m,) onto {lo <= v <= hi, a v >= b} (a (k, m)) by its KKT conditions:
    for active sets S of the rows (the conditions and the finite bounds) of growing size up to
    m, v = v0 + G_S' lam with G_S v = h_S; the first with lam >= 0 and v feasible is the answer
    (a convex QP's KKT point).  (v, solved); unsolved: v0 clipped."""
    from itertools import combinations

    m = len(v0)
    eye = np.eye(m)
    fl, fh = np.isfinite(lo), np.isfinite(hi)
    G = np.vstack([a, eye[fl], -eye[fh]])
    h = np.concatenate([b, lo[fl], -hi[fh]])
    tol = 1e-10 * (1.0 + np.abs(h))
    for size in range(m + 1):
        for S in combinations(range(len(h)), size):
            S = list(S)
            if size:
                GS = G[S]
                M = GS @ GS.T
                if np.linalg.cond(M) > 1e12:  # dependent rows: another set covers it
                    continue
                lam = np.linalg.solve(M, h[S] - GS @ v0)
                if np.any(lam < -1e-12):
                    continue
                v = v0 + GS.T @ lam
            else:
                v = v0
            if np.all(G @ v >= h - tol):
                return np.clip(v, lo, hi), True
    return np.clip(v0, lo, hi), False


class SafetyFilter:
    """``controller`` (u = c(t, x), x (B, n) -> u (B, m), numpy) with its control, saturated to the
    bounds, projected onto the controls that keep ``problem``'s path constraints (module
    docstring); ``rate`` [1/s] the barriers' slope.  A controller of the same call convention
    (``saturates``: its output is within the bounds); ``infeasible`` counts the (call, state)
    pairs where no control of the box met every condition, ``calls`` the states filtered."""

    saturates = True

    def __init__(self, controller, problem, rate: float = DEFAULT_RATE):
        if not problem.n_g:
            raise ValueError(f"problem {problem.name} has no path constraints: there is nothing for a safety "
                             "filter to keep")
        if not (np.isfinite(rate) and rate > 0):
            raise ValueError(f"the safety filter's rate must be finite and > 0 (1/s), got {rate}")
        self.controller, self.problem, self.rate = controller, problem, float(rate)
        self._fun, self.degrees = _barriers(problem, self.rate)
        self._maps: dict[int, ca.Function] = {}
        m = problem.m
        lb = np.full(m, -np.inf) if problem.u_lb is None else np.asarray(problem.u_lb, float).reshape(m)
        ub = np.full(m, np.inf) if problem.u_ub is None else np.asarray(problem.u_ub, float).reshape(m)
        half = (ub - lb) / 2
        self.scale = np.where(np.isfinite(half) & (half > 0), half, 1.0)  # (m,)
        self._lo, self._hi = lb / self.scale, ub / self.scale
        self.breakpoints = getattr(controller, "breakpoints", None)
        self._qps: dict[int, ca.Function] = {}
        self._lb, self._ub = lb, ub
        self.infeasible = 0
        self.calls = 0

    def conditions(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """psi (B, k) and dpsi/du (B, k, m) at states x (B, n) and controls u (B, m)."""
        B, k, m = len(x), self.problem.n_g, self.problem.m
        if B not in self._maps:
            self._maps[B] = self._fun.map(B)
        psi, A = self._maps[B](x.T, u.T)
        return np.array(psi).T.reshape(B, k), np.array(A).reshape(k, B, m).transpose(1, 0, 2)

    def _solve(self, v0: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The nearest v (R, m) to v0 in the box with a . v >= b (a (R, k, m), b (R, k)), and the
        rows where none exists.  A row that breaks one condition: the exact projection onto it
        (:func:`_project`); a row whose projection breaks another, or that breaks several: the
        exact QP (:meth:`_qp`) on the conditions broken so far, grown by those its answer breaks.  Where the QP has no solution, the projection onto the condition broken
        most (in distance) is applied and the row counted."""
        R, k, _ = a.shape
        gap = b - (a * v0[:, None, :]).sum(axis=2)  # (R, k): > 0 where broken
        v, bad = v0.copy(), np.zeros(R, bool)
        one = (gap > 0).sum(axis=1) == 1
        if one.any():
            r = np.flatnonzero(one)
            j = np.argmax(gap[r] > 0, axis=1)
            v[r], bad[r] = _project(v0[r], a[r, j], b[r, j], self._lo, self._hi)
        tol = 1e-9 * (1.0 + np.abs(b))
        for i in np.flatnonzero(np.any((a * v[:, None, :]).sum(axis=2) < b - tol, axis=1) & ~bad):
            # active set: the conditions broken at v0 or by the last answer (satisfied ones left out:
            # two parallel rows, as a state's upper and lower bound, make the QP degenerate)
            act = (gap[i] > 0) | (a[i] @ v[i] < b[i] - tol[i])
            for _ in range(k):
                w, ok = self._qp(v0[i], a[i, act], b[i, act])
                broken = a[i] @ w < b[i] - tol[i]
                if not ok or not (broken & ~act).any():
                    break
                act |= broken
            if ok and not broken.any():
                v[i], bad[i] = w, False
            else:
                norm = np.maximum(np.linalg.norm(a[i], axis=1), 1e-300)
                j = int(np.argmax(gap[i] / norm))
                v[i:i + 1], _ = _project(v0[i:i + 1], a[i:i + 1, j], b[i:i + 1, j], self._lo, self._hi)
                bad[i] = True
        return v, bad

    def _qp(self, v0: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, bool]:
        """min |v - v0|^2 over the box with a v >= b (a (k, m)): (v, solved).  Up to
        :data:`_ENUMERATE` controls by its active sets (exact, robust to parallel rows); more by
        CasADi's qrqp."""
        k, m = a.shape
        if m <= _ENUMERATE:
            return _qp_by_active_sets(v0, a, b, self._lo, self._hi)
        if k not in self._qps:
            self._qps[k] = ca.conic("cbf_qp", "qrqp", {"h": ca.Sparsity.dense(m, m), "a": ca.Sparsity.dense(k, m)},
                                    {"print_iter": False, "print_header": False, "print_info": False,
                                     "error_on_fail": False})
        qp = self._qps[k]
        r = qp(h=2.0 * np.eye(m), g=-2.0 * v0, a=a, lba=b, uba=np.full(k, np.inf), lbx=self._lo, ubx=self._hi)
        w = np.clip(np.array(r["x"]).ravel(), self._lo, self._hi)
        return w, bool(qp.stats()["success"]) and bool(np.all(np.isfinite(w)))

    def __call__(self, t, x):
        x = np.atleast_2d(np.asarray(x, float))
        u0 = self.problem.saturate(np.asarray(self.controller(t, x), float).reshape(len(x), self.problem.m))
        psi, A = self.conditions(x, u0)
        self.calls += len(x)
        unknown = ~np.isfinite(psi) | ~np.all(np.isfinite(A), axis=2)  # left out (a NaN state, 0 / 0, ...)
        psi, A = np.where(unknown, np.inf, psi), np.where(unknown[:, :, None], 0.0, A)
        rows = np.flatnonzero(np.any(psi < 0, axis=1))
        if not len(rows):
            return u0
        s = self.scale
        v0 = u0[rows] / s  # (R, m) in the scaled controls
        a = A[rows] * s  # (R, k, m)
        b = (a * v0[:, None, :]).sum(axis=2) - psi[rows]  # (R, k): a . v >= b
        v, bad = self._solve(v0, a, b)
        self.infeasible += int(bad.sum())
        u = u0.copy()
        u[rows] = np.clip(v * s, self._lb, self._ub)  # the scaling's round-off stays inside the bounds
        return u
