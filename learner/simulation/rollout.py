"""Batched closed-loop rollouts x' = f(x, pi(t, x)) with the running cost as an extra state.

One small entry point, :func:`rollout`, in the style of torchdiffeq's ``odeint``: an explicit
Runge-Kutta step driven by a Butcher tableau (:mod:`learner.simulation.rk`: Bogacki-Shampine RK23,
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
import sys
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch

from learner.simulation.rk import (NORMS, TABLEAUS, Rhs, StepControl, Tableau, error_ratio_tensor, initial_step, method_name,
                 rk_step)
from factory.problems.ops import get_ops
from learner.model.policy import fused_apply, fused_lqr_apply
from factory.common.progress import verbosity

# step(t [s], y (B, d), k1 (B, d), h [s], nz (B, n) or None) -> (y_new (B, d), k_s (B, d), ratio):
# one RK trial; ratio (a float or a 0-d tensor, None in fixed-step mode) is its error over the tolerance
Trial = Callable[[float, torch.Tensor, torch.Tensor, float, "torch.Tensor | None"],
                 "tuple[torch.Tensor, torch.Tensor, torch.Tensor | float | None]"]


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


# torch.compile-d steps and right-hand sides by (kind, problem key, method, network shape, ...)
_COMPILED: dict = {}
# the batch size from which rollout(compile=None) compiles (float32 CPU training rollouts of a
# Policy): from there on the compiled step's saving per iteration repays its one-off compilation
# within a fine-tuning run (benchmarks/results/rollout_speed.md)
AUTO_COMPILE_MIN_BATCH = 512
_WARNED: list[str] = []
# torch.compile's backend for the compiled steps ("aot_eager" traces and differentiates the same
# single graph without generating code: the tests use it to keep their compilation short)
COMPILE_BACKEND = "inductor"


def _axpy_tensor(y: torch.Tensor, k: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    return y + c * k


def _warn_once(msg: str) -> None:
    if msg not in _WARNED:
        _WARNED.append(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=3)


class _Compiled:
    """A torch.compile-d function with its eager twin: the first call, which compiles the
    forward graph, is timed (``seconds``; printed once at verbosity 2), and if compilation fails (no C++ compiler, an
    unsupported Python, an inductor error) a warning is given once and the eager twin runs from
    then on (a genuine error of the computation is raised by the twin as well)."""

    def __init__(self, fn: Callable, eager: Callable, label: str):
        self.eager, self.label, self.seconds, self.calls = eager, label, None, 0
        try:
            self.fn = torch.compile(fn, dynamic=False, backend=COMPILE_BACKEND)
        except Exception as e:  # e.g. "Dynamo is not supported on this Python"
            self.fn = None
            self._failed(e)

    def _failed(self, e: Exception) -> None:
        line = (str(e).strip().splitlines() or [""])[0][:200]
        _warn_once(f"torch.compile is unavailable ({type(e).__name__}: {line}); rollouts run eagerly")
        self.fn = None

    def __call__(self, *args):
        if self.fn is None:
            return self.eager(*args)
        first = self.calls == 0
        t0 = time.perf_counter()
        try:
            out = self.fn(*args)
        except Exception as e:
            self._failed(e)
            return self.eager(*args)
        self.calls += 1
        if first:
            self.seconds = time.perf_counter() - t0

            if verbosity() >= 2:
                print(f"rollout: compiled the {self.label} in {self.seconds:.1f} s (its backward compiles on the "
                      "first backward pass)", file=sys.stderr, flush=True)
        return out


def compile_seconds() -> float:
    """Seconds spent on the first (compiling) calls of every compiled step and right-hand side
    of this process so far (0 if none)."""
    return sum(c.seconds or 0.0 for c in _COMPILED.values() if isinstance(c, _Compiled))


def _compiled(problem, meth: str, policy, kind: str, rtol: float = 0.0, atol: float = 0.0,
              norm: str = "rms") -> "_Compiled":
    """The cached compiled ``kind`` for a problem, method and network shape, on the policy's
    folded parameters P (:meth:`Policy.fused_params`), t and h 0-d tensors:

    * ``"step"``: ``(t, h, y, k1, nz, P, fL) -> (y_new, k_s, ratio)``, one whole RK trial (every
      stage: policy, dynamics, running cost, the stage combinations) and, for an adaptive
      tableau, its embedded error estimate over the tolerance (a 0-d tensor; no gradient);
    * ``"fixed"``: the same without the error estimate (ratio None);
    * ``"rhs"``: ``(t, y, nz, P, fL) -> y'`` (a fresh k1 after a noise draw or for a non-FSAL
      tableau);

    fL: the problem's (f, L) as a traced graph (:func:`_traced_dynamics`).

    float32 graphs use :func:`learner.model.policy.rational_tanh` (fuses with its neighbours).  For the
    LQR-residual head P ends with the head's constants (:meth:`Policy.head_constants`) and the policy is
    :func:`learner.model.policy.fused_lqr_apply` (library tanh: its anchor's tangents use tanh's slope)."""

    fast = next(policy.parameters()).dtype == torch.float32
    mode = policy.squash if policy.bounded else None
    act, depth = policy.activation, policy.depth
    head = getattr(policy, "head", "plain")
    nH = 0 if head == "plain" else 4 + (policy.lqr_dK is not None)  # len(policy.head_constants())
    key = ((kind, problem.key(), meth, act, depth, mode, fast, head, nH)
           + ((rtol, atol, norm) if kind == "step" else ()))
    fn = _COMPILED.get(key)
    if fn is not None:
        return fn
    nP = len(policy.fused_params())
    tab, n = TABLEAUS[meth], problem.n

    def make(fast_tanh: bool):
        def rhs(t, y, nz, P, fL):
            x = y[:, :n]
            xm = x if nz is None else x + nz
            if head == "plain":
                u = fused_apply(P, t, xm, act, depth, mode, fast_tanh=fast_tanh)
            else:
                u = fused_lqr_apply(P[:nP], P[nP:], t, xm, act, depth, mode)
            return fL(x, u)

        if kind == "rhs":
            return rhs

        def step(t, h, y, k1, nz, P, fL):
            y_new, ks = rk_step(tab, lambda ti, yi, nzi: rhs(ti, yi, nzi, P, fL), t, y, k1, h, nz,
                                axpy=_axpy_tensor)
            ratio = error_ratio_tensor(tab, ks, h, y, y_new, rtol, atol, norm) if kind == "step" else None
            return y_new, ks[-1], ratio

        return step

    label = {"step": f"{meth} step", "fixed": f"{meth} fixed step", "rhs": "right-hand side"}[kind]
    fn = _COMPILED[key] = _Compiled(make(fast), make(False), label)
    return fn


_TRACED: dict = {}


def _traced_dynamics(problem, B: int, dtype: torch.dtype, device: torch.device):
    """``fL(x (B, n), u (B, m)) -> (f, L) (B, n + 1)`` of the problem's component functions as
    an FX graph of torch operators (``make_fx``, cached per problem key, batch size, dtype and
    device).  Tracing runs the problem's Python once, so its numpy constants and Python control
    flow (``float(self.u_d[i])``, ``A.tolist()``, ``if W[i][j] != 0``) become constants of the
    graph instead of breaking the compiled step into pieces (the component functions also
    build CasADi expressions, so they cannot branch on the values of their inputs)."""
    key = (problem.key(), B, dtype, device)
    gm = _TRACED.get(key)
    if gm is None:
        from torch.fx.experimental.proxy_tensor import make_fx


        ops = get_ops("torch")

        def fL(x, u):
            xs, us = list(x.unbind(-1)), list(u.unbind(-1))
            return ops.pack(problem._f(xs, us, ops) + [problem._L(xs, us, ops)])

        try:
            with torch.no_grad():
                gm = make_fx(fL)(torch.zeros(B, problem.n, dtype=dtype, device=device),
                                 torch.zeros(B, problem.m, dtype=dtype, device=device))
        except Exception as e:  # not traceable: dynamo traces the Python function itself (maybe in pieces)
            _warn_once(f"{problem.name}: f, L not traceable by make_fx ({type(e).__name__}); compiling them as they are")
            gm = fL
        _TRACED[key] = gm
    return gm


def compiled_available(policy, problem) -> bool:
    """Whether :func:`rollout` can compile for this policy and problem (a Policy, whose folded
    parameters and head constants describe it, and a problem with component functions _f, _L)."""
    return (hasattr(policy, "fused_params") and getattr(policy, "head", "plain") in ("plain", "lqr-residual")
            and hasattr(problem, "_f") and hasattr(problem, "_L"))


def auto_compile(policy, problem, x0: torch.Tensor) -> bool:
    """``rollout(compile=None)``: compile the steps of a float32 CPU training rollout (gradients
    on, a Policy with trainable parameters) of batch >= :data:`AUTO_COMPILE_MIN_BATCH`."""
    if not compiled_available(policy, problem) or x0.dtype != torch.float32 or x0.device.type != "cpu":
        return False
    if not torch.is_grad_enabled() or x0.shape[0] < AUTO_COMPILE_MIN_BATCH:
        return False
    return any(p.requires_grad for p in policy.parameters()) and next(policy.parameters()).dtype == torch.float32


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


def integrate_fixed(step: Trial, rhs: Rhs, tab: Tableau, t0: float, T: float, y: torch.Tensor,
                    noise: _Noise, n_steps: int, n: int, keep: bool) -> _Path:
    """``n_steps`` equal steps over [t0, T] from y (B, n + 1); noise drawn once per step."""
    nz = noise.draw()
    k1 = rhs(t0, y, nz)
    nfe, h, t = 1, (T - t0) / int(n_steps), t0
    ts, xs = [t0], [y[:, :n]] if keep else None
    for s in range(int(n_steps)):
        y, k_last, _ = step(t, y, k1, h, nz)
        nfe += len(tab.c) - 1
        t = t0 + (s + 1) * h
        if keep:
            ts.append(t)
            xs.append(y[:, :n])
        if s + 1 < n_steps:
            nz_new = noise.draw()
            if tab.fsal and nz_new is None:
                k1 = k_last
            else:
                nz = nz_new
                k1 = rhs(t, y, nz)
                nfe += 1
    return _Path(y, int(n_steps), 0, nfe, ts, xs)


def integrate_adaptive(step: Trial, rhs: Rhs, tab: Tableau, t0: float, T: float, y: torch.Tensor,
                       noise: _Noise, n: int, keep: bool, rtol: float, atol: float, norm: str,
                       h0: float | None, max_steps: int, control: StepControl,
                       first_rhs: Rhs | None = None) -> _Path:
    """Adaptive steps over [t0, T] from y (B, n + 1), one step size for the batch.  The step
    search runs under ``no_grad`` (one host sync per trial: its error ratio); only accepted
    steps stay in the autograd graph.  ``first_rhs`` (default ``rhs``): the right-hand side of
    the first-step estimate."""
    nz = noise.draw()
    k1 = rhs(t0, y, nz)
    nfe, t, steps, rejected = 1, t0, 0, 0
    ts, xs = [t0], [y[:, :n]] if keep else None
    if h0 is None:
        h = initial_step(tab, first_rhs or rhs, t0, T, y, k1, nz, rtol, atol, norm)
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
        y_new, k_last, r = step(t, y, k1, h, nz)
        nfe += len(tab.c) - 1
        ratio = float(r)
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
                k1 = k_last
            elif t < T:
                nz = nz_new
                k1 = rhs(t, y, nz)
                nfe += 1
        else:
            rejected += 1
        del k_last, y_new, r
        h = h * control.factor(ratio, tab.order, accepted)
        if not h >= 1e-12 * span:
            raise RolloutError(f"step size underflow at t = {t:.6g} (state not finite or too stiff)")
    return _Path(y, steps, rejected, nfe, ts, xs)


def _eager_trial(tab: Tableau, rhs: Rhs, adaptive: bool, rtol: float, atol: float, norm: str) -> Trial:
    """The RK trial of :func:`learner.simulation.rk.rk_step` on ``rhs`` (and its error ratio if adaptive)."""

    def trial(t, y, k1, h, nz):
        y_new, ks = rk_step(tab, rhs, t, y, k1, h, nz)
        if not adaptive:
            return y_new, ks[-1], None
        with torch.no_grad():
            return y_new, ks[-1], error_ratio_tensor(tab, ks, h, y, y_new, rtol, atol, norm)

    return trial


def _compiled_trial(tab: Tableau, meth: str, policy, problem, x0: torch.Tensor, adaptive: bool, rtol: float,
                    atol: float, norm: str) -> tuple[Trial, Rhs]:
    """The compiled whole RK trial and right-hand side on the policy's folded parameters (taken
    once per rollout, differentiably), with t and h passed as 0-d tensors so that the step
    size never causes a recompilation."""
    P = tuple(policy.fused_params()) + policy.head_constants()
    fL = _traced_dynamics(problem, x0.shape[0], x0.dtype, x0.device)
    cstep = _compiled(problem, meth, policy, "step" if adaptive else "fixed", rtol, atol, norm)
    crhs = _compiled(problem, meth, policy, "rhs")
    dt, dev = x0.dtype, x0.device

    def trial(t, y, k1, h, nz):
        return cstep(torch.tensor(t, dtype=dt, device=dev), torch.tensor(h, dtype=dt, device=dev), y, k1, nz, P, fL)

    def rhs(t, y, nz):
        return crhs(torch.tensor(t, dtype=dt, device=dev), y, nz, P, fL)

    return trial, rhs


def _check_rollout(problem, x0: torch.Tensor, t0: float, T: float, tab: Tableau, method: str,
                   step_size: float | None, n_steps: int | None, norm: str) -> bool:
    """ValueError for arguments :func:`rollout` cannot integrate with; returns whether the step is fixed."""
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
    if norm not in NORMS:
        raise ValueError(f"unknown norm {norm!r} (choose {', '.join(NORMS)})")
    return fixed


def _use_compile(compile: bool | None, policy, problem, x0: torch.Tensor) -> bool:
    """``rollout``'s ``compile`` resolved: None -> :func:`auto_compile`; True for the LQR-residual
    head without component functions falls back to eager steps, for anything else that cannot
    compile it is a ValueError."""
    if compile is None:
        return auto_compile(policy, problem, x0)
    if compile and not compiled_available(policy, problem):
        if getattr(policy, "head", "plain") != "plain":
            return False  # the LQR-residual head: eager steps
        raise ValueError("compile=True needs a learner.Policy and a problem with component functions _f, _L")
    return bool(compile)


def _result(problem, path: _Path, n: int, return_traj: bool) -> RolloutResult:
    """The costs of a driver's path; RolloutError if they are not finite."""
    xT = path.y[:, :n]
    running = path.y[:, n]
    terminal = problem.M(xT)
    res = RolloutResult(J=running + terminal, running=running, terminal=terminal, xT=xT, steps=path.steps,
                        rejected=path.rejected, nfe=path.nfe, t=path.t,
                        x=torch.stack(path.x) if return_traj else None)
    if not bool(torch.isfinite(res.J.detach()).all()):
        raise RolloutError("non-finite cost (the closed loop diverged)")
    return res


