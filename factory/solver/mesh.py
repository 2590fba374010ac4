"""Adaptive mesh refinement (h): split the intervals whose verification error exceeds the tolerance.

After a solve whose verification fails, the error of every interval is known
(:func:`factory.solver.collocation.interval_errors`): the scaled state error at its end,
integrated from its own start, and its share of the cost error.  An interval fails when its
state error exceeds ``tol`` or its cost share exceeds ``tol`` times its fraction of the horizon
(so that the shares of a mesh that passes add up to at most ``tol``).  A failing interval is
split into p equal pieces, with p from the error's expected decay: a collocation interval's
local error falls like h^(d+1) at least (the stage order), so p = ceil((e / (SAFETY tol))^(1 /
(d+1))), between 2 and MAX_PIECES (MAX_PIECES where the error is not finite).  Intervals that
pass are kept as they are: no merging (the data are stored on an output grid, so a few extra
intervals cost only solve time) and no change of degree (p-refinement is not done: d stays the
option's).  The count of a refined mesh is rounded up to a multiple of QUANTUM by halving the
longest intervals.  A mesh that would exceed ``max_intervals`` is refused (None): the budget is
spent.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["refined_mesh", "split", "changed", "failing", "MAX_PIECES", "SAFETY", "BUDGET", "MIN_BUDGET", "budget", "CHANGED_FRACTION", "CONVERGE_PASSES"]

#: The largest number of pieces one interval is split into per pass.
MAX_PIECES = 8
#: Pieces are sized for SAFETY x tol, so that one pass usually suffices.
SAFETY = 0.1
#: A refined mesh has at most BUDGET x the intervals of the initial one, and at least
#: MIN_BUDGET intervals may always be reached (:func:`budget`).
BUDGET = 16
MIN_BUDGET = 512


def budget(N0: int) -> int:
    """The most intervals a mesh refined from N0 initial ones may have."""
    return max(BUDGET * int(N0), MIN_BUDGET)
#: A refined mesh's interval count is a multiple of QUANTUM (the longest intervals are halved to
#: get there): meshes of one count share one compiled NLP, so this bounds the compilations.
QUANTUM = 8


def failing(frac: np.ndarray, state_err: np.ndarray, cost_err: np.ndarray, tol: float) -> np.ndarray:
    """(N,) bool: the intervals of the mesh ``frac`` (N+1,) whose state error (N,) exceeds
    ``tol`` or whose cost share (N,) exceeds ``tol`` times their fraction of the horizon."""
    with np.errstate(invalid="ignore"):
        return ~((state_err <= tol) & (cost_err <= tol * np.diff(frac)))


def refined_mesh(frac: np.ndarray, state_err: np.ndarray, cost_err: np.ndarray, tol: float, degree: int,
                 max_intervals: int) -> tuple | None:
    """The boundaries (tuple of N'+1 fractions of the horizon, 0 to 1) of the mesh ``frac``
    (N+1,) with its failing intervals split (see the module), or None when no interval fails or
    the new mesh would have more than ``max_intervals`` intervals."""
    frac = np.asarray(frac, float)
    dfrac = np.diff(frac)
    bad = failing(frac, state_err, cost_err, tol)
    if not bad.any():
        return None
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.maximum(state_err / tol, cost_err / (tol * dfrac)) / SAFETY  # (N,)
    out = [0.0]
    for k in range(len(dfrac)):
        if bad[k]:
            r = ratio[k]
            p = MAX_PIECES if not np.isfinite(r) else min(MAX_PIECES, max(2, math.ceil(r ** (1.0 / (degree + 1)))))
            out.extend(frac[k] + dfrac[k] * np.arange(1, p + 1) / p)
        else:
            out.append(frac[k + 1])
    out[-1] = 1.0
    out = padded(np.array(out))
    if len(out) - 1 > max_intervals:
        return None
    return out


def padded(frac: np.ndarray) -> tuple:
    """The mesh ``frac`` (N+1,) with its longest intervals halved until N is a multiple of
    QUANTUM (ties: the earliest first)."""
    frac = np.asarray(frac, float)
    extra = (-(len(frac) - 1)) % QUANTUM
    if extra:
        order = np.argsort(-np.diff(frac), kind="stable")[:extra]
        flags = np.zeros(len(frac) - 1, bool)
        flags[order] = True
        return split(frac, flags, pad=False)
    return tuple(float(v) for v in frac)


#: Largest number of re-solves on finer meshes of the cost's convergence check
#: (:class:`factory.solver.collocation.MeshConvergence`).
CONVERGE_PASSES = 8
#: :func:`changed`: an interval is refined where the two solutions differ by at least this
#: fraction of their largest difference.
CHANGED_FRACTION = 0.25


def split(frac: np.ndarray, flags: np.ndarray, pad: bool = True) -> tuple:
    """The boundaries of the mesh ``frac`` (N+1,) with the intervals ``flags`` (N,) halved (and,
    with ``pad``, :func:`padded`)."""
    out = [0.0]
    for k in range(len(frac) - 1):
        if flags[k]:
            out.append(0.5 * (frac[k] + frac[k + 1]))
        out.append(float(frac[k + 1]))
    out[-1] = 1.0
    return padded(np.array(out)) if pad else tuple(out)


def changed(fine, w_fine: np.ndarray, coarse, w_coarse: np.ndarray, t0: float, problem) -> np.ndarray:
    """(N_fine,) bool: the intervals of the transcription ``fine`` where its solution and the
    ``coarse`` one differ by at least CHANGED_FRACTION of their largest difference, compared at
    the fine collocation points: controls scaled by their bounds' width (or s_u + |u|), states by
    s_x + |x| (s_x, s_u: the NLP's scales, 1 on a well scaled problem)."""
    tc = (t0 + (problem.T - t0) * fine.frac_coll).ravel()  # (N d,)
    du = np.abs(fine.control_at(w_fine, t0, tc) - coarse.control_at(w_coarse, t0, tc))  # (N d, m)
    uf = fine.control_at(w_fine, t0, tc)
    if problem.u_lb is not None and problem.u_ub is not None:
        us = np.broadcast_to(np.asarray(problem.u_ub, float) - np.asarray(problem.u_lb, float), uf.shape)
    else:
        us = fine.u_scale + np.abs(uf)
    xf = fine.state_at(w_fine, t0, tc)
    dx = np.abs(xf - coarse.state_at(w_coarse, t0, tc)) / (fine.x_scale + np.abs(xf))
    d = np.concatenate([du / us, dx], axis=1).max(axis=1).reshape(fine.N, fine.d).max(axis=1)  # (N,)
    top = float(np.max(d))
    if not np.isfinite(top) or top <= 0.0:
        return np.ones(fine.N, bool)
    return d >= CHANGED_FRACTION * top
