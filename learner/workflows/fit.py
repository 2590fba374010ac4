"""``oclearn fit``: the whole recipe for a problem, from nothing to an evaluated policy.

The recipe behind the README's best results, as one resumable job (``fit``):

1. Data and training (:func:`learner.workflows.adaptive.adaptive`), by one of two recipes
   (:data:`RECIPES`): "uniform" (the default without control bounds) solves 1000 uniform
   initial states with one restart each and feedback gains, pre-trains the LQR-residual head
   with the gain loss and fine-tunes with the log-J loss plus a regret term on the worst of
   those states (anchors); "adaptive" (the default with bounds) runs IVP-enhanced rounds on a
   time grid (the paper's quadrotor proportions 0 < 5T/8 < 7T/8 < T), a polish on all the data
   and plain log-J fine-tuning.  Both decay the fine-tuning lr on a cosine.
   Optionally (``mine`` > 0), regret mining (:mod:`learner.workflows.mining`): fresh states solved from
   the fine-tuned policy's own loops, the highest-regret ones as anchors of more fine-tuning,
   whose last iterate becomes the final policy (``OUT/mining``).
2. A fresh test set of ``n_test`` states (seed ``test_seed``) solved with ``test_restarts``
   restarts, so the reference optima are the best found, at a number of intervals N where J is
   converged: N is doubled from the problem's default (at most ``max_doublings`` times) until J
   changes by at most ``ref_rtol`` (relative) between N and 2N on the first three test states.
   Training data stays at the default N (its discretisation error is far below the policy's
   fitting error); the references are the ones the ratios depend on.
3. Closed-loop evaluation of the final policy and the zero / LQR baselines against it
   (:func:`learner.evaluation.closed_loop.evaluate_policies`), written to ``OUT/report``; for a
   problem with path constraints each of them behind the safety filter too (``+ CBF`` rows).
4. A sweep: closed loops of the final policy from ``n_sweep`` further fresh states (seed
   ``sweep_seed``; DOP853 at ``sweep_rtol``); the count of costs above ``sweep_factor`` x their
   median (or blown up) is the reference-free "divergence" figure.  With ``sweep_optima`` (the
   default) the sweep's states are solved too, and a loop counts as served when its cost is
   within ``sweep_factor`` x that state's own optimum (:func:`served`): the per-state criterion,
   with the states whose solve failed counted as unscored.

``OUT/fit.json`` is the record of the stages adaptive, mining, test data, evaluate and sweep
(:mod:`factory.common.stage`: the settings and what each stage did) and the summary: the stage
times, the cost-ratio statistics and the CPU time of all processes (this one and its finished
workers; the times and CPU of a stage are those of the run that did it).  Every stage resumes:
a rerun of the same command skips what is done, and one with other settings redoes the stages
that depend on them (the test set is kept when only the training changed).
"""
from __future__ import annotations

import json
import os
import resource
import sys
from dataclasses import asdict, dataclass, replace
from typing import Callable

import numpy as np
import torch

from factory.common.settings import check, setting
from factory.common.files import check_output_dir, write_text
from factory.common.stage import OTHERS, Stage, Workflow
from factory.run.failures import reasons_text
from factory.run.generate import generate, shutdown_workers
from factory.solver.options import DEFAULT_ALLOW_FAILURES, SolverOptions
from factory.problems import get_problem
from learner.workflows.adaptive import adaptive, check_folder, AdaptiveConfig
from learner.evaluation.closed_loop import evaluate_policies, EvalConfig, closed_loop_costs, policy_controller
from learner.model.safety import barrier_degrees
from learner.evaluation.report import markdown_table
from learner.workflows.mining import mine, MineConfig
from factory.solver.convergence import convergence_check
from learner.model.policy import Policy
from factory.storage.dataset import read_dataset
from learner.training.config import FinetuneConfig, SLConfig
from learner.training.recipe import lqr_gain_problem, unbounded


def _end_compile_workers() -> None:
    """End torch inductor's compile worker processes, if any were started, so that their CPU
    counts (as :func:`factory.run.generate.shutdown_workers` does for the factory's)."""
    if "torch._inductor.async_compile" in sys.modules:
        try:
            sys.modules["torch._inductor.async_compile"].shutdown_compile_workers()
        except Exception:  # noqa: BLE001 - accounting only
            pass


