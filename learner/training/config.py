"""Every hyper-parameter in one dataclass per configuration, with the paper's defaults.

Paper appendix C, table "Experimental Settings": 3 x 64 tanh network; Adam; SL learning rate
0.01 (satellite, uniform large quadrotor), 0.001 (small quadrotor), 0.005 (adaptive large),
decayed x0.5 every 500 epochs; SL batch 1024 (satellite) / 4096 (quadrotor); SL epochs 100
(satellite) / 1000 (small quadrotor) / 2000 (large quadrotor); DO learning rate 0.01, batch
1024 (satellite) / 2048 (quadrotor), 2000 (satellite) / 3000 (quadrotor) iterations; fine-tuning
100 iterations, lr 1e-4, batch 2048; Dopri5 (satellite) / RK23 (quadrotor), rtol = atol = 1e-5.
"""
from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any
from learner.model.device import resolve_device
from factory.problems import get_problem
from learner.model.policy import ACTIVATIONS, HEADS
from learner.simulation.rk import NORMS, TABLEAUS, method_name

DTYPES = ("float32", "float64", "float", "double")
LOSSES = ("mean", "log")


# ----------------------------------------------------------------------------- checks
def _fail(name: str, why: str, value) -> None:
    raise ValueError(f"{name} {why}, got {value!r}")


def _int(name: str, v, lo: int) -> None:
    """An integer >= lo (bools refused)."""
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        _fail(name, f"must be an integer >= {lo}", v)


def _num(name: str, v, lo: float = 0.0, hi: float = math.inf, lo_open: bool = True, hi_open: bool = False,
         optional: bool = False) -> None:
    """A finite number in the interval (lo, hi] (the ends open or closed as told); None if optional."""
    if v is None and optional:
        return
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        _fail(name, "must be a finite number", v)
    if (v <= lo if lo_open else v < lo) or (v >= hi if hi_open else v > hi):
        lo_s = f"> {lo:g}" if lo_open else f">= {lo:g}"
        hi_s = "" if hi == math.inf else (f" and < {hi:g}" if hi_open else f" and <= {hi:g}")
        _fail(name, f"must be {lo_s}{hi_s}", v)


def _choice(name: str, v, choices) -> None:
    if v not in choices:
        raise ValueError(f"unknown {name} {v!r} (choose {', '.join(choices)})")


def _runtime(cfg, prefix: str) -> None:
    """device, dtype and threads of a configuration."""

    _choice(prefix + "dtype", cfg.dtype, DTYPES)
    try:
        resolve_device(cfg.device)
    except ValueError as e:  # "CUDA is not available", "unknown device 'foo' (...)"
        raise ValueError(f"{prefix}device: {e}" if prefix else str(e)) from None
    if cfg.threads is not None:
        _int(prefix + "threads", cfg.threads, 1)


#: Smallest iters x batch of a DO / fine-tuning run that compiles its rollouts by default
#: (compile=None): 100 iterations at batch 2048.
COMPILE_MIN_WORK = 100 * 2048


@dataclass
class NetConfig:
    """Network: ``depth`` hidden layers of ``width`` units with ``activation``.

    head: ``"plain"`` (the paper's u = u_d + s_u net) or ``"lqr-residual"`` (beyond the paper:
    u = u_d - K_lqr(t) (x - x*) + a network residual that vanishes with its state Jacobian at the
    target x*, so the policy starts as the finite-horizon LQR near the target; see
    :mod:`learner.model.policy`)."""

    width: int = 64
    depth: int = 3
    activation: str = "tanh"
    head: str = "plain"

    def validate(self, prefix: str = "") -> "NetConfig":
        """ValueError (one line, naming the option) unless this makes a network; returns self."""

        _int(prefix + "width", self.width, 1)
        _int(prefix + "depth", self.depth, 1)
        _choice(prefix + "activation", self.activation, tuple(ACTIVATIONS))
        _choice(prefix + "head", self.head, HEADS)
        return self


