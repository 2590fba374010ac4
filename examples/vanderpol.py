"""Van der Pol oscillator with a tight control bound (active on much of the optimal paths)."""
from __future__ import annotations

import numpy as np

from factory.problems import Problem


class VanDerPol(Problem):
    """x = (x1, x2), u = (u1) with |u1| <= u_max:

        x1' = x2,   x2' = -x1 + mu (1 - x1^2) x2 + u1

    mu = 1: the origin is an unstable focus (eigenvalues (1 +- i sqrt 3) / 2) inside a stable
    limit cycle of amplitude about 2. L = x1^2 + x2^2 + 0.1 u1^2;  M = 5 (x1^2 + x2^2).
    Initial states in [-2.5, 2.5]^2; T = 6 s. With u_max = 1 the optimal control saturates on a
    large part of most trajectories from the box.
    """

    name = "vanderpol"
    n, m = 2, 1
    state_names = ("x1", "x2")
    control_names = ("u1",)
    state_units = ("-", "-")
    control_units = ("-",)

    def __init__(self, T: float = 6.0, mu: float = 1.0, u_max: float = 1.0):
        self.T, self.mu, self.u_max = float(T), float(mu), float(u_max)
        self.x0_lb, self.x0_ub = np.full(2, -2.5), np.full(2, 2.5)
        self.u_d = np.zeros(1)
        self.u_lb, self.u_ub = np.array([-self.u_max]), np.array([self.u_max])

    def params(self) -> dict:
        return {"T": self.T, "mu": self.mu, "u_max": self.u_max}

    def _f(self, x, u, ops):
        x1, x2 = x
        return [x2, -x1 + self.mu * (1.0 - x1 * x1) * x2 + u[0]]

    def _L(self, x, u, ops):
        return x[0] * x[0] + x[1] * x[1] + 0.1 * u[0] * u[0]

    def _M(self, x, ops):
        return 5.0 * (x[0] * x[0] + x[1] * x[1])
