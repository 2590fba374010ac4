"""A double integrator whose control is nearly free: bang-bang arcs with steep switches."""
from __future__ import annotations

import numpy as np

from factory.problems import Problem


class BangBang(Problem):
    """x = (p [m], v [m/s]), u = (a [m/s^2]) with |a| <= 1:  p' = v,  v' = a.

    L = p^2 + eps a^2 with eps = 1e-4 and M = 10 (p^2 + v^2), T = 5 s, initial states in
    [-2, 2]^2.  With so small a control weight the optimal control rides its bound over whole
    sub-intervals (full acceleration, then full braking) and switches between them within a time
    of the order of sqrt(eps): a uniform mesh fine enough for the switches is wasted on the arcs.
    """

    name = "bangbang"
    n, m = 2, 1
    state_names = ("p", "v")
    control_names = ("a",)
    state_units = ("m", "m/s")
    control_units = ("m/s^2",)

    def __init__(self, T: float = 5.0, eps: float = 1e-4):
        self.T, self.eps = float(T), float(eps)
        self.x0_lb, self.x0_ub = np.full(2, -2.0), np.full(2, 2.0)
        self.u_d = np.zeros(1)
        self.u_lb, self.u_ub = np.array([-1.0]), np.array([1.0])

    def params(self) -> dict:
        return {"T": self.T, "eps": self.eps}

    def _f(self, x, u, ops):
        return [x[1], u[0]]

    def _L(self, x, u, ops):
        return x[0] * x[0] + self.eps * u[0] * u[0]

    def _M(self, x, ops):
        return 10.0 * (x[0] * x[0] + x[1] * x[1])
