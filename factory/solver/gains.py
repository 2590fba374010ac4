"""Neighbouring-optimal feedback gains K(t) = du*/dx along an optimal trajectory.

Along an extremal (x*, u*, lambda*) of  min M(x(T)) + int L(x, u) dt,  x' = f(x, u),  with
H = L + lambda^T f and the costate of the stored convention lambda = dV/dx (so H_u = 0 on free
controls; :mod:`factory.solver.collocation`), the second-order (neighbouring-extremal) conditions give
the matrix Riccati equation

    -dP/dt = H_xx + P f_x + f_x^T P - (H_xu + P f_u) H_uu^{-1} (H_ux + f_u^T P),   P(T) = M_xx,

with P = V_xx the Hessian of the optimal cost-to-go, and the feedback gain

    K(t) = -H_uu^{-1} (H_ux + f_u^T P)        (m, n),   u ~ u*(t) + K(t) (x - x*(t)).

For the LQ toy (:mod:`factory.problems.lq`, V = x^T P_lq x) this is P = 2 P_lq, lambda = P x and
K = -R^{-1} B^T P_lq.

Control bounds: a component of u within ``bound_tol`` (relative to the bound width) of a bound
at a sample is saturated there: it is removed from the free set, its gain row is exactly 0, and
the Riccati correction term uses only the free components' block of H_uu (saturated controls are
fixed to first order).  Between two samples with different free sets the switch is placed where
the unconstrained minimiser of H (u - H_uu^{-1} H_u), interpolated linearly, crosses the bound,
and becomes a point of the integration grid.  Right at a junction the gain jumps (to 0 on the
saturated side); finite differences of re-solved problems are ill-posed there.

Numerics: every derivative (f_x, f_u, H_x, H_xx, H_ux, H_uu, M_xx) is built once per problem
with CasADi from the problem's own f, L, M and evaluated on all grid points in one mapped call
(only the structural nonzeros cross over to numpy).  The Riccati equation is integrated in its
linear Hamiltonian form, d/dt [X; Y] = Z(t) [X; Y] with P = Y X^{-1}, backward over every grid
interval by one 4th-order Magnus step, exp of (h/2)(Z1 + Z2) + (sqrt(3) h^2 / 12)[Z2, Z1] with
Z at the two Gauss points (the derivative matrices there from a cubic spline through the grid
points): exact for the LQ problem, and stable however fast the closed loop is.  At output
times between samples, P comes from one more Magnus step from the next grid point and the
derivative matrices from the same spline.  ``generate --gains``
passes the solution's node grid (where lambda is the collocation's own costate estimate) and
asks for the K output times: the stored ``lam`` samples are linearly interpolated between nodes,
so gains computed from a file's samples are less accurate than from the node grid.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.interpolate import CubicSpline
from scipy.linalg.lapack import dgesv

from factory.problems import Problem

__all__ = ["feedback_gains", "free_mask", "DEFAULT_BOUND_TOL"]

#: A control within this fraction of its bound width (or of max(1, |bound|) for a one-sided
#: bound) of a bound is saturated.
DEFAULT_BOUND_TOL = 1e-6


@dataclass(frozen=True)
class _Functions:
    """CasADi functions of one problem (built once per problem key)."""

    n: int
    m: int
    point: ca.Function   # (x, u, lam) -> the unconstrained argmin_u H (one Newton step)
    coef: ca.Function    # (x, u, lam) -> the structural nonzeros of fx, fu, Hxx, Hux, Huu (one column)
    Mxx: ca.Function     # x -> (n, n)
    layout: tuple        # per matrix: (name, shape, row indices, column indices) of its nonzeros
    maps: dict           # mapped versions by (name, count)


_CACHE: dict[str, _Functions] = {}


def _functions(problem: Problem) -> _Functions:
    key = problem.key()
    if key in _CACHE:
        return _CACHE[key]
    n, m = int(problem.n), int(problem.m)
    x, u, lam = ca.SX.sym("x", n), ca.SX.sym("u", m), ca.SX.sym("lam", n)
    f = problem.f(x, u)
    H = problem.L(x, u) + ca.dot(lam, f)
    Hx, Hu = ca.gradient(H, x), ca.gradient(H, u)
    mats = {"fx": ca.jacobian(f, x), "fu": ca.jacobian(f, u), "Hxx": ca.jacobian(Hx, x),
            "Hux": ca.jacobian(Hu, x), "Huu": ca.jacobian(Hu, u)}
    unc = u - ca.solve(mats["Huu"], Hu)  # the unconstrained minimiser of H (exact for H quadratic in u)
    layout, nz = [], []
    for name, e in mats.items():  # only the structural nonzeros cross over to numpy (CasADi -> numpy is slow)
        sp = e.sparsity()
        rows, cols = sp.get_triplet()
        layout.append((name, e.shape, np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64)))
        nz.append(e.nz[:] if e.nnz() else ca.SX(0, 1))
    fns = _Functions(n, m,
                     point=ca.Function("gain_point", [x, u, lam], [unc]),
                     coef=ca.Function("gain_coef", [x, u, lam], [ca.vertcat(*nz)]),
                     Mxx=ca.Function("gain_Mxx", [x], [ca.densify(ca.hessian(problem.M(x), x)[0])]),
                     layout=tuple(layout), maps={})
    _CACHE[key] = fns
    return fns


def _mapped(fns: _Functions, name: str, count: int) -> ca.Function:
    k = (name, count)
    if k not in fns.maps:
        fns.maps[k] = getattr(fns, name).map(count)
    return fns.maps[k]


def _nonzeros(fns: _Functions, z: np.ndarray) -> np.ndarray:
    """The nonzeros of (fx, fu, Hxx, Hux, Huu) at the points z (Q, 2n+m) -> (Q, nnz)."""
    n, m = fns.n, fns.m
    out = _mapped(fns, "coef", len(z))(z[:, :n].T, z[:, n:n + m].T, z[:, n + m:].T)
    return np.asarray(out).T.reshape(len(z), -1)


def _matrices(fns: _Functions, nz: np.ndarray, mask: np.ndarray) -> tuple:
    """From nonzeros (Q, nnz) and free masks (Q, m): fx (Q, n, n), fu (Q, n, m), Hxx (Q, n, n),
    Hux (Q, m, n) and W (Q, m, m), the free block's H_uu^{-1} (zero rows and columns elsewhere)."""
    Q, m = len(nz), fns.m
    mats, pos = {}, 0
    for name, shape, rows, cols in fns.layout:
        a = np.zeros((Q,) + tuple(shape))
        a[:, rows, cols] = nz[:, pos:pos + len(rows)]
        pos += len(rows)
        mats[name] = a
    D = mask[:, :, None] * mask[:, None, :]  # (Q, m, m)
    Hhat = D * mats["Huu"] + np.eye(m) * (1.0 - mask)[:, None, :]
    W = D * np.linalg.inv(Hhat)
    return mats["fx"], mats["fu"], mats["Hxx"], mats["Hux"], W


