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

Files in the stage's folder: ``stage.json`` (the record of its steps pool, regret, anchors,
mined and final, :mod:`factory.common.stage`: the settings with the policy's sha256, and what
is done; a rerun from another policy or with other settings redoes what depends on them),
``pool.h5``, ``regret.npy`` ((2, P): J_pi and J of the pool's ok rows), ``anchors.h5``,
``mined.pt`` / ``mined.last.pt`` (fine-tuning), ``final.pt`` and ``mining.json``.  Every step
resumes.
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np
import torch

from factory.common.settings import check, setting
from factory.storage.dataset import read_dataset
from factory.common.files import atomic_write, sha256_of, write_text
from factory.common.stage import Stage, Workflow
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
    return _Mining(problem, policy_path, out_dir, (config or MineConfig()).validate(), quiet,
                   log or (lambda s: None)).run()


class _Mining:
    """One mining run: the stages pool, regret, anchors, mined (fine-tuning) and final over
    ``out_dir``, recorded in ``stage.json``; every stage reads its inputs from the files of the
    stages before it."""

    def __init__(self, problem, policy_path: str, out_dir: str, cfg: MineConfig, quiet: bool, say):
        self.problem, self.policy_path, self.out_dir, self.cfg = problem, policy_path, out_dir, cfg
        self.quiet, self.say = quiet, say
        self.final = self.path("final.pt")
        self._policy = None

    def path(self, name: str) -> str:
        return os.path.join(self.out_dir, name)

    def stages(self) -> list[Stage]:
        """The stages in order and the settings each depends on (all of them on the policy's
        sha256): a rerun whose settings differ redoes the first stage that depends on a changed
        one and every stage after it (as ``oclearn adaptive`` redoes its stages)."""
        def data(name):  # a dataset file and what its writer leaves beside it
            return {"outputs": (self.path(name),), "resume_files": (self.path(name + ".parts"), self.path(name + ".lock"))}

        return [Stage("pool", keys=("policy_sha256", "pool", "seed"), **data("pool.h5")),
                Stage("regret", outputs=(self.path("regret.npy"),), keys=("rtol",)),
                Stage("anchors", keys=("top",), **data("anchors.h5")),
                Stage("mined", outputs=(self.path("mined.pt"),),
                      resume_files=(self.path("mined.last.pt"), self.path("mined.csv")),
                      keys=("iters", "batch", "lr", "lr_final", "anchor_batch", "anchor_tail", "anchor_weight",
                            "train_seed")),
                Stage("final", outputs=(self.final, self.path("mining.json")))]

    def upgrade(self, record: dict) -> dict:
        """``stage.json`` of the version before the stage layer ({"policy", "policy_sha256",
        "settings"}, no stage entries) in this format: a stage is done once a later one made a
        file (they run in order, each after the one before finished), the last once its outputs
        exist."""
        if "policy_sha256" not in record or "timings" in record:
            return record
        record.setdefault("settings", {})["policy_sha256"] = record.pop("policy_sha256")
        stages = self.stages()
        made = [any(os.path.exists(p) for p in s.files()) for s in stages]
        done = [any(made[i + 1:]) for i in range(len(stages) - 1)] + [all(map(os.path.exists, stages[-1].outputs))]
        record["timings"] = {s.name: {"done": True} for s, d in zip(stages, done) if d or done[-1]}
        return record

    def run(self) -> dict:
        cfg = self.cfg
        settings = {k: v for k, v in asdict(cfg).items() if k != "jobs"}  # what the stage's files depend on
        settings["policy_sha256"] = self.digest = sha256_of(self.policy_path)
        wf = Workflow(self.path("stage.json"), settings, self.stages(), what="a mining stage", upgrade=self.upgrade,
                      log=self.say)
        if wf.stale_files:
            self.say(f"mining: the policy or the settings changed since {self.out_dir} was made: redoing "
                     f"{', '.join(os.path.basename(p) for p in wf.stale_files)}")
        wf.begin(policy=os.path.abspath(self.policy_path))
        wf.run("pool", self.solve_pool, start=f"mining: {cfg.pool} fresh states (seed {cfg.seed}) solved from the "
                                              f"policy's closed loops -> {self.path('pool.h5')}")
        wf.run("regret", self.score)
        wf.run("anchors", self.solve_anchors)
        wf.run("mined", self.finetune, start=f"mining: {cfg.iters} fine-tuning iterations with the anchors -> "
                                             f"{self.path('mined.pt')} (the last iterate is kept)")
        wf.run("final", self.summarize)
        with open(self.path("mining.json")) as fh:
            return {**json.load(fh), "final": self.final}  # this folder's, wherever it was made

    # ------------------------------------------------------------------ inputs
    def policy(self) -> Policy:
        if self._policy is None:
            self._policy = Policy.load(self.policy_path, problem=self.problem, dtype=torch.float64)
        return self._policy

    def guesses(self) -> PolicyGuesses:
        return PolicyGuesses(self.policy(), label=f"policy {os.path.basename(self.policy_path)}")

    def pool(self) -> dict:
        """The pool's ok rows: x0 (P, n) and J (P,)."""
        return read_dataset(self.path("pool.h5"), ok_only=True, fields=["x0", "J"])

    def regret(self) -> tuple[np.ndarray, np.ndarray]:
        """The pool's regret J_pi / J (P,; inf for a loop that blew up) and the anchors' indices in
        it (the highest first, at most ``top``)."""
        J_pi, J = np.load(self.path("regret.npy"))
        regret = np.where(np.isnan(J_pi), np.inf, J_pi) / J  # (P,)
        return regret, np.argsort(-regret, kind="stable")[:self.cfg.top]

    # ------------------------------------------------------------------ the stages
    def solve_pool(self) -> dict:
        out = generate(self.problem, n=self.cfg.pool, seed=self.cfg.seed, out=self.path("pool.h5"),
                       guesses=self.guesses(), jobs=self.cfg.jobs, quiet=self.quiet)
        if not len(self.pool()["J"]):
            raise RuntimeError(f"mining: no state of the pool {self.path('pool.h5')} was solved")
        return {"solved": out["solved"], "ok": out["file_ok"]}

    def score(self) -> None:
        """regret.npy (2, P): the policy's closed-loop costs J_pi (DOP853 at ``rtol``) and the
        pool's optima J."""
        d = self.pool()
        J_pi = closed_loop_costs(self.problem, policy_controller(self.policy()), d["x0"], 0.0,
                                 config=EvalConfig(rtol=self.cfg.rtol, atol=self.cfg.rtol))  # (P,)
        with atomic_write(self.path("regret.npy"), "regret file") as tmp:
            with open(tmp, "wb") as fh:
                np.save(fh, np.stack([J_pi, d["J"]]))

    def solve_anchors(self) -> None:
        regret, top = self.regret()
        if len(top) < self.cfg.top:
            self.say(f"mining: only {len(top)} of the pool's states were solved: all of them are anchors")
        st = _quantiles(regret)
        self.say(f"mining: regret of the pool median {st['median']:.4g}, p99 {st['p99']:.4g}, max {st['max']:.4g}"
                 if st else "mining: every loop of the pool blew up")
        anchors = self.path("anchors.h5")
        self.say(f"mining: the {len(top)} highest ({regret[top].min():.4g}-{regret[top].max():.4g}) -> {anchors}")
        generate(self.problem, self.pool()["x0"][top], out=anchors, guesses=self.guesses(), jobs=self.cfg.jobs,
                 quiet=self.quiet)

    def finetune(self) -> None:
        out = self.path("mined.pt")
        last = out[:-3] + ".last.pt"
        ft = self.cfg.finetune_config(self.problem, self.path("anchors.h5"))
        finetune(self.policy_path, out, ft, problem=self.problem, resume=os.path.exists(last),
                 log=None if self.quiet else self.say, progress=not self.quiet)
        done = Policy.read_checkpoint(last).get("train_state", {}).get("iter")
        if done != self.cfg.iters:
            raise RuntimeError(f"mining: the fine-tuning stopped at iteration {done} of {self.cfg.iters} (its "
                               f"divergence guard gave up; {out[:-3]}.csv has the curve): no final policy")

    def summarize(self) -> None:
        """final.pt (the last iterate, without the resume state) and mining.json."""
        Policy.load(self.path("mined.last.pt"), problem=self.problem).save(self.final)
        regret, top = self.regret()
        summary = {"config": asdict(self.cfg), "policy": os.path.abspath(self.policy_path),
                   "policy_sha256": self.digest, "pool_ok": int(len(regret)), "regret": _quantiles(regret),
                   "blown_up": int(np.isinf(regret).sum()),
                   "anchors_regret": [_finite(regret[top].min()), _finite(regret[top].max())], "final": self.final}
        write_text(self.path("mining.json"), json.dumps(summary, indent=1))


__all__ = ["MineConfig", "mine"]
