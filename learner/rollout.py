"""Batched closed-loop rollouts x' = f(x, pi(t, x)) with the running cost as an extra state.

One small entry point, :func:`rollout`, in the style of torchdiffeq's ``odeint``: an explicit
Runge-Kutta step driven by a Butcher tableau (:mod:`learner.rk`: Bogacki-Shampine RK23,
Dormand-Prince RK45, classic RK4, midpoint, Euler) and two drivers, adaptive with one step size
shared by the whole batch (:func:`integrate_adaptive`) or with a fixed step
(:func:`integrate_fixed`).  Adaptive step control follows the paper's implementation: the error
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

import numpy as np
import torch

from .rk import TABLEAUS, Rhs, StepControl, Stepper, Tableau, error_ratio, initial_step, method_name, rk_step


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

    stack: list[bool] = []  # decided on the first call: may the components be stacked as they are?

    def rhs(t: float, y: torch.Tensor, nz: torch.Tensor | None) -> torch.Tensor:
        x = y[:, :n]
        u = u_of(t, x if nz is None else x + nz)
        if comp:
            xs, us = list(x.unbind(-1)), list(u.unbind(-1))
            parts = problem._f(xs, us, ops) + [problem._L(xs, us, ops)]
            if not stack:  # the common case: every component a (B,) tensor (skips the shim's broadcasting)
                stack.append(all(isinstance(p, torch.Tensor) and p.shape == parts[0].shape for p in parts))
            return torch.stack(parts, dim=-1) if stack[0] else ops.pack(parts)
        return torch.cat([problem.f(x, u), problem.L(x, u).unsqueeze(-1)], dim=-1)

    return rhs


_COMPILED: dict = {}


def _axpy_tensor(y: torch.Tensor, k: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    return y + c * k


def _compiled_trial(problem, meth: str, policy):
    """torch.compile-d RK trial ``(t, h, y, k1, nz, P) -> (y_new, [k1, ..., k_s])`` with t, h
    0-d tensors and P the policy's folded parameters (cached per problem and network shape)."""
    from factory.problems.ops import get_ops

    from .policy import fused_apply

    fast = next(policy.parameters()).dtype == torch.float32
    mode = policy.squash if policy.bounded else None
    key = (problem.key(), meth, policy.activation, policy.depth, mode, fast)
    fn = _COMPILED.get(key)
    if fn is not None:
        return fn
    tab, n, ops = TABLEAUS[meth], problem.n, get_ops("torch")
    act, depth, bounded = policy.activation, policy.depth, mode

    def rhs(t, y, nz, P):
        x = y[:, :n]
        u = fused_apply(P, t, x if nz is None else x + nz, act, depth, bounded, fast_tanh=fast)
        xs, us = list(x.unbind(-1)), list(u.unbind(-1))
        return ops.pack(problem._f(xs, us, ops) + [problem._L(xs, us, ops)])

    def trial(t, h, y, k1, nz, P):
        return rk_step(tab, lambda ti, yi, nzi: rhs(ti, yi, nzi, P), t, y, k1, h, nz, axpy=_axpy_tensor)

    fn = _COMPILED[key] = torch.compile(trial, dynamic=False)
    return fn


class _Noise:
    """Measurement noise nz (B, n) uniform in [-sigma, sigma], one draw per step (or nothing)."""

    def __init__(self, noise, generator: torch.Generator | None, x0: torch.Tensor):
        B, n = x0.shape
        self.B, self.n, self.like, self.generator = B, n, x0, generator
        self.sigma = None
        if isinstance(noise, torch.Tensor) or any(float(s) != 0.0 for s in torch.as_tensor(noise).reshape(-1)):
            self.sigma = torch.as_tensor(noise, dtype=x0.dtype, device=x0.device).reshape(-1)
            if self.sigma.numel() not in (1, n):
                raise ValueError(f"noise must be a scalar or {n} values")

    def draw(self) -> torch.Tensor | None:
        if self.sigma is None:
            return None
        x0, gen = self.like, self.generator
        r = torch.rand(self.B, self.n, generator=gen, dtype=x0.dtype, device=x0.device) if gen is not None \
            and gen.device == x0.device else torch.rand(self.B, self.n, generator=gen).to(x0)
        return (2.0 * r - 1.0) * self.sigma


@dataclass
class _Path:
    """What a driver returns: the final y (B, n + 1), step counts, and the accepted path."""

    y: torch.Tensor
    steps: int
    rejected: int
    nfe: int
    t: list[float]
    x: list[torch.Tensor] | None


def integrate_fixed(step: Stepper, rhs: Rhs, tab: Tableau, t0: float, T: float, y: torch.Tensor,
                    noise: _Noise, n_steps: int, n: int, keep: bool) -> _Path:
    """``n_steps`` equal steps over [t0, T] from y (B, n + 1); noise drawn once per step."""
    nz = noise.draw()
    k1 = rhs(t0, y, nz)
    nfe, h, t = 1, (T - t0) / int(n_steps), t0
    ts, xs = [t0], [y[:, :n]] if keep else None
    for s in range(int(n_steps)):
        y, ks = step(t, y, k1, h, nz)
        nfe += len(ks) - 1
        t = t0 + (s + 1) * h
        if keep:
            ts.append(t)
            xs.append(y[:, :n])
        if s + 1 < n_steps:
            nz_new = noise.draw()
            if tab.fsal and nz_new is None:
                k1 = ks[-1]
            else:
                nz = nz_new
                k1 = rhs(t, y, nz)
                nfe += 1
    return _Path(y, int(n_steps), 0, nfe, ts, xs)


