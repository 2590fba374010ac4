"""Quadrotor optimal landing (paper appendix B.2): n=12, m=4."""
from __future__ import annotations

import math

import numpy as np

from factory.problems.base import Problem, quadratic

MASS = 2.0  # kg
JX, JY, JZ = 1.2416, 1.2416, 2.4832  # kg m^2
G = 9.81  # m/s^2

# Initial-state boxes (w_b = 0 always): (x, y, z, vx, vy, vz, phi, theta, psi) half-ranges / ranges.
DOMAINS = {
    "large": dict(xy=40.0, z=(20.0, 40.0), v=1.0, tilt=math.pi / 4, yaw=math.pi, T=16.0),
    "small": dict(xy=8.0, z=(4.0, 8.0), v=0.2, tilt=math.pi / 20, yaw=math.pi / 5, T=16.0),
}


class Quadrotor(Problem):
    """x = (p [m] earth frame, v_b [m/s] body frame, eta = (phi, theta, psi) [rad], w_b [rad/s]).

    p' = R(eta)^T v_b;  v_b' = -w_b x v_b - R(eta) g + A u / m;  eta' = K(eta) w_b;
    w_b' = -J^-1 (w_b x J w_b) + J^-1 B u,   u = (total thrust [N], tau1, tau2, tau3 [N m]).
    L = |u - u_d|^2 with u_d = (m g, 0, 0, 0);  M = 5|p|^2 + 10|v|^2 + 25|eta|^2 + 50|w|^2.
    """

    name = "quadrotor"
    n, m = 12, 4
    state_names = ("x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "wx", "wy", "wz")
    control_names = ("thrust", "tau1", "tau2", "tau3")
    state_units = ("m", "m", "m", "m/s", "m/s", "m/s", "rad", "rad", "rad", "rad/s", "rad/s", "rad/s")
    control_units = ("N", "N m", "N m", "N m")

    def __init__(self, domain: str = "large", T: float | None = None,
                 terminal_weights=(5.0, 10.0, 25.0, 50.0), u_lb=None, u_ub=None):
        if domain not in DOMAINS:
            raise ValueError(f"unknown quadrotor domain {domain!r} (choose {', '.join(DOMAINS)})")
        d = DOMAINS[domain]
        T = d["T"] if T is None else float(T)
        if not T > 0:
            raise ValueError(f"T must be > 0, got {T}")
        self.domain, self.T = domain, T
        self.terminal_weights = tuple(float(w) for w in terminal_weights)
        self.x0_lb = np.array([-d["xy"], -d["xy"], d["z"][0], -d["v"], -d["v"], -d["v"],
                               -d["tilt"], -d["tilt"], -d["yaw"], 0, 0, 0], dtype=float)
        self.x0_ub = np.array([d["xy"], d["xy"], d["z"][1], d["v"], d["v"], d["v"],
                               d["tilt"], d["tilt"], d["yaw"], 0, 0, 0], dtype=float)
        self.u_d = np.array([MASS * G, 0.0, 0.0, 0.0])
        self.u_lb = None if u_lb is None else np.asarray(u_lb, dtype=float)
        self.u_ub = None if u_ub is None else np.asarray(u_ub, dtype=float)

    def defaults(self, section: str) -> dict:
        """The paper's settings (appendix C, "Experimental Settings"); h: the collocation interval length [s]."""
        small = self.domain == "small"
        table = {
            "solver": {"h": 0.5},
            "sl": {"epochs": 1000, "lr": 1e-3, "batch": 4096} if small else {"epochs": 2000, "lr": 1e-2, "batch": 4096},
            "sl_adaptive": ({"epochs": 1000, "lr": 1e-3, "batch": 4096} if small
                            else {"epochs": 2000, "lr": 5e-3, "batch": 4096}),
            "do": {"iters": 3000, "batch": 2048, "lr": 1e-2, "method": "rk23"},
            "finetune": {"method": "rk23"},
        }
        return dict(table.get(section, {}))

    def params(self) -> dict:
        return {"domain": self.domain, "T": self.T, "terminal_weights": list(self.terminal_weights),
                "u_lb": None if self.u_lb is None else self.u_lb.tolist(),
                "u_ub": None if self.u_ub is None else self.u_ub.tolist()}

    def _f(self, x, u, ops):
        px, py, pz, vx, vy, vz, phi, th, psi, wx, wy, wz = x
        sf, cf, st, ct, ss, cs = ops.sin(phi), ops.cos(phi), ops.sin(th), ops.cos(th), ops.sin(psi), ops.cos(psi)
        R = [[ct * cs, ct * ss, -st],
             [st * cs * sf - ss * cf, st * ss * sf + cs * cf, ct * sf],
             [st * cs * cf + ss * sf, st * ss * cf - cs * sf, ct * cf]]
        v = (vx, vy, vz)
        dp = [R[0][i] * v[0] + R[1][i] * v[1] + R[2][i] * v[2] for i in range(3)]  # R^T v
        # -w x v - R g + A u / m
        dv = [-(wy * vz - wz * vy) - R[0][2] * G,
              -(wz * vx - wx * vz) - R[1][2] * G,
              -(wx * vy - wy * vx) - R[2][2] * G + u[0] / MASS]
        tt = st / ct
        deta = [wx + sf * tt * wy + cf * tt * wz, cf * wy - sf * wz, (sf * wy + cf * wz) / ct]
        # -J^-1 (w x J w) + J^-1 tau
        dw = [(-(wy * JZ * wz - wz * JY * wy) + u[1]) / JX,
              (-(wz * JX * wx - wx * JZ * wz) + u[2]) / JY,
              (-(wx * JY * wy - wy * JX * wx) + u[3]) / JZ]
        return dp + dv + deta + dw

    def _L(self, x, u, ops):
        du = [u[i] - float(self.u_d[i]) for i in range(4)]
        return quadratic(ops, du, 1.0)

    def _M(self, x, ops):
        qp, qv, qe, qw = self.terminal_weights
        return (quadratic(ops, x[0:3], qp) + quadratic(ops, x[3:6], qv)
                + quadratic(ops, x[6:9], qe) + quadratic(ops, x[9:12], qw))
