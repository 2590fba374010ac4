"""The safety filter's barrier rate a: cost and constraint violation of filtered controllers
against a, on states of a constrained problem's test file.

    python -m benchmarks.safety_rate --data benchmarks/runs/constrained/test.h5 --n 100 \\
        --policy benchmarks/runs/constrained/ft.pt --rates 2,5,10,20,40,80 \\
        --out benchmarks/results/safety_rate.md

Each policy (and the LQR baseline) is evaluated behind :class:`learner.model.safety.SafetyFilter`
at every rate, on the first ``--n`` converged states of ``--data`` (DOP853 at 1e-10, as ``oclearn
evaluate``): mean and max cost ratio, loops above the violation tolerance 1e-3, the largest
violation, the filter's calls where no bounded control met a barrier condition, CPU seconds.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from benchmarks.report import emit, load, machine


def main() -> None:
    from factory.problems import from_description
    from learner.evaluation.closed_loop import EvalConfig, closed_loop_costs, load_policy_file, load_reference
    from learner.model.lqr import LQRController
    from learner.model.safety import SafetyFilter

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="an ocfactory test file of a problem with path constraints")
    ap.add_argument("--n", type=int, default=100, help="the first N converged states")
    ap.add_argument("--policy", action="append", default=[], help="policy checkpoints (repeat)")
    ap.add_argument("--rates", default="2,5,10,20,40,80", help="comma-separated barrier rates [1/s]")
    ap.add_argument("--out", default=None, help="Markdown report")
    a = ap.parse_args()
    ref = load_reference(a.data)
    prob = from_description(ref.description)
    x0, t0, J = ref.x0[:a.n], ref.t0[:a.n], ref.J[:a.n]
    cfg = EvalConfig()
    ctrls = {p: load_policy_file(p, prob) for p in a.policy}
    ctrls["lqr"] = LQRController(prob, t0=float(np.min(t0)))
    rows = []
    for name, c in ctrls.items():
        for rate in [float(r) for r in a.rates.split(",") if r]:
            f = SafetyFilter(c, prob, rate=rate)
            tic = time.process_time()
            Jc, G = closed_loop_costs(prob, f, x0, t0, config=cfg, violations=True)
            r = Jc / J
            rows.append(f"| {name} | {rate:g} | {np.mean(r):.5g} | {np.max(r):.5g} | {int(np.sum(~(G <= 1e-3)))} | "
                        f"{max(float(np.max(G)), 0.0):.3g} | {f.infeasible} | {time.process_time() - tic:.1f} |")
            print(rows[-1], flush=True)
    L = ["# The safety filter's barrier rate", "",
         f"Made by `python -m benchmarks.safety_rate {' '.join(sys.argv[1:])}` on {machine(load())}: "
         f"{len(x0)} states of {a.data} ({prob.name}); each controller behind the filter at each rate a [1/s].", "",
         "| controller | rate a | mean | max | violating (> 1e-3) | max violation | infeasible calls | CPU [s] |",
         "|---|---|---|---|---|---|---|---|", *rows, ""]
    emit("\n".join(L), a.out)


if __name__ == "__main__":
    main()
