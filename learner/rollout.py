"""Batched closed-loop rollouts x' = f(x, pi(t, x)) with the running cost as an extra state.

One small entry point, :func:`rollout`, in the style of torchdiffeq's ``odeint``: an explicit
Runge-Kutta loop driven by a Butcher tableau (Bogacki-Shampine RK23, Dormand-Prince RK45,
classic RK4, midpoint, Euler), either adaptive with one step size shared by the whole batch
or with a fixed step.  Adaptive step control follows the paper's implementation: the error
estimate and the step-size search run under ``no_grad`` (the step sizes are constants to
autograd) and only the accepted steps stay in the graph, so ``J.mean().backward()``
differentiates the accepted discrete trajectory.  A rejected trial's graph is dropped at
once.  Works in float32 or float64, on CPU or CUDA (whatever ``x0`` lives on).
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import torch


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
ALIASES = {"bosh3": "rk23", "dopri5": "rk45", "rk45": "rk45", "rk23": "rk23"}


class RolloutError(RuntimeError):
    """The integration failed (non-finite state, step size underflow, too many steps)."""


@dataclass
class RolloutResult:
    """J, running, terminal: (B,) total, integrated running and terminal cost.  xT: (B, n).
    steps / rejected: accepted / rejected steps; nfe: right-hand-side evaluations.
    t, x: accepted times (S+1,) and states (S+1, B, n) if ``return_traj``."""

    J: torch.Tensor
    running: torch.Tensor
    terminal: torch.Tensor
    xT: torch.Tensor
    steps: int
    rejected: int
    nfe: int
    t: list[float] = field(default_factory=list)
    x: torch.Tensor | None = None


def closed_loop_rhs(problem, policy) -> Callable:
    """rhs(t: float, y (B, n+1), nz (B, n) or None) -> y' (B, n+1) = (f(x, u), L(x, u)),
    u = pi(t, x + nz).  Uses the policy's fused closure when it has one and the problem's
    component functions (one stack for f and L together) when available."""
    u_of = policy.fused() if hasattr(policy, "fused") else policy
    n = problem.n
    comp = hasattr(problem, "_f") and hasattr(problem, "_L")
    if comp:
        from factory.problems.ops import get_ops

        ops = get_ops("torch")

    def rhs(t: float, y: torch.Tensor, nz: torch.Tensor | None) -> torch.Tensor:
        x = y[:, :n]
        u = u_of(t, x if nz is None else x + nz)
        if comp:
            xs, us = list(x.unbind(-1)), list(u.unbind(-1))
            parts = problem._f(xs, us, ops) + [problem._L(xs, us, ops)]
            try:  # the common case: every component a (B,) tensor (skips the shim's broadcasting)
                return torch.stack(parts, dim=-1)
            except (TypeError, RuntimeError):
                return ops.pack(parts)
        return torch.cat([problem.f(x, u), problem.L(x, u).unsqueeze(-1)], dim=-1)

    return rhs


_COMPILED: dict = {}


def _compiled_trial(problem, meth: str, policy):
    """torch.compile-d RK trial ``(t, h, y, k1, nz, P) -> (y_new, [k1, ..., k_s])`` with t, h
    0-d tensors and P the policy's folded parameters (cached per problem and network shape)."""
    from factory.problems.ops import get_ops

    from .policy import fused_apply

    fast = next(policy.parameters()).dtype == torch.float32
    key = (type(problem).__qualname__, problem.params_json(), meth, policy.activation, policy.depth, policy.bounded,
           fast)
    fn = _COMPILED.get(key)
    if fn is not None:
        return fn
    tab, n, ops = TABLEAUS[meth], problem.n, get_ops("torch")
    act, depth, bounded = policy.activation, policy.depth, policy.bounded

    def rhs(t, y, nz, P):
        x = y[:, :n]
        u = fused_apply(P, t, x if nz is None else x + nz, act, depth, bounded, fast_tanh=fast)
        xs, us = list(x.unbind(-1)), list(u.unbind(-1))
        return ops.pack(problem._f(xs, us, ops) + [problem._L(xs, us, ops)])

    def trial(t, h, y, k1, nz, P):
        ks = [k1]
        for i in range(1, len(tab.c)):
            yi = y
            for aij, kj in zip(tab.a[i], ks):
                if aij != 0.0:
                    yi = yi + (h * aij) * kj
            ks.append(rhs(t + tab.c[i] * h, yi, nz, P))
        if tab.fsal:
            return yi, ks
        y_new = y
        for bj, kj in zip(tab.b, ks):
            if bj != 0.0:
                y_new = y_new + (h * bj) * kj
        return y_new, ks

    fn = _COMPILED[key] = torch.compile(trial, dynamic=False)
    return fn


def _error_norm(err: torch.Tensor, scale: torch.Tensor, norm: str) -> float:
    r = err / scale
    if norm == "rms":  # the whole batch as one state (torchdiffeq, torch-ACA)
        return float(r.pow(2).mean().sqrt())
    if norm == "max":  # the worst sample's RMS norm
        return float(r.pow(2).mean(dim=1).max().sqrt())
    raise ValueError(f"unknown norm {norm!r} (rms or max)")