def _hamiltonian(fx, fu, Hxx, Hux, W) -> np.ndarray:
    """The Riccati equation's Hamiltonian matrices (Q, 2n, 2n):  d/dt [X; Y] = Z [X; Y] with
    P = Y X^{-1};  Z = [[A, -G], [-Qm, -A^T]],  A = fx - fu W Hux,  G = fu W fu^T,
    Qm = Hxx - Hux^T W Hux."""
    WH = W @ Hux  # (Q, m, n)
    A = fx - fu @ WH
    G = fu @ W @ fu.transpose(0, 2, 1)
    Qm = Hxx - Hux.transpose(0, 2, 1) @ WH
    return np.block([[A, -G], [-Qm, -A.transpose(0, 2, 1)]])


#: Pade [6/6] coefficients of exp (used after scaling to 1-norm <= 1/2, where [6/6] is exact to double precision)
_PADE6 = [math.factorial(12 - k) * math.factorial(6) / (math.factorial(12) * math.factorial(k) * math.factorial(6 - k))
          for k in range(7)]


def _expm(A: np.ndarray) -> np.ndarray:
    """Matrix exponentials of a stack A (B, k, k): scaling to 1-norm <= 1/2, Pade [6/6], squaring."""
    norm = np.abs(A).sum(axis=-2).max(axis=-1)  # (B,)
    s = np.maximum(0, np.ceil(np.log2(np.maximum(norm, 1e-300) / 0.5))).astype(int)
    As = A / (2.0 ** s)[:, None, None]
    c, eye = _PADE6, np.eye(A.shape[-1])
    A2 = As @ As
    A4 = A2 @ A2
    A6 = A4 @ A2
    U = As @ (c[1] * eye + c[3] * A2 + c[5] * A4)
    V = c[0] * eye + c[2] * A2 + c[4] * A4 + c[6] * A6
    E = np.linalg.solve(V - U, V + U)
    for r in range(int(s.max(initial=0))):
        sq = E @ E
        E = np.where((r < s)[:, None, None], sq, E)
    return E


