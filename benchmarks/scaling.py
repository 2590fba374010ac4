"""The NLP's scaling (``nlp_scales``): a problem in badly scaled units, and what scaling a well
scaled one would cost.

    python -m benchmarks.scaling --out benchmarks/results/scaling.md

Part 1: the two-link arm (examples/arm.py) and the same arm in mrad and krad/s (states 1e6 apart
in scale), from the 16 corners of its box and 8 random states (seed 0), ``factory.solve`` at the
defaults, with the scaling (the default rule) and with every scale 1 (as before it).
Part 2: the quadrotor, large domain, T = 16, 40 random states (seed 7): IPOPT iterations and CPU
seconds per solve with the default rule (every scale 1 there: its half widths are within 100x of
1) and with every state scaled by its box's half width (positions 40 m, angles 0.79 rad; 1 where the box is flat), and the
largest relative difference of J.
"""
from __future__ import annotations

import argparse
import itertools
import subprocess
import sys
import time

import numpy as np

import factory.solver.transcription as tr
from benchmarks.report import ROOT, emit, load, machine
from factory import solve


def _ones(p):
    return np.ones(p.n), np.ones(p.m)


def _half_widths(p):  # every state by half its box width (1 where the box is flat)
    w = 0.5 * (p.x0_ub - p.x0_lb)
    return np.where(w > 0, w, 1.0), np.ones(p.m)


def _solve_all(prob, states, scales):
    """[(status, J, iterations, CPU s)] of ``states`` under the scale rule ``scales`` (fresh caches)."""
    tr._SHARED.clear()
    tr._CACHE.clear()
    saved, tr.nlp_scales = tr.nlp_scales, scales
    try:
        out = []
        for x in states:
            t = time.process_time()
            s = solve(prob, x)
            out.append((s.status, s.J, s.iterations, time.process_time() - t))
        return out
    finally:
        tr.nlp_scales = saved
        tr._SHARED.clear()
        tr._CACHE.clear()


def part1() -> list[str]:
    from examples.arm import ArmInOtherUnits, TwoLinkArm
    base, other = TwoLinkArm(), ArmInOtherUnits()
    D = np.array(other.D)
    rng = np.random.default_rng(0)
    states = [np.array(c) for c in itertools.product(*zip(base.x0_lb, base.x0_ub))]
    states += [base.x0_lb + rng.random(4) * (base.x0_ub - base.x0_lb) for _ in range(8)]
    ref = _solve_all(base, states, tr.nlp_scales)
    rows = []
    for label, prob, scale, Dk in [("arm, as written, default rule", base, tr.nlp_scales, np.ones(4)),
                                  ("arm in mrad, krad/s, default rule (scales 1e3, 1e-3)", other, tr.nlp_scales, D),
                                  ("arm in mrad, krad/s, every scale 1", other, _ones, D)]:
        res = ref if prob is base and scale is tr.nlp_scales else _solve_all(prob, [x * Dk for x in states], scale)
        ok = [r[0] == "ok" for r in res]
        diff = [abs(r[1] - q[1]) / abs(q[1]) for r, q in zip(res, ref) if r[0] == "ok" and q[0] == "ok"]
        bad = sorted({r[0] for r in res if r[0] != "ok"})
        rows.append(f"| {label} | {len(res)} | {sum(ok)} | {', '.join(bad) or '-'} | "
                    f"{max(diff):.1e} | {np.median([r[3] for r in res]):.2f} |")
    return rows


def part2() -> list[str]:
    from factory.problems import get_problem
    quad = get_problem("quad", domain="large", T=16.0)
    states = quad.sample_x0(40, 7)
    a = _solve_all(quad, states, tr.nlp_scales)
    b = _solve_all(quad, states, _half_widths)
    rows = []
    for label, res in [("default rule (every scale 1)", a), ("every state by its half width", b)]:
        rows.append(f"| {label} | {sum(r[0] == 'ok' for r in res)} of {len(res)} | {np.median([r[2] for r in res]):.0f} "
                    f"| {np.median([r[3] for r in res[1:]]):.3f} |")
    dJ = max(abs(x[1] - y[1]) / abs(x[1]) for x, y in zip(a, b))
    return rows + ["", f"Largest relative J difference between the two: {dJ:.1e}."]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="Markdown report")
    a = ap.parse_args()
    before = load()
    r1, r2 = part1(), part2()
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout
    L = ["# Scaling of the NLP", "",
         f"Made by `python -m benchmarks.scaling {' '.join(sys.argv[1:])}` at {head.strip()} (uncommitted changes "
         f"included), on {machine(before)}.", "",
         "## A problem in badly scaled units", "",
         "The two-link arm from its 16 corners and 8 random states, at the defaults; J compared with the arm as "
         "written under the default rule.", "",
         "| problem, scale rule | states | ok | other statuses | max relative J difference (both ok) | "
         "median CPU s per solve |", "|---|---|---|---|---|---|", *r1, "",
         "## A well scaled problem: the quadrotor, large domain", "",
         "| scale rule | ok | median IPOPT iterations | median CPU s per solve (first left out: compilation) |",
         "|---|---|---|---|", *r2, ""]
    emit("\n".join(L), a.out)


if __name__ == "__main__":
    main()