def cpu_seconds() -> float:
    """CPU time [s] of this process and of its children that have ended (workers included once
    their pool is shut down)."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


#: The two recipes of ``oclearn fit`` and the defaults each gives the settings left at None.
#: "uniform": one round of uniform initial states whose data store feedback gains (the gain loss
#: teaches the network the feedback off the optimal paths, so no IVP rounds are needed), one
#: restart per solve (the anchors' optima must be the best ones), fine-tuning anchored on them.
#: "adaptive": the IVP-enhanced rounds, a polish on all the data, plain fine-tuning.
RECIPES = {
    "uniform": {"n": 1000, "grid": None, "epochs": 300, "polish_epochs": 0, "finetune_iters": 80,
                "restarts": 1, "anchors": True},
    "adaptive": {"n": 500, "grid": None, "epochs": None, "polish_epochs": 200, "finetune_iters": 120,
                 "restarts": 0, "anchors": False},
}


@dataclass
class FitConfig:
    """Every setting of ``oclearn fit`` (None: the recipe's or the problem's own default).

    recipe: "uniform" or "adaptive" (None: "uniform" when the SL stages use the gain loss, i.e. by
    default for a problem without control bounds, else "adaptive"; :data:`RECIPES` holds what
    each sets).  Fine-tuning uses the log-J loss, with a cosine decay from ``finetune_lr`` to
    ``finetune_lr_final``.  head and gain_weight default by the problem's control bounds
    (:func:`unbounded`).  ``restarts`` removes most local minima from round 0's data
    (benchmarks/results/local_minima.md); ``anchors`` (with restarts, so that the anchors'
    optima are the best found) brings the worst test states down
    (benchmarks/results/fit_spring_chain.md).  ``policy_guesses``:
    :attr:`~learner.workflows.adaptive.AdaptiveConfig.guess_from_policy`.  Regret mining
    (:mod:`learner.workflows.mining`, ``mine`` > 0): ``mine`` fresh states (seed ``mine_seed``)
    solved from the policy's loops, the ``mine_top`` of highest regret J_pi / J as anchors of
    ``mine_iters`` more fine-tuning iterations (lr 1e-4 to ``finetune_lr_final``), whose last
    iterate is the final policy (benchmarks/results/fit_quad_large.md).
    """

    n: int | None = setting(None, bounds="[1, inf)", none="the recipe's", help="initial states of the rounds")
    grid: tuple[float, ...] | None = setting(None, none="uniform: 0,T; adaptive: 0,5T/8,7T/8,T",
                                             help="the rounds' time grid")
    epochs: int | None = setting(None, bounds="[1, inf)", none="the recipe's, or the problem's SL epochs",
                                 help="SL epochs of round 0")
    later_epochs: int | None = setting(None, bounds="[1, inf)", none="30 % of epochs", help="SL epochs of later rounds")
    polish_epochs: int | None = setting(None, bounds="[0, inf)", none="the recipe's",
                                        help="SL epochs on all the data after the rounds, lr 1e-3 halved every "
                                             "quarter (0: none)")
    finetune_iters: int | None = setting(None, bounds="[0, inf)", none="the recipe's",
                                         help="fine-tuning iterations (0: none)")
    finetune_batch: int = setting(512, bounds="[1, inf)", help="fine-tuning initial states per iteration")
    finetune_lr: float = setting(3e-4, bounds="(0, inf)", help="first fine-tuning lr, cosine decay to finetune_lr_final")
    finetune_lr_final: float = setting(1e-5, bounds="(0, inf)", help="last fine-tuning lr")
    n_test: int = setting(300, bounds="[1, inf)", help="fresh test states, solved with restarts")
    test_seed: int = setting(12345, bounds="[0, inf)", help="seed of the test states")
    test_restarts: int = setting(4, bounds="[0, inf)", help="restarts of each test reference solve")
    ref_rtol: float = setting(1e-5, bounds="[1e-13, 1)", help="convergence in N asked of the test references")
    max_doublings: int = setting(2, bounds="[0, inf)", help="doublings of N allowed to the test references")
    n_sweep: int = setting(4096, bounds="[0, inf)", help="fresh states of the reference-free divergence sweep (0: none)")
    sweep_seed: int = setting(54321, bounds="[0, inf)", help="seed of the sweep's states")
    sweep_rtol: float = setting(1e-7, bounds="[1e-13, 1)", help="tolerance of the sweep's closed loops")
    sweep_factor: float = setting(10.0, bounds="(1, inf)",
                                  help="a sweep cost above this x the median counts as diverged, above this x the "
                                       "state's own optimum as not served")
    sweep_optima: bool = setting(True, help="solve the sweep's states too: each loop against its own state's optimum")
    jobs: int = setting(2, bounds="[1, inf)", short="-j", help="factory worker processes")
    seed: int = setting(0, bounds="[0, inf)", help="seed of the sampling and of the training")
    head: str | None = setting(None, none="lqr-residual without control bounds, plain with them",
                               help="policy head: plain or lqr-residual")
    gain_weight: float | None = setting(None, bounds="[0, inf)", none="1 without control bounds, 0 with them",
                                        help="SL gain-loss weight; the data then store feedback gains")
    restarts: int | None = setting(None, bounds="[0, inf)", none="the recipe's",
                                   help="extra solves of round 0's problems from perturbed guesses, the lowest "
                                        "cost kept")
    anchors: bool | None = setting(None, none="the recipe's",
                                   help="fine-tune with a regret term on the worst of round 0's initial states "
                                        "(their optima known)")
    recipe: str | None = setting(None, choices=tuple(RECIPES), none="uniform without control bounds, adaptive "
                                                                    "with them",
                                 help="uniform (one round with gains, restarts, anchored fine-tuning) or adaptive "
                                      "(IVP rounds, polish)")
    policy_guesses: bool = setting(False, help="rounds k > 0: solve from the current policy's closed loops, with the "
                                               "guard of ocfactory generate --guess-policy (off: cold)")
    mine: int = setting(0, bounds="[0, inf)",
                        help="regret mining after fine-tuning: fresh states solved from the policy's loops, the "
                             "highest-regret ones anchors of more fine-tuning (0: none)")
    mine_top: int = setting(256, bounds="[1, inf)", help="mined states kept as anchors")
    mine_iters: int = setting(100, bounds="[1, inf)",
                              help="fine-tuning iterations of the mining stage; its last iterate is the final policy")
    mine_seed: int = setting(777, bounds="[0, inf)", help="sampling seed of the mined states")
    allow_failures: float = setting(DEFAULT_ALLOW_FAILURES, bounds="[0, 1]",
                                    help="largest fraction of a round's states that may fail: above it the run "
                                         "stops before training on that round (its data kept; a rerun resumes)")

    def recipe_for(self, problem) -> str:
        """``recipe`` if set, else "uniform" when the SL stages use the gain loss, else "adaptive"."""
        if self.recipe is not None:
            return self.recipe
        return "uniform" if self.gain_weight_for(problem) > 0 else "adaptive"

    def resolved(self, problem) -> "FitConfig":
        """This configuration with the recipe's defaults filled in for ``problem`` (recipe, head
        and gain weight too), as ``fit`` runs and records it."""
        from dataclasses import replace

        rec = self.recipe_for(problem)
        T = float(problem.T)
        fill = {k: v for k, v in RECIPES[rec].items() if getattr(self, k) is None}
        if self.grid is None:
            fill["grid"] = (0.0, T) if rec == "uniform" else (0.0, 5 * T / 8, 7 * T / 8, T)
        return replace(self, recipe=rec, head=self.head_for(problem), gain_weight=self.gain_weight_for(problem),
                       **fill)

    def gain_weight_for(self, problem) -> float:
        """The SL gain-loss weight for ``problem``: ``gain_weight`` if set, else 1 without control
        bounds and 0 with them (:func:`unbounded`)."""
        if self.gain_weight is not None:
            return float(self.gain_weight)
        return 1.0 if unbounded(problem) else 0.0

    def head_for(self, problem) -> str:
        """The policy head for ``problem``: ``head`` if set, else "lqr-residual" without control
        bounds (and with an LQR gain at the target) and "plain" otherwise (:func:`unbounded`)."""
        if self.head is not None:
            return self.head
        return "lqr-residual" if unbounded(problem) and lqr_gain_problem(problem) is None else "plain"

    def validate(self) -> "FitConfig":
        """ValueError (one line naming the option) on a bad setting; return self."""
        check(self)
        if self.mine:
            if self.mine_seed in (self.test_seed, self.sweep_seed, self.seed):
                raise ValueError(f"mine_seed {self.mine_seed} is the test, sweep or training seed: the mined states "
                                 f"must be fresh ones")
            self.mine_config().validate()
        else:
            given = [f"mine_{k}" for k, v in (("top", self.mine_top), ("iters", self.mine_iters), ("seed", self.mine_seed))
                     if v != getattr(FitConfig, f"mine_{k}")]
            if given:
                raise ValueError(f"{', '.join(given)} set without mine (the mining stage's pool size): give --mine N")
        return self

    def mine_config(self):
        """The :class:`~learner.workflows.mining.MineConfig` of the mining stage (``mine`` > 0)."""

        return MineConfig(pool=self.mine, top=self.mine_top, iters=self.mine_iters, seed=self.mine_seed,
                          batch=self.finetune_batch, lr_final=self.finetune_lr_final, train_seed=self.seed + 1,
                          jobs=self.jobs)

    def adaptive_config(self, problem):
        """The :class:`~learner.workflows.adaptive.AdaptiveConfig` of step 1 for ``problem`` (validated)."""

        c = self.resolved(problem)
        sl = SLConfig.for_problem(problem, sampling="adaptive", epochs=c.epochs, seed=c.seed,
                                  head=c.head, gain_weight=c.gain_weight)
        later = c.later_epochs if c.later_epochs is not None else max(1, int(0.3 * sl.epochs))
        ft = (FinetuneConfig.for_problem(problem, iters=c.finetune_iters, batch=c.finetune_batch,
                                         lr=c.finetune_lr, lr_final=c.finetune_lr_final, loss="log",
                                         seed=c.seed) if c.finetune_iters else None)
        cfg = AdaptiveConfig(n=c.n, grid=tuple(c.grid), jobs=c.jobs, seed=c.seed, sl=sl,
                             later_epochs=later, polish=sl.polish(c.polish_epochs) if c.polish_epochs else None,
                             finetune=ft, restarts=c.restarts, anchor_round0=bool(c.anchors and ft is not None),
                             guess_from_policy=c.policy_guesses, allow_failures=c.allow_failures)
        return cfg.validate(float(problem.T))


def fit(problem, out_dir: str, config: FitConfig | None = None, log: Callable[[str], None] | None = print,
        quiet: bool = False) -> dict:
    """Run (or resume) the recipe into ``out_dir``; returns the summary written to ``fit.json``
    (stage times [s], CPU [s], the final policy's and the baselines' cost-ratio statistics)."""
    prob = get_problem(problem)
    cfg = (config or FitConfig()).validate().resolved(prob)
    acfg = cfg.adaptive_config(prob)  # every stage checked before any work
    check_output_dir(out_dir, "fit folder")
    check_folder(prob, os.path.join(out_dir, "adaptive"), acfg)  # a folder of other rounds: refused now
    return _Fit(prob, out_dir, cfg, acfg, log or (lambda s: None), quiet).run()


#: The settings of fit's stages that only they depend on (beyond those of the stages they need);
#: "adaptive" depends on the problem and on every setting no stage names.
_MINE_KEYS = ("mine", "mine_top", "mine_iters", "mine_seed")
_TEST_KEYS = ("problem", "n_test", "test_seed", "test_restarts", "ref_rtol", "max_doublings")
_SWEEP_KEYS = ("n_sweep", "sweep_seed", "sweep_rtol", "sweep_factor", "sweep_optima")


class _Fit:
    """One ``oclearn fit`` run: its stages over ``out_dir``, recorded in ``fit.json``."""

    STAGES = ("adaptive", "mining", "test data", "evaluate", "sweep")

    def __init__(self, prob, out_dir: str, cfg: FitConfig, acfg: AdaptiveConfig, say, quiet: bool):
        self.prob, self.out_dir, self.cfg, self.acfg, self.say, self.quiet = prob, out_dir, cfg, acfg, say, quiet
        self.steps = 5 if cfg.mine else 4  # the numbers of the progress lines
        self.cpu0 = cpu_seconds()

    def path(self, name: str) -> str:
        return os.path.join(self.out_dir, name)

    def stages(self) -> list[Stage]:
        """adaptive -> mining -> evaluate / sweep; the test data need no policy."""
        def data(name):  # a dataset file and what its writer leaves beside it
            return (self.path(name + ".parts"), self.path(name + ".lock"))

        both = ("mining", "test data")
        return [Stage("adaptive", keys=("problem", OTHERS)),
                Stage("mining", keys=_MINE_KEYS),
                Stage("test data", outputs=(self.path("test.h5"), self.path("reference_N.json")),
                      resume_files=data("test.h5"), keys=_TEST_KEYS, needs=()),
                Stage("evaluate", outputs=(self.path("report"),), needs=both),
                Stage("sweep", resume_files=(self.path("sweep_check.h5"), self.path("sweep_optima.h5"))
                      + data("sweep_check.h5") + data("sweep_optima.h5"), keys=_SWEEP_KEYS, needs=both)]

    def settings(self) -> dict:
        return {"problem": self.prob.describe(),
                **{k: v for k, v in asdict(self.cfg).items() if k not in ("jobs", "allow_failures")}}

    def run(self) -> dict:
        cfg, steps = self.cfg, self.steps
        wf = Workflow(self.path("fit.json"), self.settings(), self.stages(), what="a fit", log=self.say)
        if wf.redo:
            self.say(f"{', '.join(wf.changed)} changed since {self.out_dir} was made: redoing {', '.join(wf.redo)}")
        wf.begin()
        final = wf.run("adaptive", lambda: self.timed(self.train), skip=f"[1/{steps}] adaptive: done (kept)",
                       start=f"[1/{steps}] adaptive sampling, pre-training and fine-tuning of {self.prob.name} into "
                             f"{self.path('adaptive')}")["final"]
        mining = None
        if cfg.mine:
            mining = wf.run("mining", lambda: self.timed(lambda: {"summary": self.mine(final)}),
                            skip=f"[2/{steps}] regret mining: done (kept)",
                            start=f"[2/{steps}] regret mining: {cfg.mine} fresh states solved from the policy's loops, "
                                  f"the {cfg.mine_top} of highest regret as anchors of {cfg.mine_iters} more "
                                  f"fine-tuning iterations")["summary"]
            final = mining["final"]
        ref = wf.run("test data", lambda: self.timed(self.test_data),
                     skip=f"[{steps - 2}/{steps}] test data: done (kept {self.path('test.h5')})")["reference"]
        ev = wf.run("evaluate", lambda: self.timed(lambda: self.evaluate(final)),
                    start=f"[{steps - 1}/{steps}] closed-loop evaluation",
                    skip=f"[{steps - 1}/{steps}] closed-loop evaluation: done (kept {self.path('report')})")
        sweep = None
        if cfg.n_sweep:
            sweep = wf.run("sweep", lambda: self.timed(lambda: self.sweep(final, ref["N"])),
                           start=f"[{steps}/{steps}] sweep: closed loops from {cfg.n_sweep} fresh states (seed "
                                 f"{cfg.sweep_seed})" + (", and their optima" if cfg.sweep_optima else ""),
                           skip=f"[{steps}/{steps}] sweep: done (kept)")["sweep"]
        summary = self.summary(wf, final, mining, ref, sweep, ev["results"])
        wf.note(**summary)
        self.report(summary, ev["table"])
        return summary

    # ------------------------------------------------------------------ the stages
    def timed(self, fn: Callable[[], dict]) -> dict:
        """``fn()``'s record with the CPU seconds of this process and of its workers while it ran
        (the factory's and torch.compile's worker pools are ended, so that theirs count)."""
        c0 = cpu_seconds()
        out = fn()
        shutdown_workers()
        _end_compile_workers()
        return {**out, "cpu_seconds": cpu_seconds() - c0}

    def train(self) -> dict:
        meta = adaptive(self.prob, self.path("adaptive"), self.acfg, quiet=self.quiet, log=self.say)
        return {"final": meta["final"]}

    def mine(self, policy: str) -> dict:
        return mine(self.prob, policy, self.path("mining"), self.cfg.mine_config(), quiet=self.quiet, log=self.say)

    def test_data(self) -> dict:
        """The test set solved with restarts at an N where J is converged (module docstring)."""
        cfg = self.cfg
        x_test = self.prob.sample_x0(cfg.n_test, cfg.test_seed)  # the states generate(n=, seed=) draws
        ref = _reference_intervals(self.prob, x_test[:3], cfg, self.path("reference_N.json"))
        self.say(f"[{self.steps - 2}/{self.steps}] {cfg.n_test} test states (seed {cfg.test_seed}) solved with "
                 f"{cfg.test_restarts} restarts at N = {ref['N']} ({ref['note']})")
        generate(self.prob, n=cfg.n_test, seed=cfg.test_seed, out=self.path("test.h5"),
                 options=SolverOptions(restarts=cfg.test_restarts, N=ref["N"]), jobs=cfg.jobs, quiet=True)
        return {"reference": ref}

    def evaluate(self, final: str) -> dict:
        # a problem with path constraints: the policy (and the baselines) behind the safety filter too
        safety = self.prob.n_g > 0
        if safety:
            try:
                barrier_degrees(self.prob)
            except ValueError as e:  # a constraint of relative degree above 2
                safety = False
                self.say(f"no safety-filter rows: {e}")
        ev = evaluate_policies([final], self.path("test.h5"), self.path("report"), labels=["fit"], echo=None,
                               command="oclearn fit", config=EvalConfig(safety_filter=safety))
        return {"results": {r["controller"]: r["stats"] for r in ev["results"]}, "table": markdown_table(ev["results"])}

    def sweep(self, final: str, N: int) -> dict:
        """The divergence sweep; its flagged states (if any) solved and scored (:func:`check_flagged`)."""
        x0, J = sweep_costs(self.prob, final, self.cfg)
        sweep = divergence_sweep(self.prob, final, self.cfg, costs=(x0, J))
        flagged_x0 = np.asarray(sweep.pop("flagged_x0"))
        if sweep["flagged"]:  # expensive, or diverging? their ratios against solved optima tell
            sweep["check"] = check_flagged(self.prob, final, flagged_x0, N, self.cfg,
                                            self.path("sweep_check.h5"), median=sweep["median"])
        if self.cfg.sweep_optima:
            sweep["per_state"] = served(self.prob, x0, J, N, self.cfg, self.path("sweep_optima.h5"))
        return {"sweep": sweep}

    # ------------------------------------------------------------------ the summary
    def summary(self, wf: Workflow, final: str, mining, ref: dict, sweep, results: dict) -> dict:
        entries = {n: wf.entry(n) for n in self.STAGES if wf.entry(n)}
        return {"problem": self.prob.describe(), "config": asdict(self.cfg), "final": final, "mining": mining,
                "times": {n: e["seconds"] for n, e in entries.items()},
                "cpu_seconds_this_run": cpu_seconds() - self.cpu0,
                "cpu_seconds_by_stage": {n: e["cpu_seconds"] for n, e in entries.items()},
                "reference": ref, "sweep": sweep, "results": results}

    def report(self, s: dict, table: str) -> None:
        """The cost-ratio table, the sweep's counts, the wall and CPU times."""
        cfg, say, sweep = self.cfg, self.say, s["sweep"]
        say(table)
        if sweep is not None:
            say(f"sweep: {sweep['diverged']} of {sweep['n']} closed loops above {cfg.sweep_factor:g}x the median cost "
                f"{sweep['median']:.4g} (max/median {sweep['max_over_median']:.3g}, {sweep['blown_up']} blown up)")
            if "check" in sweep:
                c = sweep["check"]
                say(f"  of these, {c['solved']} solved (with {cfg.test_restarts} restarts): cost ratio mean "
                    f"{c['mean']:.4g}, max {c['max']:.4g}; {c['above_1_1']} above 1.1")
                say(f"  their optima: {c['optimum_above']} themselves above {cfg.sweep_factor:g}x the median (an "
                    f"expensive part of the box), {c['policy_above']} below it (loops the policy put above it"
                    + (f", ratio max {c['policy_max']:.4g})" if c["policy_max"] is not None else ")"))
        if sweep is not None and "per_state" in sweep:
            ps = sweep["per_state"]
            say(f"sweep, per state: {ps['not_served']} of {ps['scored']} closed loops above {cfg.sweep_factor:g}x "
                f"their own state's optimum (J / J* median {ps['ratio_median']:.4g}, max {ps['ratio_max']:.4g}); "
                f"{ps['unscored']} states unscored" + (f" ({reasons_text(ps['unscored_by_reason'])})" if ps['unscored'] else ""))
        say("wall [s]: " + ", ".join(f"{k} {v:.1f}" for k, v in s["times"].items()))
        say("CPU of all processes [s]: " + ", ".join(f"{k} {v:.1f}" for k, v in s["cpu_seconds_by_stage"].items())
            + f"; total this run {s['cpu_seconds_this_run']:.0f} s")


