"""Supervised pre-training, direct policy optimisation and fine-tuning.

Checkpoint files for an output path ``out.pt``: ``out.pt`` is the best policy (by validation
loss / cost; what to deploy), ``out.last.pt`` the last state with everything needed to resume
(optimiser, scheduler, random generator, curve), ``out.csv`` the learning curve.  Both .pt
files load with :meth:`learner.Policy.load`.
"""
from __future__ import annotations

import copy
import csv
import json
import math
import os
import statistics
import time
from collections import deque
from dataclasses import asdict
from typing import Callable

import numpy as np
import torch

from .config import DOConfig, FinetuneConfig, SLConfig
from .policy import Policy, check_problem
from .rollout import RolloutError, rollout

Log = Callable[[str], None]


def side_paths(out) -> tuple[str, str, str]:
    """(best, last, csv) paths for an output path."""
    out = os.fspath(out)
    stem = out[:-3] if out.endswith(".pt") else out
    return out, stem + ".last.pt", stem + ".csv"


def _dtype(name: str) -> torch.dtype:
    try:
        return {"float32": torch.float32, "float64": torch.float64, "double": torch.float64,
                "float": torch.float32}[name]
    except KeyError:
        raise ValueError(f"dtype must be float32 or float64, got {name!r}") from None


def _runtime(cfg) -> tuple[torch.dtype, torch.device]:
    """dtype and device of a configuration; sets torch's intra-op threads (cfg.threads)."""
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    return _dtype(cfg.dtype), torch.device(cfg.device)


class _CSV:
    """A training curve; ``append`` continues it, dropping the rows of steps >= ``keep_before``
    (written after the last checkpoint by a run that was killed, and about to be redone)."""

    def __init__(self, path: str, header: list[str], append: bool, keep_before: float = math.inf):
        exists = append and os.path.exists(path)
        if exists:
            with open(path, newline="") as fh:
                rows = list(csv.reader(fh))
            with open(path + ".tmp", "w", newline="") as fh:
                csv.writer(fh).writerows(rows[:1] + [r for r in rows[1:] if r and float(r[0]) < keep_before])
            os.replace(path + ".tmp", path)
        self.fh = open(path, "a" if exists else "w", newline="")
        self.w = csv.writer(self.fh)
        if not exists:
            self.w.writerow(header)
        self.fh.flush()

    def row(self, values):
        self.w.writerow(["" if v is None else (f"{v:.8g}" if isinstance(v, float) else v) for v in values])
        self.fh.flush()

    def close(self):
        self.fh.close()


class _Bar:
    """rich progress bar (or nothing)."""

    def __init__(self, enabled: bool, total: int, done: int, what: str):
        self.p = None
        if enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self.p = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                              TimeRemainingColumn(), TextColumn("{task.fields[info]}"))
            self.p.start()
            self.task = self.p.add_task(what, total=total, completed=done, info="")

    def update(self, info: str):
        if self.p is not None:
            self.p.update(self.task, advance=1, info=info)

    def close(self):
        if self.p is not None:
            self.p.stop()


