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


@dataclass
class DemoConfig:
    """Sizes of the demo (defaults: a few minutes on 2 cores)."""

    out: str = "demo"
    n_train: int = 100
    n_val: int = 100
    jobs: int = 2
    epochs: int = 100
    finetune_iters: int = 20
    finetune_batch: int = 256
    seed: int = 0


def run_demo(cfg: DemoConfig | None = None, echo=print) -> dict:
    from factory.generate import generate
    from factory.problems import get_problem

    from .config import FinetuneConfig, SLConfig
    from .evaluation import run_evaluation
    from .train import finetune, pretrain

    cfg = cfg or DemoConfig()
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
    sl = SLConfig.for_problem("satellite", epochs=cfg.epochs, seed=cfg.seed)
    pretrain(path("train.h5"), path("pretrained.pt"), sl, val_data=path("val.h5"),
             resume=os.path.exists(path("pretrained.last.pt")), log=None)
    times["pretrain"] = time.perf_counter() - tic
    tic = time.perf_counter()
    echo(f"[3/4] fine-tuning, {cfg.finetune_iters} iterations of batch {cfg.finetune_batch}")
    ft = FinetuneConfig.for_problem("satellite", iters=cfg.finetune_iters, batch=cfg.finetune_batch,
                                    seed=cfg.seed, val_every=max(1, cfg.finetune_iters // 4), n_val=64)
    finetune(path("pretrained.pt"), path("finetuned.pt"), ft, problem=p,
             resume=os.path.exists(path("finetuned.last.pt")), log=None)
    times["finetune"] = time.perf_counter() - tic
    tic = time.perf_counter()
    echo(f"[4/4] closed-loop evaluation on {cfg.n_val} held-out states")
    ev = run_evaluation([path("pretrained.pt"), path("finetuned.pt")], path("val.h5"), path("report"),
                        baselines=("zero", "lqr"), echo=None, command="oclearn demo")
    times["evaluate"] = time.perf_counter() - tic
    from .report import markdown_table

    echo(markdown_table(ev["results"]))
    echo("time [s]: " + ", ".join(f"{k} {v:.1f}" for k, v in times.items()))
    echo(f"report, plots and per-state costs in {path('report')}/")
    ev["times"] = times
    return ev
