"""Regret mining: fine-tune a policy on the fresh states where it is furthest from a local optimum.

A policy fitted to uniform data is worst where the optimal feedback changes fastest, e.g. near
the states where two families of extremals exchange the lead: there the data, at their spacing,
mix controls of both families and a smooth network blurs them.  Its test-set maximum is set by
a few such states, which neither more uniform data nor fine-tuning on uniform batches reach
(benchmarks/results/fit_quad_large.md).  Mining looks for them without a reference:

1. ``pool`` fresh states (seed ``seed``) are solved from the policy's own closed loops
   (:class:`learner.workflows.guesses.PolicyGuesses`, with the factory's two-sided guard): the optimum
   found is the local optimum of the family the policy follows (or a cold solve's, if lower),
   so the regret J_pi / J measures how far the policy is from a solution it can reach, not the
   distance to another family that it could only reach by a jump.
2. The policy's closed loops from the pool (DOP853 at ``rtol``) give J_pi; the ``top`` states of
   highest regret become anchors (their solutions re-solved into a dataset file of their own).
3. Fine-tuning from the policy, ``iters`` iterations of the log-J loss on fresh uniform batches
   plus the anchors' regret term (:class:`learner.training.config.DOConfig`: the worst ``anchor_tail`` of
   ``anchor_batch`` anchors per iteration, weight ``anchor_weight``); the **last iterate** is
   the result, since the validation set's mean log J, by which fine-tuning otherwise keeps its
   best policy, does not see the tail this stage trades a little of the mean for.

Files in the stage's folder: ``stage.json`` (the policy's sha256 and the settings: a rerun
from another policy or with other settings redoes what depends on them), ``pool.h5``, ``regret.npy`` ((2, P): J_pi and J of the pool's ok
rows), ``anchors.h5``, ``mined.pt`` / ``mined.last.pt`` (fine-tuning), ``final.pt`` and
``mining.json``.  Every step resumes.
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np

from factory.common.settings import check, setting
from factory.storage.dataset import read_dataset
from factory.common.files import atomic_write, sha256_of, write_text
from factory.run.generate import generate
from learner.evaluation.closed_loop import EvalConfig, closed_loop_costs, policy_controller
from learner.workflows.guesses import PolicyGuesses
from learner.model.policy import Policy
from learner.training.train import finetune
from learner.training.config import FinetuneConfig


@dataclass
class MineConfig:
    """Settings of a mining stage (module docstring); ``oclearn fit`` refuses its test, sweep and
    training seeds as the pool's ``seed``.  The fine-tuning uses the log-J loss with a cosine
    decay from ``lr`` to ``lr_final``; the regret term is :class:`learner.training.config.DOConfig`'s.
    Messages name the fields as ``oclearn fit`` does (``mine_top``)."""

    pool: int = setting(4096, bounds="[1, inf)", help="fresh states solved from the policy's loops")
    top: int = setting(256, bounds="[1, inf)", help="the highest-regret states kept as anchors")
    seed: int = setting(777, bounds="[0, inf)", help="the pool's sampling seed")
    rtol: float = setting(1e-8, bounds="[1e-13, 1)", help="tolerance of the closed loops that give J_pi")
    iters: int = setting(100, bounds="[1, inf)", help="fine-tuning iterations")
    batch: int = setting(512, bounds="[1, inf)", help="fine-tuning initial states per iteration")
    lr: float = setting(1e-4, bounds="(0, inf)", help="first fine-tuning lr")
    lr_final: float = setting(1e-5, bounds="(0, inf)", help="last fine-tuning lr")
    anchor_batch: int = setting(128, bounds="[1, inf)", help="anchor states per iteration")
    anchor_tail: float = setting(0.1, bounds="(0, 1]", help="worst fraction of the anchors' log regrets averaged")
    anchor_weight: float = setting(2.0, bounds="[0, inf)", help="weight of the anchors' regret term")
    train_seed: int = setting(1, bounds="[0, inf)", help="the fine-tuning's sampling seed")
    jobs: int = setting(2, bounds="[1, inf)", help="factory worker processes")

    def validate(self) -> "MineConfig":
        """ValueError (one line naming the option) on a bad setting; returns self."""
        check(self, "mine_")
        if self.top > self.pool:
            raise ValueError(f"mine_top ({self.top}) must not exceed the pool ({self.pool})")
        if self.lr_final > self.lr:
            raise ValueError(f"the mining stage's final lr ({self.lr_final:g}; fit: --finetune-lr-final) must be "
                             f"<= its lr ({self.lr:g})")
        return self

    def finetune_config(self, problem, anchors: str):
        """The stage's :class:`~learner.training.config.FinetuneConfig` for ``problem`` (validated)."""

        return FinetuneConfig.for_problem(problem, iters=self.iters, batch=self.batch, lr=self.lr,
                                          lr_final=self.lr_final, loss="log", seed=self.train_seed,
                                          anchors=anchors, anchor_batch=self.anchor_batch,
                                          anchor_tail=self.anchor_tail, anchor_weight=self.anchor_weight).validate()


