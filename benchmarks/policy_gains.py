"""The feedback gain of trained policies: the spectral norm of dpi/dx at the target x* over time
and its median over the initial-state box at t = 0.

    python -m benchmarks.policy_gains models/paper_quad-large_ada.pt models/paper_quad-large_ours_large.pt \
        [--times 0,3.75,7.5,11.25,15] [--n 200] [--seed 3]

A large gain at x* feeds measurement noise into the controls: it explains why the locally
optimal LQR-residual policies are the most noise-sensitive of the good ones on the large
quadrotor domain (docs/results.md, "The paper's tables").  Exact Jacobians (``Policy.jacobian``).
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from learner.model.policy import Policy


def gains(path: str, times: list[float], n: int, seed: int) -> tuple[np.ndarray, float]:
    """(|dpi/dx(t, x*)| for t in times, median |dpi/dx(0, x0)| over n states of the box)."""
    pi = Policy.load(path, dtype=torch.float64)
    prob = pi.make_problem()
    xt = torch.tensor(np.asarray(prob.x_target, float)).repeat(len(times), 1)  # (len(times), n)
    at_target = pi.jacobian(torch.tensor(times, dtype=torch.float64), xt)[1].detach().numpy()  # (k, m, n)
    x0 = torch.tensor(prob.sample_x0(n, seed))
    box = pi.jacobian(torch.zeros(n, dtype=torch.float64), x0)[1].detach().numpy()
    return np.linalg.norm(at_target, 2, axis=(1, 2)), float(np.median(np.linalg.norm(box, 2, axis=(1, 2))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policies", nargs="+")
    ap.add_argument("--times", default="0,3.75,7.5,11.25,15", help="times [s] of the gains at x*")
    ap.add_argument("--n", type=int, default=200, help="states of the box for the t = 0 median")
    ap.add_argument("--seed", type=int, default=3)
    a = ap.parse_args()
    try:
        try:
            times = [float(v) for v in a.times.split(",")]
        except ValueError:
            raise ValueError(f"--times must be comma-separated numbers, got {a.times!r}") from None
        if a.n < 1:
            raise ValueError(f"--n must be >= 1, got {a.n}")
        rows = [(p, *gains(p, times, a.n, a.seed)) for p in a.policies]
    except (OSError, ValueError) as e:
        sys.exit(f"error: {e}")
    print("| policy | " + " | ".join(f"t = {t:g} s" for t in times) + " | median over the box, t = 0 |")
    print("|---|" + "---|" * (len(times) + 1))
    for p, g, med in rows:
        print(f"| {p} | " + " | ".join(f"{v:.2f}" for v in g) + f" | {med:.2f} |")


if __name__ == "__main__":
    main()
