"""Every hyper-parameter in one dataclass per configuration, each declared once with its
default, bounds and help (:func:`factory.common.settings.setting`).

The dataclass defaults are the generic ones; a problem declares its own where they differ
(``Problem.defaults(section)``, applied by ``for_problem``), the paper's settings included.
Paper appendix C, table "Experimental Settings": 3 x 64 tanh network; Adam; SL learning rate
0.01 (satellite, uniform large quadrotor), 0.001 (small quadrotor), 0.005 (adaptive large),
decayed x0.5 every 500 epochs; SL batch 1024 (satellite) / 4096 (quadrotor); SL epochs 100
(satellite) / 1000 (small quadrotor) / 2000 (large quadrotor); DO learning rate 0.01, batch
1024 (satellite) / 2048 (quadrotor), 2000 (satellite) / 3000 (quadrotor) iterations; fine-tuning
100 iterations, lr 1e-4, batch 2048; Dopri5 (satellite) / RK23 (quadrotor), rtol = atol = 1e-5.
"""
from __future__ import annotations

import os
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, ClassVar
from factory.common.settings import check, check_value, setting
from learner.model.device import resolve_device
from factory.problems import get_problem
from learner.model.policy import ACTIVATIONS, HEADS
from learner.simulation.rk import METHODS, NORMS, TABLEAUS, method_name

DTYPES = ("float32", "float64", "float", "double")
LOSSES = ("mean", "log")
#: First learning rate of :meth:`SLConfig.polish` (halved every quarter of its epochs).
POLISH_LR = 1e-3


# ----------------------------------------------------------------------------- shared declarations
def _device_setting() -> Any:
    return setting("cpu", help="torch device: cpu, cuda, cuda:N or mps")


def _dtype_setting() -> Any:
    return setting("float32", choices=DTYPES, help="torch dtype of the network and the rollouts")


def _threads_setting() -> Any:
    return setting(1, bounds="[1, inf)", none="torch's default",
                   help="torch intra-op threads (more threads slow small batches down on a shared CPU)")


def _seed_setting(what: str) -> Any:
    return setting(0, bounds="[0, inf)", help=f"seed of {what}")


def _net_setting() -> Any:
    return setting(factory=lambda: NetConfig(), help="the network (NetConfig)")


def _check_device(cfg, prefix: str) -> None:
    """The configuration's device exists (``resolve_device``)."""
    try:
        resolve_device(cfg.device)
    except ValueError as e:  # "CUDA is not available", "unknown device 'foo' (...)"
        raise ValueError(f"{prefix}device: {e}" if prefix else str(e)) from None


#: Smallest iters x batch of a DO / fine-tuning run that compiles its rollouts by default
#: (compile=None): 100 iterations at batch 2048.
COMPILE_MIN_WORK = 100 * 2048


@dataclass
class NetConfig:
    """Network: ``depth`` hidden layers of ``width`` units with ``activation``; the head is
    described in :mod:`learner.model.policy`."""

    width: int = setting(64, bounds="[1, inf)", help="hidden units per layer")
    depth: int = setting(3, bounds="[1, inf)", help="hidden layers")
    activation: str = setting("tanh", choices=tuple(ACTIVATIONS), help="activation of the hidden layers")
    head: str = setting("plain", choices=HEADS,
                        help="plain (the paper's u = u_d + s_u net) or lqr-residual (u = u_d - K_lqr(t)(x - x*) "
                             "+ a residual flat at x*)")

    def validate(self, prefix: str = "") -> "NetConfig":
        """ValueError (one line, naming the option) unless this makes a network; returns self."""
        return check(self, prefix)


