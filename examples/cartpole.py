"""Inverted pendulum on a cart (theta = 0 upright): open-loop unstable, force-bounded."""
from __future__ import annotations

import numpy as np

from factory.problems import Problem


class CartPole(Problem):
    """x = (p [m], v [m/s], theta [rad] from upright, omega [rad/s]), u = (F [N]), |F| <= u_max.

    With cart mass M_c, pole mass m_p and pole length l (point mass at its end):

        p'' = (F - m_p sin(th) (l om^2 - g cos(th))) / (M_c + m_p sin^2(th))
        th'' = (F cos(th) - m_p l om^2 sin(th) cos(th) + (M_c + m_p) g sin(th)) / (l (M_c + m_p sin^2(th)))

    The upright equilibrium is unstable with rate sqrt((M_c + m_p) g / (l M_c)) = 4.6 /s.
    L = p^2 + 0.1 v^2 + 10 th^2 + 0.1 om^2 + 0.01 F^2;  M = 10 (p^2 + v^2 + 10 th^2 + om^2).
    Initial states: |p|, |v|, |omega| <= 1, |theta| <= 0.6.
    """

    name = "cartpole"
    n, m = 4, 1
    state_names = ("p", "v", "theta", "omega")
    control_names = ("F",)
    state_units = ("m", "m/s", "rad", "rad/s")
    control_units = ("N",)
    g, M_c, m_p, l = 9.81, 1.0, 0.1, 0.5

    def __init__(self, T: float = 5.0, u_max: float = 15.0):
        self.T, self.u_max = float(T), float(u_max)
        self.x0_lb = np.array([-1.0, -1.0, -0.6, -1.0])
        self.x0_ub = -self.x0_lb
        self.u_d = np.zeros(1)
        self.u_lb, self.u_ub = np.array([-self.u_max]), np.array([self.u_max])

    def params(self) -> dict:
        return {"T": self.T, "u_max": self.u_max}

    def _f(self, x, u, ops):
        p, v, th, om = x
        F = u[0]
        s, c = ops.sin(th), ops.cos(th)
        den = self.M_c + self.m_p * s * s
        acc = (F - self.m_p * s * (self.l * om * om - self.g * c)) / den
        alpha = (F * c - self.m_p * self.l * om * om * s * c + (self.M_c + self.m_p) * self.g * s) / (self.l * den)
        return [v, acc, om, alpha]

    def _L(self, x, u, ops):
        p, v, th, om = x
        return p * p + 0.1 * v * v + 10.0 * th * th + 0.1 * om * om + 0.01 * u[0] * u[0]

    def _M(self, x, ops):
        p, v, th, om = x
        return 10.0 * (p * p + v * v + 10.0 * th * th + om * om)
