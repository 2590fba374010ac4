"""IVP-enhanced adaptive sampling: the loop between the factory and the learner.

Round 0 solves the open-loop problems from n initial states on [0, T] and trains a policy.
Round k (grid 0 = t_0 < t_1 < ... < t_K = T) simulates the current policy's closed loop from the
same n initial states up to t_k, solves new open-loop problems from the states reached on
[t_k, T] (the factory's start-time option), adds them to the data and retrains, warm-started
from the previous policy.  The number of initial states is n, as for a uniform dataset.

Everything lives in one directory::

    DIR/adaptive.json        the record of the stages (:mod:`factory.common.stage`): the
                             settings and what each stage did; a rerun with other settings
                             is refused, except other polish / fine-tuning settings: then the
                             rounds are kept and the first changed stage and those after it
                             are redone
    DIR/data_round{k}.h5     the trajectories solved in round k (round = k, origin = index of
                             the initial state they continue)
    DIR/train_round{k}.h5    rounds 0..k merged: the training set of round k
    DIR/policy_round{k}.pt   the policy trained on it (+ .last.pt, .csv)
    DIR/polished.pt          optional: the last round's policy trained further on all the data
                             with a small, decaying learning rate (+ .last.pt, .csv)
    DIR/finetuned.pt         optional: the (polished) last round's policy fine-tuned
    DIR/final.pt             the last policy of the above

The stages are round0, ..., round{K-1}, polish, finetune and final (the copy).  A run killed
at any point resumes: generation resumes inside each data file, training from its last
checkpoint, and finished stages are skipped.
"""
from __future__ import annotations

import math
import os
import shutil
import time
from dataclasses import dataclass, replace

import numpy as np

from learner.training.config import FinetuneConfig, SLConfig, to_dict
from factory.common.settings import check, setting
from learner.evaluation.closed_loop import EvalConfig, policy_controller, simulate, widened_box
from factory.problems import get_problem
from factory.common.files import check_output_dir, atomic_write
from factory.common.stage import OTHERS, Stage, Workflow
from factory.common.interrupt import handled
from learner.training.callbacks import TrainingInterrupted
from factory.storage.dataset import merge, read_dataset, summarize
from factory.run.failures import failure_region, reasons_text, too_many_failures
from factory.run.generate import generate, recorded_N
from learner.model.policy import Policy
from learner.training.train import finetune, pretrain
from factory.solver.options import DEFAULT_ALLOW_FAILURES, SolverOptions
from learner.workflows.guesses import PolicyGuesses


