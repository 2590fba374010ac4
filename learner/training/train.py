"""Supervised pre-training, direct policy optimisation and fine-tuning.

Each reads as: set up the data, the policy and the optimiser (a :class:`SupervisedSteps` or a
:class:`DirectSteps`, the work of one epoch / iteration), build the callbacks
(:mod:`learner.training.callbacks`: learning curve, progress, best and last checkpoints,
Ctrl-C / SIGTERM; for direct optimisation also :mod:`learner.training.guard`'s divergence
guard) and run :class:`learner.training.trainer.Trainer`.  Files for an output path ``out.pt``
(:mod:`learner.training.checkpoint`): ``out.pt`` the best policy, ``out.last.pt`` the last
resumable state, ``out.csv`` the learning curve.
"""
from __future__ import annotations

import copy
import math
import os
import time
from dataclasses import asdict, dataclass
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np
import torch

from factory.common.progress import verbosity
from factory.problems import from_description
from factory.storage.dataset import read_dataset

from learner.model.device import resolve_device
from learner.model.policy import Policy, check_problem, head_kwargs
from learner.simulation.rollout import RolloutError, rollout
from learner.training.penalty import penalised
from learner.training.callbacks import BestModel, CSVLog, Interruption, LastCheckpoint, ProgressReport
from learner.training.checkpoint import Checkpointer, RunPaths, checked_paths, read_resume
from learner.training.config import DOConfig, FinetuneConfig, SLConfig
from learner.training.data import Samples, load_samples
from learner.training.guard import DivergenceGuard
from learner.training.trainer import Callback, StepRecord, Trainer

Log = Callable[[str], None]

__all__ = ["pretrain", "direct", "finetune", "check_gain_data", "validation_x0", "sobolev_terms", "load_anchors", "anchor_regret",
           "SupervisedSteps", "DirectSteps", "SL_COLUMNS", "DO_COLUMNS"]

#: Learning-curve columns of pre-training (then ``gain_loss`` when gain_weight > 0).
SL_COLUMNS = ["epoch", "train_loss", "val_loss", "lr", "seconds"]
#: Learning-curve columns of direct optimisation and fine-tuning.
DO_COLUMNS = ["iter", "loss", "val_cost", "lr", "grad_norm", "steps", "rejected_steps", "seconds", "event"]


def _say(log: Log | None) -> Log:
    """``log`` when the process-wide verbosity is not quiet, else nothing."""
    return (lambda s: log(s) if verbosity() > 0 else None) if log else (lambda s: None)


def _dtype(name: str) -> torch.dtype:
    return {"float32": torch.float32, "float64": torch.float64, "double": torch.float64,
            "float": torch.float32}[name]


def _runtime(cfg) -> tuple[torch.dtype, torch.device]:
    """dtype and device of a configuration; sets torch's intra-op threads (cfg.threads)."""
    device = resolve_device(cfg.device)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    return _dtype(cfg.dtype), device


