"""Baseline controllers: zero control (u = u_d) and finite-horizon LQR, both saturated to the
problem's control bounds when it has them (:meth:`factory.problems.Problem.saturate`), which
their ``saturates`` attribute tells :func:`learner.evaluation.closed_loop.simulate`.

The LQR is designed on the linearisation at the target (x = x_target, u = u_d) with the
problem's own weights (the second-order expansion of L and M there):

    A = f_x, B = f_u;  Q = L_xx / 2, R = L_uu / 2, S = L_xu / 2, Qf = M_xx / 2;
    -P' = A^T P + P A - (P B + S) R^-1 (B^T P + S^T) + Q,  P(T) = Qf,
    u = u_d - K(t) (x - x_target),  K = R^-1 (B^T P + S^T).

The Riccati ODE is integrated backward with scipy's DOP853 (rtol 1e-10) and K(t) is read off
its dense output.  Note u_d: the paper writes u = -K(t) x, i.e. without the hover thrust, which
explains its poor quadrotor LQR numbers (docs/conventions.md).
"""
from __future__ import annotations

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp

from factory.solver.compiled import compiled


class ZeroController:
    """u(t, x) = u_d (no feedback). Batched: t float, x (B, n) -> (B, m)."""

    name = "zero"
    saturates = True

    def __init__(self, problem):
        self.problem = problem
        self.u_d = np.asarray(problem.u_d, float)

    def __call__(self, t, x):
        return self.problem.saturate(np.broadcast_to(self.u_d, (np.shape(x)[0], self.u_d.size)).copy())


def linearise(problem):
    """(A, B, Q, R, S, Qf) of the problem at (x_target, u_d); the cost is x'Qx + u'Ru + 2x'Su."""
    n, m = problem.n, problem.m
    x, u = ca.SX.sym("x", n), ca.SX.sym("u", m)
    cp = compiled(problem)
    f, L, M = cp.f(x, u), cp.L(x, u), cp.M(x)
    fun = ca.Function("lin", [x, u], [ca.jacobian(f, x), ca.jacobian(f, u), ca.hessian(L, x)[0],
                                      ca.hessian(L, u)[0], ca.jacobian(ca.gradient(L, x), u), ca.hessian(M, x)[0]])
    A, B, Lxx, Luu, Lxu, Mxx = (np.array(v) for v in fun(problem.x_target, problem.u_d))
    return A, B, Lxx / 2, Luu / 2, Lxu / 2, Mxx / 2


class LQRController:
    """Finite-horizon LQR u = sat(u_d - K(t)(x - x_target)) on [t0, T] (sat: the control bounds, if
    any; the gain ignores them). Batched like ZeroController."""

    name = "lqr"
    saturates = True

    def __init__(self, problem, t0: float = 0.0, rtol: float = 1e-10):
        self.problem = problem
        A, B, Q, R, S, Qf = linearise(problem)
        n = problem.n
        Rinv = np.linalg.inv(R)

        def riccati(t, p):
            P = p.reshape(n, n)
            G = P @ B + S
            dP = -(A.T @ P + P @ A - G @ Rinv @ G.T + Q)
            return dP.ravel()

        sol = solve_ivp(riccati, (problem.T, t0), Qf.ravel(), method="DOP853", rtol=rtol, atol=rtol,
                        dense_output=True)
        if not sol.success:
            raise ValueError(f"Riccati integration failed: {sol.message}")
        self._P, self._B, self._S, self._Rinv, self._n = sol.sol, B, S, Rinv, n
        self._riccati = riccati
        self.u_d = np.asarray(problem.u_d, float)
        self.x_target = np.asarray(problem.x_target, float)

    def P(self, t: float) -> np.ndarray:
        """(n, n) Riccati matrix: the LQ cost-to-go is dx' P(t) dx."""
        P = self._P(min(max(t, self._P.t_min), self._P.t_max)).reshape(self._n, self._n)
        return 0.5 * (P + P.T)

    def K(self, t: float) -> np.ndarray:
        """(m, n) feedback gain."""
        return self._Rinv @ (self._B.T @ self.P(t) + self._S.T)

    def dK(self, t: float) -> np.ndarray:
        """(m, n) time derivative dK/dt [1/s] = R^-1 B^T dP/dt, dP/dt from the Riccati equation."""
        dP = self._riccati(t, self.P(t).ravel()).reshape(self._n, self._n)
        return self._Rinv @ self._B.T @ (0.5 * (dP + dP.T))

    def __call__(self, t, x):
        return self.problem.saturate(self.u_d - (np.asarray(x, float) - self.x_target) @ self.K(float(t)).T)



