"""Explicit Runge-Kutta building blocks: Butcher tableaus, one step, step-size control.

A step is driven by a :class:`Tableau` only (:func:`rk_step`); the adaptive controller is the
error ratio of a step (:func:`error_ratio`), Hairer's first step (:func:`initial_step`) and the
step-size factor after an accepted or rejected step (:func:`step_factor`).  The closed-loop
drivers that use them are in :mod:`learner.simulation.rollout`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch

# rhs(t [s], y (B, d), nz (B, n) or None) -> y' (B, d)
Rhs = Callable[[float, torch.Tensor, "torch.Tensor | None"], torch.Tensor]
# step(t, y, k1, h, nz) -> (y_new, [k_1, ..., k_s]) (learner.simulation.rollout.Trial adds the error ratio)
Stepper = Callable[[float, torch.Tensor, torch.Tensor, float, "torch.Tensor | None"],
                   "tuple[torch.Tensor, list[torch.Tensor]]"]


@dataclass(frozen=True)
class Tableau:
    """Explicit RK tableau.  ``e`` = b - b_hat (error weights, None for fixed-step only methods);
    ``order``: the order used by the step-size controller; ``fsal``: last stage = f(y_new)."""

    c: tuple[float, ...]
    a: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    e: tuple[float, ...] | None
    order: int
    fsal: bool = False


TABLEAUS: dict[str, Tableau] = {
    "rk23": Tableau(  # Bogacki-Shampine 3(2), FSAL
        c=(0.0, 0.5, 0.75, 1.0),
        a=((), (0.5,), (0.0, 0.75), (2 / 9, 1 / 3, 4 / 9)),
        b=(2 / 9, 1 / 3, 4 / 9, 0.0),
        e=(2 / 9 - 7 / 24, 1 / 3 - 1 / 4, 4 / 9 - 1 / 3, -1 / 8),
        order=3, fsal=True),
    "rk45": Tableau(  # Dormand-Prince 5(4), FSAL
        c=(0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0),
        a=((), (1 / 5,), (3 / 40, 9 / 40), (44 / 45, -56 / 15, 32 / 9),
           (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
           (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
           (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84)),
        b=(35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84, 0.0),
        e=(35 / 384 - 5179 / 57600, 0.0, 500 / 1113 - 7571 / 16695, 125 / 192 - 393 / 640,
           -2187 / 6784 + 92097 / 339200, 11 / 84 - 187 / 2100, -1 / 40),
        order=5, fsal=True),
    "rk4": Tableau(c=(0.0, 0.5, 0.5, 1.0), a=((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)),
                   b=(1 / 6, 1 / 3, 1 / 3, 1 / 6), e=None, order=4),
    "midpoint": Tableau(c=(0.0, 0.5), a=((), (0.5,)), b=(0.0, 1.0), e=None, order=2),
    "euler": Tableau(c=(0.0,), a=((),), b=(1.0,), e=None, order=1),
}
ALIASES = {"bosh3": "rk23", "dopri5": "rk45"}
METHODS = tuple(TABLEAUS) + tuple(ALIASES)
NORMS = ("rms", "max")


def method_name(method: str) -> str:
    """The tableau name of ``method`` (aliases resolved); ValueError if unknown."""
    meth = ALIASES.get(method, method)
    if meth not in TABLEAUS:
        raise ValueError(f"unknown method {method!r} (choose {', '.join(METHODS)})")
    return meth


def add_scaled(y: torch.Tensor, k: torch.Tensor, c: float) -> torch.Tensor:
    """y + c k with a Python float c (one fused kernel)."""
    return torch.add(y, k, alpha=c)


def rk_step(tab: Tableau, rhs: Rhs, t, y: torch.Tensor, k1: torch.Tensor, h, nz: torch.Tensor | None,
            axpy: Callable = add_scaled) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """One explicit RK step of size h [s] from (t, y (B, d)) with k1 = rhs(t, y, nz).

    Returns y_new (B, d) and the stages [k_1, ..., k_s]; for an FSAL tableau the last stage is
    rhs(t + h, y_new), the next step's k1.  t and h are floats, or 0-d tensors with
    ``axpy(y, k, c) = y + c * k`` (the torch.compile-d step)."""
    ks = [k1]
    for i in range(1, len(tab.c)):
        yi = y
        for aij, kj in zip(tab.a[i], ks):
            if aij != 0.0:
                yi = axpy(yi, kj, h * aij)
        if tab.fsal and i == len(tab.c) - 1:
            ks.append(rhs(t + h, yi, nz))  # last row of a == b: yi is y_new
            return yi, ks
        ks.append(rhs(t + tab.c[i] * h, yi, nz))
    y_new = y
    for bj, kj in zip(tab.b, ks):
        if bj != 0.0:
            y_new = axpy(y_new, kj, h * bj)
    return y_new, ks


def error_norm_tensor(err: torch.Tensor, scale: torch.Tensor, norm: str) -> torch.Tensor:
    """Scaled norm of an error (B, d) as a 0-d tensor (no host sync; usable inside a
    torch.compile-d step): "rms" over the whole batch (torchdiffeq, torch-ACA) or "max", the
    worst sample's RMS norm."""
    r = err / scale
    if norm == "rms":
        return r.pow(2).mean().sqrt()
    if norm == "max":
        return r.pow(2).mean(dim=1).max().sqrt()
    raise ValueError(f"unknown norm {norm!r} (choose {', '.join(NORMS)})")


