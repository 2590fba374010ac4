"""Linear-quadratic toy problem with an exact Riccati solution (for tests)."""
from __future__ import annotations

import numpy as np

from factory.problems.base import Problem

A_DEFAULT = [[0.0, 1.0], [-1.0, -0.2]]
B_DEFAULT = [[0.0], [1.0]]


class LinearQuadratic(Problem):
    """x' = A x + B u,  L = x^T Q x + u^T R u,  M = x^T Qf x  (a damped oscillator by default).

    The optimal cost-to-go is V(t, x) = x^T P(t) x with P from the Riccati equation, solved
    in closed form through the matrix exponential of the Hamiltonian matrix; the costate is
    lambda = dV/dx = 2 P(t) x and the optimal feedback is u = -R^-1 B^T P(t) x.
    """

    name = "lq"
    state_units = ("1", "1")
    control_units = ("1",)

    def __init__(self, T: float = 3.0, A=A_DEFAULT, B=B_DEFAULT, Q=None, R=None, Qf=None):
        if not T > 0:
            raise ValueError(f"T must be > 0, got {T}")
        self.A, self.B = np.asarray(A, float), np.asarray(B, float)
        self.n, self.m = self.B.shape
        self.Q = np.eye(self.n) if Q is None else np.asarray(Q, float)
        self.R = 0.5 * np.eye(self.m) if R is None else np.asarray(R, float)
        self.Qf = 2.0 * np.eye(self.n) if Qf is None else np.asarray(Qf, float)
        self.T = float(T)
        self.x0_ub = np.full(self.n, 1.0)
        self.x0_lb = -self.x0_ub
        self.u_d = np.zeros(self.m)
        self.state_names = tuple(f"x{i + 1}" for i in range(self.n))
        self.control_names = tuple(f"u{i + 1}" for i in range(self.m))

    def params(self) -> dict:
        return {"T": self.T, "A": self.A.tolist(), "B": self.B.tolist(), "Q": self.Q.tolist(),
                "R": self.R.tolist(), "Qf": self.Qf.tolist()}

    def _f(self, x, u, ops):
        A, B = self.A.tolist(), self.B.tolist()
        return [sum(A[i][j] * x[j] for j in range(self.n)) + sum(B[i][k] * u[k] for k in range(self.m))
                for i in range(self.n)]

    @staticmethod
    def _form(v, W):
        W = W.tolist()
        return sum(W[i][j] * v[i] * v[j] for i in range(len(v)) for j in range(len(v)) if W[i][j] != 0)

    def _L(self, x, u, ops):
        return self._form(x, self.Q) + self._form(u, self.R)

    def _M(self, x, ops):
        return self._form(x, self.Qf)

    # ---- exact solution -----------------------------------------------------------------
    def riccati(self, t: float) -> np.ndarray:
        """P(t), (n, n): V(t, x) = x^T P(t) x."""
        from scipy.linalg import expm  # lazy: keeps worker start-up light

        n = self.n
        Rinv = np.linalg.inv(self.R)
        Ham = np.block([[self.A, -self.B @ Rinv @ self.B.T], [-self.Q, -self.A.T]])
        XY = expm(Ham * (t - self.T)) @ np.vstack([np.eye(n), self.Qf])
        P = XY[n:] @ np.linalg.inv(XY[:n])
        return 0.5 * (P + P.T)

    def gain(self, t: float) -> np.ndarray:
        """K(t), (m, n): optimal feedback u = -K(t) x."""
        return np.linalg.solve(self.R, self.B.T @ self.riccati(t))

    def optimal_cost(self, x0, t0: float = 0.0) -> float:
        x0 = np.asarray(x0, float)
        return float(x0 @ self.riccati(t0) @ x0)
