"""Does this checkout give the same numbers as an earlier commit?  For refactors.

    python -m benchmarks.equivalence --base 8fe4f50 --out benchmarks/results/equivalence.md

Runs one small pipeline with the code of ``--base`` (a temporary ``git worktree``) and with this
checkout, one after the other, in the same Python environment and with one thread each: satellite
training data (24 states, 2 workers) and a test set (24 states, 2 restarts), quadrotor small-domain
T = 4 data (8 states), ``oclearn pretrain`` (40 epochs, the paper's recipe), ``oclearn finetune``
(4 iterations) and ``oclearn evaluate``.  Compared: every row's status, J and states, the
policies' weights and the report's mean / max cost ratios.  Commands that a later version spells
differently take the ``--extra-new`` options (default: ``pretrain --recipe paper``).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile

import h5py
import numpy as np
import torch

from benchmarks.report import ROOT, emit

#: the pipeline: (program, arguments); {out} is the run's folder
STEPS = [
    ("factory", "generate -p sat --n 24 --seed 0 --jobs 2 --out {out}/train.h5"),
    ("factory", "generate -p sat --n 24 --seed 7 --restarts 2 --jobs 2 --out {out}/test.h5"),
    ("factory", "generate -p quad --domain small --T 4 --n 8 --seed 0 --jobs 2 --out {out}/quad.h5"),
    ("learn", "pretrain --data {out}/train.h5 --epochs 40 --no-progress --out {out}/sl.pt"),
    ("learn", "finetune --policy {out}/sl.pt --iters 4 --batch 64 --n-val 16 --no-progress --out {out}/ft.pt"),
    ("learn", "evaluate --policy {out}/sl.pt --policy {out}/ft.pt --data {out}/test.h5 --out {out}/rep"),
]


def run_pipeline(tree: str, out: str, extra: dict[str, list[str]]) -> None:
    """The STEPS with the code of ``tree`` (on PYTHONPATH, run from it) into ``out``."""
    os.makedirs(out, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=tree, OMP_NUM_THREADS="1")
    for app, args in STEPS:
        argv = args.format(out=out).split()
        argv += extra.get(argv[0], [])
        cmd = [sys.executable, "-c", f"from cli import {app}_app; {app}_app()", "-q", *argv]
        p = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
        if p.returncode != 0:
            sys.exit(f"{tree}: {' '.join(argv)} failed ({p.returncode}):\n{p.stdout[-1500:]}{p.stderr[-1500:]}")


def compare(a: str, b: str) -> list[str]:
    """Markdown rows comparing the two run folders."""
    rows = []
    for f in ("train.h5", "test.h5", "quad.h5"):
        with h5py.File(os.path.join(a, f)) as fa, h5py.File(os.path.join(b, f)) as fb:
            ia, ib = np.argsort(fa["index"][()]), np.argsort(fb["index"][()])
            same_status = bool(np.array_equal(fa["status"][()][ia], fb["status"][()][ib]))
            Ja, Jb = fa["J"][()][ia], fb["J"][()][ib]
            dJ = float(np.nanmax(np.abs(Ja - Jb) / np.abs(Ja)))
            dx = float(np.nanmax(np.abs(fa["x"][()][ia] - fb["x"][()][ib])))
        rows.append(f"| {f} | status {'equal' if same_status else 'DIFFERENT'}; max relative J difference {dJ:.1e}; "
                    f"max state difference {dx:.1e} |")
    for p in ("sl.pt", "ft.pt"):
        wa = torch.load(os.path.join(a, p), weights_only=False)["state_dict"]
        wb = torch.load(os.path.join(b, p), weights_only=False)["state_dict"]
        dw = max(float((wa[k] - wb[k]).abs().max()) for k in wa) if set(wa) == set(wb) else float("nan")
        rows.append(f"| {p} | max weight difference {dw:.1e} |")
    ra = json.load(open(os.path.join(a, "rep", "report.json")))["results"]
    rb = json.load(open(os.path.join(b, "rep", "report.json")))["results"]
    for x, y in zip(ra, rb):
        rows.append(f"| evaluate {x['controller']} | mean {x['stats']['mean']:.10g} vs {y['stats']['mean']:.10g}; "
                    f"max {x['stats']['max']:.10g} vs {y['stats']['max']:.10g} |")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="the earlier commit")
    ap.add_argument("--extra-new", default="pretrain --recipe paper",
                    help="'COMMAND OPTIONS...' added to that command of this checkout's run")
    ap.add_argument("--out", default=None, help="Markdown report")
    a = ap.parse_args()
    extra = {}
    if a.extra_new.strip():
        words = a.extra_new.split()
        extra[words[0]] = words[1:]
    work = tempfile.mkdtemp(prefix="equivalence-")
    base_tree = os.path.join(work, "base")
    try:
        subprocess.run(["git", "worktree", "add", "--detach", base_tree, a.base], cwd=ROOT, check=True,
                       capture_output=True)
        run_pipeline(base_tree, os.path.join(work, "old"), {})
        run_pipeline(ROOT, os.path.join(work, "new"), extra)
        rows = compare(os.path.join(work, "old"), os.path.join(work, "new"))
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", base_tree], cwd=ROOT, capture_output=True)
        shutil.rmtree(work, ignore_errors=True)
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout
    L = [f"# The same numbers as {a.base}?", "",
         f"Made by `python -m benchmarks.equivalence {' '.join(sys.argv[1:])}` at {head.strip()} (uncommitted changes "
         f"included): the pipeline of benchmarks/equivalence.py with the code of {a.base} and of this checkout, one "
         f"Python environment, one thread; this checkout's `{a.extra_new}` added.", "",
         "| what | comparison |", "|---|---|", *rows, ""]
    emit("\n".join(L), a.out)


if __name__ == "__main__":
    main()
