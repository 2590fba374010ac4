"""The main job on a small embedded default: a handful of satellite and quadrotor solves."""
from __future__ import annotations

import numpy as np

from factory.solver.collocation import solve
from factory.problems import get_problem


def run_demo(count: int = 3, seed: int = 0, echo=print) -> list:
    """Solve ``count`` random states of each paper setting; print cost, status and time."""
    settings = [("satellite", dict()), ("quadrotor", dict(domain="small", T=16.0)),
                ("quadrotor", dict(domain="large", T=16.0))]
    rng = np.random.default_rng(seed)
    rows = []
    echo(f"{'problem':<28} {'J':>12} {'status':>8} {'iters':>6} {'time [s]':>9} {'defect':>9}")
    for name, kw in settings:
        p = get_problem(name, **kw)
        label = f"{name}" + (f" {kw['domain']} T={p.T:g}" if "domain" in kw else f" T={p.T:g}")
        for x0 in p.sample_x0(count, rng):
            s = solve(p, x0)
            rows.append((label, s.J, s.status, s.iterations, s.solve_time, s.defect))
            echo(f"{label:<28} {s.J:12.6f} {s.status:>8} {s.iterations:6d} {s.solve_time:9.3f} {s.defect:9.1e}")
    echo("(the first solve of each setting includes building its NLP)")
    return rows
