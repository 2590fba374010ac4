"""Two-link arm held against gravity: m = 2, a nonzero holding torque, torque bounds."""
from __future__ import annotations

import math

import numpy as np

from factory.problems import Problem


class TwoLinkArm(Problem):
    """x = (e1, e2 [rad], w1, w2 [rad/s]), u = (tau1, tau2 [N m]) with bounds.

    Two links of length 1 m with 1 kg point masses at their ends, in a vertical plane; q1 is the
    shoulder angle from the horizontal, q2 the elbow angle, both measured from the target pose
    q* = (pi/6, pi/6): q = q* + e.  With M(q) the mass matrix, c(q, w) the Coriolis terms and
    G(q) the gravity torques (g = 9.81 m/s^2):

        e' = w,   M(q) w' = tau - c(q, w) - G(q)

    The target is held by tau = G(q*) = u_d (about (21.9, 4.9) N m), so u_d is nonzero.
    L = |e|^2 + 0.1 |w|^2 + 0.01 |tau - u_d|^2;  M = 10 (|e|^2 + |w|^2).  Initial states:
    |e| <= 0.5 rad, |w| <= 1 rad/s; T = 3 s; |tau1| <= 30 and |tau2| <= 10 N m (one or both bounds are
    active early on the trajectories from most corners of the box).
    """

    name = "two_link_arm"
    n, m = 4, 2
    state_names = ("e1", "e2", "w1", "w2")
    control_names = ("tau1", "tau2")
    state_units = ("rad", "rad", "rad/s", "rad/s")
    control_units = ("N m", "N m")
    g = 9.81
    q_star = (math.pi / 6, math.pi / 6)

    def __init__(self, T: float = 3.0, tau1_max: float = 30.0, tau2_max: float = 10.0):
        self.T, self.tau1_max, self.tau2_max = float(T), float(tau1_max), float(tau2_max)
        self.x0_lb = np.array([-0.5, -0.5, -1.0, -1.0])
        self.x0_ub = -self.x0_lb
        a, b = self.q_star
        self.u_d = np.array([2 * self.g * math.cos(a) + self.g * math.cos(a + b), self.g * math.cos(a + b)])
        self.u_lb = np.array([-self.tau1_max, -self.tau2_max])
        self.u_ub = -self.u_lb

    def params(self) -> dict:
        return {"T": self.T, "tau1_max": self.tau1_max, "tau2_max": self.tau2_max}

    def _f(self, x, u, ops):
        e1, e2, w1, w2 = x
        q1, q2 = self.q_star[0] + e1, self.q_star[1] + e2
        c2, s2 = ops.cos(q2), ops.sin(q2)
        m11, m12, m22 = 3.0 + 2.0 * c2, 1.0 + c2, 1.0
        r1 = u[0] + s2 * (2.0 * w1 * w2 + w2 * w2) - 2.0 * self.g * ops.cos(q1) - self.g * ops.cos(q1 + q2)
        r2 = u[1] - s2 * w1 * w1 - self.g * ops.cos(q1 + q2)
        det = m11 * m22 - m12 * m12  # = 2 - cos^2 q2 >= 1
        return [w1, w2, (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det]

    def _L(self, x, u, ops):
        d1, d2 = u[0] - self.u_d[0], u[1] - self.u_d[1]
        return (x[0] * x[0] + x[1] * x[1] + 0.1 * (x[2] * x[2] + x[3] * x[3])
                + 0.01 * (d1 * d1 + d2 * d2))

    def _M(self, x, ops):
        return 10.0 * (x[0] * x[0] + x[1] * x[1] + x[2] * x[2] + x[3] * x[3])


class ArmInOtherUnits(TwoLinkArm):
    """:class:`TwoLinkArm` written in other units: angles in mrad, rates in krad/s (x = D x_arm,
    D = (1e3, 1e3, 1e-3, 1e-3)), so that its states are 1e6 apart in scale: |e| <= 500 mrad,
    |w| <= 1e-3 krad/s.  The same optimal control problem: the same J from x0 and D x0."""

    name = "arm_other_units"
    state_units = ("mrad", "mrad", "krad/s", "krad/s")
    D = (1e3, 1e3, 1e-3, 1e-3)

    def __init__(self, T: float = 3.0, tau1_max: float = 30.0, tau2_max: float = 10.0):
        super().__init__(T, tau1_max, tau2_max)
        self.x0_lb, self.x0_ub = self.x0_lb * np.array(self.D), self.x0_ub * np.array(self.D)

    def _arm(self, x):  # states in the arm's own units
        return [x[i] / self.D[i] for i in range(4)]

    def _f(self, x, u, ops):
        return [self.D[i] * fi for i, fi in enumerate(super()._f(self._arm(x), u, ops))]

    def _L(self, x, u, ops):
        return super()._L(self._arm(x), u, ops)

    def _M(self, x, ops):
        return super()._M(self._arm(x), ops)
