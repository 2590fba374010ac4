"""Closed-loop evaluation cost of a policy: the module call against the folded network, one
integration across the LQR head's gain knots against one per piece between them, and the
head's gain table in cubic Hermite form (the default) against the linear one of older checkpoints.

For each head (plain, LQR-residual with each table) a policy of the problem with seeded random residual weights
(``--scale`` x a standard normal on every layer: a smooth, non-trivial feedback, no training
needed) is evaluated by :func:`learner.evaluation.closed_loop.simulate` (DOP853, ``--rtol``) from ``--n``
states of the box, three ways:

- ``module``: the controller calls ``Policy.forward`` and integrates across every knot (the
  evaluator before breakpoints);
- ``fused``: the folded network ``Policy.fused`` (same u to round-off), still across the knots;
- ``fused + breakpoints``: what :func:`learner.evaluation.closed_loop.policy_controller` gives now (the
  integration restarts at each knot).

Reports right-hand-side calls (deterministic), CPU seconds (median of ``--rounds``) and the
largest relative change of J against the first variant.  Writes a Markdown table.

    python -m benchmarks.eval_speed --problem examples.spring_chain:SpringChain --n 100 \\
        --rounds 3 --out benchmarks/results/eval_speed.md
"""
from __future__ import annotations

import argparse
import datetime
import platform
import statistics
import sys
import time

import numpy as np
import torch

from benchmarks.report import emit, load
from factory.problems import get_problem
from learner.evaluation.closed_loop import EvalConfig, policy_controller, simulate
from learner.model.lqr import gain_table
from learner.model.policy import Policy


def _policy(prob, head: str, scale: float, seed: int) -> Policy:
    if head == "lqr-residual, linear table":
        t, K, _ = gain_table(prob, start=65, slopes=False)  # the table of checkpoints before the slopes
        pi = Policy.for_problem(prob, seed=seed, head="lqr-residual").double()
        pi = Policy(**{**pi.config(), "lqr_times": t, "lqr_gain": K}).double()
    else:
        pi = Policy.for_problem(prob, seed=seed, head=head).double()
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in pi.net.parameters():
            p.copy_(scale * torch.randn(p.shape, generator=g, dtype=torch.float64))
    return pi.eval()


def _variants(pi: Policy) -> dict:
    def module(t, x):
        with torch.no_grad():
            return pi(torch.full((len(x),), float(t), dtype=torch.float64), torch.as_tensor(x)).numpy()

    new = policy_controller(pi)

    def fused(t, x):
        return new(t, x)

    return {"module": module, "fused": fused, "fused + breakpoints": new}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--problem", default="examples.spring_chain:SpringChain")
    ap.add_argument("--n", type=int, default=100, help="initial states")
    ap.add_argument("--rtol", type=float, default=1e-10)
    ap.add_argument("--scale", type=float, default=0.3, help="std of the random network weights")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    torch.set_num_threads(1)
    prob = get_problem(a.problem)
    x0 = prob.sample_x0(a.n, a.seed)
    cfg = EvalConfig(rtol=a.rtol, atol=a.rtol)
    load0 = load()
    rows = []
    J_ref = {}
    for head in ("plain", "lqr-residual", "lqr-residual, linear table"):
        pi = _policy(prob, head, a.scale, a.seed)
        ctrls = _variants(pi)
        if head == "plain":
            ctrls.pop("fused + breakpoints")  # no knots: the same as "fused"
        if head == "lqr-residual, linear table":
            ctrls.pop("module")  # 9x the others' CPU (see the cubic table's row)
            ctrls.pop("fused")
        res = {k: {"cpu": [], "calls": 0, "J": None} for k in ctrls}
        for r in range(a.rounds):
            for name in list(ctrls)[r % len(ctrls):] + list(ctrls)[:r % len(ctrls)]:  # rotate the order
                c, count = ctrls[name], [0]

                def counted(t, x, c=c, count=count):
                    count[0] += 1
                    return c(t, x)

                if getattr(c, "breakpoints", None) is not None:
                    counted.breakpoints = c.breakpoints
                tic = time.process_time()
                J = simulate(prob, counted, x0, config=cfg).J
                res[name]["cpu"].append(time.process_time() - tic)
                res[name]["calls"], res[name]["J"] = count[0], J
        J0 = res["module"]["J"] if "module" in res else J_ref["lqr-residual"]
        J_ref[head] = J0
        for name, v in res.items():
            rows.append((head, name, v["calls"], statistics.median(v["cpu"]),
                         float(np.max(np.abs(v["J"] / J0 - 1.0))),
                         len(pi.breakpoints()) if pi.breakpoints() is not None else 0))
    load1 = load()
    L = ["# Closed-loop evaluation cost: module call, folded network, restarts at the gain knots", "",
         f"Command: `python -m benchmarks.eval_speed {' '.join(sys.argv[1:])}`",
         f"Date: {datetime.datetime.utcnow().strftime('%Y-%m-%d %H:%M')} UTC; {platform.machine()}, 1 torch thread.",
         f"- load before: `{load0}`", f"- load after: `{load1}`", "",
         f"Problem `{a.problem}`, {a.n} states (seed {a.seed}), DOP853 at rtol = atol = {a.rtol:g}, policies with "
         f"seeded random weights (std {a.scale:g}); CPU: median of {a.rounds} interleaved rounds.", "",
         "| head | controller | gain knots | right-hand-side calls | CPU [s] | max rel. change of J "
         "(against the module row; the linear table: against the cubic's) |",
         "|---|---|---|---|---|---|"]
    for head, name, calls, cpu, dJ, knots in rows:
        L.append(f"| {head} | {name} | {knots} | {calls} | {cpu:.2f} | {dJ:.1e} |")
    emit("\n".join(L) + "\n", a.out)


if __name__ == "__main__":
    main()