@dataclass
class SLConfig:
    """Supervised pre-training (MSE on scaled u over all (t, x, u) samples of ok trajectories).

    epochs: passes over the samples.  lr: Adam learning rate.  batch: samples per step.
    lr_step, lr_gamma: StepLR (lr x gamma every lr_step epochs).  val_every: epochs between
    validation losses.  weight_decay: Adam's L2 term.  seed: initialisation and shuffling.
    device / dtype: "cpu" / "cuda", "float32" / "float64".  threads: torch intra-op threads
    (None: torch's default); 1 by default because on a small shared CPU two OpenMP threads made a
    training step 3.5x slower (155 vs 43 ms, batch 4096, measured with another job running).
    gain_weight: weight of the gain (Sobolev) term, beyond the paper: the loss becomes
    mean_{b,i} ((u_b,i - u*_b,i) / s_u,i)^2 + gain_weight * mean_{b,i,j} ((du_i/dx_j - K_b,ij) s_x,j / s_u,i)^2,
    with K = du*/dx the data's ``gain`` (``ocfactory generate --gains``), s_u the output scaling
    and s_x = (x_ub - x_lb) / 2 the input scaling of the policy: the Jacobian error in the same
    [-1, 1] units as the u error.  0 (default) is the paper's loss, bit for bit.
    """

    epochs: int = 100
    lr: float = 1e-2
    batch: int = 1024
    lr_step: int = 500
    lr_gamma: float = 0.5
    val_every: int = 5
    weight_decay: float = 0.0
    seed: int = 0
    net: NetConfig = field(default_factory=NetConfig)
    device: str = "cpu"
    dtype: str = "float32"
    threads: int | None = 1
    gain_weight: float = 0.0

    def validate(self, prefix: str = "") -> "SLConfig":
        """ValueError (one line, naming the option) for a value that makes no sense; returns self."""
        _int(prefix + "epochs", self.epochs, 1)
        _num(prefix + "lr", self.lr)
        _int(prefix + "batch", self.batch, 1)
        _int(prefix + "lr_step", self.lr_step, 1)
        _num(prefix + "lr_gamma", self.lr_gamma, hi=1.0)
        _int(prefix + "val_every", self.val_every, 1)
        _num(prefix + "weight_decay", self.weight_decay, lo_open=False)
        _int(prefix + "seed", self.seed, 0)
        _num(prefix + "gain_weight", self.gain_weight, lo_open=False)
        self.net.validate(prefix)
        _runtime(self, prefix)
        return self

    @classmethod
    def for_problem(cls, problem, domain: str | None = None, sampling: str = "uniform", **over) -> "SLConfig":
        """The problem's own settings (``Problem.defaults("sl")``, or ``"sl_adaptive"`` for
        adaptive data; the paper's for the satellite and quadrotor), then ``over``."""
        p = _problem(problem, domain)
        return _override(cls(), {**p.defaults("sl_adaptive" if sampling == "adaptive" else "sl"), **_given(over)})

    def polish(self, epochs: int, lr: float = 1e-3) -> "SLConfig":
        """This configuration for a last pass over the data: ``epochs`` epochs from ``lr``,
        halved every epochs / 4 (so the last quarter runs at lr / 8)."""
        _int("polish epochs", epochs, 1)
        _num("polish lr", lr)
        return replace(self, epochs=int(epochs), lr=float(lr), lr_step=max(1, int(epochs) // 4), lr_gamma=0.5)


@dataclass
class DOConfig:
    """Direct policy optimisation: loss = mean closed-loop J over a fresh uniform batch of x0.

    iters: optimiser steps.  batch: x0 per step.  lr: Adam learning rate.  lr_final: if set,
    the learning rate follows a cosine from lr down to lr_final over the iterations.  margin:
    training batches are drawn from the domain's box widened by this fraction of its width on
    each side, so that its boundary is trained as interior (validation stays on the domain).
    method, rtol, atol, norm: the rollout integrator (see :func:`learner.simulation.rollout.rollout`);
    step_size: fixed-step mode if set.  val_every / n_val: validation mean cost on a fixed set
    of n_val x0 every val_every iterations (the best policy by it is kept).  val_rtol: the
    validation integrator's tolerance.  clip_grad: max gradient norm (None: no clipping).
    noise: measurement noise sigma for robustness training (the validation rollouts see it too,
    with the same draws at every validation).  explode_factor: a batch cost (the
    mean J, or exp of the mean log J) above explode_factor x the median of the recent accepted
    ones (or a NaN loss / gradient) is a divergence: the step is rejected, the last good state
    restored and lr x lr_backoff.
    max_rejects: give up after that many consecutive rejections.  seed: sampling seed.
    compile: torch.compile the whole RK trial of the training rollouts (None: on when it pays,
    i.e. when iters x batch >= COMPILE_MIN_WORK (the one-off compilation, about a minute, costs
    what roughly 70 iterations at batch 2048 save) and the rollout's own rule allows it (float32
    CPU batches of 512 or more, plain or LQR-residual head); benchmarks/results/rollout_speed.md).
    threads: torch intra-op threads (None: torch default; 1 by default, see SLConfig).
    loss: "mean" (the paper: batch mean of J) or "log" (batch mean of log J).  Since
    log J = log(J / J*) + log J*(x0) and J* does not depend on the policy, "log" minimises the
    expected log cost ratio, the quantity controllers are judged by, and one diverging sample
    (J 1e6 against a typical 5) no longer swamps a batch's gradient.  Validation uses the same form.
    chunk: roll the batch out this many states at a time, back-propagating each chunk's share of
        the loss before the next (gradients accumulate: the same loss, memory about chunk x
        steps instead of batch x steps; the anchors get a chunk of their own).  Each chunk takes
        its own adaptive steps, so the result is not bit-identical to one rollout.  None: the
        whole batch at once.  Back-propagation keeps every step of a rollout: from a random
        policy on the large quadrotor domain (800 rk23 steps) batch 2048 needed more than 24 GB.
    """

    iters: int = 3000
    batch: int = 2048
    lr: float = 1e-2
    lr_final: float | None = None
    margin: float = 0.0
    method: str = "rk23"
    rtol: float = 1e-5
    atol: float = 1e-5
    norm: str = "rms"
    step_size: float | None = None
    val_every: int = 50
    n_val: int = 100
    val_rtol: float = 1e-5
    clip_grad: float | None = None
    noise: float = 0.0
    explode_factor: float = 10.0
    lr_backoff: float = 0.5
    max_rejects: int = 20
    max_steps: int = 20_000
    seed: int = 0
    compile: bool | None = None
    net: NetConfig = field(default_factory=NetConfig)
    device: str = "cpu"
    dtype: str = "float32"
    threads: int | None = 1
    loss: str = "mean"
    anchors: str | None = None
    anchor_batch: int = 128
    anchor_weight: float = 2.0
    anchor_tail: float = 0.1
    chunk: int | None = None

    def use_compile(self) -> bool | None:
        """The ``compile`` argument of the training rollouts: False when ``compile`` is None and
        the run is too short for the compilation to pay (see ``compile``), else ``compile``."""
        if self.compile is None and self.iters * self.batch < COMPILE_MIN_WORK:
            return False
        return self.compile

    def validate(self, prefix: str = "") -> "DOConfig":
        """ValueError (one line, naming the option) for a value that makes no sense, an unknown
        choice or an impossible combination; returns self."""

        _int(prefix + "iters", self.iters, 1)
        _int(prefix + "batch", self.batch, 1)
        if self.chunk is not None:
            _int(prefix + "chunk", self.chunk, 1)
        _num(prefix + "lr", self.lr)
        _num(prefix + "lr_final", self.lr_final, optional=True)
        if self.lr_final is not None and self.lr_final > self.lr:
            raise ValueError(f"{prefix}lr_final must be <= lr ({self.lr:g}), got {self.lr_final:g}")
        _num(prefix + "margin", self.margin, lo_open=False, hi=1.0, hi_open=True)
        try:
            meth = method_name(self.method)
        except ValueError as e:
            raise ValueError(f"{prefix}method: {e}") from None
        _num(prefix + "rtol", self.rtol)
        _num(prefix + "atol", self.atol)
        _choice(prefix + "norm", self.norm, NORMS)
        _num(prefix + "step_size", self.step_size, optional=True)
        if self.step_size is None and TABLEAUS[meth].e is None:
            raise ValueError(f"{prefix}method {self.method!r} is fixed-step only: give a step_size")
        _int(prefix + "val_every", self.val_every, 1)
        _int(prefix + "n_val", self.n_val, 1)
        _num(prefix + "val_rtol", self.val_rtol)
        _num(prefix + "clip_grad", self.clip_grad, optional=True)
        _num(prefix + "noise", self.noise, lo_open=False)
        _num(prefix + "explode_factor", self.explode_factor, lo=1.0)
        _num(prefix + "lr_backoff", self.lr_backoff, hi=1.0, hi_open=True)
        _int(prefix + "max_rejects", self.max_rejects, 0)
        _int(prefix + "max_steps", self.max_steps, 1)
        _int(prefix + "seed", self.seed, 0)
        _choice(prefix + "loss", self.loss, LOSSES)
        paths = (self.anchors,) if isinstance(self.anchors, (str, os.PathLike)) else self.anchors
        if self.anchors is not None and not (isinstance(paths, (list, tuple)) and paths
                                             and all(isinstance(a, (str, os.PathLike)) for a in paths)):
            _fail(prefix + "anchors", "must be a path or a list of paths", self.anchors)
        _int(prefix + "anchor_batch", self.anchor_batch, 1)
        _num(prefix + "anchor_weight", self.anchor_weight, lo_open=False)
        _num(prefix + "anchor_tail", self.anchor_tail, hi=1.0)
        if self.compile is not None and not isinstance(self.compile, bool):
            _fail(prefix + "compile", "must be True or False", self.compile)
        self.net.validate(prefix)
        _runtime(self, prefix)
        return self

    @classmethod
    def for_problem(cls, problem, domain: str | None = None, **over) -> "DOConfig":
        """The problem's own settings (``Problem.defaults("do")``), then ``over``; a problem that
        declares none gets 500 iterations of batch 256 with RK45."""
        p = _problem(problem, domain)
        base = {"iters": 500, "batch": 256, "method": "rk45"}
        return _override(cls(), {**base, **p.defaults("do"), **_given(over)})


@dataclass
class FinetuneConfig(DOConfig):
    """Fine-tuning: the DO objective from a pre-trained policy, 100 iterations at lr 1e-4, batch 2048.

    One departure from the paper: loss "log" (mean log J) by default.  On the large quadrotor
    domain the adaptive pre-trained policy diverges from 25 of 4096 fresh initial states (J up to
    1e6 against a median 5.5); with the paper's mean-J loss those samples dominated every batch
    and fine-tuning made no progress (benchmarks/results/adaptive_vs_uniform_large_mean_loss.md),
    with "log" it removed them (adaptive_vs_uniform_large.md).  ``loss="mean"``: the paper's.
    """

    iters: int = 100
    lr: float = 1e-4
    batch: int = 2048
    val_every: int = 10
    loss: str = "log"

    @classmethod
    def for_problem(cls, problem, domain: str | None = None, **over) -> "FinetuneConfig":
        """The problem's own settings (``Problem.defaults("finetune")``), then ``over``."""
        p = _problem(problem, domain)
        return _override(cls(), {**p.defaults("finetune"), **_given(over)})


def _given(over: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in over.items() if v is not None}


def _problem(problem, domain: str | None):
    """A Problem instance from an instance or a registry name (with the quadrotor's domain)."""
    if not isinstance(problem, str):
        return problem

    return get_problem(problem, domain=domain) if domain is not None else get_problem(problem)


def _override(cfg, over: dict[str, Any]):
    over = {k: v for k, v in over.items() if v is not None}
    net_keys = {f.name for f in fields(NetConfig)}
    net_over = {k: over.pop(k) for k in list(over) if k in net_keys}
    known = {f.name for f in fields(cfg)}
    unknown = set(over) - known
    if unknown:
        raise ValueError(f"unknown {type(cfg).__name__} fields: {', '.join(sorted(unknown))}")
    cfg = replace(cfg, **over)
    if net_over:
        cfg.net = replace(cfg.net, **net_over)
    return cfg


def to_dict(cfg) -> dict[str, Any]:
    """A configuration as a JSON-ready dict (nested NetConfig included)."""
    return asdict(cfg)
