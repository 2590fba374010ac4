"""The constrained example end to end at the defaults: data, pre-training, fine-tuning with the
constraint penalty, evaluation with the violation columns.

    python -m benchmarks.constrained --out benchmarks/results/constrained.md

examples/obstacle.py: ``ocfactory generate`` (``--n`` training states, seed 0) and a test set
(``--n-test`` states, seed 9, 2 restarts), ``oclearn pretrain`` at its defaults, ``oclearn
finetune`` (``--iters`` iterations, the default penalty weight, and one more fine-tuning per
``--weights`` value: ``--constraint-weight W``), ``oclearn evaluate`` of them all with the zero
and LQR baselines; the report's table is copied here with the command lines and CPU seconds of
each step.  ``--safety`` evaluates the policies behind the control-barrier safety
filter too (``oclearn evaluate --safety-filter``, ``--safety-rate R`` its rate); ``--fit`` adds
``oclearn fit`` at its defaults (without the sweep) and its final policy; ``--dir DIR`` keeps the files in
DIR, and a rerun with the same DIR reuses each step whose output is there (its CPU seconds as
recorded then, in DIR/cpu.json).

    python -m benchmarks.constrained --n-test 1000 --weights 1e5 --safety --fit \
        --dir benchmarks/runs/constrained --out benchmarks/results/constrained.md
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import tempfile

from benchmarks.report import Recorded, emit

PROBLEM = "examples.obstacle:Obstacle"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--n-test", type=int, default=100)
    ap.add_argument("--iters", type=int, default=60)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--weights", default="", help="comma-separated penalty weights fine-tuned besides the default")
    ap.add_argument("--safety", action="store_true", help="also evaluate every controller behind the safety filter")
    ap.add_argument("--safety-rate", type=float, default=None, help="the filter's barrier rate [1/s] (default: its own)")
    ap.add_argument("--fit", action="store_true", help="also run oclearn fit at its defaults (no sweep) and evaluate it")
    ap.add_argument("--fit-out", default=None, help="the fit's folder (default: DIR/fit)")
    ap.add_argument("--dir", default=None, help="keep the files here and reuse the steps done (default: a new temporary folder)")
    ap.add_argument("--out", default=None, help="Markdown report")
    a = ap.parse_args()
    d = os.path.abspath(a.dir) if a.dir else tempfile.mkdtemp(prefix="constrained-")
    os.makedirs(d, exist_ok=True)
    rec = Recorded(d, {"n": a.n, "n_test": a.n_test, "iters": a.iters})  # what reused files depend on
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
    fit_out = a.fit_out or f"{d}/fit"
    if a.fit:  # the whole recipe at its defaults (no sweep); its final policy joins the evaluation
        steps += [("learn", f"fit -p {PROBLEM} --out {fit_out} --jobs {a.jobs} --n-sweep 0")]
        others += f" --policy {fit_out}/adaptive/final.pt --label fit"
    policies = f"--policy {d}/sl.pt --label SL --policy {d}/ft.pt --label 'SL + FT'{others}"
    reports = [f"{d}/rep"]
    steps += [("learn", f"evaluate {policies} --data {d}/test.h5 --out {d}/rep")]
    if a.safety:  # the policies behind the filter (the baselines' rows are in the first report)
        rate = f" --safety-rate {a.safety_rate:g}" if a.safety_rate else ""
        reports.append(f"{d}/rep_cbf")
        steps += [("learn", f"evaluate {policies} --baselines '' --safety-filter{rate} --data {d}/test.h5 "
                            f"--out {d}/rep_cbf")]
    def fit_cpu(out: str) -> float:  # the fit's own account (stages resumed from an earlier run included)
        with open(os.path.join(out, "fit.json")) as fh:
            return sum(json.load(fh)["cpu_seconds_by_stage"].values())

    def output(args: str) -> str:
        words = shlex.split(args)
        return words[words.index("--out") + 1]

    rows = [rec.run(app, args, output(args), fit_cpu if args.startswith("fit ") else None) for app, args in steps]
    table = []
    for i, rep in enumerate(reports):
        with open(os.path.join(rep, "report.md")) as fh:
            lines = [ln for ln in fh.read().splitlines() if ln.startswith("|")]
        table += lines if i == 0 else [ln for ln in lines[2:] if "+ CBF" in ln]
    L = ["# The constrained example end to end", "",
         f"Made by `python -m benchmarks.constrained {' '.join(sys.argv[1:])}` on a 2-core CPU: "
         "examples/obstacle.py (a disc to steer around and a speed limit), every command at its defaults "
         "(and with the penalty weights named" + (", behind the safety filter: rows '+ CBF'" if a.safety else "")
         + ").", "",
         "| command | CPU [s] |", "|---|---|", *rows, "", "The evaluation (cost ratios against the constrained "
         "optima of the test set; max violation of max(g, 0) along each closed loop, violating: loops above 1e-3):",
         "", *table, ""]
    emit("\n".join(L), a.out)


if __name__ == "__main__":
    main()