def _reference_intervals(prob, states, cfg: FitConfig, path: str) -> dict:
    """The N of the test references (see the module doc), cached in ``path`` for reruns."""
    if os.path.isfile(path):
        with open(path) as fh:
            return json.load(fh)
    opts = SolverOptions()
    N = opts.intervals(prob)
    checks = []
    for k in range(cfg.max_doublings + 1):
        c = convergence_check(prob, replace(opts, N=N), states)
        checks.append({"N": N, "change_to_2N": c.change, "states": c.states})
        if c.change <= cfg.ref_rtol or k == cfg.max_doublings:
            break
        N *= 2
    ok = checks[-1]["change_to_2N"] <= cfg.ref_rtol
    note = (f"J changes by {checks[-1]['change_to_2N']:.1e} to 2N" if ok else
            f"NOT converged: J changes by {checks[-1]['change_to_2N']:.1e} to 2N > ref_rtol {cfg.ref_rtol:g}")
    if not ok and opts.checks_convergence(prob) and opts.cost_tol <= cfg.ref_rtol:  # the mesh checks each row
        ok = True
        note = (f"J changes by {checks[-1]['change_to_2N']:.1e} to 2N on a uniform mesh; each test row's J is "
                f"converged by the mesh to cost_tol {opts.cost_tol:g}, or the row fails")
    out = {"N": N, "converged": ok, "checks": checks, "note": note}
    write_text(path, json.dumps(out, indent=1))
    return out