# =========================================================================== supervised
def sobolev_terms(policy: Policy, t: torch.Tensor, x: torch.Tensor, u: torch.Tensor,
                  K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The two terms of the gain-augmented (Sobolev) SL loss of a batch, both in the policy's
    scaled units: ``mean(((pi(t, x) - u) / s_u) ** 2)`` and ``mean(((dpi/dx - K) s_x / s_u) ** 2)``.

    t (B,) [s], x (B, n), u (B, m) the optimal controls, K (B, m, n) their gains du*/dx; s_u
    (m,) the output scaling, s_x = (x_ub - x_lb) / 2 (n,) the input scaling (so the Jacobian is
    compared as d(u / s_u) / d(x / s_x), like the u error on [-1, 1]).  dpi/dx is the exact
    Jacobian of :meth:`Policy.jacobian` (by hand through the layers, reverse mode when m <= n:
    about m + 1 network evaluations per sample); both terms are differentiable in the
    parameters.  The first equals the plain SL loss bit for bit."""
    sc = policy.u_scale.to(x.dtype)
    gsc = (0.5 * (policy.x_ub - policy.x_lb)).to(x.dtype).unsqueeze(0) / sc.unsqueeze(1)  # (m, n)
    up, J = policy.jacobian(t, x)
    return (((up - u) / sc) ** 2).mean(), (((J - K) * gsc) ** 2).mean()


@dataclass
class SampleTensors:
    """The samples of one file as tensors: t (S,) [s], x (S, n), u (S, m), gain (S, m, n) or None."""

    t: torch.Tensor
    x: torch.Tensor
    u: torch.Tensor
    gain: torch.Tensor | None

    @classmethod
    def of(cls, smp: Samples, dtype: torch.dtype, device: torch.device, gains: bool) -> "SampleTensors":
        """``smp`` as tensors, with its gains when ``gains``."""
        def tens(a):
            return torch.as_tensor(a, dtype=dtype, device=device)
        return cls(tens(smp.t), tens(smp.x), tens(smp.u), tens(smp.gain) if gains else None)

    def __len__(self) -> int:
        return int(self.t.shape[0])


class SupervisedSteps:
    """Supervised pre-training, one epoch per step: Adam over shuffled batches of the samples,
    then StepLR; the validation loss (when there is validation data) every ``val_every`` epochs
    and after the last.  ``state``: the saved training state of a resumed run, or None."""

    def __init__(self, policy: Policy, cfg: SLConfig, train: Samples, val: Samples | None,
                 dtype: torch.dtype, device: torch.device, state: dict | None):
        self.policy, self.cfg, self.device, self.gw = policy, cfg, device, float(cfg.gain_weight)
        self.train = SampleTensors.of(train, dtype, device, self.gw > 0)
        self.val = None if val is None else SampleTensors.of(val, dtype, device, self.gw > 0 and val.gain is not None)
        self.sc = policy.u_scale.to(dtype)
        self.opt = torch.optim.Adam(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.sched = torch.optim.lr_scheduler.StepLR(self.opt, step_size=cfg.lr_step, gamma=cfg.lr_gamma)
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.start, self.best0, self.curve = 0, math.inf, []
        if state is not None:
            self.opt.load_state_dict(state["optimizer"])
            self.sched.load_state_dict(state["scheduler"])
            self.gen.set_state(state["generator"])
            self.start, self.best0, self.curve = int(state["epoch"]), float(state["best"]), list(state["curve"])
        self.t_start = time.perf_counter()

    def mse(self, t: torch.Tensor, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The plain SL loss of a batch: mean(((pi(t, x) - u) / s_u) ** 2)."""
        return (((self.policy(t, x) - u) / self.sc) ** 2).mean()

    def val_loss(self) -> float:
        """The loss on the validation samples (with the gain term when they have gains)."""
        v = self.val
        with torch.no_grad():
            if v.gain is not None:
                tot = 0.0
                for i in range(0, len(v), 8192):
                    lu, lg = sobolev_terms(self.policy, v.t[i:i + 8192], v.x[i:i + 8192], v.u[i:i + 8192],
                                           v.gain[i:i + 8192])
                    tot += float(lu + self.gw * lg) * len(v.t[i:i + 8192])
                return tot / len(v)
            return float(sum(self.mse(v.t[i:i + 65536], v.x[i:i + 65536], v.u[i:i + 65536]) * len(v.t[i:i + 65536])
                             for i in range(0, len(v), 65536)) / len(v))

    def epoch(self) -> tuple[float, float]:
        """One pass over the shuffled samples; the mean training loss and mean gain term."""
        tr, S = self.train, len(self.train)
        perm = torch.randperm(S, generator=self.gen).to(self.device)
        tot = gtot = 0.0
        for j in range(0, S, self.cfg.batch):
            idx = perm[j:j + self.cfg.batch]
            if self.gw > 0:
                lu, lg = sobolev_terms(self.policy, tr.t[idx], tr.x[idx], tr.u[idx], tr.gain[idx])
                loss = lu + self.gw * lg
                gtot += float(lg.detach()) * len(idx)
            else:
                loss = self.mse(tr.t[idx], tr.x[idx], tr.u[idx])
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            self.opt.step()
            tot += float(loss.detach()) * len(idx)
        return tot / S, gtot / S

    def validate(self, done: int) -> None:
        return None  # after the epoch, in its record

    def step(self, i: int) -> StepRecord:
        """Epoch ``i`` (0-based); its record counts it as epoch i + 1."""
        train_loss, gain_loss = self.epoch()
        lr_now = self.opt.param_groups[0]["lr"]
        self.sched.step()
        e = i + 1
        vl = self.val_loss() if self.val is not None and (e % self.cfg.val_every == 0 or e == self.cfg.epochs) else None
        self.curve.append([e, train_loss, vl])
        row = [e, train_loss, vl, lr_now, time.perf_counter() - self.t_start] + ([gain_loss] if self.gw > 0 else [])
        return StepRecord(e, row, {"loss": train_loss, "val": vl},
                          validation=vl if self.val is not None else train_loss)

    def final(self, done: int) -> None:
        return None

    def summary(self, done: int, best: float) -> dict[str, Any]:
        """The run's entry in the policy's history after ``done`` epochs."""
        return {"epochs_done": done, "best_loss": best, "curve": self.curve}

    def state(self, done: int, best: float) -> dict[str, Any]:
        """The resumable training state after ``done`` epochs."""
        return {"epoch": done, "best": best, "curve": self.curve, "optimizer": self.opt.state_dict(),
                "scheduler": self.sched.state_dict(), "generator": self.gen.get_state()}


def _sl_start(tr: Samples, problem, cfg: SLConfig, paths: RunPaths, resume: bool, init) -> tuple[Policy, dict | None]:
    """The policy a pre-training run starts from and its saved state (None unless resumed):
    the last checkpoint (``resume``), a copy of ``init``, or a fresh network scaled to the data."""
    if resume and os.path.exists(paths.last):
        return read_resume(paths.last, "pretrain", problem, cfg)
    if init is not None:
        policy = Policy.load(init) if not isinstance(init, Policy) else copy.deepcopy(init)
        check_problem(policy.problem_desc, problem)
        torch.manual_seed(cfg.seed)
        return policy, None
    torch.manual_seed(cfg.seed)
    u_lo, u_hi = tr.u.min(0), tr.u.max(0)
    u_scale = np.maximum(u_hi - problem.u_d, problem.u_d - u_lo)
    u_scale = np.where(u_scale > 1e-9, u_scale, 1.0)
    return Policy(problem.n, problem.m, problem.T, tr.x.min(0), tr.x.max(0), u_d=problem.u_d, u_scale=u_scale,
                  width=cfg.net.width, depth=cfg.net.depth, activation=cfg.net.activation,
                  u_lb=problem.u_lb, u_ub=problem.u_ub, problem=problem.describe(),
                  **head_kwargs(problem, cfg.net.head)), None


def _sl_data(data, val_data, cfg: SLConfig) -> tuple[Samples, Samples | None, Any]:
    """The training and validation samples and their problem; ValueError for files of two
    problems, or without (finite) gains when gain_weight > 0."""
    tr = load_samples(data)
    problem = from_description(tr.problem)
    va = load_samples(val_data) if val_data is not None else None
    if va is not None:
        check_problem(tr.problem, va.problem)
    check_gain_data(cfg, tr, va)
    return tr, va, problem


def check_gain_data(cfg: SLConfig, train: Samples, val: Samples | None = None) -> None:
    """ValueError (one line) when ``cfg`` uses the gain loss and the training samples have no
    gains, or the training or validation gains are not finite."""
    if cfg.gain_weight <= 0:
        return
    if train.gain is None:
        raise ValueError(f"{train.path} has no gain dataset (needed by gain_weight > 0): "
                         "generate it with `ocfactory generate --gains`")
    for smp in (train, val):
        if smp is not None and smp.gain is not None and not np.isfinite(smp.gain).all():
            raise ValueError(f"{smp.path}: dataset 'gain' is not finite at some samples")


def pretrain(data, out, config: SLConfig | None = None, val_data=None, resume: bool = False,
             progress: bool = True, log: Log | None = print, init: "Policy | str | None" = None,
             callbacks: Sequence[Callback] = ()) -> Policy:
    """Supervised pre-training on the (t, x, u) samples of ``data`` (an HDF5 path).

    Loss: MSE on u scaled by the data's range, plus ``gain_weight`` x the MSE of the state
    Jacobian du/dx against the data's gains in the same scaled units (:class:`SLConfig`; the
    file must have a ``gain`` dataset; the validation loss has the gain term too when the
    validation file has gains).  Adam with StepLR(lr_step, lr_gamma); the
    validation loss on ``val_data`` (another HDF5 file; default: the training loss) every
    ``val_every`` epochs picks the best checkpoint.  ``resume``: continue from ``out.last.pt``.
    ``init``: warm start from this policy (its weights and input/output scaling; same problem),
    e.g. the previous round of adaptive sampling.  ``progress``: report epochs through
    factory.common.progress.  ``callbacks``: more :class:`learner.training.callbacks.Callback` s.  Settings and
    output paths are checked before anything is read or written.  Returns the best policy.
    """
    cfg = (config or SLConfig()).validate()
    say = _say(log)
    paths = checked_paths(out)
    tr, va, problem = _sl_data(data, val_data, cfg)
    dtype, device = _runtime(cfg)
    policy, state = _sl_start(tr, problem, cfg, paths, resume, init)
    steps = SupervisedSteps(policy.to(device=device, dtype=dtype).train(), cfg, tr, va, dtype, device, state)
    if state is not None:
        say(f"resuming pre-training at epoch {steps.start} (best loss {steps.best0:.4g})")
    record = {"kind": "pretrain", "data": os.fspath(data), "val_data": None if val_data is None else os.fspath(val_data),
              "samples": len(tr), "trajectories": tr.n_trajectories, "config": asdict(cfg)}
    ckpt = Checkpointer(steps.policy, paths, "pretrain", record, summary=lambda e: steps.summary(e, best.value),
                        state=lambda e: steps.state(e, best.value))
    best = BestModel(ckpt, steps.best0)
    say(f"pre-training on {tr.n_trajectories} trajectories ({len(tr)} samples) of {problem.name}; "
        f"{cfg.epochs} epochs, batch {cfg.batch}, lr {cfg.lr}")
    last = LastCheckpoint(ckpt, cfg.val_every)
    csv_log = CSVLog(paths.csv, SL_COLUMNS + (["gain_loss"] if cfg.gain_weight > 0 else []),
                     resume_at=steps.start + 1 if state is not None else None)
    cbs = [Interruption(last, "epoch"), csv_log, best, last, ProgressReport("pretrain", progress), *callbacks]
    Trainer(steps, cfg.epochs, cbs, start=steps.start).run()
    say(f"done: best {'validation' if va is not None else 'training'} loss {best.value:.4g}; "
        f"best -> {paths.best}, last -> {paths.last}, curve -> {paths.csv}")
    return Policy.load(paths.best, device=device, dtype=dtype)


# =========================================================================== direct / fine-tune
def validation_x0(problem, n_val: int, seed: int) -> np.ndarray:
    """The fixed validation initial states (n_val, n) of a run."""
    return problem.sample_x0(n_val, np.random.default_rng([seed, 7919]))


def _cosine(it: int, iters: int, ratio: float) -> float:
    """Cosine decay of the learning rate from 1 to ``ratio`` over ``iters`` iterations."""
    return 1.0 if ratio == 1.0 else ratio + (1.0 - ratio) * 0.5 * (1.0 + math.cos(math.pi * it / max(1, iters)))


# batch loss of the costs J (B,), and the map from a loss value to a cost scale (for the guard)
_LOSSES = {"mean": (lambda J: J.mean(), lambda v: v),
           "log": (lambda J: torch.log(J.clamp_min(1e-30)).mean(), lambda v: math.exp(min(v, 700.0)))}


def load_anchors(path, problem, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    """The anchors of :class:`~learner.training.config.DOConfig`: initial states x0 (D, n) and their
    optimal costs J* (D,) from the ok rows of the trajectory file ``path`` (or of every file of a
    list of paths, concatenated) that start at t0 = 0 (ValueError, one line, for a file of
    another problem or without such rows)."""

    if isinstance(path, (list, tuple)):
        parts = [load_anchors(p, problem, dtype, device) for p in path]
        return torch.cat([x for x, _ in parts]), torch.cat([J for _, J in parts])
    d = read_dataset(path, ok_only=True, fields=["x0", "t0", "J"])
    try:
        check_problem(d["problem"], problem.describe())
    except ValueError:
        raise ValueError(f"{os.fspath(path)}: the anchors are states of another problem ({d['problem']['problem']}), "
                         f"not {problem.name}") from None
    keep = (np.abs(d["t0"]) < 1e-12) & np.isfinite(d["J"]) & (d["J"] > 0)
    if not keep.any():
        raise ValueError(f"{os.fspath(path)}: no ok row starting at t0 = 0 with a positive cost to anchor on")
    return (torch.as_tensor(d["x0"][keep], dtype=dtype, device=device),
            torch.as_tensor(d["J"][keep], dtype=dtype, device=device))


def anchor_regret(J: torch.Tensor, J_star: torch.Tensor, tail: float) -> torch.Tensor:
    """The anchors' loss term: the mean of the worst ``tail`` fraction (at least one) of the log
    regrets log(J / J*) of a batch (a CVaR; J, J_star (A,)), differentiable in J."""
    r = torch.log(J.clamp_min(1e-30)) - torch.log(J_star)
    k = max(1, int(math.ceil(tail * r.shape[0])))
    return torch.topk(r, k).values.mean()


def _do_start(problem, cfg: DOConfig, paths: RunPaths, resume: bool, policy: Policy | None,
              kind: str) -> tuple[Policy, dict | None]:
    """The policy a direct / fine-tuning run starts from and its saved state (None unless
    resumed): the last checkpoint (``resume``), a copy of ``policy``, or a fresh network."""
    if resume and os.path.exists(paths.last):
        return read_resume(paths.last, kind, problem, cfg)
    if policy is None:
        return Policy.for_problem(problem, width=cfg.net.width, depth=cfg.net.depth, activation=cfg.net.activation,
                                  seed=cfg.seed, head=cfg.net.head), None
    check_problem(policy.problem_desc, problem)
    return copy.deepcopy(policy), None


def _training_box(problem, margin: float, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """(lb, ub) (n,) of the training batches' x0: the domain's box widened by ``margin`` of its
    width on each side (validation states stay on the domain)."""
    lb = torch.as_tensor(problem.x0_lb, dtype=dtype)
    ub = torch.as_tensor(problem.x0_ub, dtype=dtype)
    return lb - margin * (ub - lb), ub + margin * (ub - lb)


class RandomStreams:
    """The random streams of a direct / fine-tuning run, each its own generator: the training
    batches' x0 (seed), the measurement noise (seed + 1) and the anchors drawn (seed + 2, so
    that the batches stay those of a run without anchors)."""

    def __init__(self, seed: int):
        self.batch = torch.Generator().manual_seed(seed)
        self.noise = torch.Generator().manual_seed(seed + 1)
        self.anchors = torch.Generator().manual_seed(seed + 2)

    def state(self) -> dict[str, torch.Tensor]:
        """The generators' states under their checkpoint keys."""
        return {"generator": self.batch.get_state(), "noise_generator": self.noise.get_state(),
                "anchor_generator": self.anchors.get_state()}

    def restore(self, state: dict[str, Any]) -> None:
        """Set the generators from a checkpoint's training state."""
        self.batch.set_state(state["generator"])
        if "noise_generator" in state:  # absent from checkpoints written before it was saved
            self.noise.set_state(state["noise_generator"])
        if "anchor_generator" in state:
            self.anchors.set_state(state["anchor_generator"])


class Trial(NamedTuple):
    """The loss and gradient of one step, before the update.  event: "" or why the step is
    rejected; loss: the fresh batch's loss; grad_norm: before clipping (None if not computed);
    steps, rejected: the rollout's accepted / rejected integrator steps (None if it failed)."""

    event: str
    loss: float
    grad_norm: float | None
    steps: int | None
    rejected: int | None


class DirectSteps:
    """Direct policy optimisation, one Adam step per step: a fresh uniform batch of x0 (with the
    anchors), the closed-loop rollout (in chunks when ``chunk`` is set), the batch loss,
    back-propagation, the divergence guard's judgement, the update.  The validation cost on the
    fixed states every ``val_every`` iterations (before that iteration's step) and after the last.
    ``state``: the saved training state of a resumed run, or None.  ``log``: the guard's reports."""

    def __init__(self, policy: Policy, problem, cfg: DOConfig, dtype: torch.dtype, device: torch.device,
                 state: dict | None, log: Log):
        # the rollouts' problem: path constraints penalised in the running cost
        self.problem = penalised(problem, 0.0 if cfg.ignore_constraints else cfg.constraint_weight)
        self.policy, self.cfg, self.device = policy, cfg, device
        self.batch_loss, cost_scale = _LOSSES[cfg.loss]
        self.params = list(policy.parameters())
        self.opt = torch.optim.Adam(self.params, lr=cfg.lr)
        self.streams = RandomStreams(cfg.seed)
        self.lb, self.ub = _training_box(problem, cfg.margin, dtype)
        self.xv = torch.as_tensor(validation_x0(problem, cfg.n_val, cfg.seed), dtype=dtype, device=device)
        self.xa, self.Ja = (load_anchors(cfg.anchors, problem, dtype, device) if cfg.anchors is not None
                            else (None, None))  # (D, n), (D,)
        self.start, self.best0, self.curve, recent, lr, rejects = 0, math.inf, [], [], cfg.lr, 0
        if state is not None:
            self.opt.load_state_dict(state["optimizer"])
            self.streams.restore(state)
            self.start, self.best0, self.curve = int(state["iter"]), float(state["best"]), list(state["curve"])
            recent, lr, rejects = list(state["recent"]), float(state["lr"]), int(state["rejects"])
        self.guard = DivergenceGuard(policy, self.opt, cfg.explode_factor, cfg.lr_backoff, cfg.max_rejects, cost_scale,
                                     recent, rejects, lr=lr, log=log)
        self.ro = dict(method=cfg.method, rtol=cfg.rtol, atol=cfg.atol, norm=cfg.norm, step_size=cfg.step_size,
                       max_steps=cfg.max_steps)
        self.lr_ratio = cfg.lr_final / cfg.lr if cfg.lr_final else 1.0
        self.val: float | None = None  # the validation cost before the current step
        self.t_start = time.perf_counter()

    def validation_cost(self) -> float:
        """The batch loss on the fixed validation states (inf for a failed or non-finite one)."""
        # under the training noise, with the same draws every time (common random numbers), so
        # that the best validation policy is the best under noise, not the noise-free start
        cfg = self.cfg
        nz = {"noise": cfg.noise, "generator": torch.Generator().manual_seed(cfg.seed + 3)} if cfg.noise else {}
        with torch.no_grad():
            try:
                r = rollout(self.policy, self.problem, self.xv, method=cfg.method, rtol=cfg.val_rtol, atol=cfg.val_rtol,
                            norm=cfg.norm, step_size=cfg.step_size, max_steps=cfg.max_steps, **nz)
                v = float(self.batch_loss(r.J))
            except RolloutError:
                v = math.inf
        return v if math.isfinite(v) else math.inf

    def validate(self, done: int) -> float | None:
        self.val = self.validation_cost() if done % self.cfg.val_every == 0 else None
        return self.val

    def draw(self) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The step's x0 (batch + anchor_batch, n), the anchors riding after the fresh batch, and
        the anchors' indices (None without anchors)."""
        cfg, s = self.cfg, self.streams
        x0 = (self.lb + (self.ub - self.lb) * torch.rand(cfg.batch, self.problem.n, generator=s.batch,
                                                         dtype=self.lb.dtype)).to(self.device)
        if self.xa is None:
            return x0, None
        ia = torch.randint(self.xa.shape[0], (cfg.anchor_batch,), generator=s.anchors).to(self.device)
        return torch.cat([x0, self.xa[ia]]), ia

    def step(self, it: int) -> StepRecord:
        for g in self.opt.param_groups:  # lr (the guard's back-offs) x the cosine schedule
            g["lr"] = self.guard.lr * _cosine(it, self.cfg.iters, self.lr_ratio)
        x0, ia = self.draw()
        chunk = self.cfg.chunk
        trial = self.chunked(x0, ia) if chunk is not None and x0.shape[0] > chunk else self.whole(x0, ia)
        return self.rejected(it, trial) if trial.event else self.update(it, trial)

    def grad_norm(self) -> tuple[float, str]:
        """The gradient's norm (clipped to clip_grad if set) and "nan-grad" if it is not finite."""
        gn = float(torch.nn.utils.clip_grad_norm_(self.params, self.cfg.clip_grad if self.cfg.clip_grad else math.inf))
        return gn, "" if math.isfinite(gn) else "nan-grad"

    def whole(self, x0: torch.Tensor, ia: torch.Tensor | None) -> Trial:
        """The loss and gradient of the batch rolled out at once."""
        cfg, B = self.cfg, self.cfg.batch
        event, gn, loss_v, res = "", None, math.nan, None
        try:
            res = rollout(self.policy, self.problem, x0, noise=cfg.noise, generator=self.streams.noise,
                          compile=cfg.use_compile(), **self.ro)
            loss = self.batch_loss(res.J[:B])
            loss_v = float(loss.detach())  # the guard and the curve see the fresh batch's loss
            event = self.guard.loss_event(loss_v)
            if ia is not None and not event:
                reg = anchor_regret(res.J[B:], self.Ja[ia], cfg.anchor_tail)
                event = "" if math.isfinite(float(reg.detach())) else "nan-anchor"
                loss = loss + cfg.anchor_weight * reg
            if not event:
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                gn, event = self.grad_norm()
            del loss
        except RolloutError as e:
            event = f"rollout-failed({e})"
        steps, rejected = (res.steps, res.rejected) if res is not None else (None, None)
        del res
        return Trial(event, loss_v, gn, steps, rejected)

    def chunked(self, x0: torch.Tensor, ia: torch.Tensor | None) -> Trial:
        """The same trial with the batch rolled out ``chunk`` states at a time, each chunk's
        share of the loss back-propagated at once (gradients accumulate; memory ~ chunk x steps).
        The batch losses are means, so the sum of the shares is the whole batch's loss."""
        cfg, B = self.cfg, self.cfg.batch
        event, gn, loss_v, steps, rejected = "", None, 0.0, 0, 0
        self.opt.zero_grad(set_to_none=True)
        try:
            for a in range(0, B, cfg.chunk):
                res = rollout(self.policy, self.problem, x0[a:min(a + cfg.chunk, B)], noise=cfg.noise,
                              generator=self.streams.noise, compile=cfg.use_compile(), **self.ro)
                part = self.batch_loss(res.J) * (res.J.shape[0] / B)
                loss_v += float(part.detach())
                steps, rejected = max(steps, res.steps), max(rejected, res.rejected)
                del res
                if not math.isfinite(loss_v):
                    break
                part.backward()
                del part
            event = self.guard.loss_event(loss_v)
            if ia is not None and not event:
                event = self.anchor_chunk(x0[B:], ia)
            if not event:
                gn, event = self.grad_norm()
        except RolloutError as e:
            event = f"rollout-failed({e})"
        return Trial(event, loss_v, gn, steps, rejected)

    def anchor_chunk(self, xa: torch.Tensor, ia: torch.Tensor) -> str:
        """The anchors' term of a chunked step, a chunk of its own, back-propagated; "nan-anchor"
        if it is not finite, else ""."""
        res = rollout(self.policy, self.problem, xa, noise=self.cfg.noise, generator=self.streams.noise, **self.ro)
        reg = anchor_regret(res.J, self.Ja[ia], self.cfg.anchor_tail)
        del res
        if not math.isfinite(float(reg.detach())):
            return "nan-anchor"
        (self.cfg.anchor_weight * reg).backward()
        return ""

    def row(self, it: int, trial: Trial, lr: float, event: str) -> list:
        """The learning-curve row of step ``it`` (DO_COLUMNS)."""
        return [it, trial.loss, self.val, lr, trial.grad_norm, trial.steps, trial.rejected,
                time.perf_counter() - self.t_start, event]

    def rejected(self, it: int, trial: Trial) -> StepRecord:
        lr = self.guard.reject()  # applied at the top of the next step
        return StepRecord(it, self.row(it, trial, lr, trial.event.split("(")[0]), accepted=False, event=trial.event)

    def update(self, it: int, trial: Trial) -> StepRecord:
        self.guard.accept()  # parameters that produced a sane loss
        self.opt.step()
        self.guard.record(trial.loss)
        self.curve.append([it, trial.loss, self.val])
        return StepRecord(it + 1, self.row(it, trial, self.opt.param_groups[0]["lr"], ""),
                          {"J": trial.loss, "val": self.val, "steps": trial.steps})

    def final(self, it: int) -> StepRecord:
        """The last validation, after every step ran."""
        vc = self.validation_cost()
        self.curve.append([it, None, vc])
        return StepRecord(it, [it, None, vc, self.guard.lr, None, None, None, time.perf_counter() - self.t_start,
                               "final"], validation=vc)

    def summary(self, it: int, best: float) -> dict[str, Any]:
        """The run's entry in the policy's history after ``it`` iterations."""
        return {"iters_done": it, "best_val": best, "rejects": self.guard.rejects, "curve": self.curve}

    def state(self, it: int, best: float) -> dict[str, Any]:
        """The resumable training state after ``it`` iterations."""
        return {"iter": it, "best": best, "curve": self.curve, "recent": list(self.guard.recent), "lr": self.guard.lr,
                "rejects": self.guard.rejects, "optimizer": self.opt.state_dict(), **self.streams.state()}


def direct(problem, out, config: DOConfig | None = None, policy: Policy | None = None, resume: bool = False,
           progress: bool = True, log: Log | None = print, kind: str = "direct",
           callbacks: Sequence[Callback] = ()) -> Policy:
    """Direct policy optimisation: minimise the batch loss of the closed-loop cost J.

    Each iteration draws a fresh uniform batch of x0 from the problem's box, rolls out the
    closed loop (running cost as an extra state) and back-propagates through the accepted
    steps; Adam.  ``policy``: the start (default: a fresh random one).  Every ``val_every``
    iterations the loss on a fixed validation set is logged and the best policy saved.
    Divergence guard (:class:`learner.training.guard.DivergenceGuard`): a NaN / exploding loss or
    gradient, or a failed rollout, rejects the step, restores the last good parameters and
    optimiser state and multiplies lr by ``lr_backoff``; the saved policy is never corrupted.
    Settings and output paths are checked before any work.  A problem with path constraints is
    rolled out with their penalty in the running cost (:mod:`learner.training.penalty`,
    ``constraint_weight``; with weight 0 it is refused unless ``ignore_constraints``).
    Returns the best policy.
    """
    cfg = (config or DOConfig.for_problem(problem)).validate()  # the problem's own settings, as the CLI
    if problem.n_g and not cfg.constraint_weight and not cfg.ignore_constraints:
        raise ValueError(f"{problem.label()} has path constraints ({', '.join(problem.constraint_labels())}) "
                         f"and --constraint-weight is 0: {kind} would optimise the cost alone, which a loop that "
                         f"breaks them may lower; give a weight, or pass --ignore-constraints")
    say = _say(log)
    paths = checked_paths(out)
    dtype, device = _runtime(cfg)
    policy, state = _do_start(problem, cfg, paths, resume, policy, kind)
    steps = DirectSteps(policy.to(device=device, dtype=dtype).train(), problem, cfg, dtype, device, state, say)
    if state is not None:
        say(f"resuming {kind} at iteration {steps.start} (best validation cost {steps.best0:.6g}, "
            f"lr {steps.guard.lr:.3g})")
    record = {"kind": kind, "problem": problem.describe(), "config": asdict(cfg)}
    ckpt = Checkpointer(steps.policy, paths, kind, record, summary=lambda it: steps.summary(it, best.value),
                        state=lambda it: steps.state(it, best.value))
    best = BestModel(ckpt, steps.best0, first=steps.start if state is None else None)
    say(f"{kind}: {problem.name} {problem.params_json()}; {cfg.iters} iterations, batch {cfg.batch}, "
        f"lr {cfg.lr}, loss {cfg.loss}, {cfg.method} rtol {cfg.rtol} atol {cfg.atol}")
    last = LastCheckpoint(ckpt, cfg.val_every)
    csv_log = CSVLog(paths.csv, DO_COLUMNS, resume_at=steps.start if state is not None else None)
    cbs = [Interruption(last, "iteration"), steps.guard, csv_log, best, last, ProgressReport(kind, progress),
           *callbacks]
    it = Trainer(steps, cfg.iters, cbs, start=steps.start).run()
    say(f"done: {it} iterations, best validation cost {best.value:.6g}, {steps.guard.rejects} rejected steps; "
        f"best -> {paths.best}, last -> {paths.last}, curve -> {paths.csv}")
    return Policy.load(paths.best, device=device, dtype=dtype)


def finetune(policy, out, config: FinetuneConfig | None = None, problem=None, resume: bool = False,
             progress: bool = True, log: Log | None = print, callbacks: Sequence[Callback] = ()) -> Policy:
    """Fine-tune a pre-trained policy (a Policy or a checkpoint path) with the DO objective."""
    cfg = (config or FinetuneConfig()).validate()
    if not isinstance(policy, Policy):
        policy = Policy.load(policy)
    problem = problem if problem is not None else policy.make_problem()
    return direct(problem, out, cfg, policy=policy, resume=resume, progress=progress, log=log, kind="finetune",
                  callbacks=callbacks)