@dataclass
class AdaptiveConfig:
    """Settings of the adaptive loop.

    Round k > 0 starts from round k-1's policy.  Feedback gains are stored in the rounds' data
    when an SL stage uses the gain loss (``sl.gain_weight`` or ``polish.gain_weight`` > 0;
    :meth:`gains`).  The rounds keep their learning rate high (each one starts from the previous
    policy on more data); ``polish``, a last pass at a small, decaying learning rate, brings the
    fit error down (benchmarks/results/adaptive_vs_uniform_large.md compares the policies before
    and after it).  ``anchor_round0`` fine-tunes with round 0's data (``DIR/data_round0.h5``: its
    initial states and their optima) as the anchors of :class:`~learner.training.config.DOConfig`,
    unless ``finetune.anchors`` names a file itself.  ``restarts`` applies to round 0 only: a
    solve that lands in a local minimum teaches the policy the wrong control around its state,
    and supervised learning cannot tell; the tails of later rounds (from the closed loops'
    states) have few (benchmarks/results/fit_spring_chain.md).  ``reach_box``: a reached state
    is solved from only if every component lies within the initial-state box widened by this
    many half-widths on each side (a zero-width component, such as the quadrotor's angular
    rates, counts as width 1); the others (closed loops of an early policy that ran away) are
    dropped and counted.  The same bound freezes a runaway loop during the simulation, so one
    diverging state cannot shrink the shared step of the whole batch.  ``guess_from_policy``:
    rounds k > 0 solve each reached state from the current policy's closed loop from it
    (:class:`learner.workflows.guesses.PolicyGuesses`, with the cost guard of
    ``factory.solver.collocation.solve_guessed``) instead of cold; off by default, since an early
    policy's loop lies far above a tail's small cost, so that the guard fires and the state is
    solved twice.  Round 0 has no policy and solves cold either way.
    """

    n: int = setting(1000, bounds="[1, inf)", help="initial states (sampled uniformly from the domain)")
    grid: tuple[float, ...] = setting((0.0, 10.0, 14.0, 16.0),
                                      help="time grid 0 = t_0 < ... < t_K = T")
    jobs: int = setting(2, bounds="[1, inf)", short="-j", help="factory worker processes")
    seed: int = setting(0, bounds="[0, inf)", help="seed of the sampling and of the training")
    points: int = setting(81, bounds="[2, inf)", help="samples per trajectory in the data files")
    sl: SLConfig = setting(factory=SLConfig, help="supervised training of every round")
    later_epochs: int | None = setting(None, bounds="[1, inf)", none="sl.epochs", help="SL epochs of rounds k > 0")
    polish: SLConfig | None = setting(None, none="no polish",
                                      help="supervised training of the last round's policy on all the data")
    finetune: FinetuneConfig | None = setting(None, none="no fine-tuning", help="fine-tuning of the final policy")
    reach_box: float = setting(10.0, bounds="[0, inf)",
                               help="drop reached states outside the x0 box widened by this many half-widths "
                                    "per side")
    restarts: int | None = setting(None, bounds="[0, inf)", none="the solver options' (0)",
                                   help="extra solves of round 0's problems from perturbed guesses, the lowest "
                                        "cost kept")
    anchor_round0: bool = setting(False, help="fine-tune with round 0's initial states and optima as anchors")
    guess_from_policy: bool = setting(False, cli="--policy-guesses",
                                      help="rounds k > 0: solve from the current policy's closed loops, with the "
                                           "guard of ocfactory generate --guess-policy (off: cold)")
    allow_failures: float = setting(DEFAULT_ALLOW_FAILURES, bounds="[0, 1]",
                                    help="largest fraction of a round's states that may fail: above it the run "
                                         "stops before training on that round (its data kept; a rerun resumes)")

    def gains(self) -> bool:
        """Whether the rounds' data store feedback gains (``ocfactory generate --gains``): when
        the rounds' or the polish's SL uses the gain loss."""
        return self.sl.gain_weight > 0 or (self.polish is not None and self.polish.gain_weight > 0)

    def validate(self, T: float) -> "AdaptiveConfig":
        """ValueError (one line, naming the option) for any stage's bad setting, so that nothing
        is refused after round 0's solves and training; the grid is stored as floats."""
        try:
            g = [float(v) for v in self.grid]
        except (TypeError, ValueError):
            raise ValueError(f"grid must be numbers, got {self.grid!r}") from None
        if (len(g) < 2 or not all(math.isfinite(v) for v in g) or g[0] != 0.0 or abs(g[-1] - T) > 1e-9
                or any(b <= a for a, b in zip(g, g[1:]))):
            raise ValueError(f"grid must increase from 0 to T={T:g}, got {', '.join(f'{v:g}' for v in g)}")
        check(self)
        self.sl.validate("sl.")
        if self.polish is not None:
            self.polish.validate("polish.")
        if self.finetune is not None:
            self.finetune.validate("finetune.")
        self.grid = tuple(g)
        return self


def _settings(problem, cfg: AdaptiveConfig) -> dict:
    """The settings recorded in ``adaptive.json`` and compared with a rerun's."""
    return {"problem": problem.describe(), "n": cfg.n, "grid": list(cfg.grid), "seed": cfg.seed,
            "points": cfg.points, "sl": to_dict(cfg.sl), "later_epochs": cfg.later_epochs,
            "polish": to_dict(cfg.polish) if cfg.polish else None,
            "finetune": to_dict(cfg.finetune) if cfg.finetune else None,
            **({"restarts": cfg.restarts} if cfg.restarts is not None else {}),
            **({"anchor_round0": True} if cfg.anchor_round0 else {})}


_POST = ("polish", "finetune")  # stages after the rounds, in order; each works on the one before
_STAGE_FILE = {"polish": "polished", "finetune": "finetuned"}

#: Settings added after runs were recorded, with the value that behaves as the versions before
#: them did: a record without the key counts as holding that value
#: (:func:`factory.common.stage.same_settings`).
ADDED_SETTINGS = {"chunk": None}