def rollout(policy, problem, x0: torch.Tensor, t0: float = 0.0, T: float | None = None,
            method: str = "rk23", rtol: float = 1e-5, atol: float = 1e-5, step_size: float | None = None,
            n_steps: int | None = None, h0: float | None = None, noise: float | Sequence[float] = 0.0,
            generator: torch.Generator | None = None, norm: str = "rms", max_steps: int = 100_000,
            safety: float = 0.9, ifactor: float = 10.0, dfactor: float = 0.2,
            return_traj: bool = False, compile: bool = False) -> RolloutResult:
    """Integrate the closed loop of ``policy`` on ``problem`` from ``x0`` over [t0, T].

    Args:
        policy: a :class:`~learner.policy.Policy` or any ``u = pi(t: float, x (B, n))``.
        problem: a :class:`factory.problems.Problem` (torch-batched f, L, M).
        x0: (B, n) initial states (dtype and device decide the computation's).
        t0, T: time interval [s] (T defaults to ``problem.T``).
        method: ``rk23`` (``bosh3``), ``rk45`` (``dopri5``): adaptive unless a fixed step is
            given; ``rk4``, ``midpoint``, ``euler``: fixed step only.
        rtol, atol: adaptive tolerances; the error of a step is measured on (x, running cost)
            with ``norm`` "rms" (whole batch, as torchdiffeq) or "max" (worst sample).
        step_size / n_steps: fixed-step mode (one of them).
        h0: first trial step of the adaptive mode (default: Hairer's estimate).
        noise: sigma (scalar or (n,)): the controller sees x + nz, nz uniform in [-sigma, sigma],
            drawn once per step (held over its stages) from ``generator``.
        max_steps: accepted + rejected step limit (RolloutError beyond).
        return_traj: keep the accepted times and states.
        compile: run each RK trial (all stages: policy, dynamics, running cost) as one
            ``torch.compile``-d graph (needs a Policy; compiles once per problem / method /
            network shape / batch size, ~1 min on a laptop CPU; see
            benchmarks/results/rollout_speed.md).

    Returns:
        :class:`RolloutResult` with J = running + M(x(T)) differentiable w.r.t. the policy's
        parameters and x0.
    """
    meth = ALIASES.get(method, method)
    if meth not in TABLEAUS:
        raise ValueError(f"unknown method {method!r} (choose {', '.join(list(ALIASES) + ['rk4', 'midpoint', 'euler'])})")
    tab = TABLEAUS[meth]
    T = float(problem.T if T is None else T)
    t0 = float(t0)
    if not T > t0:
        raise ValueError(f"need T > t0, got t0={t0}, T={T}")
    if x0.dim() != 2 or x0.shape[1] != problem.n:
        raise ValueError(f"x0 must be (B, {problem.n}), got {tuple(x0.shape)}")
    fixed = step_size is not None or n_steps is not None
    if not fixed and tab.e is None:
        raise ValueError(f"method {method!r} has no error estimate: give step_size or n_steps")
    B, n = x0.shape
    rhs = closed_loop_rhs(problem, policy)
    sig = None
    if isinstance(noise, torch.Tensor) or any(float(s) != 0.0 for s in torch.as_tensor(noise).reshape(-1)):
        sig = torch.as_tensor(noise, dtype=x0.dtype, device=x0.device).reshape(-1)
        if sig.numel() not in (1, n):
            raise ValueError(f"noise must be a scalar or {n} values")

    def draw():
        if sig is None:
            return None
        r = torch.rand(B, n, generator=generator, dtype=x0.dtype, device=x0.device) if generator is not None \
            and generator.device == x0.device else torch.rand(B, n, generator=generator).to(x0)
        return (2.0 * r - 1.0) * sig

    y = torch.cat([x0, x0.new_zeros(B, 1)], dim=1)
    t, steps, rejected, nfe = t0, 0, 0, 0
    ts, xs = [t0], [x0] if return_traj else None
    nz = draw()
    k1 = rhs(t, y, nz)
    nfe += 1

    def trial(t, y, k1, h, nz):
        ks = [k1]
        for i in range(1, len(tab.c)):
            yi = y
            for aij, kj in zip(tab.a[i], ks):
                if aij != 0.0:
                    yi = torch.add(yi, kj, alpha=h * aij)
            if tab.fsal and i == len(tab.c) - 1:
                y_new = yi  # last row of a == b
                ks.append(rhs(t + h, y_new, nz))
                return y_new, ks
            ks.append(rhs(t + tab.c[i] * h, yi, nz))
        y_new = y
        for bj, kj in zip(tab.b, ks):
            if bj != 0.0:
                y_new = torch.add(y_new, kj, alpha=h * bj)
        return y_new, ks

    if compile:
        if not hasattr(policy, "fused_params"):
            raise ValueError("compile=True needs a learner.Policy")
        P = tuple(policy.fused_params())
        ctrial = _compiled_trial(problem, meth, policy)

        def trial(t, y, k1, h, nz):  # noqa: F811 - the compiled variant
            return ctrial(x0.new_tensor(t), x0.new_tensor(h), y, k1, nz, P)

    if fixed:
        if n_steps is None:
            n_steps = max(1, math.ceil((T - t0) / float(step_size) - 1e-9))
        h = (T - t0) / int(n_steps)
        for s in range(int(n_steps)):
            y, ks = trial(t, y, k1, h, nz)
            nfe += len(ks) - 1
            t = t0 + (s + 1) * h
            steps += 1
            if return_traj:
                ts.append(t)
                xs.append(y[:, :n])
            if s + 1 < n_steps:
                nz_new = draw()
                if tab.fsal and nz_new is None:
                    k1 = ks[-1]
                else:
                    nz = nz_new
                    k1 = rhs(t, y, nz)
                    nfe += 1
    else:
        e = tab.e
        with torch.no_grad():
            if h0 is None:  # Hairer, Norsett & Wanner, II.4
                yd = y.detach()
                sc = atol + rtol * yd.abs()
                d0 = _error_norm(yd, sc, norm)
                d1 = _error_norm(k1.detach(), sc, norm)
                hh = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
                hh = min(hh, T - t0)
                y1 = yd + hh * k1.detach()
                d2 = _error_norm(rhs(t0 + hh, y1, nz).detach() - k1.detach(), sc, norm) / hh
                nfe += 1
                h1 = max(1e-6, hh * 1e-3) if max(d1, d2) <= 1e-15 else (0.01 / max(d1, d2)) ** (1.0 / tab.order)
                h = min(100 * hh, h1, T - t0)
            else:
                h = float(h0)
        if not (math.isfinite(h) and h > 0):
            raise RolloutError("non-finite initial step (the closed-loop right-hand side is not finite)")
        span = T - t0
        while t < T - 1e-12 * span:
            if steps + rejected >= max_steps:
                raise RolloutError(f"more than {max_steps} steps (t = {t:.6g} of {T:g})")
            last = t + h >= T - 1e-10 * span or t + 1.01 * h >= T
            if last:
                h = T - t
            y_new, ks = trial(t, y, k1, h, nz)
            nfe += len(ks) - 1
            with torch.no_grad():
                err = None
                for ej, kj in zip(e, ks):
                    if ej != 0.0:
                        err = kj * (h * ej) if err is None else torch.add(err, kj, alpha=h * ej)
                sc = atol + rtol * torch.maximum(y.detach().abs(), y_new.detach().abs())
                ratio = _error_norm(err, sc, norm)
            if math.isfinite(ratio) and ratio <= 1.0:
                t = T if last else t + h
                y = y_new
                steps += 1
                if return_traj:
                    ts.append(t)
                    xs.append(y[:, :n])
                nz_new = draw()
                if tab.fsal and nz_new is None:
                    k1 = ks[-1]
                elif t < T:
                    nz = nz_new
                    k1 = rhs(t, y, nz)
                    nfe += 1
                fac = ifactor if ratio == 0.0 else min(ifactor, max(dfactor, safety * ratio ** (-1.0 / tab.order)))
            else:
                rejected += 1
                fac = dfactor if not math.isfinite(ratio) else min(1.0, max(dfactor, safety * ratio ** (-1.0 / tab.order)))
            del ks, y_new
            h = h * fac
            if not h >= 1e-12 * span:
                raise RolloutError(f"step size underflow at t = {t:.6g} (state not finite or too stiff)")
    xT = y[:, :n]
    running = y[:, n]
    terminal = problem.M(xT)
    res = RolloutResult(J=running + terminal, running=running, terminal=terminal, xT=xT, steps=steps,
                        rejected=rejected, nfe=nfe, t=ts)
    if return_traj:
        res.x = torch.stack(xs)
    if not bool(torch.isfinite(res.J.detach()).all()):
        raise RolloutError("non-finite cost (the closed loop diverged)")
    return res