def sweep_costs(prob, policy_path: str, cfg: FitConfig) -> tuple[np.ndarray, np.ndarray]:
    """(x0 (n_sweep, n), J (n_sweep,)): the sweep's fresh states (seed ``cfg.sweep_seed``) and
    the policy's closed-loop costs from them (inf: blown up)."""
    x0 = prob.sample_x0(cfg.n_sweep, cfg.sweep_seed)
    ctrl = policy_controller(Policy.load(policy_path, dtype=torch.float64))
    ecfg = EvalConfig(rtol=cfg.sweep_rtol, atol=cfg.sweep_rtol)
    J = np.concatenate([closed_loop_costs(prob, ctrl, x0[i:i + 1024], 0.0, config=ecfg)
                        for i in range(0, len(x0), 1024)])
    return x0, J


def divergence_sweep(prob, policy_path: str, cfg: FitConfig, costs: tuple | None = None) -> dict:
    """Closed-loop costs of the policy from ``cfg.n_sweep`` fresh states (no references needed;
    ``costs``: :func:`sweep_costs`' result, when already computed): the count above
    ``cfg.sweep_factor`` x the median cost (blown-up loops included)."""
    x0, J = costs if costs is not None else sweep_costs(prob, policy_path, cfg)
    fin = np.isfinite(J)
    med = float(np.median(J[fin])) if fin.any() else float("inf")
    flag = ~fin | (J > cfg.sweep_factor * med)
    worst = np.argsort(-np.where(fin, J, np.inf))[:int(flag.sum())][:MAX_CHECKED]  # the most expensive first
    return {"n": int(len(J)), "seed": cfg.sweep_seed, "rtol": cfg.sweep_rtol, "median": med,
            "max_over_median": float(J[fin].max() / med) if fin.any() else float("inf"),
            "blown_up": int((~fin).sum()), "diverged": int(flag.sum()), "flagged": int(flag.sum()),
            "flagged_x0": x0[worst].tolist(), "flagged_J": J[worst].tolist()}


