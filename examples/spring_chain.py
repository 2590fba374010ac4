"""Four masses on nonlinear springs: n = 8, m = 2, fast oscillations over a short horizon."""
from __future__ import annotations

import numpy as np

from factory.problems import Problem


class SpringChain(Problem):
    """x = (q1..q4 [m] displacements, v1..v4 [m/s]), u = (F1 on mass 1, F4 on mass 4) [N].

    Unit masses in a row, the first tied to a wall: spring i joins mass i-1 (the wall for i = 1)
    and mass i with force k d + k3 d^3 for an extension d; damping c on every velocity.

        q_i' = v_i,   v_i' = s_{i+1} - s_i - c v_i + (F1 if i = 1) + (F4 if i = 4)

    with s_i the force of spring i (s_5 = 0). k = 10, k3 = 5, c = 0.1: periods of about 1-4 s,
    T = 3 s. L = |q|^2 + 0.1 |v|^2 + 0.1 |u|^2;  M = 10 (|q|^2 + |v|^2). Initial states in [-1, 1]^8.
    """

    name = "spring_chain"
    n, m = 8, 2
    state_names = ("q1", "q2", "q3", "q4", "v1", "v2", "v3", "v4")
    control_names = ("F1", "F4")
    state_units = ("m",) * 4 + ("m/s",) * 4
    control_units = ("N", "N")

    def __init__(self, T: float = 3.0, k: float = 10.0, k3: float = 5.0, c: float = 0.1):
        self.T, self.k, self.k3, self.c = float(T), float(k), float(k3), float(c)
        self.x0_lb, self.x0_ub = -np.ones(8), np.ones(8)
        self.u_d = np.zeros(2)

    def params(self) -> dict:
        return {"T": self.T, "k": self.k, "k3": self.k3, "c": self.c}

    def _f(self, x, u, ops):
        q, v = x[:4], x[4:]
        ext = [q[0]] + [q[i] - q[i - 1] for i in range(1, 4)]
        s = [self.k * d + self.k3 * d * d * d for d in ext] + [0.0]
        acc = [s[i + 1] - s[i] - self.c * v[i] for i in range(4)]
        acc[0] = acc[0] + u[0]
        acc[3] = acc[3] + u[1]
        return list(v) + acc

    def _L(self, x, u, ops):
        q, v = x[:4], x[4:]
        return (sum(qi * qi for qi in q) + 0.1 * sum(vi * vi for vi in v)
                + 0.1 * (u[0] * u[0] + u[1] * u[1]))

    def _M(self, x, ops):
        return 10.0 * sum(xi * xi for xi in x)
