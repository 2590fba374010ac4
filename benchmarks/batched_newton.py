"""A batched, structure-exploiting Newton solver for the collocation NLP, measured against IPOPT.

The speed issue proposed it as the way to a 3x faster factory: solve many problems of one
transcription at once in numpy, eliminating the collocation states per interval and running a
Riccati recursion over the intervals (exact-Hessian SQP, i.e. Newton on the KKT conditions of the
equality-constrained NLP; the transcription's own w and g, so converged results are IPOPT's).
This script holds that solver and measures it on the same cold starts as IPOPT (the factory's
solver, ``factory.solver.collocation.solve`` without verification): CPU per trajectory, iterations,
convergence and agreement of J; and how far apart the nearest neighbours of a dataset's
initial states are (what a warm start from a neighbour has to bridge).

    OMP_NUM_THREADS=1 python benchmarks/batched_newton.py --n 64 --out benchmarks/results/batched_newton.md

Not part of the factory: it did not beat IPOPT (``benchmarks/results/batched_newton.md``).

The solver.  Many problems of one :class:`~factory.solver.collocation.Transcription` are solved at once, in numpy.
Each iteration is one exact-Hessian SQP step, i.e. Newton's method on the KKT conditions of the
equality-constrained NLP ``min J(w) s.t. g(w) = 0`` (the transcription's own w and g, so that its
solutions unpack, verify and store exactly like IPOPT's):

1. At every collocation point (k, j) of every problem, one mapped CasADi function gives h f, its
   Jacobians, w_j h L, its gradient and the Hessian of w_j h L + mu_kj^T h f in (x, u): the
   Lagrangian's Hessian is block diagonal, one (n+m)^2 block per point, plus M's at X_N.
2. Per interval, the linearised collocation equations are solved for the collocation states
   (one (dn, dn) solve per interval, batched): dXc = T_x dX_k + T_u dU_k + t0.  What is left is
   a discrete-time LQ problem in the boundary states X_k (n) and the interval's controls U_k (dm),
   solved by a backward Riccati recursion over the N intervals and a forward pass; the
   multipliers of the step (continuity: minus the cost-to-go gradient; collocation: the adjoint
   of the interval solve) come out of the same recursion.
3. A backtracking line search on the l1 merit J + rho |g|_1; a reduced Hessian that is not
   positive definite (a failed Cholesky factorisation at any stage) is shifted by delta I on
   every point block of that problem, delta raised until it is (inertia correction).

A problem is converged when |g|_inf <= ``ctol`` and the full step's largest change of w is
below ``step_tol`` (Newton converges quadratically, so the iterate is then as exact as the
step); it fails when the iteration limit or the line search gives out.  The solver returns the
transcription's (w, lam_g) per problem (IPOPT's layout and sign convention), so a factory could
unpack and verify them like IPOPT's and fall back to IPOPT where it did not converge.

Cost per iteration and problem (quadrotor, n = 12, m = 4, N = 32, d = 4): one mapped CasADi
evaluation of 128 points, 32 (48, 48) solves and a 32-stage Riccati recursion with (16, 16)
Cholesky factorisations, all vectorised over the batch.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


@dataclass
class NewtonOptions:
    """max_iter: Newton iterations.  ctol: largest constraint violation |g|_inf accepted.
    step_tol: largest full-step change of w (in w's units) accepted as converged.
    min_alpha: smallest line-search step before a problem is given up.
    delta0, delta_max: first and largest Hessian shift of the inertia correction."""

    max_iter: int = 60
    ctol: float = 1e-9
    step_tol: float = 1e-8
    min_alpha: float = 1e-6
    delta0: float = 1e-6
    delta_max: float = 1e8


@dataclass
class NewtonResult:
    """w: (B, nw) primal solutions.  lam_g: (B, ng) constraint multipliers (IPOPT's convention:
    grad J + dg/dw^T lam_g = 0).  J: (B,) costs.  converged: (B,) bool.  iterations: (B,) Newton
    iterations used (to convergence, or all of them)."""

    w: np.ndarray
    lam_g: np.ndarray
    J: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray


def _solve(A, b):
    """np.linalg.solve over a batch, (x, ok): a singular or non-finite item gives zeros and ok False."""
    try:
        return np.linalg.solve(A, b), np.ones(len(A), bool)
    except np.linalg.LinAlgError:
        x, ok = np.zeros(b.shape), np.ones(len(A), bool)
        for i in range(len(A)):
            try:
                x[i] = np.linalg.solve(A[i], b[i])
            except np.linalg.LinAlgError:
                ok[i] = False
        return x, ok & np.all(np.isfinite(x.reshape(len(A), -1)), axis=1)


class BatchedNewton:
    """Newton's method on the collocation NLP of ``tr`` for a batch of initial states.

    ``solve(x0, t0, w0)``: x0 (B, n) initial states, t0 the common initial time [s], w0 (B, nw)
    initial guesses (``tr.initial_guess`` for a cold start, a neighbour's solution for a warm
    one), optional lam0 (B, ng) multipliers (zero by default)."""

    def __init__(self, tr, options: NewtonOptions | None = None):
        p = tr.problem
        if p.u_lb is not None or p.u_ub is not None:
            raise ValueError(f"{p.name}: the batched Newton solver handles no control bounds")
        self.tr, self.opts = tr, options or NewtonOptions()
        n, m, d = p.n, p.m, tr.d
        self.n, self.m, self.d, self.N = n, m, d, tr.N
        x, u, mu, cw, h = ca.SX.sym("x", n), ca.SX.sym("u", m), ca.SX.sym("mu", n), ca.SX.sym("cw"), ca.SX.sym("h")
        F = h * tr.fns.f(x, u)
        Lw = cw * tr.fns.L(x, u)
        v = ca.vertcat(x, u)
        H = ca.hessian(Lw + ca.dot(mu, F), v)[0]
        dense = ca.densify
        self._full = ca.Function("pt", [x, u, mu, cw, h],
                                 [dense(e) for e in (F, ca.jacobian(F, x), ca.jacobian(F, u), Lw, ca.gradient(Lw, v), H)])
        self._val = ca.Function("pv", [x, u, cw, h], [dense(F), dense(Lw)])
        xN = ca.SX.sym("xN", n)
        Mx = tr.fns.M(xN)
        self._term = ca.Function("term", [xN], [dense(Mx), dense(ca.gradient(Mx, xN)), dense(ca.hessian(Mx, xN)[0])])
        self._maps: dict[tuple, tuple] = {}  # (which, K) -> the mapped function, its buffer, outputs, inputs
        C, D = tr.C, tr.D  # C[r, j]: d/dtau of state basis r at node j; D[r]: its value at 1
        self.Ccol = C[1:, 1:].T  # (d, d): [j, r] coefficient of Xc_r in defect j
        self.C0 = C[0, 1:]  # (d,): coefficient of X_k in defect j
        self.D0, self.Dc = float(D[0]), D[1:]  # continuity: X_{k+1} = D0 X_k + sum_j Dc_j Xc_j
        self.wq = tr.w  # (d,) quadrature weights
        self._C0k = np.kron(self.C0[:, None], np.eye(n))  # (dn, n): the X_k column of the defects
        self._Dck = np.kron(self.Dc[None, :], np.eye(n))  # (n, dn): the Xc row of the continuity

    # -- evaluation -----------------------------------------------------------------------------
    def _eval(self, which: str, *args) -> list:
        """The point (or terminal) function ``which`` on K columns: args (K, rows_i) arrays;
        returns per output a (K, cols, rows) array (a matrix output transposed; a vector (K, 1, rows)).
        Evaluated through a CasADi buffer straight into numpy memory (no DM conversion)."""
        K = args[0].shape[0]
        key = (which, K)
        if key not in self._maps:
            f = {"full": self._full, "val": self._val, "term": self._term}[which]
            F = f.map(K)
            buf, ev = F.buffer()
            res = [np.zeros((K, f.size2_out(i), f.size1_out(i))) for i in range(f.n_out())]
            for i, r in enumerate(res):
                buf.set_res(i, memoryview(r.reshape(-1)))
            self._maps[key] = (F, buf, ev, res, [np.zeros((K, f.size1_in(i))) for i in range(f.n_in())])
        F, buf, ev, res, ins = self._maps[key]
        for i, a in enumerate(args):
            ins[i][...] = a
            buf.set_arg(i, memoryview(ins[i].reshape(-1)))
        ev()
        return [r.copy() for r in res]

    def _unpack_w(self, w):
        """w (B, nw) -> Xb (B, N+1, n), Xc (B, N, d, n), U (B, N, d, m)."""
        tr = self.tr
        return w[:, tr.ix_bound], w[:, tr.ix_x], w[:, tr.ix_u]

    def _residuals(self, x0, Xb, Xc, F):
        """g0 (B, n), defects (B, N, d, n), continuity (B, N, n) from h f at the points F (B, N, d, n)."""
        g0 = Xb[:, 0] - x0
        xp = self.C0[None, None, :, None] * Xb[:, :-1, None, :] + np.einsum("jr,zkrn->zkjn", self.Ccol, Xc)
        gc = F - xp
        ge = Xb[:, 1:] - self.D0 * Xb[:, :-1] - np.einsum("j,zkjn->zkn", self.Dc, Xc)
        return g0, gc, ge

    def _values(self, x0, h, w):
        """(J (B,), g0, gc, ge) at w."""
        B, n, m, N, d = w.shape[0], self.n, self.m, self.N, self.d
        Xb, Xc, U = self._unpack_w(w)
        K = B * N * d
        cw = np.broadcast_to((h[:, None, None] * self.wq[None, None, :]), (B, N, d)).reshape(1, K)
        hh = np.broadcast_to(h[:, None, None], (B, N, d)).reshape(1, K)
        F, Lw = self._eval("val", Xc.reshape(K, n), U.reshape(K, m), cw.reshape(K, 1), hh.reshape(K, 1))
        F = F.reshape(B, N, d, n)
        Mv = self._eval("term", Xb[:, N])[0].reshape(B)
        J = Lw.reshape(B, N * d).sum(axis=1) + Mv
        return (J,) + self._residuals(x0, Xb, Xc, F)

    # -- one Newton step ------------------------------------------------------------------------
    def _linearise(self, x0, h, w, mu) -> dict:
        """Everything of the SQP step at (w, mu) that does not depend on the Hessian shift: the
        point blocks, the residuals and the interval condensing (arrays over the batch B)."""
        B, n, m, N, d = w.shape[0], self.n, self.m, self.N, self.d
        nv = n + m
        Xb, Xc, U = self._unpack_w(w)
        K = B * N * d
        cw = np.broadcast_to((h[:, None, None] * self.wq[None, None, :]), (B, N, d)).reshape(K, 1)
        hh = np.broadcast_to(h[:, None, None], (B, N, d)).reshape(K, 1)
        out = self._eval("full", Xc.reshape(K, n), U.reshape(K, m), mu.reshape(K, n), cw, hh)
        F = out[0].reshape(B, N, d, n)
        Fx = np.swapaxes(out[1], 1, 2).reshape(B, N, d, n, n)
        Fu = np.swapaxes(out[2], 1, 2).reshape(B, N, d, n, m)
        Lw = out[3].reshape(B, N * d)
        gv = out[4].reshape(B, N, d, nv)
        Hv = out[5].reshape(B, N, d, nv, nv)  # symmetric
        tM = self._eval("term", Xb[:, N])
        Mv, Mg, MH = tM[0].reshape(B), tM[1].reshape(B, n), tM[2]
        g0, gc, ge = self._residuals(x0, Xb, Xc, F)
        # interval condensing: Gc dXc + Gu dU - C0 dX_k = -gc, Gc = blockdiag(h f_x) - Ccol (x) I
        dn, dm = d * n, d * m
        Gc = -np.einsum("jr,ab->jarb", self.Ccol, np.eye(n))[None, None].repeat(B, 0).repeat(N, 1)
        for j in range(d):
            Gc[:, :, j, :, j, :] += Fx[:, :, j]
        try:
            Gi = np.linalg.inv(Gc.reshape(B, N, dn, dn))
        except np.linalg.LinAlgError:  # a singular interval (a diverged iterate): NaN, the problem fails
            Gi = np.stack([[np.linalg.pinv(G) if np.all(np.isfinite(G)) else np.full_like(G, np.nan) for G in Gb]
                           for Gb in Gc.reshape(B, N, dn, dn)])
        Gu = np.zeros((B, N, d, n, d, m))
        for j in range(d):
            Gu[:, :, j, :, j, :] = Fu[:, :, j]
        rhs = np.concatenate([np.broadcast_to(self._C0k, (B, N, dn, n)), -Gu.reshape(B, N, dn, dm),
                              -gc.reshape(B, N, dn, 1)], axis=3)
        T = Gi @ rhs  # (B, N, dn, n + dm + 1)
        Tx, Tu, t0 = T[..., :n], T[..., n:n + dm], T[..., n + dm]
        DT = self._Dck @ T  # (B, N, n, n + dm + 1)
        A = self.D0 * np.eye(n) + DT[..., :n]
        Bm = DT[..., n:n + dm]
        bvec = DT[..., n + dm] - ge
        return dict(Hv=Hv, MH=MH, Mg=Mg, gv=gv, J=Lw.sum(axis=1) + Mv, g=(g0, gc, ge), Gi=Gi, Tx=Tx, Tu=Tu, t0=t0,
                    A=A, Bm=Bm, bvec=bvec)

    def _qp(self, L: dict, delta) -> tuple:
        """The step of the linearisation L with the Hessian shift delta (B,): (dw (B, nw),
        multipliers (lam0, mu, nu), grad J . dw (B,), pd (B,) whether the reduced Hessian was
        positive definite on every stage)."""
        n, m, N, d = self.n, self.m, self.N, self.d
        B = len(delta)
        dn, dm = d * n, d * m
        Hv = L["Hv"] + delta[:, None, None, None, None] * np.eye(n + m)
        Hxx, Hxu, Huu_j = Hv[..., :n, :n], Hv[..., :n, n:], Hv[..., n:, n:]  # (B, N, d, ., .) point blocks
        Tx5 = L["Tx"].reshape(B, N, d, n, n)
        Tu5 = L["Tu"].reshape(B, N, d, n, dm)
        t05 = L["t0"].reshape(B, N, d, n)
        gv = L["gv"]
        gx, gu = gv[..., :n], gv[..., n:].reshape(B, N, dm)  # (B, N, d, n), (B, N, dm)
        # stage cost in (s = dX_k, v = dU_k) after substituting dXc = Tx s + Tu v + t0
        T5 = np.concatenate([Tx5, Tu5, t05[..., None]], axis=4)  # (B, N, d, n, n + dm + 1)
        HT = (Hxx @ T5).reshape(B, N, dn, -1)  # Hcc [Tx Tu t0]
        HuT = (np.swapaxes(Hxu, -1, -2) @ T5).reshape(B, N, dm, -1)  # Hcu^T [Tx Tu t0]
        HTx, HTu, Hm0 = HT[..., :n], HT[..., n:n + dm].copy(), HT[..., n + dm]
        for j in range(d):
            HTu[:, :, j * n:(j + 1) * n, j * m:(j + 1) * m] += Hxu[:, :, j]  # + Hcu
        TxT, TuT = np.swapaxes(L["Tx"], -1, -2), np.swapaxes(L["Tu"], -1, -2)  # (B, N, n, dn), (B, N, dm, dn)
        Q = TxT @ HTx
        S = TuT @ HTx + HuT[..., :n]  # (B, N, dm, n)
        R = TuT @ HTu + HuT[..., n:n + dm]
        for j in range(d):
            R[:, :, j * m:(j + 1) * m, j * m:(j + 1) * m] += Huu_j[:, :, j]
        gz_c = Hm0 + gx.reshape(B, N, dn)  # (B, N, dn)
        q = (TxT @ gz_c[..., None])[..., 0]
        r = (TuT @ gz_c[..., None])[..., 0] + HuT[..., n + dm] + gu
        A, Bm, bvec = L["A"], L["Bm"], L["bvec"]
        # backward Riccati recursion
        P = L["MH"] + delta[:, None, None] * np.eye(n)
        p = L["Mg"].copy()
        Ks, ks = np.empty((B, N, dm, n)), np.empty((B, N, dm))
        Ps, ps = np.empty((B, N + 1, n, n)), np.empty((B, N + 1, n))
        Ps[:, N], ps[:, N] = P, p
        pd = np.ones(B, bool)
        eye = np.eye(dm)
        for k in range(N - 1, -1, -1):
            Ak, Bk = A[:, k], Bm[:, k]
            PB, PA = P @ Bk, P @ Ak
            Pbp = np.einsum("zij,zj->zi", P, bvec[:, k]) + p
            BkT = np.swapaxes(Bk, 1, 2)
            Rb = R[:, k] + BkT @ PB
            Sb = S[:, k] + BkT @ PA
            Qb = Q[:, k] + np.swapaxes(Ak, 1, 2) @ PA
            rb = r[:, k] + np.einsum("zij,zi->zj", Bk, Pbp)
            qb = q[:, k] + np.einsum("zij,zi->zj", Ak, Pbp)
            Rb = 0.5 * (Rb + np.swapaxes(Rb, 1, 2))
            try:
                np.linalg.cholesky(Rb)
            except np.linalg.LinAlgError:  # which problems' blocks are not positive definite
                ev = np.linalg.eigvalsh(Rb)[:, 0]
                bad = ~(ev > 0)
                pd &= ~bad
                Rb = Rb + (bad * (1.0 - np.where(np.isfinite(ev), np.minimum(ev, 0), 0)))[:, None, None] * eye
                Rb = np.where(np.isfinite(Rb), Rb, eye)
            sol, ok = _solve(Rb, np.concatenate([Sb, rb[..., None]], axis=2))
            pd &= ok
            Kk, kk = -sol[..., :n], -sol[..., n]
            Ks[:, k], ks[:, k] = Kk, kk
            P = Qb + np.swapaxes(Sb, 1, 2) @ Kk
            P = 0.5 * (P + np.swapaxes(P, 1, 2))
            p = qb + np.einsum("zji,zj->zi", Sb, kk)
            Ps[:, k], ps[:, k] = P, p
        # forward pass
        g0 = L["g"][0]
        dX = np.empty((B, N + 1, n))
        dU = np.empty((B, N, dm))
        dX[:, 0] = -g0
        for k in range(N):
            dU[:, k] = np.einsum("zij,zj->zi", Ks[:, k], dX[:, k]) + ks[:, k]
            dX[:, k + 1] = (np.einsum("zij,zj->zi", A[:, k], dX[:, k]) + np.einsum("zij,zj->zi", Bm[:, k], dU[:, k])
                            + bvec[:, k])
        dXc = ((L["Tx"] @ dX[:, :-1, :, None])[..., 0] + (L["Tu"] @ dU[..., None])[..., 0]
               + L["t0"]).reshape(B, N, d, n)
        # multipliers: continuity nu_k = -(P dX + p)_{k+1}, initial lam0 = -(P dX + p)_0
        pi = (Ps @ dX[..., None])[..., 0] + ps  # (B, N+1, n)
        nu = -pi[:, 1:]
        # collocation: Gc^T mu = -(Hcc dXc + Hcu dU + g_x - Dc^T nu)
        dU5 = dU.reshape(B, N, d, m)
        rc = ((Hxx @ dXc[..., None])[..., 0] + (Hxu @ dU5[..., None])[..., 0] + gx
              - self.Dc[None, None, :, None] * nu[:, :, None, :])
        mu_new = -(np.swapaxes(L["Gi"], -1, -2) @ rc.reshape(B, N, dn, 1)).reshape(B, N, d, n)
        tr = self.tr
        dw = np.zeros((B, tr.nw))
        dw[:, tr.ix_bound] = dX
        dw[:, tr.ix_x] = dXc
        dw[:, tr.ix_u] = dU5
        dJ = (np.einsum("zkja,zkja->z", gx, dXc) + np.einsum("zku,zku->z", gu, dU)
              + np.einsum("zi,zi->z", L["Mg"], dX[:, N]))
        return dw, (-pi[:, 0], mu_new, nu), dJ, pd

    def _lam_g(self, lam0, mu, nu):
        B = lam0.shape[0]
        tr = self.tr
        lam = np.zeros((B, tr.ng))
        lam[:, tr.ig_bound[0]] = lam0
        lam[:, tr.ig_bound[1:]] = nu
        lam[:, tr.ig_coll] = mu
        return lam

    # -- the solve ------------------------------------------------------------------------------
    def solve(self, x0, t0: float, w0, lam0=None) -> NewtonResult:
        o, tr = self.opts, self.tr
        x0 = np.atleast_2d(np.asarray(x0, float))
        B = len(x0)
        w = np.array(w0, float, copy=True).reshape(B, tr.nw)
        h = np.full(B, (tr.problem.T - t0) / tr.N)
        mu = np.zeros((B, self.N, self.d, self.n)) if lam0 is None else np.asarray(lam0)[:, tr.ig_coll]
        lam = np.zeros((B, tr.ng)) if lam0 is None else np.array(lam0, float)
        d_last = np.zeros(B)  # the last Hessian shift used (IPOPT's inertia-correction memory)
        active = np.ones(B, bool)
        conv = np.zeros(B, bool)
        iters = np.zeros(B, int)

        def viol(g, k):
            return sum(np.abs(a).reshape(k, -1).sum(1) for a in g), np.max([np.abs(a).reshape(k, -1).max(1) for a in g], 0)

        for it in range(o.max_iter):
            idx = np.flatnonzero(active)
            if not len(idx):
                break
            with np.errstate(all="ignore"):
                L = self._linearise(x0[idx], h[idx], w[idx], mu[idx])
                delta = np.zeros(len(idx))
                dw, (l0, mun, nu), dJ, pd = self._qp(L, delta)
                while not pd.all():  # inertia correction: shift the non-PD problems until PD
                    bad = ~pd
                    delta[bad] = np.where(delta[bad] == 0, np.maximum(d_last[idx[bad]] / 3, o.delta0), delta[bad] * 8)
                    over = bad & (delta > o.delta_max)
                    active[idx[over]] = False
                    bad &= ~over
                    if not bad.any():
                        break
                    sub = {k: (v[bad] if isinstance(v, np.ndarray) else tuple(a[bad] for a in v)) for k, v in L.items()}
                    dwb, (l0b, mub, nub), dJb, pdb = self._qp(sub, delta[bad])
                    dw[bad], l0[bad], mun[bad], nu[bad], dJ[bad] = dwb, l0b, mub, nub, dJb
                    pd[bad] = pdb
            good = pd & active[idx] & np.all(np.isfinite(dw), axis=1)
            active[idx[~good]] = False
            if not good.any():
                continue
            gi = idx[good]
            k = len(gi)
            d_last[gi] = np.where(delta[good] > 0, delta[good], d_last[gi])
            wa, dw, dJ, J = w[gi], dw[good], dJ[good], L["J"][good]
            vsum, cmax = viol(tuple(a[good] for a in L["g"]), k)
            l0, mun, nu = l0[good], mun[good], nu[good]
            lmax = np.max([np.abs(a).reshape(k, -1).max(1) for a in (l0, mun, nu)], 0)
            rho = 2.0 * lmax + 1.0
            phi0 = J + rho * vsum
            Dphi = np.minimum(dJ - rho * vsum, 0.0)
            alpha = np.ones(k)
            todo = np.ones(k, bool)
            wnew = wa.copy()
            while todo.any():  # backtracking on the l1 merit
                ti = np.flatnonzero(todo)
                trial = wa[ti] + alpha[ti, None] * dw[ti]
                with np.errstate(all="ignore"):
                    Jt, *gt = self._values(x0[gi[ti]], h[gi[ti]], trial)
                vt, _ = viol(gt, len(ti))
                ok = np.isfinite(Jt) & (Jt + rho[ti] * vt <= phi0[ti] + 1e-4 * alpha[ti] * Dphi[ti]
                                        + 1e-12 * np.abs(phi0[ti]))
                wnew[ti[ok]] = trial[ok]
                todo[ti[ok]] = False
                alpha[ti[~ok]] *= 0.5
                small = todo & (alpha < o.min_alpha)
                todo &= ~small
                active[gi[small]] = False
            stepmax = np.abs(dw).max(1)
            w[gi] = wnew
            a4 = alpha[:, None, None, None]
            mu[gi] = a4 * mun + (1 - a4) * mu[gi]
            lam[gi] = self._lam_g(l0, mun, nu)
            iters[gi] = it + 1
            done = (alpha == 1.0) & (stepmax <= o.step_tol) & (cmax <= o.ctol)
            conv[gi[done]] = True
            active[gi[done]] = False
        # final values at the returned iterates
        with np.errstate(all="ignore"):
            Jf, *g = self._values(x0, h, w)
        _, cmax = viol(g, B)
        conv &= np.isfinite(Jf) & (cmax <= 10 * o.ctol)
        return NewtonResult(w, lam, Jf, conv, iters)


def neighbour_distances(problem, sizes=(1000, 10_000, 100_000), seed: int = 1) -> list[tuple[int, float]]:
    """(n, median distance to the nearest other state) of n uniform initial states, in the box
    scaled to [0, 1] on its free coordinates."""
    from scipy.spatial import cKDTree

    lo, hi = problem.x0_lb, problem.x0_ub
    free = (hi - lo) > 0
    out = []
    for n in sizes:
        z = (problem.sample_x0(n, seed) - lo)[:, free] / (hi - lo)[free]
        d, _ = cKDTree(z).query(z, k=2)
        out.append((n, float(np.median(d[:, 1]))))
    return out


def main() -> None:
    from benchmarks._report import emit, load, machine
    from factory.solver.collocation import solve, transcription
    from factory.solver.options import SolverOptions
    from factory.problems import get_problem

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=64, help="initial states (one batch)")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--max-iter", type=int, default=60)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    p = get_problem("quad", domain="large", T=16.0)
    opts = SolverOptions(verify=False)
    tr = transcription(p, opts.intervals(p), opts.degree, opts.scheme)
    x0 = p.sample_x0(a.n, a.seed)
    ld0 = load()
    solve(p, x0[0], options=opts)  # builds the NLP once
    t = time.process_time()
    ref = [solve(p, x, options=opts) for x in x0]
    t_ipopt = (time.process_time() - t) / a.n
    J_ref = np.array([r.J for r in ref])
    it_ipopt = np.array([sum(at.iterations for at in r.attempts) for r in ref])
    nt = BatchedNewton(tr, NewtonOptions(max_iter=a.max_iter))
    w0 = np.stack([tr.initial_guess(x, 0.0) for x in x0])
    nt.solve(x0[:2], 0.0, w0[:2])  # builds the mapped functions
    t = time.process_time()
    res = nt.solve(x0, 0.0, w0)
    t_newton = (time.process_time() - t) / a.n
    ok = res.converged
    rel = np.abs(res.J - J_ref) / np.abs(J_ref)
    same = ok & (rel <= 1e-8)
    fall = (~ok).sum() * t_ipopt / a.n  # the not-converged ones solved again by IPOPT
    ld1 = load()
    nn = neighbour_distances(p)
    lines = [
        "# A batched structure-exploiting Newton solver against IPOPT (quadrotor large, T = 16)",
        "",
        f"Command: `OMP_NUM_THREADS=1 python benchmarks/batched_newton.py --n {a.n} --seed {a.seed}"
        f"{' --max-iter %d' % a.max_iter if a.max_iter != 60 else ''}` on {machine(ld0)}; "
        f"load before `{ld0}`, after `{ld1}`. CPU time of this process (1 thread).",
        "",
        f"NLP: Legendre d = {tr.d}, N = {tr.N}, {tr.nw} variables, {tr.ng} constraints; {a.n} cold starts "
        f"(the factory's linear guess) from initial states of seed {a.seed}.",
        "",
        "| solver | CPU-s / trajectory | iterations (median / max) | converged | J equal to IPOPT's (1e-8) |",
        "|---|---|---|---|---|",
        f"| IPOPT + MUMPS (`factory.solve`, no verification) | {t_ipopt:.4f} | {np.median(it_ipopt):.0f} / "
        f"{it_ipopt.max()} | {a.n} / {a.n} | - |",
        f"| batched Newton, one batch of {a.n} | {t_newton:.4f} | {np.median(res.iterations):.0f} / "
        f"{res.iterations.max()} | {ok.sum()} / {a.n} | {same.sum()} / {ok.sum()} |",
        f"| batched Newton, IPOPT for the rest | {t_newton + fall:.4f} | - | {a.n} / {a.n} | - |",
        "",
        f"IPOPT / batched Newton with fallback: **{t_ipopt / (t_newton + fall):.2f}x**. "
        f"Converged to another stationary point (J off IPOPT's by > 1e-8): {int((ok & ~same).sum())}.",
        "",
        "Median distance from a uniform initial state to its nearest neighbour among n (box scaled to [0, 1]",
        "on its free coordinates; what a warm start from the nearest solved neighbour must bridge):",
        "",
        "| n | median nearest-neighbour distance |",
        "|---|---|",
        *[f"| {n} | {d:.3f} |" for n, d in nn],
    ]
    emit("\n".join(lines) + "\n", a.out)


if __name__ == "__main__":
    main()
