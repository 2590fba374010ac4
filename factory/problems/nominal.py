"""The nominal control ``u_d`` when a problem does not set it: the control that holds the target.

``u_d`` is the control at the target (the policy network outputs ``u - u_d``, the solver's cold
guess is ``u = u_d``), so it must satisfy ``f(x_target, u_d) = 0``.  When ``f(x_target, 0) = 0``
it is 0; otherwise Gauss-Newton steps from u = 0 on ``f(x_target, u) = 0`` (central-difference
Jacobian, least-squares steps) find it, or the problem is refused with the residual left.
"""
from __future__ import annotations

from typing import Any

import numpy as np

#: u holds the target when max |f(x_target, u)| <= HOLD_RTOL * (1 + max |f(x_target, 0)|)
HOLD_RTOL = 1e-10
#: Gauss-Newton iterations on f(x_target, u) = 0
NEWTON_STEPS = 20
#: relative central-difference step of the Jacobian df/du
FD_STEP = 1e-6


def _show(v: np.ndarray) -> str:
    return "0" if not np.any(v) else str([float(f"{x:.6g}") for x in v])


def _residual(problem: Any, x: np.ndarray, us: np.ndarray) -> np.ndarray:
    """f(x, u) for each control of us (B, m) at the state x (n,): (B, n)."""
    with np.errstate(all="ignore"):
        return np.asarray(problem.f(np.tile(x, (len(us), 1)), us), dtype=float).reshape(len(us), -1)


def _jacobian(problem: Any, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """df/du at (x, u) by central differences, (n, m)."""
    h = FD_STEP * (1.0 + np.abs(u))  # (m,)
    steps = np.diag(h)
    r = _residual(problem, x, np.vstack([u + steps, u - steps]))  # (2m, n)
    m = len(u)
    return ((r[:m] - r[m:]) / (2.0 * h[:, None])).T


def hold_tolerance(r0: np.ndarray) -> float:
    """The largest max |f(x_target, u)| that counts as holding the target, from r0 = f(x_target, 0) (n,)."""
    return HOLD_RTOL * (1.0 + float(np.max(np.abs(r0), initial=0.0)))


def holding_control(problem: Any, x: np.ndarray) -> tuple[np.ndarray, float]:
    """The control u (m,) that makes f(x, u) smallest in the least-squares sense (Gauss-Newton
    from 0) and the max |f(x, u)| left."""
    u = np.zeros(int(problem.m))
    r = _residual(problem, x, u[None])[0]
    tol = hold_tolerance(r)
    for _ in range(NEWTON_STEPS):
        if not np.all(np.isfinite(r)) or np.max(np.abs(r), initial=0.0) <= tol:
            break
        step = np.linalg.lstsq(_jacobian(problem, x, u), -r, rcond=None)[0]
        u_new = u + step
        r_new = _residual(problem, x, u_new[None])[0]
        if not np.max(np.abs(r_new)) < np.max(np.abs(r)):
            break
        u, r = u_new, r_new
    left = float(np.max(np.abs(r), initial=0.0))
    return u, left if np.isfinite(left) else float("inf")


def nominal_control(problem: Any, name: str) -> tuple[np.ndarray, str]:
    """``u_d`` for a problem that does not set it, and the note that says so; ValueError when no
    control holds the target (f(x_target, u) = 0 has no solution)."""
    x = np.asarray(problem.x_target, dtype=float).reshape(-1)
    try:
        r0 = _residual(problem, x, np.zeros((1, int(problem.m))))[0]
        u, left = holding_control(problem, x)
    except Exception as e:  # noqa: BLE001 - a user's code: say where it failed, in one line
        raise ValueError(f"{name}: u_d is not set, and evaluating f(x_target, u) failed: "
                         f"{type(e).__name__}: {e}".splitlines()[0]) from None
    where = f"x_target = {_show(x)}"
    if not left <= hold_tolerance(r0):
        raise ValueError(f"{name}: u_d is not set: the nominal control at the target; no control holds {where} "
                         f"(the least-squares u = {_show(u)} leaves |f(x_target, u)| = {left:.3g}): set u_d, "
                         f"and x_target to an equilibrium")
    how = ("f(x_target, 0) = 0" if not np.any(u)
           else f"it solves f(x_target, u) = 0, |f| = {left:.1g}")
    return u, f"{name}: u_d is not set; using u_d = {_show(u)}, the control that holds the target {where} ({how})"