def integrate_adaptive(step: Stepper, rhs: Rhs, tab: Tableau, t0: float, T: float, y: torch.Tensor,
                       noise: _Noise, n: int, keep: bool, rtol: float, atol: float, norm: str,
                       h0: float | None, max_steps: int, control: StepControl) -> _Path:
    """Adaptive steps over [t0, T] from y (B, n + 1), one step size for the batch.  The step
    search runs under ``no_grad``; only accepted steps stay in the autograd graph."""
    nz = noise.draw()
    k1 = rhs(t0, y, nz)
    nfe, t, steps, rejected = 1, t0, 0, 0
    ts, xs = [t0], [y[:, :n]] if keep else None
    if h0 is None:
        h = initial_step(tab, rhs, t0, T, y, k1, nz, rtol, atol, norm)
        nfe += 1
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
        y_new, ks = step(t, y, k1, h, nz)
        nfe += len(ks) - 1
        ratio = error_ratio(tab, ks, h, y, y_new, rtol, atol, norm)
        accepted = math.isfinite(ratio) and ratio <= 1.0
        if accepted:
            t = T if last else t + h
            y = y_new
            steps += 1
            if keep:
                ts.append(t)
                xs.append(y[:, :n])
            nz_new = noise.draw()
            if tab.fsal and nz_new is None:
                k1 = ks[-1]
            elif t < T:
                nz = nz_new
                k1 = rhs(t, y, nz)
                nfe += 1
        else:
            rejected += 1
        del ks, y_new
        h = h * control.factor(ratio, tab.order, accepted)
        if not h >= 1e-12 * span:
            raise RolloutError(f"step size underflow at t = {t:.6g} (state not finite or too stiff)")
    return _Path(y, steps, rejected, nfe, ts, xs)


def _stepper(tab: Tableau, meth: str, rhs: Rhs, policy, problem, x0: torch.Tensor, compile: bool) -> Stepper:
    """The RK step of a rollout: the tableau-driven :func:`learner.rk.rk_step` on ``rhs``, or its
    torch.compile-d twin on the policy's folded parameters."""
    if not compile or getattr(policy, "head", "plain") != "plain":  # the LQR-residual head: eager steps
        return lambda t, y, k1, h, nz: rk_step(tab, rhs, t, y, k1, h, nz)
    if not hasattr(policy, "fused_params"):
        raise ValueError("compile=True needs a learner.Policy")
    P = tuple(policy.fused_params())
    ctrial = _compiled_trial(problem, meth, policy)
    return lambda t, y, k1, h, nz: ctrial(x0.new_tensor(t), x0.new_tensor(h), y, k1, nz, P)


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
        step_size / n_steps: fixed-step mode (one of them; step_size [s] > 0, n_steps >= 1).
        h0: first trial step of the adaptive mode (default: Hairer's estimate).
        noise: sigma (scalar or (n,)): the controller sees x + nz, nz uniform in [-sigma, sigma],
            drawn once per step (held over its stages) from ``generator``.
        max_steps: accepted + rejected step limit (RolloutError beyond).
        safety, ifactor, dfactor: the step-size controller (:class:`learner.rk.StepControl`).
        return_traj: keep the accepted times and states.
        compile: run each RK trial (all stages: policy, dynamics, running cost) as one
            ``torch.compile``-d graph (needs a Policy; compiles once per problem / method /
            network shape / batch size, ~1 min on a laptop CPU; see
            benchmarks/results/rollout_speed.md).

    Returns:
        :class:`RolloutResult` with J = running + M(x(T)) differentiable w.r.t. the policy's
        parameters and x0.
    """
    meth = method_name(method)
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
    if step_size is not None and not (math.isfinite(float(step_size)) and float(step_size) > 0):
        raise ValueError(f"step_size must be a finite number > 0, got {step_size}")
    if n_steps is not None and int(n_steps) < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    B, n = x0.shape
    rhs = closed_loop_rhs(problem, policy)
    noise_src = _Noise(noise, generator, x0)
    step = _stepper(tab, meth, rhs, policy, problem, x0, compile)
    y = torch.cat([x0, x0.new_zeros(B, 1)], dim=1)
    if fixed:
        if n_steps is None:
            n_steps = max(1, math.ceil((T - t0) / float(step_size) - 1e-9))
        path = integrate_fixed(step, rhs, tab, t0, T, y, noise_src, int(n_steps), n, return_traj)
    else:
        path = integrate_adaptive(step, rhs, tab, t0, T, y, noise_src, n, return_traj, rtol, atol, norm, h0,
                                  max_steps, StepControl(safety, ifactor, dfactor))
    xT = path.y[:, :n]
    running = path.y[:, n]
    terminal = problem.M(xT)
    res = RolloutResult(J=running + terminal, running=running, terminal=terminal, xT=xT, steps=path.steps,
                        rejected=path.rejected, nfe=path.nfe, t=path.t,
                        x=torch.stack(path.x) if return_traj else None)
    if not bool(torch.isfinite(res.J.detach()).all()):
        raise RolloutError("non-finite cost (the closed loop diverged)")
    return res


def rollout_cost(policy, problem, x0, method: str | None = None, rtol: float = 1e-7, atol: float = 1e-7,
                 noise=0.0, seed: int | None = 0, dtype=torch.float64, chunk: int = 4096, **kw) -> np.ndarray:
    """Closed-loop costs J (N,) of ``policy`` from initial states x0 (N, n) (numpy or torch),
    without gradients, in ``dtype``, by :func:`rollout` in chunks of ``chunk`` states; a numpy
    array (NaN where a chunk diverged)."""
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