def free_mask(problem: Problem, u: np.ndarray, bound_tol: float = DEFAULT_BOUND_TOL) -> np.ndarray:
    """Free (1.0) / saturated (0.0) controls: u (K, m) -> (K, m) float; a component within
    ``bound_tol`` times its bound width (max(1, |bound|) for a one-sided bound) of a bound is
    saturated.  All ones for a problem without bounds."""
    u = np.asarray(u, float)
    m = problem.m
    if problem.u_lb is None and problem.u_ub is None:
        return np.ones(u.shape)
    lb = np.full(m, -np.inf) if problem.u_lb is None else np.asarray(problem.u_lb, float)
    ub = np.full(m, np.inf) if problem.u_ub is None else np.asarray(problem.u_ub, float)
    with np.errstate(invalid="ignore"):
        width = ub - lb
        one_sided = np.maximum(1.0, np.where(np.isfinite(lb), np.abs(lb), np.abs(ub)))
        scale = np.where(np.isfinite(width), width, np.where(np.isfinite(one_sided), one_sided, 1.0))
    tol = bound_tol * scale
    sat = (u <= lb + tol) | (u >= ub - tol)
    return (~sat).astype(float)


def feedback_gains(problem: Problem, t, x, u, lam, t_final: float, at=None, *,
                   bound_tol: float = DEFAULT_BOUND_TOL) -> np.ndarray:
    """The neighbouring-optimal feedback gains K = du*/dx along one optimal trajectory.

    problem: the Problem solved.  t: (K,) strictly increasing sample times [s] ending at
    ``t_final`` (the horizon's end T, where P = M_xx).  x: (K, n) states, u: (K, m) controls,
    lam: (K, n) costates dV/dx at t (the convention of the stored ``lam``; e.g. a
    :class:`factory.solver.collocation.Solution`'s node grid ``sol.t, sol.x, sol.u, sol.lam``, or the
    samples of a trajectory file).  at: (A,) output times in [t[0], t_final] (default: t).
    bound_tol: see :func:`free_mask`.
    Returns K (A, m, n) [control unit / state unit]: u ~ u*(t) + K(t) (x - x*(t)); rows of
    saturated components are exactly 0.  ValueError on malformed input; RuntimeError when the
    Riccati integration breaks down (non-finite P).
    """
    n, m = int(problem.n), int(problem.m)
    t = np.asarray(t, float).reshape(-1)
    x, u, lam = (np.asarray(a, float) for a in (x, u, lam))
    K0 = len(t)
    if K0 < 2:
        raise ValueError("feedback_gains needs at least 2 sample times")
    if x.shape != (K0, n) or u.shape != (K0, m) or lam.shape != (K0, n):
        raise ValueError(f"shapes t {t.shape}, x {x.shape}, u {u.shape}, lam {lam.shape} do not match "
                         f"(K,), (K, {n}), (K, {m}), (K, {n})")
    if not all(np.all(np.isfinite(a)) for a in (t, x, u, lam)):
        raise ValueError("t, x, u and lam must be finite")
    if np.any(np.diff(t) <= 0):
        raise ValueError("sample times t must be strictly increasing")
    t_final = float(t_final)
    span = 1e-9 * max(1.0, abs(t_final))
    if abs(t[-1] - t_final) > span:
        raise ValueError(f"the last sample time {t[-1]:g} is not the final time T = {t_final:g}")
    at = t if at is None else np.asarray(at, float).reshape(-1)
    if at.size == 0 or not np.all(np.isfinite(at)) or at.min() < t[0] - span or at.max() > t[-1] + span:
        raise ValueError(f"output times must lie in [{t[0]:g}, {t[-1]:g}]")
    try:
        return _gains(problem, _functions(problem), t, x, u, lam, at, span, bound_tol)
    except np.linalg.LinAlgError as e:  # e.g. H_uu singular on the free controls
        raise RuntimeError(f"the Riccati integration broke down ({e})") from None


