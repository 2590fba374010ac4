"""Local defect vs open-loop re-simulation, on stable and open-loop unstable problems.

    python -m benchmarks.verification --n 100 --out benchmarks/results/verification.md

For n random initial states per problem (seed 123), solve with refinement off and report both
verification figures: how many exceed the default defect_tol 1e-5, their maxima and medians,
and J's change when N is doubled (the convergence check) on the first few states.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from factory import solve
from factory.problems import get_problem

PROBLEMS = {
    "satellite T=20": lambda: get_problem("sat"),
    "quadrotor large T=16": lambda: get_problem("quad", domain="large", T=16.0),
    "cart-pole (unstable, F bounded)": lambda: get_problem("examples.cartpole:CartPole"),
    "Van der Pol (u bounded)": lambda: get_problem("examples.vanderpol:VanDerPol"),
    "spring chain (n = 8)": lambda: get_problem("examples.spring_chain:SpringChain"),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--conv", type=int, default=5, help="states checked for convergence in N")
    ap.add_argument("--seed", type=int, default=123)
    ap.add_argument("--out", default="benchmarks/results/verification.md")
    a = ap.parse_args()
    rows = []
    for name, make in PROBLEMS.items():
        p = make()
        xs = p.sample_x0(a.n, a.seed)
        loc, ol, conv, tic = [], [], [], time.process_time()
        for i, x0 in enumerate(xs):
            s = solve(p, x0, verify_open_loop=True, refine=0)
            loc.append(s.defect)
            ol.append(s.open_loop_defect)
            if i < a.conv:
                conv.append(abs(solve(p, x0, N=2 * s.intervals, refine=0).J - s.J) / abs(s.J))
        loc, ol = np.array(loc), np.array(ol)
        rows.append((name, int((loc > 1e-5).sum()), float(np.max(loc)), float(np.median(loc)),
                     int((~(ol <= 1e-5)).sum()), float(np.max(ol)), float(np.median(ol)), float(max(conv)),
                     (time.process_time() - tic) / a.n))
        print(rows[-1], flush=True)
    lines = [f"# Verification: local defect vs open-loop re-simulation\n",
             f"`python -m benchmarks.verification --n {a.n} --conv {a.conv} --seed {a.seed}`: {a.n} random "
             "initial states per problem, refinement off, default h. 'fail' = figure above defect_tol 1e-5 "
             "(or not finite). 'J(2N) vs J(N)': largest relative change of J when N is doubled, over the "
             f"first {a.conv} states.\n",
             "| problem | local: fail | local max | local median | open loop: fail | open-loop max | "
             "open-loop median | J(2N) vs J(N) | CPU s per state (both figures + the 2N solves) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r[0]} | {r[1]} / {a.n} | {r[2]:.2g} | {r[3]:.2g} | {r[4]} / {a.n} | {r[5]:.3g} | "
                     f"{r[6]:.3g} | {r[7]:.1e} | {r[8]:.3f} |")
    with open(a.out, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