def hermite(t: float, a: float, b: float, Ka, Kb, dKa, dKb):
    """The cubic Hermite interpolant on [a, b] of values Ka, Kb and slopes dKa, dKb, at t."""
    h = b - a
    s = (t - a) / h
    s2, s3 = s * s, s * s * s
    return ((2 * s3 - 3 * s2 + 1) * Ka + (s3 - 2 * s2 + s) * h * dKa + (3 * s2 - 2 * s3) * Kb
            + (s3 - s2) * h * dKb)


def gain_table(problem, tol: float = 1e-4, start: int = 17, max_points: int = 4097,
               rtol: float = 1e-10, slopes: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The finite-horizon LQR gain of :class:`LQRController` tabulated for cubic Hermite
    interpolation (values and exact slopes at the knots, so the interpolant is C1 in t).

    Returns ``(t, K, dK)``: increasing knots t (G,) on [0, T] [s] (t[0] = 0, t[-1] = T), K
    (G, m, n) and dK/dt (G, m, n) [1/s], with u = u_d - K(t) (x - x_target) the LQR law (the
    quadratic approximation of L and M at the target, as :func:`linearise`).  The knots start
    uniform (``start`` of them) and every interval whose midpoint is off the interpolant by more
    than ``tol`` x max |K| is halved, until none is or there are ``max_points`` knots: the gain
    of a large terminal weight has a boundary layer before T, much shorter than T.  The cubic's
    error falls like the fourth power of the spacing against the second for linear
    interpolation, so it needs far fewer knots at the same ``tol``.  ``slopes=False``: the table for
    linear interpolation instead (dK None; the form of checkpoints written before, kept for
    comparisons).  Used by :class:`learner.model.policy.Policy`'s ``"lqr-residual"`` head."""
    if not (int(start) >= 2 and int(max_points) >= int(start)):
        raise ValueError(f"gain table needs 2 <= start <= max_points, got {start}, {max_points}")
    ctrl = LQRController(problem, t0=0.0, rtol=rtol)
    T = float(problem.T)
    ts = list(np.linspace(0.0, T, int(start)))
    Ks = [ctrl.K(float(t)) for t in ts]
    dKs = [ctrl.dK(float(t)) for t in ts]
    scale = max(float(np.abs(np.stack(Ks)).max()), 1e-300)
    while len(ts) < max_points:
        new_t, new_K, new_dK, split = [ts[0]], [Ks[0]], [dKs[0]], False
        for a, b, Ka, Kb, dKa, dKb in zip(ts[:-1], ts[1:], Ks[:-1], Ks[1:], dKs[:-1], dKs[1:]):
            if len(ts) + split < max_points:
                mid = 0.5 * (a + b)
                Km = ctrl.K(mid)
                Ki = hermite(mid, a, b, Ka, Kb, dKa, dKb) if slopes else 0.5 * (Ka + Kb)
                if mid > a and mid < b and np.abs(Km - Ki).max() > tol * scale:
                    new_t.append(mid)
                    new_K.append(Km)
                    new_dK.append(ctrl.dK(mid))
                    split += 1
            new_t.append(b)
            new_K.append(Kb)
            new_dK.append(dKb)
        ts, Ks, dKs = new_t, new_K, new_dK
        if not split:
            break
    return np.asarray(ts), np.stack(Ks), np.stack(dKs) if slopes else None
