"""The whole pipeline on a small embedded default: generate -> pretrain -> fine-tune -> evaluate.

``oclearn demo`` (and ``make demo``) runs it for the satellite: 100 training trajectories
(the paper's dataset size), 100 held-out validation states with their optimal costs, the
paper's supervised settings, a short fine-tuning, and the evaluation of both policies and the
zero / LQR baselines.  Every stage resumes if the run is interrupted.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass
from factory.common.interrupt import handled
from learner.training.callbacks import TrainingInterrupted
from factory.run.generate import generate
from factory.problems import get_problem
from learner.training.config import FinetuneConfig, SLConfig
from factory.common.settings import check, setting
from learner.evaluation.closed_loop import evaluate_policies
from learner.training.train import finetune, pretrain
from learner.evaluation.report import markdown_table
from factory.common.files import check_output_dir


@dataclass
class DemoConfig:
    """Sizes of the demo (the defaults run in about a minute on 2 cores)."""

    out: str = setting("demo", short="-o", help="folder of the data, the policies and the report")
    n_train: int = setting(100, bounds="[1, inf)", help="training trajectories")
    n_val: int = setting(100, bounds="[1, inf)", help="held-out validation states")
    jobs: int = setting(2, bounds="[1, inf)", short="-j", help="solver processes")
    epochs: int = setting(100, bounds="[1, inf)", help="supervised epochs")
    finetune_iters: int = setting(20, bounds="[1, inf)", help="fine-tuning iterations")
    finetune_batch: int = setting(256, bounds="[1, inf)", help="fine-tuning initial states per iteration")
    seed: int = setting(0, bounds="[0, inf)", help="seed of the sampling and of the training")

    def validate(self) -> "DemoConfig":
        """ValueError (one line, naming the option) for a size that makes no sense; returns self."""
        check(self)
        check_output_dir(self.out, "demo folder")
        return self


def run_pipeline_demo(cfg: DemoConfig | None = None, echo=print) -> dict:
    """generate -> pretrain -> fine-tune -> evaluate on the satellite into ``cfg.out``; returns
    the evaluation summary with the stage times [s] under "times".  Ctrl-C / SIGTERM:
    :class:`learner.training.callbacks.TrainingInterrupted` (rerunning resumes every stage)."""


    cfg = (cfg or DemoConfig()).validate()
    try:
        with handled():  # also between the stages
            return _run(cfg, echo)
    except KeyboardInterrupt:
        raise TrainingInterrupted(f"interrupted; rerun the same command (same --out {cfg.out}) to resume") from None


def _run(cfg: DemoConfig, echo) -> dict:


    sl = SLConfig.for_problem("satellite", epochs=cfg.epochs, seed=cfg.seed).validate()
    ft = FinetuneConfig.for_problem("satellite", iters=cfg.finetune_iters, batch=cfg.finetune_batch,
                                    seed=cfg.seed, val_every=max(1, cfg.finetune_iters // 4), n_val=64).validate()
    os.makedirs(cfg.out, exist_ok=True)
    p = get_problem("satellite")
    path = lambda name: os.path.join(cfg.out, name)  # noqa: E731
    times = {}
    tic = time.perf_counter()
    echo(f"[1/4] solving {cfg.n_train} training and {cfg.n_val} validation problems ({p.name}, T={p.T:g})")
    generate(p, out=path("train.h5"), n=cfg.n_train, seed=cfg.seed, jobs=cfg.jobs, quiet=True)
    generate(p, out=path("val.h5"), n=cfg.n_val, seed=cfg.seed + 10_000, jobs=cfg.jobs, quiet=True)
    times["generate"] = time.perf_counter() - tic
    tic = time.perf_counter()
    echo(f"[2/4] supervised pre-training, {cfg.epochs} epochs")
    pretrain(path("train.h5"), path("pretrained.pt"), sl, val_data=path("val.h5"),
             resume=os.path.exists(path("pretrained.last.pt")), log=None)
    times["pretrain"] = time.perf_counter() - tic
    tic = time.perf_counter()
    echo(f"[3/4] fine-tuning, {cfg.finetune_iters} iterations of batch {cfg.finetune_batch}")
    finetune(path("pretrained.pt"), path("finetuned.pt"), ft, problem=p,
             resume=os.path.exists(path("finetuned.last.pt")), log=None)
    times["finetune"] = time.perf_counter() - tic
    tic = time.perf_counter()
    echo(f"[4/4] closed-loop evaluation on {cfg.n_val} held-out states")
    ev = evaluate_policies([path("pretrained.pt"), path("finetuned.pt")], path("val.h5"), path("report"),
                           labels=["pretrained (SL)", f"finetuned (SL + {cfg.finetune_iters} DO iterations)"],
                           echo=None, command="oclearn demo")
    times["evaluate"] = time.perf_counter() - tic

    echo(markdown_table(ev["results"]))
    echo("time [s]: " + ", ".join(f"{k} {v:.1f}" for k, v in times.items()))
    echo(f"report, plots and per-state costs in {path('report')}/")
    ev["times"] = times
    return ev
