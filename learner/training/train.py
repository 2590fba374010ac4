"""Supervised pre-training, direct policy optimisation and fine-tuning.

Each is a short set-up followed by the shared loop of :mod:`learner.training.callbacks` (CSV log,
progress, periodic checkpoint) and, for direct optimisation, :mod:`learner.training.guard`'s divergence
guard.  Files for an output path ``out.pt`` (:mod:`learner.training.checkpoint`): ``out.pt`` the best
policy, ``out.last.pt`` the last resumable state, ``out.csv`` the learning curve.
"""
from __future__ import annotations

import copy
import math
import os
import time
from dataclasses import asdict
from typing import Callable, Sequence

import numpy as np
import torch

from factory.common.progress import verbosity

from learner.training.callbacks import BestModel, Callback, CSVLog, PeriodicCheckpoint, ProgressReport, StepRecord, learn
from learner.training.checkpoint import Checkpointer, checked_paths, read_resume
from learner.training.config import DOConfig, FinetuneConfig, SLConfig
from learner.model.device import resolve_device
from learner.training.guard import DivergenceGuard
from learner.model.policy import Policy, check_problem, head_kwargs
from learner.simulation.rollout import RolloutError, rollout
from factory.problems import from_description
from learner.training.data import load_samples
from factory.storage.dataset import read_dataset

Log = Callable[[str], None]

__all__ = ["pretrain", "direct", "finetune", "validation_x0", "sobolev_terms"]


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


def _hint(paths, saved: int, unit: str) -> str:
    """How to go on after an interruption, ``saved`` the step count of the newest last checkpoint."""
    if not saved:
        return "no checkpoint saved yet: rerun to start over"
    return (f"rerun with --resume (Python: resume=True) to continue from the last checkpoint at {unit} {saved} "
            f"({paths.last})")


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