def _gains(problem: Problem, fns: _Functions, t, x, u, lam, at, span: float, bound_tol: float) -> np.ndarray:
    """The body of :func:`feedback_gains` (inputs checked)."""
    n, m = fns.n, fns.m
    z = np.hstack([x, u, lam])  # (G, q)
    mask = free_mask(problem, u, bound_tol)
    nz = _nonzeros(fns, z)  # (G, nnz) the derivative matrices at the samples
    tsw, changed = _switch_times(problem, fns, t, z, mask)
    tf = np.union1d(t, tsw[changed])  # (F,) the integration grid: the samples and the switches
    magnus = _Magnus(fns, t, mask, tsw, CubicSpline(t, nz, axis=0))
    Pf = _riccati_backward(magnus(tf[:-1], tf[1:]), np.asarray(fns.Mxx(x[-1])), n)  # (F, n, n)
    Kg = _gain(fns, nz, mask, Pf[np.searchsorted(tf, t)])  # (G, m, n) at the samples
    out = np.empty((len(at), m, n))
    near = np.abs(at[:, None] - t[None, :]) <= span  # (A, G)
    on = near.any(axis=1)
    out[on] = Kg[near[on].argmax(axis=1)]
    if not on.all():  # output times between samples: the derivative matrices from the spline
        te = at[~on]
        out[~on] = _gain(fns, magnus.spline(te), magnus.free_at(te), _riccati_between(magnus, tf, Pf, te))
    if not np.all(np.isfinite(out)):
        raise RuntimeError("the Riccati integration broke down (non-finite gains)")
    return out


class _Magnus:
    """Backward transition matrices of the Riccati equation's Hamiltonian system along one
    trajectory: the derivative matrices from ``spline`` (a cubic spline through the samples t
    (G,)), the free set at a time by the switch rule (``tsw`` (G-1, m): before a component's
    switch the left sample's set, after it the right one's)."""

    def __init__(self, fns: _Functions, t: np.ndarray, mask: np.ndarray, tsw: np.ndarray, spline: CubicSpline):
        self.fns, self.t, self.mask, self.tsw, self.spline = fns, t, mask, tsw, spline

    def free_at(self, ts: np.ndarray) -> np.ndarray:
        """Free masks (len(ts), m) at times ts."""
        k = np.clip(np.searchsorted(self.t, ts, side="right") - 1, 0, len(self.t) - 2)
        return np.where(ts[:, None] < self.tsw[k], self.mask[k], self.mask[k + 1])

    def __call__(self, tl: np.ndarray, tr: np.ndarray) -> np.ndarray:
        """Transition matrices (B, 2n, 2n) over [tl, tr] (B,) (no switch inside), [X; Y](tl) =
        Phi [X; Y](tr): one 4th-order Magnus step with the Hamiltonian at the two Gauss points."""
        n = self.fns.n
        h = tr - tl
        c = np.array([0.5 - np.sqrt(3.0) / 6.0, 0.5 + np.sqrt(3.0) / 6.0])
        tq = (tl[:, None] + h[:, None] * c[None, :]).reshape(-1)
        Z = _hamiltonian(*_matrices(self.fns, self.spline(tq), self.free_at(tq))).reshape(len(h), 2, 2 * n, 2 * n)
        Z1, Z2 = Z[:, 0], Z[:, 1]
        hh = h[:, None, None]
        return _expm(-(0.5 * hh * (Z1 + Z2) + (np.sqrt(3.0) / 12.0) * hh * hh * (Z2 @ Z1 - Z1 @ Z2)))