def rollout(policy, problem, x0: torch.Tensor, t0: float = 0.0, T: float | None = None,
            method: str = "rk23", rtol: float = 1e-5, atol: float = 1e-5, step_size: float | None = None,
            n_steps: int | None = None, h0: float | None = None, noise: float | Sequence[float] = 0.0,
            generator: torch.Generator | None = None, norm: str = "rms", max_steps: int = 100_000,
            safety: float = 0.9, ifactor: float = 10.0, dfactor: float = 0.2,
            return_traj: bool = False, compile: bool | None = None) -> RolloutResult:
    """Integrate the closed loop of ``policy`` on ``problem`` from ``x0`` over [t0, T].

    Args:
        policy: a :class:`~learner.model.policy.Policy` or any ``u = pi(t: float, x (B, n))``.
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
        safety, ifactor, dfactor: the step-size controller (:class:`learner.simulation.rk.StepControl`).
        return_traj: keep the accepted times and states.
        compile: run each whole RK trial (every stage: policy, dynamics, running cost, the
            stage combinations, and the error estimate) as one ``torch.compile``-d graph, the
            step-size control staying in Python (needs a Policy and a problem with component
            functions; compiles once per problem / method / tolerance / network shape / batch
            size, its time printed at verbosity 2).  None (default): on for float32 CPU
            training rollouts (gradients on) of batch >= :data:`AUTO_COMPILE_MIN_BATCH`, off
            otherwise.  Without a working compiler (no C++ compiler, an unsupported Python) a
            warning is given once and the rollout runs eagerly.

    Returns:
        :class:`RolloutResult` with J = running + M(x(T)) differentiable w.r.t. the policy's
        parameters and x0.
    """
    meth = method_name(method)
    tab = TABLEAUS[meth]
    T, t0 = float(problem.T if T is None else T), float(t0)
    fixed = _check_rollout(problem, x0, t0, T, tab, method, step_size, n_steps, norm)
    B, n = x0.shape
    rhs = closed_loop_rhs(problem, policy)
    noise_src = _Noise(noise, generator, x0)
    compiled = _use_compile(compile, policy, problem, x0)
    if compiled:
        step, step_rhs = _compiled_trial(tab, meth, policy, problem, x0, not fixed, rtol, atol, norm)
    else:
        step, step_rhs = _eager_trial(tab, rhs, not fixed, rtol, atol, norm), rhs
    y = torch.cat([x0, x0.new_zeros(B, 1)], dim=1)
    if compiled and torch.is_grad_enabled() and not y.requires_grad:
        y.requires_grad_(True)  # as every later step's y: one compiled graph, not a second for the first step
    if fixed:
        n_steps = max(1, math.ceil((T - t0) / float(step_size) - 1e-9)) if n_steps is None else n_steps
        path = integrate_fixed(step, step_rhs, tab, t0, T, y, noise_src, int(n_steps), n, return_traj)
    else:
        path = integrate_adaptive(step, step_rhs, tab, t0, T, y, noise_src, n, return_traj, rtol, atol, norm, h0,
                                  max_steps, StepControl(safety, ifactor, dfactor), first_rhs=rhs)
    return _result(problem, path, n, return_traj)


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
