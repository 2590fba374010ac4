"""IVP-enhanced adaptive sampling: the loop between the factory and the learner.

Round 0 solves the open-loop problems from n initial states on [0, T] and trains a policy.
Round k (grid 0 = t_0 < t_1 < ... < t_K = T) simulates the current policy's closed loop from the
same n initial states up to t_k, solves new open-loop problems from the states reached on
[t_k, T] (the factory's start-time option), adds them to the data and retrains, warm-started
from the previous policy.  The number of initial states is n, as for a uniform dataset.

Everything lives in one directory::

    DIR/adaptive.json        the settings (a rerun with other settings is refused, except
                             other polish / fine-tuning settings: then the rounds are kept and
                             only those stages are redone)
    DIR/data_round{k}.h5     the trajectories solved in round k (round = k, origin = index of
                             the initial state they continue)
    DIR/train_round{k}.h5    rounds 0..k merged: the training set of round k
    DIR/policy_round{k}.pt   the policy trained on it (+ .last.pt, .csv)
    DIR/polished.pt          optional: the last round's policy trained further on all the data
                             with a small, decaying learning rate (+ .last.pt, .csv)
    DIR/finetuned.pt         optional: the (polished) last round's policy fine-tuned
    DIR/final.pt             the last policy of the above

A run killed at any point resumes: generation resumes inside each data file, training from
its last checkpoint, and finished stages are skipped.
"""
from __future__ import annotations

import json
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
from factory.common.files import check_output_dir, atomic_write, write_text
from factory.common.interrupt import handled
from learner.training.callbacks import TrainingInterrupted
from factory.storage.dataset import merge, read_dataset
from factory.run.generate import generate
from learner.model.policy import Policy
from learner.training.train import finetune, pretrain
from factory.solver.options import SolverOptions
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
    return {"problem": problem.describe(), "n": cfg.n, "grid": list(cfg.grid), "seed": cfg.seed,
            "points": cfg.points, "sl": to_dict(cfg.sl), "later_epochs": cfg.later_epochs,
            "polish": to_dict(cfg.polish) if cfg.polish else None,
            "finetune": to_dict(cfg.finetune) if cfg.finetune else None,
            **({"restarts": cfg.restarts} if cfg.restarts is not None else {}),
            **({"anchor_round0": True} if cfg.anchor_round0 else {})}


_POST = ("polish", "finetune")  # stages after the rounds, in order; each works on the one before
_STAGE_FILE = {"polish": "polished", "finetune": "finetuned"}


def reached_states(problem, policy, x0: np.ndarray, t_end: float, reach_box: float = 10.0) -> np.ndarray:
    """States (B, n) at t_end of the policy's closed loops from x0 at t = 0; NaN rows for loops
    that left the initial-state box widened by ``reach_box`` half-widths per side (blown up or
    merely run away: see :class:`AdaptiveConfig`)."""

    mid, far, blowup = widened_box(problem, reach_box)
    sim = problem if t_end >= problem.T else _horizon(problem, t_end)
    J, X = simulate(sim, policy_controller(policy), x0, 0.0, 0.0, EvalConfig(rtol=1e-8, atol=1e-8, blowup=blowup),
                    t_eval=np.array([t_end]))
    x = X[:, -1, :].copy()
    x[~np.isfinite(J) | np.any(np.abs(x - mid) > far, axis=1)] = np.nan
    return x


def _horizon(problem, t_end: float):
    """The same problem on [0, t_end] (only its dynamics are used for the simulation)."""

    return get_problem(problem, T=t_end)


def adaptive(problem, out_dir: str, config: AdaptiveConfig | None = None, options=None, quiet: bool = False,
             log=print) -> dict:
    """Run (or resume) the adaptive loop into ``out_dir``. Returns a summary with timings.

    Every stage's settings (``config``, the solver ``options``) and the output folder are checked
    before round 0.  Ctrl-C / SIGTERM: :class:`learner.training.callbacks.TrainingInterrupted` saying how to
    resume (the finished stages and the last checkpoints are kept)."""


    prob = _problem(problem)
    cfg = (config or AdaptiveConfig()).validate(prob.T)
    if options is not None:
        options.validate()
    check_output_dir(out_dir, "adaptive run folder")
    try:
        with handled():  # also between the stages
            return _run(prob, out_dir, cfg, options, quiet, log or (lambda s: None))
    except KeyboardInterrupt:
        raise TrainingInterrupted(f"interrupted; rerun the same command (same output folder {out_dir}) to "
                                  "resume: finished stages and the last checkpoints are kept") from None


