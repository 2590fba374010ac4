"""Fine-tuning under measurement noise: is a policy fine-tuned with noisy rollouts at least as good
as the SL policy it started from at every noise level, and as good as the noise-free fine-tuning
without noise?

    python -m benchmarks.noise_finetune --train-noise 0.01,0.05 --dir benchmarks/runs/noise_ft \\
        --out benchmarks/results/noise_finetune.md

Large-domain quadrotor, T = 16 (the paper's noise study): the shipped adaptive SL policy
(models/paper_quad-large_ada.pt) is fine-tuned as the paper-table row ``ada_ft`` was (``oclearn
finetune --loss mean --seed 0 --iters 100``), once without noise and once per ``--train-noise``
value sigma_train (``--noise sigma_train``: in every training and validation rollout the policy
sees x + U(-sigma_train, sigma_train), one draw per integrator step); all are evaluated on the
table's test set (300 states, seed 12345, 4 restarts; made here with the table's command) at the
paper's noise levels (held 1/50 s, seed 0).  ``--dir`` keeps the files; a rerun reuses each step
whose output is there (its CPU seconds as recorded then, DIR/cpu.json).
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import tempfile

from benchmarks.report import Recorded, emit, load, machine

SL = "models/paper_quad-large_ada.pt"
PROBLEM = "-p quad --domain large --T 16"
LEVELS = (0.0, 0.01, 0.05, 0.1, 0.25)  # the paper's quadrotor noise levels, and none


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train-noise", default="0.05", help="comma-separated training noise levels sigma_train")
    ap.add_argument("--iters", type=int, default=100)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--dir", default=None, help="keep the files here and reuse the steps done")
    ap.add_argument("--out", default=None, help="Markdown report")
    a = ap.parse_args()
    d = os.path.abspath(a.dir) if a.dir else tempfile.mkdtemp(prefix="noise-ft-")
    os.makedirs(d, exist_ok=True)
    rec = Recorded(d, {"iters": a.iters})
    train = [float(s) for s in a.train_noise.split(",") if s]
    ft = f"finetune --policy {SL} --loss mean --seed 0 --iters {a.iters} --no-progress"
    pols = [("adaptive SL (start)", SL), ("SL + FT, no noise", f"{d}/ft.pt")]
    steps = [("factory", f"generate {PROBLEM} --n 300 --seed 12345 --restarts 4 --jobs {a.jobs} --out {d}/test.h5 -q",
              f"{d}/test.h5"), ("learn", f"{ft} --out {d}/ft.pt", f"{d}/ft.pt")]
    for s in train:
        steps.append(("learn", f"{ft} --noise {s:g} --out {d}/ft_noise{s:g}.pt", f"{d}/ft_noise{s:g}.pt"))
        pols.append((f"SL + FT, sigma_train {s:g}", f"{d}/ft_noise{s:g}.pt"))
    policies = " ".join(f"--policy {p} --label {shlex.quote(lab)}" for lab, p in pols)
    steps.append(("learn", f"evaluate --data {d}/test.h5 --baselines '' {policies} "
                           f"--noise {','.join(f'{s:g}' for s in LEVELS)} --out {d}/rep", f"{d}/rep/report.json"))
    rows = [rec.run(app, args, output) for app, args, output in steps]
    rep = json.load(open(os.path.join(d, "rep", "report.json")))
    mean = {(r["controller"], r["sigma"]): r["stats"]["mean"] for r in rep["results"]}
    labels = [lab for lab, _ in pols]
    L = ["# Fine-tuning under measurement noise (large-domain quadrotor, T = 16)", "",
         f"Made by `python -m benchmarks.noise_finetune {' '.join(sys.argv[1:])}` on {machine(load())}. "
         f"Start: {SL} (the paper table's adaptive SL row); each fine-tuning as the table's `ada_ft` row "
         f"(`--loss mean --seed 0 --iters {a.iters}`), with `--noise sigma_train` where named. Test: the table's "
         "300 states (seed 12345, 4 restarts); noise held 1/50 s, seed 0.", "",
         "Mean cost ratio J / J* at each evaluation noise level sigma:", "",
         "| controller | " + " | ".join(f"sigma {s:g}" for s in LEVELS) + " |",
         "|---|" + "---|" * len(LEVELS)]
    for lab in labels:
        L.append(f"| {lab} | " + " | ".join(f"{mean[(lab, s)]:.5g}" for s in LEVELS) + " |")
    L += ["", "Against the criteria (never worse than the SL start at any level; within 0.5 % of the noise-free "
              "fine-tuning at sigma 0):", ""]
    for lab in labels[2:]:
        worse = [f"{s:g}" for s in LEVELS if mean[(lab, s)] > mean[(labels[0], s)]]
        rel = mean[(lab, 0.0)] / mean[(labels[1], 0.0)] - 1
        L.append(f"- {lab}: worse than the SL start at sigma {', '.join(worse) if worse else 'none'}; at sigma 0 "
                 f"{100 * rel:+.2f} % against the noise-free fine-tuning")
    worse = [f"{s:g}" for s in LEVELS if mean[(labels[1], s)] > mean[(labels[0], s)]]
    L.append(f"- {labels[1]}: worse than the SL start at sigma {', '.join(worse) if worse else 'none'}")
    L += ["", "| command | CPU [s] |", "|---|---|", *rows, ""]
    emit("\n".join(L), a.out)


if __name__ == "__main__":
    main()
