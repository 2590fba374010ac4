"""Satellite attitude control (paper appendix B.1): n=6, m=3, T=20."""
from __future__ import annotations

import math

import numpy as np

from factory.problems.base import Problem, quadratic

# B u: torque from three momentum wheels; J: inertia; h: angular momentum of the rigid body.
B = np.array([[1.0, 1 / 20, 1 / 10], [1 / 15, 1.0, 1 / 10], [1 / 10, 1 / 15, 1.0]])
J = np.array([2.0, 3.0, 4.0])
H = np.array([1.0, 1.0, 1.0])
# plain Python floats in the expressions: numpy scalars would force dtype casts on torch tensors
_B = B.tolist()
_J = J.tolist()


class Satellite(Problem):
    """x = (phi, theta, psi, w1, w2, w3): Euler angles [rad] and body rates [rad/s].

    v' = E(v) w,  J w' = S(w) R(v) h + B u;  L = W1|v|^2 + W2|w|^2 + W3|u|^2,
    M = W4|v(T)|^2 + W5|w(T)|^2 with W = (1/2, 5, 1/4, 1/2, 1/2).
    """

    name = "satellite"
    n, m = 6, 3
    state_names = ("phi", "theta", "psi", "w1", "w2", "w3")
    control_names = ("u1", "u2", "u3")
    state_units = ("rad", "rad", "rad", "rad/s", "rad/s", "rad/s")
    control_units = ("N m", "N m", "N m")

    def __init__(self, T: float = 20.0, weights=(0.5, 5.0, 0.25, 0.5, 0.5), u_max: float | None = None):
        if not T > 0:
            raise ValueError(f"T must be > 0, got {T}")
        self.T = float(T)
        self.weights = tuple(float(w) for w in weights)
        a, w = math.pi / 3, math.pi / 4
        self.x0_ub = np.array([a, a, a, w, w, w])
        self.x0_lb = -self.x0_ub
        self.u_d = np.zeros(3)
        self.u_max = u_max
        if u_max is not None:
            self.u_ub = np.full(3, float(u_max))
            self.u_lb = -self.u_ub

    # The paper's settings (appendix C, "Experimental Settings"); h: the collocation interval length [s].
    _DEFAULTS = {
        "solver": {"h": 0.5},
        "sl": {"epochs": 100, "lr": 1e-2, "batch": 1024},
        "sl_adaptive": {"epochs": 100, "lr": 1e-2, "batch": 1024},
        "do": {"iters": 2000, "batch": 1024, "lr": 1e-2, "method": "rk45"},
        "finetune": {"method": "rk45"},
    }

    def defaults(self, section: str) -> dict:
        return dict(self._DEFAULTS.get(section, {}))

    def params(self) -> dict:
        return {"T": self.T, "weights": list(self.weights), "u_max": self.u_max}

    def _f(self, x, u, ops):
        phi, th, psi, w1, w2, w3 = x
        sf, cf, st, ct, ss, cs = ops.sin(phi), ops.cos(phi), ops.sin(th), ops.cos(th), ops.sin(psi), ops.cos(psi)
        tt = st / ct
        # v' = E(v) w
        dphi = w1 + sf * tt * w2 + cf * tt * w3
        dth = cf * w2 - sf * w3
        dpsi = (sf * w2 + cf * w3) / ct
        # r = R(v) h (h = (1,1,1): row sums of R)
        r1 = ct * cs + ct * ss - st
        r2 = (sf * st * cs - cf * ss) + (sf * st * ss + cf * cs) + ct * sf
        r3 = (cf * st * cs + sf * ss) + (cf * st * ss - sf * cs) + ct * cf
        # S(w) r
        s1 = w3 * r2 - w2 * r3
        s2 = -w3 * r1 + w1 * r3
        s3 = w2 * r1 - w1 * r2
        tq = [_B[i][0] * u[0] + _B[i][1] * u[1] + _B[i][2] * u[2] for i in range(3)]
        return [dphi, dth, dpsi, (s1 + tq[0]) / _J[0], (s2 + tq[1]) / _J[1], (s3 + tq[2]) / _J[2]]

    def _L(self, x, u, ops):
        W1, W2, W3, _, _ = self.weights
        return quadratic(ops, x[:3], W1) + quadratic(ops, x[3:], W2) + quadratic(ops, u, W3)

    def _M(self, x, ops):
        _, _, _, W4, W5 = self.weights
        return quadratic(ops, x[:3], W4) + quadratic(ops, x[3:], W5)