# =========================================================================== supervised
def pretrain(data, out, config: SLConfig | None = None, val_data=None, resume: bool = False,
             progress: bool = False, log: Log | None = print, init: "Policy | str | None" = None) -> Policy:
    """Supervised pre-training on the (t, x, u) samples of ``data`` (an HDF5 path).

    Loss: MSE on u scaled by the data's range.  Adam with StepLR(lr_step, lr_gamma); the
    validation loss on ``val_data`` (another HDF5 file; default: the training loss) every
    ``val_every`` epochs picks the best checkpoint.  ``resume``: continue from ``out.last.pt``.
    ``init``: warm start from this policy (its weights and input/output scaling; same problem),
    e.g. the previous round of adaptive sampling.  Returns the best policy.
    """
    from factory.problems import from_description

    from .data import load_samples

    cfg = config or SLConfig()
    log = log or (lambda s: None)
    best_path, last_path, csv_path = side_paths(out)
    tr = load_samples(data)
    problem = from_description(tr.problem)
    va = load_samples(val_data) if val_data is not None else None
    if va is not None:
        check_problem(tr.problem, va.problem)
    dtype, device = _runtime(cfg)

    state = None
    if resume and os.path.exists(last_path):
        ck = Policy.read_checkpoint(last_path)
        state = ck.get("train_state")
        if not state or state.get("kind") != "pretrain":
            raise ValueError(f"{last_path} holds no pre-training state to resume")
        policy = Policy.from_checkpoint(ck, problem=problem)
        _check_resume(policy, "pretrain", cfg, last_path)
    elif init is not None:
        policy = Policy.load(init) if not isinstance(init, Policy) else copy.deepcopy(init)
        check_problem(policy.problem_desc, problem)
        torch.manual_seed(cfg.seed)
    else:
        torch.manual_seed(cfg.seed)
        u_lo, u_hi = tr.u.min(0), tr.u.max(0)
        u_scale = np.maximum(u_hi - problem.u_d, problem.u_d - u_lo)
        u_scale = np.where(u_scale > 1e-9, u_scale, 1.0)
        policy = Policy(problem.n, problem.m, problem.T, tr.x.min(0), tr.x.max(0), u_d=problem.u_d,
                        u_scale=u_scale, width=cfg.net.width, depth=cfg.net.depth, activation=cfg.net.activation,
                        u_lb=problem.u_lb, u_ub=problem.u_ub, problem=problem.describe())
    policy = policy.to(device=device, dtype=dtype).train()

    def tens(a):
        return torch.as_tensor(a, dtype=dtype, device=device)

    T_, X_, U_ = tens(tr.t), tens(tr.x), tens(tr.u)
    sc = policy.u_scale.to(dtype)
    S = T_.shape[0]
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=max(1, cfg.lr_step), gamma=cfg.lr_gamma)
    gen = torch.Generator().manual_seed(cfg.seed)
    epoch0, best, curve = 0, math.inf, []
    if state is not None:
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        gen.set_state(state["generator"])
        epoch0, best, curve = int(state["epoch"]), float(state["best"]), list(state["curve"])
        log(f"resuming pre-training at epoch {epoch0} (best loss {best:.4g})")

    def mse(t, x, u):
        return (((policy(t, x) - u) / sc) ** 2).mean()

    def val_loss():
        if va is None:
            return None
        with torch.no_grad():
            tv, xv, uv = tens(va.t), tens(va.x), tens(va.u)
            return float(sum(mse(tv[i:i + 65536], xv[i:i + 65536], uv[i:i + 65536]) * len(tv[i:i + 65536])
                             for i in range(0, len(tv), 65536)) / len(tv))

    hist = {"kind": "pretrain", "data": os.fspath(data), "val_data": None if val_data is None else os.fspath(val_data),
            "samples": S, "trajectories": tr.n_trajectories, "config": asdict(cfg)}
    log(f"pre-training on {tr.n_trajectories} trajectories ({S} samples) of {problem.name}; "
        f"{cfg.epochs} epochs, batch {cfg.batch}, lr {cfg.lr}")
    csvw = _CSV(csv_path, ["epoch", "train_loss", "val_loss", "lr", "seconds"], append=state is not None,
                keep_before=epoch0 + 1)
    bar = _Bar(progress, cfg.epochs, epoch0, "pretrain")
    t_start = time.perf_counter()

    def save(which: str, epoch: int):
        policy.history = {**(policy.history or {}), "pretrain": {**hist, "epochs_done": epoch, "best_loss": best,
                                                                 "curve": curve}}
        extra = {"train_state": {"kind": "pretrain", "epoch": epoch, "best": best, "curve": curve,
                                 "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                                 "generator": gen.get_state()}}
        policy.save(best_path if which == "best" else last_path, extra=extra)

    try:
        for epoch in range(epoch0, cfg.epochs):
            perm = torch.randperm(S, generator=gen).to(device)
            tot = 0.0
            for i in range(0, S, cfg.batch):
                idx = perm[i:i + cfg.batch]
                loss = mse(T_[idx], X_[idx], U_[idx])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                tot += float(loss.detach()) * len(idx)
            train_loss = tot / S
            lr_now = opt.param_groups[0]["lr"]
            sched.step()
            e = epoch + 1
            vl = val_loss() if (e % max(1, cfg.val_every) == 0 or e == cfg.epochs) else None
            crit = vl if va is not None else train_loss
            curve.append([e, train_loss, vl])
            csvw.row([e, train_loss, vl, lr_now, time.perf_counter() - t_start])
            if crit is not None and math.isfinite(crit) and crit < best:
                best = crit
                save("best", e)
            if e % max(1, cfg.val_every) == 0 or e == cfg.epochs:
                save("last", e)
            bar.update(f"loss {train_loss:.3e}" + (f" val {vl:.3e}" if vl is not None else ""))
    finally:
        bar.close()
        csvw.close()
    log(f"done: best {'validation' if va is not None else 'training'} loss {best:.4g}; "
        f"best -> {best_path}, last -> {last_path}, curve -> {csv_path}")
    return Policy.load(best_path, device=device, dtype=dtype)


# settings a resumed run may change: how long it runs and how fast, not what it optimises
_RESUMABLE = {"epochs", "iters", "threads", "compile", "val_every"}
# what runs recorded before a setting existed did (their config lacks the key)
_LEGACY = {"loss": "mean", "lr_final": None, "margin": 0.0}


class SettingsMismatch(ValueError):
    """A run would resume from a checkpoint trained with other settings."""


def _check_resume(policy, kind: str, cfg, last_path: str) -> None:
    """Refuse to resume a run recorded with other settings (it would mix two experiments)."""
    old = ((policy.history or {}).get(kind) or {}).get("config")
    if old is None:
        return
    new = json.loads(json.dumps(asdict(cfg)))
    old = {**{k: v for k, v in _LEGACY.items() if k in new}, **old}
    diff = sorted(k for k in old if k in new and k not in _RESUMABLE and old[k] != new[k])
    if diff:
        raise SettingsMismatch(f"{last_path} was trained with other settings ({', '.join(diff)}); "
                               "use another output path or the same settings")


# =========================================================================== direct / fine-tune
def _snapshot(policy, opt):
    return copy.deepcopy(policy.state_dict()), copy.deepcopy(opt.state_dict())


def _restore(policy, opt, snap):
    policy.load_state_dict(snap[0])
    opt.load_state_dict(snap[1])


def validation_x0(problem, n_val: int, seed: int) -> np.ndarray:
    """The fixed validation initial states (n_val, n) of a run."""
    return problem.sample_x0(n_val, np.random.default_rng([seed, 7919]))


def _cosine(it: int, iters: int, ratio: float) -> float:
    """Cosine decay of the learning rate from 1 to ``ratio`` over ``iters`` iterations."""
    return 1.0 if ratio == 1.0 else ratio + (1.0 - ratio) * 0.5 * (1.0 + math.cos(math.pi * it / max(1, iters)))


# batch loss of the costs J (B,), and the map from a loss value to a cost scale (for the guard)
_LOSSES = {"mean": (lambda J: J.mean(), lambda v: v),
           "log": (lambda J: torch.log(J.clamp_min(1e-30)).mean(), lambda v: math.exp(min(v, 700.0)))}


def direct(problem, out, config: DOConfig | None = None, policy: Policy | None = None, resume: bool = False,
           progress: bool = False, log: Log | None = print, kind: str = "direct") -> Policy:
    """Direct policy optimisation: minimise the batch mean of the closed-loop cost J.

    Each iteration draws a fresh uniform batch of x0 from the problem's box, rolls out the
    closed loop (running cost as an extra state) and back-propagates through the accepted
    steps; Adam.  ``policy``: the start (default: a fresh random one).  Every ``val_every``
    iterations the mean cost on a fixed validation set is logged and the best policy saved.
    Divergence guard: a NaN / exploding loss or gradient, or a failed rollout, rejects the
    step, restores the last good parameters and optimiser state and multiplies lr by
    ``lr_backoff``; the saved policy is never corrupted.  Returns the best policy.
    """
    cfg = config or DOConfig()
    if cfg.loss not in _LOSSES:
        raise ValueError(f"unknown loss {cfg.loss!r} (choose {', '.join(_LOSSES)})")
    batch_loss, cost_scale = _LOSSES[cfg.loss]
    if not 0 <= cfg.margin < 1:
        raise ValueError(f"margin must be in [0, 1), got {cfg.margin:g}")
    if cfg.lr_final is not None and not 0 < cfg.lr_final <= cfg.lr:
        raise ValueError(f"lr_final must be in (0, lr={cfg.lr:g}], got {cfg.lr_final:g}")
    log = log or (lambda s: None)
    best_path, last_path, csv_path = side_paths(out)
    dtype, device = _runtime(cfg)

    state = None
    if resume and os.path.exists(last_path):
        ck = Policy.read_checkpoint(last_path)
        state = ck.get("train_state")
        if not state or state.get("kind") != kind:
            raise ValueError(f"{last_path} holds no {kind} state to resume")
        policy = Policy.from_checkpoint(ck, problem=problem)
        _check_resume(policy, kind, cfg, last_path)
    elif policy is None:
        policy = Policy.for_problem(problem, width=cfg.net.width, depth=cfg.net.depth,
                                    activation=cfg.net.activation, seed=cfg.seed)
    else:
        check_problem(policy.problem_desc, problem)
        policy = copy.deepcopy(policy)
    policy = policy.to(device=device, dtype=dtype).train()
    params = [p for p in policy.parameters()]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    noise_gen = torch.Generator().manual_seed(cfg.seed + 1)
    lb = torch.as_tensor(problem.x0_lb, dtype=dtype)
    ub = torch.as_tensor(problem.x0_ub, dtype=dtype)
    lb, ub = lb - cfg.margin * (ub - lb), ub + cfg.margin * (ub - lb)  # training batches only
    xv = torch.as_tensor(validation_x0(problem, cfg.n_val, cfg.seed), dtype=dtype, device=device)
    it0, best, curve, recent, lr_now, n_rejects = 0, math.inf, [], deque(maxlen=20), cfg.lr, 0
    if state is not None:
        opt.load_state_dict(state["optimizer"])
        gen.set_state(state["generator"])
        it0, best, curve = int(state["iter"]), float(state["best"]), list(state["curve"])
        recent.extend(state["recent"])
        lr_now, n_rejects = float(state["lr"]), int(state["rejects"])
        log(f"resuming {kind} at iteration {it0} (best validation cost {best:.6g}, lr {lr_now:.3g})")
    ro = dict(method=cfg.method, rtol=cfg.rtol, atol=cfg.atol, norm=cfg.norm, step_size=cfg.step_size,
              max_steps=cfg.max_steps)
    hist = {"kind": kind, "problem": problem.describe(), "config": asdict(cfg)}
    prev_hist = dict(policy.history or {})

    def save(path, it):
        policy.history = {**prev_hist, kind: {**hist, "iters_done": it, "best_val": best, "rejects": n_rejects,
                                              "curve": curve}}
        extra = {"train_state": {"kind": kind, "iter": it, "best": best, "curve": curve, "recent": list(recent),
                                 "lr": lr_now, "rejects": n_rejects, "optimizer": opt.state_dict(),
                                 "generator": gen.get_state()}}
        policy.save(path, extra=extra)

    def validate() -> float:
        with torch.no_grad():
            try:
                r = rollout(policy, problem, xv, method=cfg.method, rtol=cfg.val_rtol, atol=cfg.val_rtol,
                            norm=cfg.norm, step_size=cfg.step_size, max_steps=cfg.max_steps)
                v = float(batch_loss(r.J))
            except RolloutError:
                v = math.inf
        return v if math.isfinite(v) else math.inf

    log(f"{kind}: {problem.name} {problem.params_json()}; {cfg.iters} iterations, batch {cfg.batch}, "
        f"lr {cfg.lr}, loss {cfg.loss}, {cfg.method} rtol {cfg.rtol} atol {cfg.atol}")
    csvw = _CSV(csv_path, ["iter", "loss", "val_cost", "lr", "grad_norm", "steps", "rejected_steps", "seconds",
                           "event"], append=state is not None, keep_before=it0)
    bar = _Bar(progress, cfg.iters, it0, kind)
    t_start = time.perf_counter()
    good = _snapshot(policy, opt)
    consecutive = 0
    it = it0
    try:
        while it < cfg.iters:
            vc = None
            if it % max(1, cfg.val_every) == 0:
                vc = validate()
                if vc < best:
                    best = vc
                    save(best_path, it)
                elif state is None and it == it0:
                    save(best_path, it)  # a fresh run never leaves a stale best file behind
            for g in opt.param_groups:  # lr_now (the guard's back-offs) x the cosine schedule
                g["lr"] = lr_now * _cosine(it, cfg.iters, cfg.lr_final / cfg.lr if cfg.lr_final else 1.0)
            x0 = (lb + (ub - lb) * torch.rand(cfg.batch, problem.n, generator=gen, dtype=dtype)).to(device)
            event, gn, loss_v, res = "", None, math.nan, None
            try:
                res = rollout(policy, problem, x0, noise=cfg.noise, generator=noise_gen, compile=cfg.compile, **ro)
                loss = batch_loss(res.J)
                loss_v = float(loss.detach())
                med = statistics.median(recent) if len(recent) >= 3 else math.inf
                if not math.isfinite(loss_v):
                    event = "nan-loss"
                elif cost_scale(loss_v) > cfg.explode_factor * med:
                    event = f"exploding-loss({cost_scale(loss_v):.3g}>{cfg.explode_factor:g}x{med:.3g})"
                else:
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    gn = float(torch.nn.utils.clip_grad_norm_(params, cfg.clip_grad if cfg.clip_grad else math.inf))
                    if not math.isfinite(gn):
                        event = "nan-grad"
                del loss
            except RolloutError as e:
                event = f"rollout-failed({e})"
            if event:
                n_rejects += 1
                consecutive += 1
                _restore(policy, opt, good)
                lr_now *= cfg.lr_backoff  # applied at the top of the next iteration
                log(f"iteration {it}: {event}; step rejected, parameters restored, lr -> {lr_now:.3g}")
                csvw.row([it, loss_v, vc, lr_now, gn, res.steps if res else None, res.rejected if res else None,
                          time.perf_counter() - t_start, event.split("(")[0]])
                if consecutive > cfg.max_rejects:
                    log(f"giving up after {consecutive} consecutive rejected steps")
                    break
                continue
            consecutive = 0
            good = _snapshot(policy, opt)  # parameters that produced a sane loss
            opt.step()
            recent.append(cost_scale(loss_v))
            curve.append([it, loss_v, vc])
            csvw.row([it, loss_v, vc, opt.param_groups[0]["lr"], gn, res.steps, res.rejected,
                      time.perf_counter() - t_start, ""])
            it += 1
            if it % max(1, cfg.val_every) == 0 or it == cfg.iters:
                save(last_path, it)
            bar.update(f"J {loss_v:.4g}" + (f" val {vc:.4g}" if vc is not None else "") + f" steps {res.steps}")
            del res
        if it == cfg.iters:
            vc = validate()
            curve.append([it, None, vc])
            csvw.row([it, None, vc, lr_now, None, None, None, time.perf_counter() - t_start, "final"])
            if vc < best:
                best = vc
                save(best_path, it)
            save(last_path, it)
    finally:
        bar.close()
        csvw.close()
    log(f"done: {it} iterations, best validation cost {best:.6g}, {n_rejects} rejected steps; "
        f"best -> {best_path}, last -> {last_path}, curve -> {csv_path}")
    return Policy.load(best_path, device=device, dtype=dtype)


def finetune(policy, out, config: FinetuneConfig | None = None, problem=None, resume: bool = False,
             progress: bool = False, log: Log | None = print) -> Policy:
    """Fine-tune a pre-trained policy (a Policy or a checkpoint path) with the DO objective."""
    if not isinstance(policy, Policy):
        policy = Policy.load(policy)
    problem = problem if problem is not None else policy.make_problem()
    return direct(problem, out, config or FinetuneConfig(), policy=policy, resume=resume, progress=progress,
                  log=log, kind="finetune")
