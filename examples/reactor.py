"""Exothermic CSTR at its unstable steady state: stiff, badly scaled states, a runaway corner."""
from __future__ import annotations

import math

import numpy as np

from factory.problems import Problem


class Reactor(Problem):
    """x = (c [mol/L], theta [K]): deviations of the concentration and the temperature from the
    open-loop unstable steady state (C_A = 1 / (1 + k(350 K)) mol/L, 350 K); u = (v [K]): the
    coolant temperature minus 300 K, |v| <= 25 K.  Time in minutes.

    A first-order exothermic reaction A -> B in a cooled continuous stirred tank (the textbook
    CSTR: q/V = 1 /min, C_Af = 1 mol/L, T_f = 350 K, k(T) = 7.2e10 exp(-8750 K / T) /min,
    -dH / (rho C_p) = 209.2 K L/mol, UA / (V rho C_p) = 2.092 /min):

        C_A' = (C_Af - C_A) - k(T) C_A
        T'   = (T_f - T) + 209.2 k(T) C_A + 2.092 (T_c - T)

    The states differ in scale by about 100 (|c| <= 0.15 mol/L, |theta| <= 12 K); from the hot,
    concentrated corner the reaction ignites and the temperature runs away faster than the
    bounded coolant can follow (a steep transient, then burn-out).
    L = (c / 0.1)^2 + (theta / 10)^2 + 0.1 (v / 25)^2;  M = 10 ((c / 0.1)^2 + (theta / 10)^2);
    T = 10 min.  u_d: the coolant temperature that holds the steady state.
    """

    name = "reactor"
    n, m = 2, 1
    time_unit = "min"
    state_names = ("c", "theta")
    control_names = ("v",)
    state_units = ("mol/L", "K")
    control_units = ("K",)
    k0, E_R, gain, ua, T_s = 7.2e10, 8750.0, 209.2, 2.092, 350.0

    def __init__(self, T: float = 10.0, v_max: float = 25.0):
        self.T, self.v_max = float(T), float(v_max)
        self.x0_lb, self.x0_ub = np.array([-0.15, -12.0]), np.array([0.15, 12.0])
        k = self.k0 * math.exp(-self.E_R / self.T_s)
        self.c_s = 1.0 / (1.0 + k)
        # the steady state's energy balance: 0 = 209.2 k c_s + 2.092 (T_c - 350)
        self.u_d = np.array([self.T_s - self.gain * k * self.c_s / self.ua - 300.0])
        self.u_lb, self.u_ub = np.array([-self.v_max]), np.array([self.v_max])

    def params(self) -> dict:
        return {"T": self.T, "v_max": self.v_max}

    def _f(self, x, u, ops):
        ca, temp = self.c_s + x[0], self.T_s + x[1]
        r = self.k0 * ops.exp(-self.E_R / temp) * ca
        return [(1.0 - ca) - r, (350.0 - temp) + self.gain * r + self.ua * (300.0 + u[0] - temp)]

    def _L(self, x, u, ops):
        a, b, v = x[0] / 0.1, x[1] / 10.0, (u[0] - self.u_d[0]) / 25.0
        return a * a + b * b + 0.1 * v * v

    def _M(self, x, ops):
        a, b = x[0] / 0.1, x[1] / 10.0
        return 10.0 * (a * a + b * b)
