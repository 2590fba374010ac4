"""Re-check the reference-free sweep of a finished ``oclearn fit`` run, or of any policy: the
closed loops above ``sweep_factor`` x the median cost are solved like the test set and scored
against their optima, and split by whether the optimum itself is above the threshold (what
``oclearn fit`` does at the end of its sweep; for runs made before it did, and for shipped models).

    python -m benchmarks.fit_sweep_check RUN_DIR [--per-state]
    python -m benchmarks.fit_sweep_check --problem P --policy POLICY.pt --N N --out DIR [--jobs J] [--per-state]

The second form uses fit's default sweep (4096 states, seed 54321, DOP853 at 1e-7) and test
solves (4 restarts at N intervals). Prints the sweep figures and the cost-ratio statistics of
the flagged states; writes RUN_DIR (or DIR)/sweep_check.json.  ``--per-state``: fit's per-state
criterion too (every sweep state solved at N, each loop against its own optimum:
:func:`learner.workflows.fit.served`; the optima in sweep_optima.h5).
"""
from __future__ import annotations

import argparse
import json
import os

import numpy as np

from factory.problems import from_description, get_problem
from factory.run.generate import shutdown_workers
from learner.workflows.fit import FitConfig, check_flagged, cpu_seconds, divergence_sweep, served, sweep_costs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", nargs="?", help="an `oclearn fit` output folder")
    ap.add_argument("--problem", help="problem name or module:Class (with --policy)")
    ap.add_argument("--policy", help="a policy checkpoint (with --problem)")
    ap.add_argument("--N", type=int, help="collocation intervals of the optima (with --policy)")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--out", help="output folder (with --policy)")
    ap.add_argument("--per-state", action="store_true", help="also every sweep state's optimum, each loop against it")
    a = ap.parse_args()
    if a.run:
        fit = json.load(open(os.path.join(a.run, "fit.json")))
        cfg = FitConfig(**{k: (tuple(v) if k == "grid" and v is not None else v) for k, v in fit["config"].items()})
        prob, policy, N, out_dir = from_description(fit["problem"]), fit["final"], fit["reference"]["N"], a.run
    else:
        if not (a.problem and a.policy and a.N and a.out):
            ap.error("give RUN_DIR, or --problem, --policy, --N and --out")
        cfg, prob, policy, N, out_dir = FitConfig(jobs=a.jobs), get_problem(a.problem), a.policy, a.N, a.out
        os.makedirs(out_dir, exist_ok=True)
    c0 = cpu_seconds()
    costs = sweep_costs(prob, policy, cfg)
    sweep = divergence_sweep(prob, policy, cfg, costs=costs)
    x0 = np.asarray(sweep.pop("flagged_x0"))
    check = check_flagged(prob, policy, x0, N, cfg, os.path.join(out_dir, "sweep_check.h5"),
                           median=sweep["median"]) if len(x0) else None
    per_state = served(prob, *costs, N, cfg, os.path.join(out_dir, "sweep_optima.h5")) if a.per_state else None
    shutdown_workers()
    out = {"sweep": sweep, "check": check, "per_state": per_state, "cpu_seconds": cpu_seconds() - c0}
    with open(os.path.join(out_dir, "sweep_check.json"), "w") as fh:
        json.dump(out, fh, indent=1)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