@dataclass
class SLConfig:
    """Supervised pre-training (MSE on scaled u over all (t, x, u) samples of ok trajectories).

    The gain (Sobolev) term, beyond the paper: with ``gain_weight`` > 0 the loss becomes
    mean_{b,i} ((u_b,i - u*_b,i) / s_u,i)^2 + gain_weight * mean_{b,i,j} ((du_i/dx_j - K_b,ij) s_x,j / s_u,i)^2,
    with K = du*/dx the data's ``gain`` (``ocfactory generate --gains``), s_u the output scaling
    and s_x = (x_ub - x_lb) / 2 the input scaling of the policy: the Jacobian error in the same
    [-1, 1] units as the u error.  0 (default) is the paper's loss, bit for bit.
    """

    problem_section: ClassVar[str] = "sl"  # Problem.defaults section ("sl_adaptive" for adaptive data)

    epochs: int = setting(100, bounds="[1, inf)", help="passes over the samples")
    lr: float = setting(1e-2, bounds="(0, inf)", help="Adam learning rate")
    batch: int = setting(1024, bounds="[1, inf)", help="samples per step")
    lr_step: int = setting(500, bounds="[1, inf)", unit="epochs", help="StepLR period: lr x lr_gamma every lr_step")
    lr_gamma: float = setting(0.5, bounds="(0, 1]", help="StepLR factor")
    val_every: int = setting(5, bounds="[1, inf)", unit="epochs", help="time between validation losses")
    weight_decay: float = setting(0.0, bounds="[0, inf)", help="Adam's L2 term")
    seed: int = _seed_setting("the initialisation and the shuffling")
    net: NetConfig = _net_setting()
    device: str = _device_setting()
    dtype: str = _dtype_setting()
    threads: int | None = _threads_setting()
    gain_weight: float = setting(0.0, bounds="[0, inf)",
                                 help="weight of the gain (du/dx) loss; needs data from ocfactory generate --gains")

    def validate(self, prefix: str = "") -> "SLConfig":
        """ValueError (one line, naming the option) for a value that makes no sense; returns self."""
        check(self, prefix)
        self.net.validate(prefix)
        _check_device(self, prefix)
        return self

    @classmethod
    def for_problem(cls, problem, domain: str | None = None, sampling: str = "uniform", **over) -> "SLConfig":
        """The problem's own settings (``Problem.defaults("sl")``, or ``"sl_adaptive"`` for
        adaptive data; the paper's for the satellite and quadrotor), then ``over``."""
        p = _problem(problem, domain)
        section = "sl_adaptive" if sampling == "adaptive" else cls.problem_section
        return _override(cls(), {**p.defaults(section), **_given(over)})

    def polish(self, epochs: int, lr: float = POLISH_LR) -> "SLConfig":
        """This configuration for a last pass over the data: ``epochs`` epochs from ``lr``,
        halved every epochs / 4 (so the last quarter runs at lr / 8)."""
        check_value("polish epochs", epochs, int, "[1, inf)")
        check_value("polish lr", lr, float, "(0, inf)")
        return replace(self, epochs=int(epochs), lr=float(lr), lr_step=max(1, int(epochs) // 4), lr_gamma=0.5)


@dataclass
class DOConfig:
    """Direct policy optimisation: loss = mean closed-loop J over a fresh uniform batch of x0.

    The rollout integrator is :func:`learner.simulation.rollout.rollout` (``method``, ``rtol``,
    ``atol``, ``norm``; fixed steps with ``step_size``).  The validation mean cost on a fixed set
    of ``n_val`` x0 picks the best policy; with ``noise`` the validation rollouts see it too,
    with the same draws at every validation.  A batch cost (the mean J, or exp of the mean log
    J) above ``explode_factor`` x the median of the recent accepted ones (or a NaN loss /
    gradient) is a divergence: the step is rejected, the last good state restored and lr x
    ``lr_backoff``; ``max_rejects`` consecutive rejections end the run.  ``compile`` None
    compiles when it pays: iters x batch >= COMPILE_MIN_WORK (the compilation is a one-off cost
    of about a minute) and the rollout's own rule allows it (float32 CPU batches of 512 or more,
    plain or LQR-residual head; benchmarks/results/rollout_speed.md).

    loss "log" (batch mean of log J): since log J = log(J / J*) + log J*(x0) and J* does not
    depend on the policy, it minimises the expected log cost ratio, the quantity controllers are
    judged by, and one diverging sample no longer swamps a batch's gradient.  Validation uses
    the same form.  ``chunk``: each chunk back-propagates its share of the loss before the next
    (gradients accumulate: the same loss, memory about chunk x steps instead of batch x steps;
    the anchors get a chunk of their own); each chunk takes its own adaptive steps, so the
    result is not bit-identical to one rollout.  Back-propagation keeps every step of a rollout,
    so memory grows with batch x steps.  Anchors: a regret term on the worst ``anchor_tail``
    fraction of ``anchor_batch`` anchor states' log (J_pi / J*) per iteration, weighted by
    ``anchor_weight``.
    """

    problem_section: ClassVar[str] = "do"

    iters: int = setting(500, bounds="[1, inf)", help="optimiser steps")
    batch: int = setting(256, bounds="[1, inf)", help="initial states per step")
    constraint_weight: float = setting(1e4, bounds="[0, inf)",
                                       help="a problem with path constraints: weight w of the penalty w sum_j "
                                            "max(g_j, 0)^2 added to the running cost in the rollouts (0: none, "
                                            "refused unless --ignore-constraints)")
    ignore_constraints: bool = setting(False, help="a problem with path constraints and --constraint-weight 0: "
                                                   "optimise the cost alone (the policy may trade the constraints "
                                                   "for cost)")
    lr: float = setting(1e-2, bounds="(0, inf)", help="Adam learning rate")
    lr_final: float | None = setting(None, bounds="(0, inf)", none="constant lr",
                                     help="cosine decay of lr down to this value over the iterations")
    margin: float = setting(0.0, bounds="[0, 1)",
                            help="draw training x0 from the domain box widened by this fraction of its width "
                                 "per side (validation stays on the domain)")
    method: str = setting("rk45", help=f"rollout integrator: {', '.join(METHODS)} (fixed-step ones need step_size)")
    rtol: float = setting(1e-5, bounds="(0, inf)", help="rollout relative tolerance")
    atol: float = setting(1e-5, bounds="(0, inf)", help="rollout absolute tolerance")
    norm: str = setting("rms", choices=NORMS, help="error norm of the adaptive steps")
    step_size: float | None = setting(None, bounds="(0, inf)", unit="s", none="adaptive steps",
                                      help="fixed step of the rollouts")
    val_every: int = setting(50, bounds="[1, inf)", help="iterations between validations")
    n_val: int = setting(100, bounds="[1, inf)", help="validation initial states (a fixed set)")
    val_rtol: float = setting(1e-5, bounds="(0, inf)", help="tolerance of the validation rollouts")
    clip_grad: float | None = setting(None, bounds="(0, inf)", none="no clipping", help="largest gradient norm")
    noise: float = setting(0.0, bounds="[0, inf)",
                           help="measurement noise sigma: the controller sees x + U(-sigma, sigma) (state units)")
    explode_factor: float = setting(10.0, bounds="(1, inf)",
                                    help="a batch cost above this x the recent median is a divergence")
    lr_backoff: float = setting(0.5, bounds="(0, 1)", help="lr factor after a rejected step")
    max_rejects: int = setting(20, bounds="[0, inf)", help="consecutive rejected steps before giving up")
    max_steps: int = setting(20_000, bounds="[1, inf)", help="largest number of integrator steps of a rollout")
    seed: int = _seed_setting("the initialisation and the sampling")
    compile: bool | None = setting(None, none="when it pays", help="torch.compile the RK steps of the training rollouts")
    net: NetConfig = _net_setting()
    device: str = _device_setting()
    dtype: str = _dtype_setting()
    threads: int | None = _threads_setting()
    loss: str = setting("mean", choices=LOSSES, help="mean (batch mean of J) or log (batch mean of log J)")
    anchors: str | list[str] | None = setting(None, none="none",
                                              help="trajectory files whose t0 = 0 rows' optima anchor a regret term "
                                                   "(e.g. the pre-training data)")
    anchor_batch: int = setting(128, bounds="[1, inf)", help="anchor states per iteration")
    anchor_weight: float = setting(2.0, bounds="[0, inf)", help="weight of the anchors' regret term")
    anchor_tail: float = setting(0.1, bounds="(0, 1]", help="worst fraction of the anchors' log regrets averaged")
    chunk: int | None = setting(None, bounds="[1, inf)", none="the whole batch at once",
                                help="roll the batch out this many states at a time (gradients accumulate; "
                                     "bounds memory)")

    def use_compile(self) -> bool | None:
        """The ``compile`` argument of the training rollouts: False when ``compile`` is None and
        the run is too short for the compilation to pay (see ``compile``), else ``compile``."""
        if self.compile is None and self.iters * self.batch < COMPILE_MIN_WORK:
            return False
        return self.compile

    def validate(self, prefix: str = "") -> "DOConfig":
        """ValueError (one line, naming the option) for a value that makes no sense, an unknown
        choice or an impossible combination; returns self."""
        check(self, prefix)
        if self.lr_final is not None and self.lr_final > self.lr:
            raise ValueError(f"{prefix}lr_final must be <= lr ({self.lr:g}), got {self.lr_final:g}")
        try:
            meth = method_name(self.method)
        except ValueError as e:
            raise ValueError(f"{prefix}method: {e}") from None
        if self.step_size is None and TABLEAUS[meth].e is None:
            raise ValueError(f"{prefix}method {self.method!r} is fixed-step only: give a step_size")
        paths = (self.anchors,) if isinstance(self.anchors, (str, os.PathLike)) else self.anchors
        if self.anchors is not None and not (isinstance(paths, (list, tuple)) and paths
                                             and all(isinstance(a, (str, os.PathLike)) for a in paths)):
            raise ValueError(f"{prefix}anchors must be a path or a list of paths, got {self.anchors!r}")
        self.net.validate(prefix)
        _check_device(self, prefix)
        return self

    @classmethod
    def for_problem(cls, problem, domain: str | None = None, **over) -> "DOConfig":
        """The problem's own settings (``Problem.defaults(cls.problem_section)``: "do", or
        "finetune" for :class:`FinetuneConfig`), then ``over``."""
        p = _problem(problem, domain)
        return _override(cls(), {**p.defaults(cls.problem_section), **_given(over)})


@dataclass
class FinetuneConfig(DOConfig):
    """Fine-tuning: the DO objective from a pre-trained policy, 100 iterations at lr 1e-4, batch 2048.

    One departure from the paper: loss "log" (mean log J) by default.  With the paper's mean-J
    loss, the few fresh initial states from which a pre-trained policy diverges (J orders of
    magnitude above the median) dominate every batch and fine-tuning makes no progress
    (benchmarks/results/adaptive_vs_uniform_large_mean_loss.md); with "log" it removes them
    (adaptive_vs_uniform_large.md).  ``loss="mean"``: the paper's.
    """

    problem_section: ClassVar[str] = "finetune"

    iters: int = setting(100, bounds="[1, inf)", help="optimiser steps")
    lr: float = setting(1e-4, bounds="(0, inf)", help="Adam learning rate")
    batch: int = setting(2048, bounds="[1, inf)", help="initial states per step")
    method: str = setting("rk23", help=f"rollout integrator: {', '.join(METHODS)} (fixed-step ones need step_size)")
    val_every: int = setting(10, bounds="[1, inf)", help="iterations between validations")
    loss: str = setting("log", choices=LOSSES, help="mean (batch mean of J) or log (batch mean of log J)")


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
