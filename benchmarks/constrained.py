"""The constrained example end to end at the defaults: data, pre-training, fine-tuning with the
constraint penalty, evaluation with the violation columns.

    python -m benchmarks.constrained --out benchmarks/results/constrained.md

examples/obstacle.py: ``ocfactory generate`` (``--n`` training states, seed 0) and a test set
(``--n-test`` states, seed 9, 2 restarts), ``oclearn pretrain`` at its defaults, ``oclearn
finetune`` (``--iters`` iterations, the default penalty weight, and one more fine-tuning per
``--weights`` value: ``--constraint-weight W``), ``oclearn evaluate`` of them all with the zero
and LQR baselines; the report's table is copied here with the command lines and CPU seconds of
each step.

    python -m benchmarks.constrained --weights 1e5,3e5,1e6 --out benchmarks/results/constrained.md
"""
from __future__ import annotations

import argparse
import os
import resource
import shlex
import subprocess
import sys
import tempfile

from benchmarks.report import ROOT, emit

PROBLEM = "examples.obstacle:Obstacle"


def run(app: str, args: str) -> float:
    """CPU seconds of one command (``app``: factory or learn)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    p = subprocess.run([sys.executable, "-c", f"from cli import {app}_app; {app}_app()", *shlex.split(args)],
                       cwd=ROOT, capture_output=True, text=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        sys.exit(f"{args} failed ({p.returncode}):\n{p.stdout[-2000:]}{p.stderr[-2000:]}")
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--n-test", type=int, default=100)
    ap.add_argument("--iters", type=int, default=60)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--weights", default="", help="comma-separated penalty weights fine-tuned besides the default")
    ap.add_argument("--out", default=None, help="Markdown report")
    a = ap.parse_args()
    d = tempfile.mkdtemp(prefix="constrained-")
    steps = [
        ("factory", f"generate -p {PROBLEM} --n {a.n} --seed 0 --jobs {a.jobs} --out {d}/train.h5 -q"),
        ("factory", f"generate -p {PROBLEM} --n {a.n_test} --seed 9 --restarts 2 --jobs {a.jobs} --out {d}/test.h5 -q"),
        ("learn", f"pretrain --data {d}/train.h5 --no-progress --out {d}/sl.pt"),
        ("learn", f"finetune --policy {d}/sl.pt --iters {a.iters} --no-progress --out {d}/ft.pt"),
    ]
    weights = [w for w in a.weights.split(",") if w]
    steps += [("learn", f"finetune --policy {d}/sl.pt --iters {a.iters} --constraint-weight {w} --no-progress "
                        f"--out {d}/ft_{i}.pt") for i, w in enumerate(weights)]
    others = "".join(f" --policy {d}/ft_{i}.pt --label 'SL + FT, w {w}'" for i, w in enumerate(weights))
    steps += [("learn", f"evaluate --policy {d}/sl.pt --label SL --policy {d}/ft.pt --label 'SL + FT'{others} "
                        f"--data {d}/test.h5 --out {d}/rep")]
    rows = []
    for app, args in steps:
        cpu = run(app, args)
        rows.append(f"| `{'ocfactory' if app == 'factory' else 'oclearn'} {args.replace(d, 'DIR')}` | {cpu:.0f} |")
    with open(os.path.join(d, "rep", "report.md")) as fh:
        table = [ln for ln in fh.read().splitlines() if ln.startswith("|")]
    L = ["# The constrained example end to end", "",
         f"Made by `python -m benchmarks.constrained {' '.join(sys.argv[1:])}` on a 2-core CPU: "
         "examples/obstacle.py (a disc to steer around and a speed limit), every command at its defaults "
         "(and with the penalty weights named).", "",
         "| command | CPU [s] |", "|---|---|", *rows, "", "The evaluation (cost ratios against the constrained "
         "optima of the test set; max violation of max(g, 0) along each closed loop, violating: loops above 1e-3):",
         "", *table, ""]
    emit("\n".join(L), a.out)


if __name__ == "__main__":
    main()