def reached_states(problem, policy, x0: np.ndarray, t_end: float, reach_box: float = 10.0) -> np.ndarray:
    """States (B, n) at t_end of the policy's closed loops from x0 at t = 0; NaN rows for loops
    that left the initial-state box widened by ``reach_box`` half-widths per side (blown up or
    merely run away: see :class:`AdaptiveConfig`)."""

    mid, far, blowup = widened_box(problem, reach_box)
    sim = problem if t_end >= problem.T else get_problem(problem, T=t_end)  # only its dynamics are used
    J, X = simulate(sim, policy_controller(policy), x0, 0.0, 0.0, EvalConfig(rtol=1e-8, atol=1e-8, blowup=blowup),
                    t_eval=np.array([t_end]))
    x = X[:, -1, :].copy()
    x[~np.isfinite(J) | np.any(np.abs(x - mid) > far, axis=1)] = np.nan
    return x


def adaptive(problem, out_dir: str, config: AdaptiveConfig | None = None, options=None, quiet: bool = False,
             log=print) -> dict:
    """Run (or resume) the adaptive loop into ``out_dir``. Returns the record of ``adaptive.json``
    (settings, per-stage timings) with ``final``, the final policy's path.

    Every stage's settings (``config``, the solver ``options``) and the output folder are checked
    before round 0.  Ctrl-C / SIGTERM: :class:`learner.training.callbacks.TrainingInterrupted` saying how to
    resume (the finished stages and the last checkpoints are kept)."""
    prob = get_problem(problem)
    cfg = (config or AdaptiveConfig()).validate(prob.T)
    if options is not None:
        options.validate()
    check_output_dir(out_dir, "adaptive run folder")
    try:
        with handled():  # also between the stages
            return _Loop(prob, out_dir, cfg, options, quiet, log or (lambda s: None)).run()
    except KeyboardInterrupt:
        raise TrainingInterrupted(f"interrupted; rerun the same command (same output folder {out_dir}) to "
                                  "resume: finished stages and the last checkpoints are kept") from None


def check_folder(problem, out_dir: str, config: AdaptiveConfig) -> None:
    """:class:`factory.common.stage.SettingsChanged` (a ValueError) if ``out_dir`` holds an
    adaptive run whose rounds had other settings, so that a caller can refuse before any work;
    reads only (an absent folder is fine)."""
    prob = get_problem(problem)
    _Loop(prob, out_dir, config.validate(prob.T), None, True, None)


def _copy(src: str, dst: str) -> None:
    """Copy a file atomically (a full disk leaves ``dst`` as it was and raises DiskFull)."""

    with atomic_write(dst, "file") as tmp:
        shutil.copyfile(src, tmp)


def upgrade_record(record: dict) -> dict:
    """``adaptive.json`` of a version before the stage layer, in its format: a round was done
    once ``trained``, the final policy once the record named it."""
    timings = record.setdefault("timings", {})
    for name, entry in timings.items():
        if name.startswith("round") and entry.get("trained"):
            entry.setdefault("done", True)
    if record.pop("final", None) is not None:
        timings.setdefault("final", {"done": True})
    return record