def _sl_start(tr, problem, cfg: SLConfig, paths, resume: bool, init) -> tuple[Policy, dict | None]:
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
    tr = load_samples(data)
    problem = from_description(tr.problem)
    va = load_samples(val_data) if val_data is not None else None
    if va is not None:
        check_problem(tr.problem, va.problem)
    gw = float(cfg.gain_weight)
    if gw > 0:
        if tr.gain is None:
            raise ValueError(f"{os.fspath(data)} has no gain dataset (needed by gain_weight > 0): "
                             "generate it with `ocfactory generate --gains`")
        for smp in (tr, va):
            if smp is not None and smp.gain is not None and not np.isfinite(smp.gain).all():
                raise ValueError(f"{smp.path}: dataset 'gain' is not finite at some samples")
    dtype, device = _runtime(cfg)

    policy, state = _sl_start(tr, problem, cfg, paths, resume, init)
    policy = policy.to(device=device, dtype=dtype).train()

    def tens(a):
        return torch.as_tensor(a, dtype=dtype, device=device)

    T_, X_, U_ = tens(tr.t), tens(tr.x), tens(tr.u)
    K_ = tens(tr.gain) if gw > 0 else None
    sc = policy.u_scale.to(dtype)
    S = T_.shape[0]
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.lr_step, gamma=cfg.lr_gamma)
    gen = torch.Generator().manual_seed(cfg.seed)
    epoch0, best0, curve = 0, math.inf, []
    if state is not None:
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        gen.set_state(state["generator"])
        epoch0, best0, curve = int(state["epoch"]), float(state["best"]), list(state["curve"])
        say(f"resuming pre-training at epoch {epoch0} (best loss {best0:.4g})")

    def mse(t, x, u):
        return (((policy(t, x) - u) / sc) ** 2).mean()

    def sobolev(t, x, u, K):
        return sobolev_terms(policy, t, x, u, K)

    val_gains = gw > 0 and va is not None and va.gain is not None

    def val_loss():
        with torch.no_grad():
            tv, xv, uv = tens(va.t), tens(va.x), tens(va.u)
            if val_gains:
                gv = tens(va.gain)
                tot = 0.0
                for i in range(0, len(tv), 8192):
                    lu, lg = sobolev(tv[i:i + 8192], xv[i:i + 8192], uv[i:i + 8192], gv[i:i + 8192])
                    tot += float(lu + gw * lg) * len(tv[i:i + 8192])
                return tot / len(tv)
            return float(sum(mse(tv[i:i + 65536], xv[i:i + 65536], uv[i:i + 65536]) * len(tv[i:i + 65536])
                             for i in range(0, len(tv), 65536)) / len(tv))

    record = {"kind": "pretrain", "data": os.fspath(data), "val_data": None if val_data is None else os.fspath(val_data),
              "samples": S, "trajectories": tr.n_trajectories, "config": asdict(cfg)}
    ckpt = Checkpointer(
        policy, paths, "pretrain", record,
        summary=lambda e: {"epochs_done": e, "best_loss": best.value, "curve": curve},
        state=lambda e: {"epoch": e, "best": best.value, "curve": curve, "optimizer": opt.state_dict(),
                         "scheduler": sched.state_dict(), "generator": gen.get_state()})
    best = BestModel(lambda e: ckpt.save("best", e), best0)
    say(f"pre-training on {tr.n_trajectories} trajectories ({S} samples) of {problem.name}; "
        f"{cfg.epochs} epochs, batch {cfg.batch}, lr {cfg.lr}")
    t_start = time.perf_counter()

    def epoch(i: int) -> StepRecord:
        perm = torch.randperm(S, generator=gen).to(device)
        tot = gtot = 0.0
        for j in range(0, S, cfg.batch):
            idx = perm[j:j + cfg.batch]
            if gw > 0:
                lu, lg = sobolev(T_[idx], X_[idx], U_[idx], K_[idx])
                loss = lu + gw * lg
                gtot += float(lg.detach()) * len(idx)
            else:
                loss = mse(T_[idx], X_[idx], U_[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            tot += float(loss.detach()) * len(idx)
        train_loss = tot / S
        lr_now = opt.param_groups[0]["lr"]
        sched.step()
        e = i + 1
        vl = val_loss() if va is not None and (e % cfg.val_every == 0 or e == cfg.epochs) else None
        curve.append([e, train_loss, vl])
        best.offer(vl if va is not None else train_loss, e)
        row = [e, train_loss, vl, lr_now, time.perf_counter() - t_start] + ([gtot / S] if gw > 0 else [])
        return StepRecord(e, row, {"loss": train_loss, "val": vl})

    with CSVLog(paths.csv, ["epoch", "train_loss", "val_loss", "lr", "seconds"] + (["gain_loss"] if gw > 0 else []),
                resume_at=epoch0 + 1 if state is not None else None) as csvw:
        last = PeriodicCheckpoint(lambda e: ckpt.save("last", e), cfg.val_every, cfg.epochs, start=epoch0)
        learn(epoch, epoch0, cfg.epochs, [csvw, last, ProgressReport("pretrain", cfg.epochs, epoch0, progress),
                                          *callbacks], lambda: _hint(paths, last.saved, "epoch"))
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


def _do_start(problem, cfg: DOConfig, paths, resume: bool, policy: Policy | None,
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
    Settings and output paths are checked before any work.  Returns the best policy.
    """
    cfg = (config or DOConfig()).validate()
    batch_loss, cost_scale = _LOSSES[cfg.loss]
    say = _say(log)
    paths = checked_paths(out)
    dtype, device = _runtime(cfg)

    policy, state = _do_start(problem, cfg, paths, resume, policy, kind)
    policy = policy.to(device=device, dtype=dtype).train()
    params = [p for p in policy.parameters()]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    noise_gen = torch.Generator().manual_seed(cfg.seed + 1)
    lb, ub = _training_box(problem, cfg.margin, dtype)
    xv = torch.as_tensor(validation_x0(problem, cfg.n_val, cfg.seed), dtype=dtype, device=device)
    xa, Ja = load_anchors(cfg.anchors, problem, dtype, device) if cfg.anchors is not None else (None, None)
    agen = torch.Generator().manual_seed(cfg.seed + 2)  # its own stream: the fresh batches stay those of a run without
    it0, best0, curve, recent, lr_now, rejects = 0, math.inf, [], [], cfg.lr, 0
    if state is not None:
        opt.load_state_dict(state["optimizer"])
        gen.set_state(state["generator"])
        if "noise_generator" in state:  # absent from checkpoints written before it was saved
            noise_gen.set_state(state["noise_generator"])
        if "anchor_generator" in state:
            agen.set_state(state["anchor_generator"])
        it0, best0, curve = int(state["iter"]), float(state["best"]), list(state["curve"])
        recent, lr_now, rejects = list(state["recent"]), float(state["lr"]), int(state["rejects"])
        say(f"resuming {kind} at iteration {it0} (best validation cost {best0:.6g}, lr {lr_now:.3g})")
    guard = DivergenceGuard(policy, opt, cfg.explode_factor, cfg.lr_backoff, cfg.max_rejects, cost_scale,
                            recent, rejects)
    ro = dict(method=cfg.method, rtol=cfg.rtol, atol=cfg.atol, norm=cfg.norm, step_size=cfg.step_size,
              max_steps=cfg.max_steps)
    record = {"kind": kind, "problem": problem.describe(), "config": asdict(cfg)}
    ckpt = Checkpointer(
        policy, paths, kind, record,
        summary=lambda it: {"iters_done": it, "best_val": best.value, "rejects": guard.rejects, "curve": curve},
        state=lambda it: {"iter": it, "best": best.value, "curve": curve, "recent": list(guard.recent),
                          "lr": lr_now, "rejects": guard.rejects, "optimizer": opt.state_dict(),
                          "generator": gen.get_state(), "noise_generator": noise_gen.get_state(),
                          "anchor_generator": agen.get_state()})
    best = BestModel(lambda it: ckpt.save("best", it), best0)

    def validate() -> float:
        # under the training noise, with the same draws every time (common random numbers), so
        # that the best validation policy is the best under noise, not the noise-free start
        nz = {"noise": cfg.noise, "generator": torch.Generator().manual_seed(cfg.seed + 3)} if cfg.noise else {}
        with torch.no_grad():
            try:
                r = rollout(policy, problem, xv, method=cfg.method, rtol=cfg.val_rtol, atol=cfg.val_rtol,
                            norm=cfg.norm, step_size=cfg.step_size, max_steps=cfg.max_steps, **nz)
                v = float(batch_loss(r.J))
            except RolloutError:
                v = math.inf
        return v if math.isfinite(v) else math.inf

    say(f"{kind}: {problem.name} {problem.params_json()}; {cfg.iters} iterations, batch {cfg.batch}, "
        f"lr {cfg.lr}, loss {cfg.loss}, {cfg.method} rtol {cfg.rtol} atol {cfg.atol}")
    t_start = time.perf_counter()
    lr_ratio = cfg.lr_final / cfg.lr if cfg.lr_final else 1.0

    def iteration(it: int) -> StepRecord:
        nonlocal lr_now
        vc = None
        if it % cfg.val_every == 0:
            vc = validate()
            if not best.offer(vc, it) and state is None and it == it0:
                ckpt.save("best", it)  # a fresh run never leaves a stale best file behind
        for g in opt.param_groups:  # lr_now (the guard's back-offs) x the cosine schedule
            g["lr"] = lr_now * _cosine(it, cfg.iters, lr_ratio)
        x0 = (lb + (ub - lb) * torch.rand(cfg.batch, problem.n, generator=gen, dtype=dtype)).to(device)
        if xa is not None:  # (batch + anchor_batch, n): the anchors ride in the same rollout
            ia = torch.randint(xa.shape[0], (cfg.anchor_batch,), generator=agen).to(device)
            x0 = torch.cat([x0, xa[ia]])
        event, gn, loss_v, res = "", None, math.nan, None
        if cfg.chunk is not None and x0.shape[0] > cfg.chunk:
            return chunked(it, x0, ia if xa is not None else None, vc)
        try:
            res = rollout(policy, problem, x0, noise=cfg.noise, generator=noise_gen, compile=cfg.use_compile(), **ro)
            loss = batch_loss(res.J[:cfg.batch])
            loss_v = float(loss.detach())  # the guard and the curve see the fresh batch's loss
            event = guard.loss_event(loss_v)
            if xa is not None and not event:
                reg = anchor_regret(res.J[cfg.batch:], Ja[ia], cfg.anchor_tail)
                event = "" if math.isfinite(float(reg.detach())) else "nan-anchor"
                loss = loss + cfg.anchor_weight * reg
            if not event:
                opt.zero_grad(set_to_none=True)
                loss.backward()
                gn = float(torch.nn.utils.clip_grad_norm_(params, cfg.clip_grad if cfg.clip_grad else math.inf))
                if not math.isfinite(gn):
                    event = "nan-grad"
            del loss
        except RolloutError as e:
            event = f"rollout-failed({e})"
        steps, rejected = (res.steps, res.rejected) if res is not None else (None, None)
        del res
        return finish_step(it, event, loss_v, vc, gn, steps, rejected)

    def finish_step(it, event, loss_v, vc, gn, steps, rejected) -> StepRecord:
        nonlocal lr_now
        if event:
            lr_now = guard.reject(lr_now)  # applied at the top of the next iteration
            say(f"iteration {it}: {event}; step rejected, parameters restored, lr -> {lr_now:.3g}")
            if guard.gave_up:
                say(f"giving up after {guard.consecutive} consecutive rejected steps")
            return StepRecord(it, [it, loss_v, vc, lr_now, gn, steps, rejected, time.perf_counter() - t_start,
                                   event.split("(")[0]], accepted=False, stop=guard.gave_up)
        guard.accept()  # parameters that produced a sane loss
        opt.step()
        guard.record(loss_v)
        curve.append([it, loss_v, vc])
        return StepRecord(it + 1, [it, loss_v, vc, opt.param_groups[0]["lr"], gn, steps, rejected,
                                   time.perf_counter() - t_start, ""], {"J": loss_v, "val": vc, "steps": steps})

    def chunked(it, x0, ia, vc) -> StepRecord:
        """The same step with the batch rolled out ``cfg.chunk`` states at a time, each chunk's
        share of the loss back-propagated at once (gradients accumulate; memory ~ chunk x steps).
        The batch losses are means, so the sum of the shares is the whole batch's loss."""
        B = cfg.batch
        event, gn, loss_v, steps, rejected = "", None, 0.0, 0, 0
        opt.zero_grad(set_to_none=True)
        try:
            for a in range(0, B, cfg.chunk):
                res = rollout(policy, problem, x0[a:min(a + cfg.chunk, B)], noise=cfg.noise, generator=noise_gen,
                              compile=cfg.use_compile(), **ro)
                part = batch_loss(res.J) * (res.J.shape[0] / B)
                loss_v += float(part.detach())
                steps, rejected = max(steps, res.steps), max(rejected, res.rejected)
                del res
                if not math.isfinite(loss_v):
                    break
                part.backward()
                del part
            event = guard.loss_event(loss_v)
            if ia is not None and not event:  # the anchors: a chunk of their own
                res = rollout(policy, problem, x0[B:], noise=cfg.noise, generator=noise_gen, **ro)
                reg = anchor_regret(res.J, Ja[ia], cfg.anchor_tail)
                del res
                if math.isfinite(float(reg.detach())):
                    (cfg.anchor_weight * reg).backward()
                else:
                    event = "nan-anchor"
            if not event:
                gn = float(torch.nn.utils.clip_grad_norm_(params, cfg.clip_grad if cfg.clip_grad else math.inf))
                if not math.isfinite(gn):
                    event = "nan-grad"
        except RolloutError as e:
            event = f"rollout-failed({e})"
        return finish_step(it, event, loss_v, vc, gn, steps, rejected)

    with CSVLog(paths.csv, ["iter", "loss", "val_cost", "lr", "grad_norm", "steps", "rejected_steps", "seconds",
                            "event"], resume_at=it0 if state is not None else None) as csvw:
        def finish(it: int) -> None:  # after the last iteration: final validation, then the last checkpoint
            vc = validate()
            curve.append([it, None, vc])
            csvw.row([it, None, vc, lr_now, None, None, None, time.perf_counter() - t_start, "final"])
            best.offer(vc, it)
            last.save(it)

        last = PeriodicCheckpoint(lambda i: ckpt.save("last", i), cfg.val_every, cfg.iters, start=it0, final=False)
        it = learn(iteration, it0, cfg.iters, [csvw, last, ProgressReport(kind, cfg.iters, it0, progress), *callbacks],
                   lambda: _hint(paths, last.saved, "iteration"), finish=finish)
    say(f"done: {it} iterations, best validation cost {best.value:.6g}, {guard.rejects} rejected steps; "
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
