"""The adaptive mesh and the cost's convergence check: hard problems at the defaults, and the
paper's two problems against an earlier commit.

    python -m benchmarks.mesh --base 5415695 --out benchmarks/results/mesh.md

Part 1, the examples no default was tuned for (examples/arm.py, reactor.py, bangbang.py and the
constrained obstacle.py): from every distinct corner of the box and 4 random states of it (seed 1),
``factory.solve`` at the defaults, against a reference solved on a uniform mesh of 4x the final
intervals (no refinement, no check).
Part 2, satellite (64 states) and quadrotor small-domain T = 4 (32 states): ``ocfactory generate``
with the code of ``--base`` and of this checkout, alternately, 3 times each, one worker and one
thread; the CPU seconds of each run (the child's user + system time), their median ratio and the
largest relative J difference of the rows.
"""
from __future__ import annotations

import argparse
import itertools
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time

import h5py
import numpy as np

from benchmarks.report import ROOT, emit

GENERATE = [("sat", "generate -p sat --n 64 --seed 3 --jobs 1"),
            ("quad", "generate -p quad --domain small --T 4 --n 32 --seed 3 --jobs 1")]


def hard_rows() -> list[str]:
    from examples.arm import TwoLinkArm
    from examples.bangbang import BangBang
    from examples.obstacle import Obstacle
    from examples.reactor import Reactor
    from factory.solver.collocation import solve

    rows = []
    for P in (TwoLinkArm, Reactor, BangBang, Obstacle):
        p = P()
        corners = list(np.unique([np.where(np.array(c), p.x0_ub, p.x0_lb)
                                  for c in itertools.product([0, 1], repeat=p.n)], axis=0))  # distinct ones
        rng = np.random.default_rng(1)
        states = corners + [p.x0_lb + rng.random(p.n) * (p.x0_ub - p.x0_lb) for _ in range(4)]
        ok, errs, times, Ns, unref, status, viol, retried_J = 0, [], [], [], 0, {}, [], []
        for x0 in states:
            t = time.perf_counter()
            s = solve(p, x0)
            times.append(time.perf_counter() - t)
            status[s.status] = status.get(s.status, 0) + 1
            if not s.success:
                continue
            ok += 1
            Ns.append(s.intervals)
            if p.n_g:
                viol.append(s.violation)
            ref = solve(p, x0, N=4 * s.intervals, refine=0, converge="off")
            # a converged reference counts even where its polynomials break a constraint between the points
            if ref.success or ref.status == "failed:constraint":
                errs.append(abs(s.J - ref.J) / abs(ref.J))
                if errs[-1] > 1e-5:  # another local minimum? the restarts' job, not the mesh's
                    again = solve(p, x0, restarts=4)
                    retried_J.append((s.J, again.J, ref.J))
            else:
                unref += 1
        errs = np.array(errs)
        rows.append(f"| {p.name} | {len(states)} | {ok} | {', '.join(f'{k} {v}' for k, v in sorted(status.items()))} | "
                    f"{int(np.sum(errs <= 1e-5))} of {len(errs)} | {np.median(errs):.1e} | {errs.max():.1e} | {unref} | {int(np.median(Ns))} ({min(Ns)}-{max(Ns)}) | "
                    f"{np.median(times):.1f} | {f'{max(viol):.1e}' if viol else '-'} | "
                    + ("; ".join(f"J {a:.6g}, with --restarts 4 {b:.6g}, reference {c:.6g}" for a, b, c in retried_J)
                       or "-") + " |")
    return rows


def infeasible_status() -> str:
    from examples.obstacle import Obstacle
    from factory.solver.collocation import solve

    return solve(Obstacle(), np.array([-1.0, 0.1, 0.0, 0.0])).status


def cpu_run(tree: str, args: str, out: str) -> float:
    """CPU seconds of one generate run with the code of ``tree``."""
    env = dict(os.environ, PYTHONPATH=tree, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-c", "from cli import factory_app; factory_app()", *args.split(), "--out", out, "-q"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    p = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        sys.exit(f"{tree}: {args} failed ({p.returncode}):\n{p.stdout[-1500:]}{p.stderr[-1500:]}")
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def paper_rows(base: str, repeats: int) -> list[str]:
    work = tempfile.mkdtemp(prefix="mesh-")
    base_tree = os.path.join(work, "base")
    rows = []
    try:
        subprocess.run(["git", "worktree", "add", "--detach", base_tree, base], cwd=ROOT, check=True,
                       capture_output=True)
        for name, args in GENERATE:
            old, new = [], []
            for i in range(repeats):
                a, b = os.path.join(work, f"{name}-old{i}.h5"), os.path.join(work, f"{name}-new{i}.h5")
                old.append(cpu_run(base_tree, args, a))
                new.append(cpu_run(ROOT, args, b))
            with h5py.File(a) as fa, h5py.File(b) as fb:
                ia, ib = np.argsort(fa["index"][()]), np.argsort(fb["index"][()])
                same = bool(np.array_equal(fa["status"][()][ia], fb["status"][()][ib]))
                dJ = float(np.nanmax(np.abs(fa["J"][()][ia] - fb["J"][()][ib]) / np.abs(fa["J"][()][ia])))
            ratio = float(np.median(np.array(new) / np.array(old)))
            rows.append(f"| {name}: `{args}` | {'equal' if same else 'DIFFERENT'} | {dJ:.1e} | "
                        f"{np.median(old):.1f} | {np.median(new):.1f} | {ratio:.2f} |")
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", base_tree], cwd=ROOT, capture_output=True)
        shutil.rmtree(work, ignore_errors=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="the earlier commit for part 2")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None, help="Markdown report")
    a = ap.parse_args()
    hard = hard_rows()
    paper = paper_rows(a.base, a.repeats)
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout
    L = ["# The adaptive mesh", "",
         f"Made by `python -m benchmarks.mesh {' '.join(sys.argv[1:])}` at {head.strip()} (uncommitted changes "
         "included), on a 2-core CPU.", "",
         "## Problems no default was tuned for, at the defaults", "",
         "From every corner of the box and 4 random states; the reference: a uniform mesh of 4x the final "
         "intervals, solved without refinement or check (a reference that fails its own verification is not "
         "compared and is counted).", "",
         "| problem | states | ok | statuses | within 1e-5 of the reference | median relative J difference | "
         "max | no reference | final intervals median (range) | median solve [s] | largest constraint value | "
         "states beyond 1e-5, solved again with --restarts 4 |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|", *hard, "",
         "The obstacle's box holds states at rest only (4 distinct corners); a state inside the disc, (-1, 0.1, 0, 0), has status "
         f"`{infeasible_status()}`.", "",
         f"## The paper's problems against {a.base}", "",
         "CPU seconds of the whole command (one worker, one thread), medians of "
         f"{a.repeats} alternating runs, and the ratio's median.", "",
         "| run | status | max relative J difference | CPU base [s] | CPU now [s] | ratio |",
         "|---|---|---|---|---|---|", *paper, ""]
    emit("\n".join(L), a.out)


if __name__ == "__main__":
    main()