def error_norm(err: torch.Tensor, scale: torch.Tensor, norm: str) -> float:
    """:func:`error_norm_tensor` as a float."""
    return float(error_norm_tensor(err, scale, norm))


def error_ratio_tensor(tab: Tableau, ks: list[torch.Tensor], h, y: torch.Tensor, y_new: torch.Tensor,
                       rtol: float, atol: float, norm: str) -> torch.Tensor:
    """Embedded error estimate of a step over its tolerance (<= 1: accept) as a 0-d tensor, on
    detached stages (no gradient).  h [s]: a float, or a 0-d tensor (the compiled step)."""
    err = None
    for ej, kj in zip(tab.e, ks):
        if ej != 0.0:
            kd = kj.detach()
            if isinstance(h, torch.Tensor):
                term = kd * (h.detach() * ej)
                err = term if err is None else err + term
            else:
                err = kd * (h * ej) if err is None else torch.add(err, kd, alpha=h * ej)
    sc = atol + rtol * torch.maximum(y.detach().abs(), y_new.detach().abs())
    return error_norm_tensor(err, sc, norm)


def error_ratio(tab: Tableau, ks: list[torch.Tensor], h: float, y: torch.Tensor, y_new: torch.Tensor,
                rtol: float, atol: float, norm: str) -> float:
    """Embedded error estimate of a step over its tolerance (<= 1: accept); no gradient."""
    with torch.no_grad():
        return float(error_ratio_tensor(tab, ks, h, y, y_new, rtol, atol, norm))


def initial_step(tab: Tableau, rhs: Rhs, t0: float, T: float, y: torch.Tensor, k1: torch.Tensor,
                 nz: torch.Tensor | None, rtol: float, atol: float, norm: str) -> float:
    """Hairer, Norsett & Wanner's first trial step (II.4) [s]; one extra rhs evaluation."""
    with torch.no_grad():
        yd = y.detach()
        sc = atol + rtol * yd.abs()
        d0 = error_norm(yd, sc, norm)
        d1 = error_norm(k1.detach(), sc, norm)
        hh = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
        hh = min(hh, T - t0)
        y1 = yd + hh * k1.detach()
        d2 = error_norm(rhs(t0 + hh, y1, nz).detach() - k1.detach(), sc, norm) / hh
        h1 = max(1e-6, hh * 1e-3) if max(d1, d2) <= 1e-15 else (0.01 / max(d1, d2)) ** (1.0 / tab.order)
        return min(100 * hh, h1, T - t0)


@dataclass(frozen=True)
class StepControl:
    """Step-size controller: h x safety x ratio^(-1/order), within [dfactor, ifactor] after an
    accepted step and [dfactor, 1] after a rejected one."""

    safety: float = 0.9
    ifactor: float = 10.0
    dfactor: float = 0.2

    def factor(self, ratio: float, order: int, accepted: bool) -> float:
        if accepted:
            if ratio == 0.0:
                return self.ifactor
            return min(self.ifactor, max(self.dfactor, self.safety * ratio ** (-1.0 / order)))
        if not math.isfinite(ratio):
            return self.dfactor
        return min(1.0, max(self.dfactor, self.safety * ratio ** (-1.0 / order)))
