"""Re-check the reference-free sweep of a finished ``oclearn fit`` run: the closed loops above
``sweep_factor`` x the median cost are solved like the test set and scored against their optima
(what ``oclearn fit`` now does at the end of its sweep; for runs made before it did).

    python benchmarks/fit_sweep_check.py RUN_DIR

Prints the sweep figures and the cost-ratio statistics of the flagged states; writes
RUN_DIR/sweep_check.json.
"""
from __future__ import annotations

import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def main() -> None:
    import numpy as np

    from factory.problems import from_description
    from factory.generate import shutdown_workers
    from learner.fit import FitConfig, _check_flagged, cpu_seconds, divergence_sweep

    run = sys.argv[1]
    fit = json.load(open(os.path.join(run, "fit.json")))
    cfg = FitConfig(**{k: (tuple(v) if k == "grid" and v is not None else v) for k, v in fit["config"].items()})
    prob = from_description(fit["problem"])
    c0 = cpu_seconds()
    sweep = divergence_sweep(prob, fit["final"], cfg)
    x0 = np.asarray(sweep.pop("flagged_x0"))
    check = _check_flagged(prob, fit["final"], x0, fit["reference"]["N"], cfg, os.path.join(run, "sweep_check.h5")) \
        if len(x0) else None
    shutdown_workers()
    out = {"sweep": sweep, "check": check, "cpu_seconds": cpu_seconds() - c0}
    with open(os.path.join(run, "sweep_check.json"), "w") as fh:
        json.dump(out, fh, indent=1)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
