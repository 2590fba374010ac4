"""A point mass steered to the origin around a round obstacle: a state constraint that is active
on part of the optimal path from most of the box, and states inside the obstacle (infeasible)."""
from __future__ import annotations

import numpy as np

from factory.problems import Problem


class Obstacle(Problem):
    """x = (px, py [m], vx, vy [m/s]), u = (ax, ay [m/s^2]), |a_i| <= 2:  p' = v,  v' = a.

    The target is the origin at rest; a disc of radius r = 0.5 m centred at (-1, 0) m lies
    between it and the box of initial states (px in [-2.5, -1.8], py in [-0.4, 0.4], at rest):
    the path constraint  r^2 - (px + 1)^2 - py^2 <= 0 [m^2]  is active on part of the optimal
    path from most of the box.  A speed limit |vx| <= 2 m/s (a state bound, ``x_ub`` /
    ``x_lb``) adds a second kind.  L = |p|^2 + 0.1 |v|^2 + 0.05 |a|^2;  M = 10 (|p|^2 + |v|^2);
    T = 4 s.  Initial states inside the disc have no feasible trajectory.
    """

    name = "obstacle"
    n, m = 4, 2
    state_names = ("px", "py", "vx", "vy")
    control_names = ("ax", "ay")
    state_units = ("m", "m", "m/s", "m/s")
    control_units = ("m/s^2", "m/s^2")
    constraint_names = ("outside the disc",)
    constraint_units = ("m^2",)
    centre, radius = (-1.0, 0.0), 0.5

    def __init__(self, T: float = 4.0, a_max: float = 2.0, v_max: float = 2.0):
        self.T, self.a_max, self.v_max = float(T), float(a_max), float(v_max)
        self.x0_lb = np.array([-2.5, -0.4, 0.0, 0.0])
        self.x0_ub = np.array([-1.8, 0.4, 0.0, 0.0])
        self.u_d = np.zeros(2)
        self.u_lb, self.u_ub = np.full(2, -self.a_max), np.full(2, self.a_max)
        self.x_lb = np.array([-np.inf, -np.inf, -self.v_max, -np.inf])
        self.x_ub = np.array([np.inf, np.inf, self.v_max, np.inf])

    def params(self) -> dict:
        return {"T": self.T, "a_max": self.a_max, "v_max": self.v_max}

    def _f(self, x, u, ops):
        return [x[2], x[3], u[0], u[1]]

    def _L(self, x, u, ops):
        return (x[0] * x[0] + x[1] * x[1] + 0.1 * (x[2] * x[2] + x[3] * x[3])
                + 0.05 * (u[0] * u[0] + u[1] * u[1]))

    def _M(self, x, ops):
        return 10.0 * (x[0] * x[0] + x[1] * x[1] + x[2] * x[2] + x[3] * x[3])

    def _g(self, x, u, ops):
        dx, dy = x[0] - self.centre[0], x[1] - self.centre[1]
        return [self.radius * self.radius - dx * dx - dy * dy]