class _Loop:
    """One adaptive run: its stages (rounds, polish, fine-tuning, final copy) over ``out_dir``."""

    def __init__(self, prob, out_dir: str, cfg: AdaptiveConfig, options, quiet: bool, log):
        self.prob, self.out_dir, self.cfg, self.quiet, self.log = prob, out_dir, cfg, quiet, log
        self.options = options  # later rounds' solver settings
        self.options0 = options  # round 0's
        if cfg.restarts is not None:
            self.options0 = replace(options or SolverOptions(), restarts=cfg.restarts)
        self.rounds = len(cfg.grid) - 1
        self.policy = None  # the last round's policy
        self.x0 = prob.sample_x0(cfg.n, cfg.seed)  # (n, n_x) the initial states of every round
        self.wf = Workflow(self.path("adaptive.json"), _settings(prob, cfg), self.stages(), what="an adaptive run",
                           added=ADDED_SETTINGS, upgrade=upgrade_record, log=log)

    def path(self, name: str) -> str:
        return os.path.join(self.out_dir, name)

    def stages(self) -> list[Stage]:
        """The rounds (other settings refuse the run), then polish, fine-tuning and the final copy
        (other settings redo them on the kept rounds)."""
        rounds = [Stage(f"round{k}", outputs=(self.path(f"policy_round{k}.pt"),), keys=(OTHERS,), refuse=True)
                  for k in range(self.rounds)]
        post = [Stage(s, outputs=(self.path(_STAGE_FILE[s] + ".pt"),), keys=(s,),
                      resume_files=tuple(self.path(_STAGE_FILE[s] + x) for x in (".last.pt", ".csv"))) for s in _POST]
        return rounds + post + [Stage("final", outputs=(self.path("final.pt"),))]

    def run(self) -> dict:
        wf = self.wf
        if wf.changed:
            redo = [s for s in wf.redo if s in _POST]
            self.log(f"{' / '.join(wf.changed)} settings changed: the rounds are kept, {' and '.join(redo)} redone")
        wf.begin()
        for k, tk in enumerate(self.cfg.grid[:-1]):
            pol_k = self.path(f"policy_round{k}.pt")
            if wf.done(f"round{k}"):
                self.policy = Policy.load(pol_k, problem=self.prob)
            wf.run(f"round{k}", lambda: self.round(k, tk), skip=f"round {k}: done (kept {pol_k})",
                   start=f"round {k} of {self.rounds} (t_k={tk:g}): solving, then training -> {pol_k}")
        current = self.path(f"policy_round{self.rounds - 1}.pt")
        for stage in _POST:
            if getattr(self.cfg, stage) is not None:
                out = self.path(_STAGE_FILE[stage] + ".pt")
                wf.run(stage, lambda: self.post(stage, current, out), start=f"{stage}: {current} -> {out}")
                current = out
        final = self.path("final.pt")
        wf.run("final", lambda: _copy(current, final))
        return {**wf.record, "final": final}

    # ------------------------------------------------------------------ a round
    def round(self, k: int, tk: float) -> dict:
        """Round k: the states to solve from (closed loops to t_k), their solves, the merged
        data and the training; returns the round's record."""
        tic = time.perf_counter()
        states, origin = self.states(k, tk)
        sim_time = time.perf_counter() - tic
        if len(states) == 0:  # every loop ran away: nothing to solve from; keep the last policy
            _copy(self.path(f"policy_round{k - 1}.pt"), self.path(f"policy_round{k}.pt"))
            self.log(f"round {k}: no closed loop left to continue from; round skipped (round {k - 1}'s policy kept)")
            return {"t_k": tk, "states": 0, "ok": 0, "simulate_s": sim_time, "generate_s": 0.0, "train_s": 0.0,
                    "trained": True, "skipped": True}
        tic = time.perf_counter()
        data_k = self.solve(k, tk, states, origin)
        gen_time = time.perf_counter() - tic
        self.check_round(k, data_k)
        self.merge(k)
        tic = time.perf_counter()
        self.train(k)
        train_time = time.perf_counter() - tic
        ok = int((read_dataset(data_k, fields=["status"])["status"] == 0).sum())
        self.log(f"round {k}: t_k={tk:g}, {len(states)} states solved ({ok} ok) in {gen_time:.1f} s, "
                 f"trained in {train_time:.1f} s -> {self.path(f'policy_round{k}.pt')}")
        return {"t_k": tk, "states": int(len(states)), "ok": ok, "simulate_s": sim_time, "generate_s": gen_time,
                "train_s": train_time, "trained": True}

    def states(self, k: int, tk: float) -> tuple[np.ndarray, np.ndarray]:
        """Round k's initial states (S, n) and the indices (S,) of the initial states they continue:
        all of them for round 0, else the closed loops' states at t_k that stayed in the box."""
        if k == 0:
            return self.x0, np.arange(self.cfg.n)
        reached = reached_states(self.prob, self.policy, self.x0, tk, self.cfg.reach_box)
        keep = np.all(np.isfinite(reached), axis=1)
        if (~keep).any():
            self.log(f"round {k}: {(~keep).sum()} closed loops left the box widened by {self.cfg.reach_box:g} "
                     f"half-widths before t={tk:g}; not continued")
        return reached[keep], np.arange(self.cfg.n)[keep]

    def solve(self, k: int, tk: float, states: np.ndarray, origin: np.ndarray) -> str:
        """Solve round k's states (S, n) into data_round{k}.h5 (resumes inside it); returns its path."""
        cfg, data_k = self.cfg, self.path(f"data_round{k}.h5")
        guesses = None
        if k > 0 and cfg.guess_from_policy:
            guesses = PolicyGuesses(self.policy, label=f"policy_round{k - 1}.pt")
        opts, same_N = self.options0 if k == 0 else self.options, {}
        made, N = recorded_N(self.path("data_round0.h5"))
        if k > 0 and made:  # every round at round 0's N (resolved, or the problem's own): the rounds merge
            opts, same_N = replace(opts or SolverOptions(), N=N), {"check_convergence": False}
        generate(self.prob, states, data_k, t0=tk, points=cfg.points, jobs=cfg.jobs, options=opts, seed=cfg.seed,
                 quiet=self.quiet, round=k, origin=origin, gains=cfg.gains(), guesses=guesses, **same_N)
        return data_k

    def check_round(self, k: int, data_k: str) -> None:
        """ValueError (one line: the counts by reason and where the failures concentrate) when more
        of round k's states failed than ``allow_failures`` allows: training on the rest would drop
        exactly the hard states."""
        d = read_dataset(data_k, fields=["x0", "status"])
        failed = d["status"] != 0
        if not failed.any():
            return
        summary = summarize(data_k)
        region = failure_region(d["x0"], failed, getattr(self.prob, "state_names", ()))
        msg = too_many_failures(f"round {k}", len(failed), int(failed.sum()), summary["failed_by_reason"],
                                float(self.cfg.allow_failures), region)
        if msg:
            raise ValueError(f"{msg}; not trained on (the rows are kept in {data_k}): rerun with --allow-failures to "
                             f"train on the rest, or start another folder with more restarts or a larger N")
        self.log(f"round {k}: {int(failed.sum())} of {len(failed)} states failed "
                 f"({reasons_text(summary['failed_by_reason'])}); {region}; trained on the rest")

    def merge(self, k: int) -> None:
        """Rounds 0..k's data (those not skipped) merged into train_round{k}.h5."""
        data_k, train_k = self.path(f"data_round{k}.h5"), self.path(f"train_round{k}.h5")
        if k == 0:
            _copy(data_k, train_k)
        else:
            parts = [self.path(f"data_round{j}.h5") for j in range(k + 1)
                     if not self.wf.entry(f"round{j}").get("skipped")]
            merge(parts, train_k, overwrite=True)

    def train(self, k: int) -> None:
        """Train round k's policy on train_round{k}.h5 (warm start from round k-1's)."""
        sl = self.cfg.sl
        if k > 0 and self.cfg.later_epochs is not None:
            sl = replace(sl, epochs=self.cfg.later_epochs)
        pol_k = self.path(f"policy_round{k}.pt")
        self.policy = pretrain(self.path(f"train_round{k}.h5"), pol_k, sl, resume=os.path.exists(pol_k[:-3] + ".last.pt"),
                               init=self.policy if k > 0 else None, log=None if self.quiet else self.log,
                               progress=not self.quiet)

    # ------------------------------------------------------------------ after the rounds
    def post(self, stage: str, current: str, out: str) -> None:
        """Polish (SL on all the data) or fine-tune ``current`` into ``out``."""
        stage_cfg = getattr(self.cfg, stage)
        resume = os.path.exists(out[:-3] + ".last.pt")
        log = None if self.quiet else self.log
        if stage == "polish":
            trained = [k for k in range(self.rounds) if not self.wf.entry(f"round{k}").get("skipped")]
            merged = self.path(f"train_round{trained[-1]}.h5")  # all the data: later rounds were skipped
            pretrain(merged, out, stage_cfg, resume=resume, init=current, log=log, progress=not self.quiet)
            return
        if self.cfg.anchor_round0 and stage_cfg.anchors is None:
            stage_cfg = replace(stage_cfg, anchors=self.path("data_round0.h5"))
        finetune(current, out, stage_cfg, problem=self.prob, resume=resume, log=log, progress=not self.quiet)