def _riccati_backward(Phi: np.ndarray, P_T: np.ndarray, n: int) -> np.ndarray:
    """P (F, n, n) on the integration grid from P(T) = P_T (n, n) and the transitions Phi
    (F-1, 2n, 2n) between consecutive grid points (P = Y X^{-1}, symmetrised at every step)."""
    F = len(Phi) + 1
    P = P_T
    Pf = np.empty((F, n, n))
    Pf[-1] = P
    P11, P12, P21, P22 = Phi[:, :n, :n], Phi[:, :n, n:], Phi[:, n:, :n], Phi[:, n:, n:]
    with np.errstate(all="ignore"):
        for k in range(F - 2, -1, -1):
            X = P11[k] + P12[k] @ P
            Y = P21[k] + P22[k] @ P
            sol = dgesv(X.T, Y.T)  # (LAPACK directly: this loop is a large part of the cost)
            if sol[3] != 0:
                raise RuntimeError("the Riccati integration broke down (singular X in P = Y X^-1)")
            P = sol[2].T
            P = 0.5 * (P + P.T)
            Pf[k] = P
    if not np.all(np.isfinite(Pf)):
        raise RuntimeError("the Riccati integration broke down (non-finite P)")
    return Pf


def _riccati_between(magnus: _Magnus, tf: np.ndarray, Pf: np.ndarray, te: np.ndarray) -> np.ndarray:
    """P (E, n, n) at times te between grid points: one Magnus step back from the next grid point."""
    n = magnus.fns.n
    j = np.clip(np.searchsorted(tf, te, side="right") - 1, 0, len(tf) - 2)
    Fe = magnus(te, tf[j + 1])
    Pn = Pf[j + 1]
    X = Fe[:, :n, :n] + Fe[:, :n, n:] @ Pn
    Y = Fe[:, n:, :n] + Fe[:, n:, n:] @ Pn
    Pe = np.linalg.solve(X.transpose(0, 2, 1), Y.transpose(0, 2, 1)).transpose(0, 2, 1)
    return 0.5 * (Pe + Pe.transpose(0, 2, 1))


def _gain(fns: _Functions, nz: np.ndarray, mask: np.ndarray, P: np.ndarray) -> np.ndarray:
    """K = -H_uu^{-1} (H_ux + f_u^T P) (Q, m, n) from nonzeros (Q, nnz), free masks (Q, m) and
    P (Q, n, n); rows of saturated components exactly 0."""
    fx, fu, Hxx, Hux, W = _matrices(fns, nz, mask)
    K = -W @ (Hux + fu.transpose(0, 2, 1) @ P)
    return np.where(mask[:, :, None] > 0, K, 0.0)


def _switch_times(problem: Problem, fns: _Functions, tg, z, mask) -> tuple[np.ndarray, np.ndarray]:
    """Where the free set changes between two samples: (tsw (G-1, m), changed (G-1, m)), the
    switch time of each component whose set changes on an interval (the middle elsewhere): where
    the unconstrained minimiser of H (u - H_uu^{-1} H_u, exact for H quadratic in u), interpolated
    linearly between the two samples, crosses the bound the saturated sample sits at (the middle
    if it does not); strictly inside the interval."""
    n, m = fns.n, fns.m
    tsw = np.repeat((0.5 * (tg[:-1] + tg[1:]))[:, None], m, axis=1)
    changed = mask[:-1] != mask[1:]
    if not changed.any():
        return tsw, changed
    unc = np.asarray(_mapped(fns, "point", len(z))(z[:, :n].T, z[:, n:n + m].T, z[:, n + m:].T)).T
    lb = np.full(m, -np.inf) if problem.u_lb is None else np.asarray(problem.u_lb, float)
    ub = np.full(m, np.inf) if problem.u_ub is None else np.asarray(problem.u_ub, float)
    u = z[:, n:n + m]
    for k, i in zip(*np.nonzero(changed)):
        ks = k if mask[k, i] == 0 else k + 1  # the saturated sample
        b = lb[i] if abs(u[ks, i] - lb[i]) <= abs(u[ks, i] - ub[i]) else ub[i]
        gL, gR = unc[k, i] - b, unc[k + 1, i] - b
        s = gL / (gL - gR) if np.isfinite(gL) and np.isfinite(gR) and gL * gR < 0 else 0.5
        tsw[k, i] = tg[k] + float(np.clip(s, 0.01, 0.99)) * (tg[k + 1] - tg[k])
    return tsw, changed
