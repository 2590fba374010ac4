"""How often the factory's default solve lands in a local minimum, and what finds the better one.

Solves the same ``--n`` initial states (``--seed``) with ``ocfactory generate``'s machinery
(:func:`factory.run.generate.generate`) several ways: the default (a cold solve, a neighbour's
trajectory only after a failure), ``--warm best`` (also a solve from the nearest solved
neighbour's shifted trajectory, the lower cost kept), and ``--restarts R`` for each R of
``--restarts`` (R extra solves from perturbed guesses, the lowest cost kept).  The best J found
by any of them is the reference; a row "lands in a local minimum" when its J exceeds the
reference by more than ``--tol`` relative.  Reports, per way: those rows, their excess (mean,
max), the IPOPT iterations per state and the CPU seconds per state (workers included).  The
data files stay in ``--workdir`` (a rerun resumes them).

    python -m benchmarks.local_minima --problem examples.spring_chain:SpringChain --n 500 \\
        --restarts 1,2,4 --jobs 2 --out benchmarks/results/local_minima.md

``--states-from FILE`` solves a data file's rows (initial states and start times) instead, e.g.
a later round of ``oclearn fit`` (``RUN/adaptive/data_round1.h5``: tails from closed-loop states).
"""
from __future__ import annotations

import argparse
import datetime
import os
import sys
import time

import numpy as np

from benchmarks.report import emit, load
from factory.problems import get_problem
from factory.run.generate import generate, shutdown_workers
from factory.solver.options import SolverOptions
from factory.storage.dataset import read_dataset
from learner.workflows.fit import cpu_seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--problem", default="examples.spring_chain:SpringChain")
    ap.add_argument("--n", type=int, default=500)
    ap.add_argument("--states-from", default=None,
                    help="an ocfactory file: solve its rows' initial states and start times instead (e.g. a "
                         "later round of `oclearn adaptive`: tails from closed-loop states)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--points", type=int, default=81)
    ap.add_argument("--restarts", default="1,2,4", help="comma-separated restart counts")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--tol", type=float, default=1e-3, help="relative excess that counts as a local minimum")
    ap.add_argument("--workdir", default=os.path.join("benchmarks", "runs", "local_minima"))
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    prob = get_problem(a.problem)
    os.makedirs(a.workdir, exist_ok=True)
    states = None
    if a.states_from:
        d = read_dataset(a.states_from, fields=["x0", "t0"])
        states = (d["x0"], d["t0"])
        a.n = len(d["x0"])
    ways = [("default", {}, SolverOptions()), ("--warm best", {"warm": "best"}, SolverOptions())]
    ways += [(f"--restarts {r}", {}, SolverOptions(restarts=int(r))) for r in a.restarts.split(",") if r.strip()]
    load0 = load()
    res = {}
    for name, gen_kw, opts in ways:
        path = os.path.join(a.workdir, name.strip("-").replace(" ", "_") + ".h5")
        c0 = cpu_seconds()
        tic = time.perf_counter()
        if states is None:
            generate(prob, n=a.n, seed=a.seed, out=path, options=opts, points=a.points, jobs=a.jobs, quiet=True,
                     **gen_kw)
        else:
            generate(prob, states[0], out=path, t0=states[1], options=opts, points=a.points, jobs=a.jobs, quiet=True,
                     **gen_kw)
        shutdown_workers()
        d = read_dataset(path, fields=["J", "iterations", "status"])
        res[name] = {"J": np.where(d["status"] == 0, d["J"], np.inf), "it": d["iterations"],
                     "cpu": (cpu_seconds() - c0) / a.n, "wall": time.perf_counter() - tic}
        print(f"{name}: {res[name]['cpu']:.3f} CPU-s per state", flush=True)
    best = np.min(np.stack([r["J"] for r in res.values()]), axis=0)
    load1 = load()
    L = ["# Local minima in the factory's data: how often, and what finds the better solution", "",
         f"Command: `python -m benchmarks.local_minima {' '.join(sys.argv[1:])}`",
         f"Date: {datetime.datetime.utcnow().strftime('%Y-%m-%d %H:%M')} UTC, {a.jobs} worker processes.",
         f"- load before: `{load0}`", f"- load after: `{load1}`", "",
         f"Problem `{a.problem}`, " + (f"{a.n} initial states (seed {a.seed}) on [0, T]" if states is None else
                                      f"the {a.n} initial states and start times of the rows of the --states-from file")
         + ", the solver's defaults otherwise. "
         f"Reference: the lowest J of all the ways below, per state; a local minimum: J above it by more than "
         f"{a.tol:g} relative. CPU: process time of all processes (workers included, gains not computed) per "
         "state; a re-run resumes the files, so its CPU column is only that of what it solved.", "",
         "| way | states in a local minimum | their excess over the best (mean / max) | IPOPT iterations per state | CPU-s per state |",
         "|---|---|---|---|---|"]
    for name, r in res.items():
        ex = r["J"] / best - 1.0
        bad = ex > a.tol
        L.append(f"| {name} | {int(bad.sum())} of {a.n} | "
                 + (f"{ex[bad].mean():.3f} / {ex[bad].max():.3f}" if bad.any() else "-")
                 + f" | {r['it'].mean():.1f} | {r['cpu']:.3f} |")
    emit("\n".join(L) + "\n", a.out)


if __name__ == "__main__":
    main()