#: The stage's files, in the order they are made, and the settings each one depends on (beyond
#: the policy, on which all depend): a rerun whose settings differ redoes the first file that
#: depends on a changed one and every file after it (as ``oclearn adaptive`` redoes its stages).
_FILES = (("pool.h5", ("pool", "seed")), ("regret.npy", ("rtol",)), ("anchors.h5", ("top",)),
          ("mined.pt", ("iters", "batch", "lr", "lr_final", "anchor_batch", "anchor_tail", "anchor_weight",
                        "train_seed")), ("mined.last.pt", ()), ("mined.csv", ()), ("final.pt", ()),
          ("mining.json", ()))


def _stale(out_dir: str, old: dict, digest: str, settings: dict) -> list[str]:
    """The stage's files to remove before a rerun with ``settings`` from the policy ``digest``."""
    if old.get("policy_sha256") != digest:
        first = 0
    else:
        prev = old.get("settings", {})
        changed = {k for k in settings if prev.get(k) != settings[k]}
        first = next((i for i, (_, deps) in enumerate(_FILES) if changed & set(deps)), len(_FILES))
    return [f for f, _ in _FILES[first:]
            if any(os.path.exists(os.path.join(out_dir, f) + x) for x in ("", ".parts", ".lock"))]


def _finite(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def _quantiles(r: np.ndarray) -> dict | None:
    """Regret statistics of the finite entries of ``r`` (None if there are none)."""
    r = r[np.isfinite(r)]
    if not len(r):
        return None
    return {"median": float(np.median(r)), "p99": float(np.quantile(r, 0.99)), "max": float(r.max()),
            "above_1_03": int((r > 1.03).sum()), "above_1_05": int((r > 1.05).sum())}


def mine(problem, policy_path: str, out_dir: str, config: MineConfig | None = None, quiet: bool = True,
         log: Callable[[str], None] | None = print) -> dict:
    """Run (or resume) a mining stage from the policy ``policy_path`` into ``out_dir``.

    Returns the summary written to ``out_dir/mining.json``: the settings, the pool's regret
    statistics (median, p99, max, counts above 1.03 and 1.05, of the finite ones; a loop that
    blew up has regret inf and ranks first among the anchors, where the policy is worst), the
    anchors' regret range and ``final`` (the path of the resulting policy).  A rerun from
    another policy, or with other settings, redoes what depends on them (logged).
    RuntimeError if the fine-tuning stopped early (its divergence guard gave up).
    """
    import shutil

    import torch



    cfg = (config or MineConfig()).validate()
    say = log or (lambda s: None)
    os.makedirs(out_dir, exist_ok=True)
    summary_path, final = os.path.join(out_dir, "mining.json"), os.path.join(out_dir, "final.pt")
    digest = sha256_of(policy_path)
    settings = {k: v for k, v in asdict(cfg).items() if k != "jobs"}  # what the stage's files depend on
    stamp = os.path.join(out_dir, "stage.json")
    record = {"policy": os.path.abspath(policy_path), "policy_sha256": digest, "settings": settings}
    old = None
    if os.path.exists(stamp):
        with open(stamp) as fh:
            old = json.load(fh)
        stale = _stale(out_dir, old, digest, settings)
        if stale:
            say(f"mining: the policy or the settings changed since {out_dir} was made: redoing {', '.join(stale)}")
            for f in stale:
                for path in (os.path.join(out_dir, f + x) for x in ("", ".parts", ".lock")):  # a dataset's shards, lock
                    if os.path.isdir(path):
                        shutil.rmtree(path)
                    elif os.path.exists(path):
                        os.remove(path)
    if old != record:
        write_text(stamp, json.dumps(record, indent=1))
    if os.path.exists(summary_path) and os.path.exists(final):
        with open(summary_path) as fh:
            return {**json.load(fh), "final": final}  # this folder's, wherever it was made
    policy = Policy.load(policy_path, problem=problem, dtype=torch.float64)
    guesses = PolicyGuesses(policy, label=f"policy {os.path.basename(policy_path)}")
    pool = os.path.join(out_dir, "pool.h5")
    say(f"mining: {cfg.pool} fresh states (seed {cfg.seed}) solved from the policy's closed loops -> {pool}")
    generate(problem, n=cfg.pool, seed=cfg.seed, out=pool, guesses=guesses, jobs=cfg.jobs, quiet=quiet)
    d = read_dataset(pool, ok_only=True, fields=["x0", "J"])
    if not len(d["J"]):
        raise RuntimeError(f"mining: no state of the pool {pool} was solved")
    regret_path = os.path.join(out_dir, "regret.npy")
    cached = np.load(regret_path) if os.path.exists(regret_path) else None
    if cached is not None and cached.shape == (2, len(d["J"])) and np.array_equal(cached[1], d["J"]):
        J_pi = cached[0]
    else:
        J_pi = closed_loop_costs(problem, policy_controller(policy), d["x0"], 0.0,
                                 config=EvalConfig(rtol=cfg.rtol, atol=cfg.rtol))  # (P,)
        with atomic_write(regret_path, "regret file") as tmp:
            with open(tmp, "wb") as fh:
                np.save(fh, np.stack([J_pi, d["J"]]))
    regret = np.where(np.isnan(J_pi), np.inf, J_pi) / d["J"]  # (P,); inf for a loop that blew up
    top = np.argsort(-regret, kind="stable")[:cfg.top]
    if len(top) < cfg.top:
        say(f"mining: only {len(top)} of the pool's states were solved: all of them are anchors")
    anchors = os.path.join(out_dir, "anchors.h5")
    st = _quantiles(regret)
    say(f"mining: regret of the pool median {st['median']:.4g}, p99 {st['p99']:.4g}, max {st['max']:.4g}"
        if st else "mining: every loop of the pool blew up")
    say(f"mining: the {len(top)} highest ({regret[top].min():.4g}-{regret[top].max():.4g}) -> {anchors}")
    generate(problem, d["x0"][top], out=anchors, guesses=guesses, jobs=cfg.jobs, quiet=quiet)
    out = os.path.join(out_dir, "mined.pt")
    last = out[:-3] + ".last.pt"
    ft = cfg.finetune_config(problem, anchors)
    say(f"mining: {cfg.iters} fine-tuning iterations with the anchors -> {out} (the last iterate is kept)")
    finetune(policy_path, out, ft, problem=problem, resume=os.path.exists(last), log=None if quiet else log,
             progress=not quiet)
    done = Policy.read_checkpoint(last).get("train_state", {}).get("iter")
    if done != cfg.iters:
        raise RuntimeError(f"mining: the fine-tuning stopped at iteration {done} of {cfg.iters} (its divergence "
                           f"guard gave up; {out[:-3]}.csv has the curve): no final policy")
    Policy.load(last, problem=problem).save(final)  # the last iterate, without the resume state
    summary = {"config": asdict(cfg), "policy": os.path.abspath(policy_path), "policy_sha256": digest,
               "pool_ok": int(len(regret)), "regret": st, "blown_up": int(np.isinf(regret).sum()),
               "anchors_regret": [_finite(regret[top].min()), _finite(regret[top].max())], "final": final}
    write_text(summary_path, json.dumps(summary, indent=1))
    return summary


__all__ = ["MineConfig", "mine"]