def _problem(problem):
    return get_problem(problem)


#: Settings added after runs were recorded, with the value that behaves as the versions before
#: them did: a record without the key counts as holding that value.
_ADDED = {"chunk": None}


def _same(a, b) -> bool:
    """Whether two recorded settings agree, a key of :data:`_ADDED` that only one of them has
    counting as its old value: a run of an earlier version is not redone for an option it
    predates, at that option's off value."""
    if isinstance(a, dict) and isinstance(b, dict):
        return all(_same(a[k] if k in a else _ADDED.get(k, _MISSING), b[k] if k in b else _ADDED.get(k, _MISSING))
                   for k in set(a) | set(b))
    return a == b


_MISSING = object()  # a key absent from one record and not in _ADDED: never equal


def _copy(src: str, dst: str) -> None:
    """Copy a file atomically (a full disk leaves ``dst`` as it was and raises DiskFull)."""

    with atomic_write(dst, "file") as tmp:
        shutil.copyfile(src, tmp)


def _run(prob, out_dir: str, cfg: AdaptiveConfig, options, quiet: bool, log) -> dict:


    os.makedirs(out_dir, exist_ok=True)
    options0 = options  # round 0's solver settings
    if cfg.restarts is not None:
        options0 = replace(options or SolverOptions(), restarts=cfg.restarts)
    meta_path = os.path.join(out_dir, "adaptive.json")
    settings = _settings(prob, cfg)
    if os.path.exists(meta_path):
        with open(meta_path) as f:
            old = json.load(f)
        new = json.loads(json.dumps(settings))
        prev = old.get("settings") or {}
        if not _same({k: v for k, v in prev.items() if k not in _POST}, {k: v for k, v in new.items() if k not in _POST}):
            raise ValueError(f"{out_dir} holds an adaptive run with other settings; use another --out")
        meta = old
        changed = [k for k in _POST if not _same(prev.get(k), new.get(k))]
        if changed:  # keep the rounds; redo the first changed stage and every stage after it
            redo = _POST[_POST.index(changed[0]):]
            log(f"{' / '.join(changed)} settings changed: the rounds are kept, {' and '.join(redo)} redone")
            meta.pop("final", None)
            for stage in redo:
                meta["timings"].pop(stage, None)
                for suffix in (".pt", ".last.pt", ".csv"):
                    f = os.path.join(out_dir, _STAGE_FILE[stage] + suffix)
                    if os.path.exists(f):
                        os.remove(f)
    else:
        meta = {"settings": settings, "timings": {}}
    meta["settings"] = settings

    def save_meta():
        write_text(meta_path, json.dumps(meta, indent=2), "adaptive run settings")

    save_meta()
    x0 = prob.sample_x0(cfg.n, cfg.seed)  # (n, n_x)
    policy = None
    for k, tk in enumerate(cfg.grid[:-1]):
        data_k = os.path.join(out_dir, f"data_round{k}.h5")
        train_k = os.path.join(out_dir, f"train_round{k}.h5")
        pol_k = os.path.join(out_dir, f"policy_round{k}.pt")
        done_k = meta["timings"].get(f"round{k}", {})
        if done_k.get("trained"):
            policy = Policy.load(pol_k, problem=prob)
            log(f"round {k}: done (kept {pol_k})")
            continue
        # -- data of round k
        log(f"round {k} of {len(cfg.grid) - 1} (t_k={tk:g}): solving, then training -> {pol_k}")
        tic = time.perf_counter()
        if k == 0:
            states, origin = x0, np.arange(cfg.n)
        else:
            reached = reached_states(prob, policy, x0, tk, cfg.reach_box)
            keep = np.all(np.isfinite(reached), axis=1)
            states, origin = reached[keep], np.arange(cfg.n)[keep]
            if (~keep).any():
                log(f"round {k}: {(~keep).sum()} closed loops left the box widened by {cfg.reach_box:g} half-widths "
                    f"before t={tk:g}; not continued")
        sim_time = time.perf_counter() - tic
        if len(states) == 0:  # every loop ran away: nothing to solve from; keep the last policy
            _copy(os.path.join(out_dir, f"policy_round{k - 1}.pt"), pol_k)
            meta["timings"][f"round{k}"] = {"t_k": tk, "states": 0, "ok": 0, "simulate_s": sim_time,
                                            "generate_s": 0.0, "train_s": 0.0, "trained": True, "skipped": True}
            save_meta()
            log(f"round {k}: no closed loop left to continue from; round skipped (round {k - 1}'s policy kept)")
            continue
        tic = time.perf_counter()
        guesses = None
        if k > 0 and cfg.guess_from_policy:
            guesses = PolicyGuesses(policy, label=f"policy_round{k - 1}.pt")
        generate(prob, states, data_k, t0=tk, points=cfg.points, jobs=cfg.jobs,
                 options=options0 if k == 0 else options, seed=cfg.seed, quiet=quiet, round=k, origin=origin,
                 gains=cfg.gains(), guesses=guesses)
        gen_time = time.perf_counter() - tic
        parts = [os.path.join(out_dir, f"data_round{j}.h5") for j in range(k + 1)
                 if not meta["timings"].get(f"round{j}", {}).get("skipped")]
        if k == 0:
            _copy(data_k, train_k)
        else:
            merge(parts, train_k, overwrite=True)
        # -- training of round k (warm start from round k-1)
        tic = time.perf_counter()
        sl = cfg.sl
        if k > 0 and cfg.later_epochs is not None:
            sl = replace(sl, epochs=cfg.later_epochs)
        last = pol_k[:-3] + ".last.pt"
        policy = pretrain(train_k, pol_k, sl, resume=os.path.exists(last), init=policy if k > 0 else None,
                          log=None if quiet else log, progress=not quiet)
        train_time = time.perf_counter() - tic
        ok = read_dataset(data_k, fields=["status"])["status"]
        meta["timings"][f"round{k}"] = {"t_k": tk, "states": int(len(states)), "ok": int((ok == 0).sum()),
                                        "simulate_s": sim_time, "generate_s": gen_time, "train_s": train_time,
                                        "trained": True}
        save_meta()
        log(f"round {k}: t_k={tk:g}, {len(states)} states solved ({int((ok == 0).sum())} ok) in {gen_time:.1f} s, "
            f"trained in {train_time:.1f} s -> {pol_k}")
    final = os.path.join(out_dir, "final.pt")
    current = os.path.join(out_dir, f"policy_round{len(cfg.grid) - 2}.pt")
    for stage in _POST:
        stage_cfg = getattr(cfg, stage)
        if stage_cfg is None:
            continue
        out = os.path.join(out_dir, _STAGE_FILE[stage] + ".pt")
        if not (meta["timings"].get(stage, {}).get("done") and os.path.exists(out)):
            tic = time.perf_counter()
            resume = os.path.exists(out[:-3] + ".last.pt")
            log(f"{stage}: {current} -> {out}")
            if stage == "polish":
                merged = os.path.join(out_dir, f"train_round{len(cfg.grid) - 2}.h5")
                pretrain(merged, out, stage_cfg, resume=resume, init=current, log=None if quiet else log,
                         progress=not quiet)
            else:
                if cfg.anchor_round0 and stage_cfg.anchors is None:
                    stage_cfg = replace(stage_cfg, anchors=os.path.join(out_dir, "data_round0.h5"))
                finetune(current, out, stage_cfg, problem=prob, resume=resume, log=None if quiet else log,
                         progress=not quiet)
            meta["timings"][stage] = {"seconds": time.perf_counter() - tic, "done": True}
            save_meta()
        current = out
    _copy(current, final)
    meta["final"] = final
    save_meta()
    return meta