#: Flagged sweep states whose optima ``fit`` solves to tell an expensive state from a diverging loop.
MAX_CHECKED = 64


def check_flagged(prob, policy_path: str, x0, N: int, cfg: FitConfig, path: str, median: float | None = None) -> dict:
    """Solve the flagged sweep states (the most expensive first, at most MAX_CHECKED) like the
    test set and return the policy's cost-ratio statistics on them: a loop that merely starts
    in an expensive corner has a ratio near 1, a diverging one does not.

    With the sweep's ``median`` closed-loop cost, the solved states are also split by their
    optimum: ``optimum_above`` counts those whose J* itself exceeds ``cfg.sweep_factor`` x the
    median (no controller can bring them under the threshold: the box is that expensive there);
    ``policy_above`` the others, the loops the policy alone put above it (``policy_max``: their
    largest ratio)."""
    # a rerun after other polish / fine-tuning flags other states: those replace the file's
    stale = os.path.isfile(path) and not _holds_states(path, x0)
    generate(prob, x0, path, options=SolverOptions(restarts=cfg.test_restarts, N=N), jobs=cfg.jobs, quiet=True,
             overwrite=stale)
    d = read_dataset(path, ok_only=True, fields=["x0", "J"])
    ctrl = policy_controller(Policy.load(policy_path, dtype=torch.float64))
    J = closed_loop_costs(prob, ctrl, d["x0"], 0.0, config=EvalConfig())
    r = J / d["J"]
    out = {"solved": int(len(r)), "of": int(len(x0)), "mean": float(np.mean(r)) if len(r) else float("nan"),
           "max": float(np.max(r)) if len(r) else float("nan"), "above_1_1": int(np.sum(r > 1.1))}
    if median is not None:
        expensive = d["J"] > cfg.sweep_factor * median  # (solved,) the optimum itself above the threshold
        by_policy = ~expensive & ~(J <= cfg.sweep_factor * median)  # the loop above it (or blown up), J* not
        out.update(optimum_above=int(expensive.sum()), policy_above=int(by_policy.sum()),
                   policy_max=float(np.max(r[by_policy])) if by_policy.any() else None,
                   optimum_max_over_median=float(np.max(d["J"]) / median) if len(r) else float("nan"))
    return out