def evaluate_cost(policy, problem, x0, method: str | None = None, rtol: float = 1e-7, atol: float = 1e-7,
                  noise=0.0, seed: int | None = 0, dtype=torch.float64, chunk: int = 4096, **kw):
    """Closed-loop costs J (N,) of ``policy`` from initial states x0 (N, n) (numpy or torch),
    without gradients, in ``dtype``; returns a numpy array (NaN where a chunk diverged)."""
    import numpy as np

    method = method or problem.defaults("finetune").get("method", "rk23")
    x0 = torch.as_tensor(np.asarray(x0, dtype=np.float64) if not isinstance(x0, torch.Tensor) else x0)
    x0 = x0.to(dtype)
    pol = copy.deepcopy(policy).to(dtype) if hasattr(policy, "to") else policy
    gen = torch.Generator().manual_seed(seed) if seed is not None else None
    out = []
    with torch.no_grad():
        for i in range(0, x0.shape[0], chunk):
            try:
                out.append(rollout(pol, problem, x0[i:i + chunk], method=method, rtol=rtol, atol=atol,
                                   noise=noise, generator=gen, **kw).J.cpu().numpy())
            except RolloutError:
                out.append(np.full(min(chunk, x0.shape[0] - i), np.nan))
    return np.concatenate(out)
