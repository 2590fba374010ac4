"""The derived collocation step of problems that declare none (factory/solver/defaults.py): J at the
derived N against J at 4N, for the step factor c in use and its neighbours.

    python -m benchmarks.derived_step --out benchmarks/results/derived_step.md

rate = max |eig(df/dx)| at (x_target, u_d); N(c) = T rate / c within the clips of
factory.solver.defaults (the factor in use is STEP_FACTOR); 5 random states per problem (seed 0),
degree-4 Legendre, refinement off.
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np

from factory import SolverOptions, solve
from factory.problems import get_problem
from factory.solver.defaults import STEP_FACTOR, derived_step, linear_rate

PROBLEMS = ["lq", "examples.vanderpol:VanDerPol", "examples.cartpole:CartPole", "examples.spring_chain:SpringChain"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--factors", type=float, nargs="+", default=[0.5, STEP_FACTOR])
    ap.add_argument("--states", type=int, default=5)
    ap.add_argument("--out", default="benchmarks/results/derived_step.md")
    a = ap.parse_args()
    rows = []
    for name in PROBLEMS:
        p = get_problem(name)
        rate, h = linear_rate(p), derived_step(p)
        xs = np.random.default_rng(0).uniform(p.x0_lb, p.x0_ub, size=(a.states, p.n))
        for c in a.factors:
            N = math.ceil(p.T / h - 1e-9) if c == STEP_FACTOR else max(20, math.ceil(p.T * rate / c - 1e-9))
            errs, ts = [], []
            for x in xs:
                tic = time.process_time()
                J = solve(p, x, options=SolverOptions(N=N, refine=0)).J
                ts.append(time.process_time() - tic)
                J4 = solve(p, x, options=SolverOptions(N=4 * N, refine=0)).J
                errs.append(abs(J - J4) / max(abs(J4), 1e-12))
            rows.append((p.name, rate, c, p.T / N, N, max(errs), float(np.median(errs)), float(np.median(ts))))
            print(rows[-1], flush=True)
    lines = ["# Derived collocation step: J at N vs 4N\n",
             f"`python -m benchmarks.derived_step --factors {' '.join(map(str, a.factors))} --states {a.states}`; "
             f"the factor in use is c = {STEP_FACTOR} (h = c / rate within the clips of factory/solver/defaults.py).\n",
             "| problem | rate [1/s] | c | h [s] | N | max rel. J error vs 4N | median | CPU s per solve at N |",
             "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r[0]} | {r[1]:.3f} | {r[2]} | {r[3]:.4g} | {r[4]} | {r[5]:.1e} | {r[6]:.1e} | {r[7]:.3f} |" for r in rows]
    with open(a.out, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