#: :func:`served`: a loop whose cost is at most this x the median optimum counts as served
#: whatever its own state's optimum (a state at the target has J* = 0 to round-off).
SERVED_FLOOR = 1e-9


def served(prob, x0, J, N: int, cfg: FitConfig, path: str) -> dict:
    """The sweep's per-state criterion: the optima J* of the states x0 (B, n) solved into
    ``path`` (at the test references' N, without restarts and without the cost's check in the
    mesh: a factor-10 criterion needs J* to a few digits only; a rerun resumes the file), and the
    closed-loop costs J (B,) from the same states compared with them.  A loop is served when
    J <= ``cfg.sweep_factor`` x J* (or below SERVED_FLOOR x the median J*); a blown-up one (J inf)
    is not.  States whose solve failed are unscored, counted by reason, never dropped silently.
    Returns the counts (scored, unscored, served, not_served), the J / J* median and max of the
    scored states, and the not-served states (the worst first, at most MAX_CHECKED)."""
    x0, J = np.asarray(x0, float), np.asarray(J, float)
    stale = os.path.isfile(path) and not _holds_states(path, x0)
    generate(prob, x0, path, options=SolverOptions(N=N, converge="off"), jobs=cfg.jobs, quiet=True,
             overwrite=stale)
    d = read_dataset(path, fields=["J", "status"])
    ok = d["status"] == 0  # (B,) rows in the order of x0
    J_opt = np.where(ok, d["J"], np.nan)
    floor = SERVED_FLOOR * (float(np.median(J_opt[ok])) if ok.any() else 0.0)
    good = ok & ((J <= cfg.sweep_factor * J_opt) | (J <= floor))
    bad = ok & ~good
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = J / J_opt  # (B,) NaN where unscored
    worst = np.argsort(-np.where(bad, ratio, -np.inf))[:min(int(bad.sum()), MAX_CHECKED)]
    names, counts = np.unique(d["status_names"][~ok], return_counts=True)
    return {"n": int(len(J)), "scored": int(ok.sum()), "unscored": int((~ok).sum()),
            "unscored_by_reason": {str(k): int(c) for k, c in zip(names, counts)},
            "served": int(good.sum()), "not_served": int(bad.sum()),
            "ratio_median": float(np.median(ratio[ok])) if ok.any() else float("nan"),
            "ratio_max": float(np.max(ratio[ok])) if ok.any() else float("nan"),
            "not_served_x0": x0[worst].tolist(), "not_served_ratio": ratio[worst].tolist()}


def _holds_states(path: str, x0) -> bool:
    """Whether the dataset ``path`` was requested for exactly the initial states x0 (B, n)."""
    try:
        req = read_dataset(path, fields=["requested_x0"])["requested_x0"]
    except Exception:  # noqa: BLE001 - unreadable: let generate say what is wrong
        return True
    x0 = np.asarray(x0, float)
    return req.shape == x0.shape and bool(np.array_equal(req, x0))
