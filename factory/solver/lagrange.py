"""The one Lagrange basis of the collocation polynomials (values, derivatives, integrals).

A basis on nodes tau_0..tau_p of [0, 1] (the interval's normalised time s) has the
polynomials l_r(s) = prod_{q != r} (s - tau_q) / (tau_r - tau_q), l_r(tau_q) = delta_rq.  The
collocation uses two: the state basis on (0, tau_1..tau_d) and the control basis on the d
collocation points tau_1..tau_d (:func:`collocation_nodes`).
"""
from __future__ import annotations

import casadi as ca
import numpy as np


def collocation_nodes(degree: int, scheme: str) -> np.ndarray:
    """(degree + 1,) nodes of one interval: 0 then the ``scheme``'s collocation points in (0, 1]."""
    return np.array([0.0] + list(ca.collocation_points(degree, scheme)))


class LagrangeBasis:
    """The Lagrange polynomials on ``nodes`` (p,) in [0, 1].

    ``at(s)`` works on numpy arrays (s (K,) -> (K, p)) and on CasADi symbols (-> list of p
    expressions), so the same basis drives the NLP, the re-simulation and the outputs.
    """

    def __init__(self, nodes):
        self.nodes = np.asarray(nodes, float)
        p = len(self.nodes)
        self.polys = []
        for r in range(p):
            poly = np.poly1d([1.0])
            for q in range(p):
                if q != r:
                    poly *= np.poly1d([1.0, -self.nodes[q]]) / (self.nodes[r] - self.nodes[q])
            self.polys.append(poly)

    def __len__(self) -> int:
        return len(self.nodes)

    def at(self, s):
        """Basis values at s: numpy (K,) -> (K, p); a CasADi scalar -> list of p expressions."""
        tau, p = self.nodes, len(self.nodes)
        symbolic = isinstance(s, (ca.SX, ca.MX))
        s = s if symbolic else np.asarray(s, float)
        out = []
        for r in range(p):
            b = 1 if symbolic else np.ones_like(s)
            for q in range(p):
                if q != r:
                    b = b * (s - tau[q]) / (tau[r] - tau[q])
            out.append(b)
        return out if symbolic else np.stack(out, axis=-1)

    def derivatives(self, s) -> np.ndarray:
        """D[r, j] = l_r'(s_j): (p, len(s))."""
        return np.array([[np.polyder(poly)(sj) for sj in np.atleast_1d(s)] for poly in self.polys])

    def values(self, s) -> np.ndarray:
        """Basis values by the monomial form (Horner): numpy (K,) -> (K, p)."""
        s = np.atleast_1d(np.asarray(s, float))
        return np.stack([poly(s) for poly in self.polys], axis=-1)

    def integrals(self, s) -> np.ndarray:
        """I[r, j] = int_0^{s_j} l_r: (p, len(s)); at s = 1 the quadrature weights."""
        return np.array([[np.polyint(poly)(sj) for sj in np.atleast_1d(s)] for poly in self.polys])

    def coefficients(self) -> np.ndarray:
        """c[k, r]: coefficient of s^k in l_r, (p, p) (monomial form, for a numpy integrator)."""
        p = len(self.polys)
        return np.array([[b.coeffs[::-1][k] if k < len(b.coeffs) else 0.0 for b in self.polys] for k in range(p)])
