"""Uniform vs IVP-enhanced adaptive data, each pre-trained and fine-tuned (paper Table 4).

For each setting (quadrotor small / large domain, T=16): a validation set of held-out initial
states solved with restarts (their J* are the reference optima; unconverged ones are dropped),
a uniform dataset of n trajectories and an adaptive one grown from n initial states on the
grid 0 < 10 < 14 < 16; each is pre-trained with the paper's supervised settings and then
fine-tuned; all four policies, the zero control and the LQR are evaluated on the same states.
Every stage resumes (rerun the same command after a kill).  Writes a Markdown table.

    python benchmarks/adaptive_vs_uniform.py --settings small large
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import replace

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from factory.collocation import SolverOptions  # noqa: E402
from factory.generate import generate  # noqa: E402
from factory.problems import get_problem  # noqa: E402
from learner.adaptive import AdaptiveConfig, adaptive  # noqa: E402
from learner.config import FinetuneConfig, SLConfig  # noqa: E402
from learner.evaluation import run_evaluation  # noqa: E402
from learner.train import finetune, pretrain  # noqa: E402

PAPER = {  # Table 3 (small, T=16) and Table 4 (large, T=16): mean / max of the cost ratio
    "small": {"uniform SL": "9.59 / 51.2", "uniform SL + FT": "2.31 / 6.93"},
    "large": {"uniform SL": "6.45 / 94.96", "uniform SL + FT": "3.07 / 23.22 (100 it)",
              "adaptive SL": "2.05 / 11.84", "adaptive SL + FT": "1.26 / 3.10 (100 it)"},
}


def timed(times, key, fn, *a, **kw):
    tic = time.perf_counter()
    out = fn(*a, **kw)
    times[key] = times.get(key, 0.0) + time.perf_counter() - tic
    return out


def run_setting(domain: str, args, log) -> dict:
    p = get_problem("quad", domain=domain, T=16.0)
    d = os.path.join(args.work, f"quad_{domain}_T16")
    os.makedirs(d, exist_ok=True)
    n = args.n or (500 if domain == "small" else 1000)
    times: dict = {}
    path = lambda s: os.path.join(d, s)  # noqa: E731
    sl_uni = SLConfig.for_problem("quadrotor", domain, sampling="uniform")
    sl_ada = SLConfig.for_problem("quadrotor", domain, sampling="adaptive")
    if args.epochs:
        sl_uni, sl_ada = replace(sl_uni, epochs=args.epochs), replace(sl_ada, epochs=args.epochs)
    ft = FinetuneConfig.for_problem("quadrotor", domain, iters=args.finetune_iters, batch=args.finetune_batch)
    log(f"== quadrotor {domain} T=16: n={n}, SL epochs {sl_uni.epochs}, fine-tune {ft.iters} x {ft.batch}")
    timed(times, "validation data", generate, p, out=path("val.h5"), n=args.n_val, seed=10_000 + args.seed,
          jobs=args.jobs, options=SolverOptions(restarts=args.val_restarts), quiet=True)
    timed(times, "uniform data", generate, p, out=path("uniform.h5"), n=n, seed=args.seed, jobs=args.jobs, quiet=True)
    if not os.path.exists(path("uniform_sl.pt")) or os.path.exists(path("uniform_sl.last.pt")):
        timed(times, "uniform SL", pretrain, path("uniform.h5"), path("uniform_sl.pt"), sl_uni,
              resume=os.path.exists(path("uniform_sl.last.pt")), log=None)
    if args.finetune_iters:
        timed(times, "uniform FT", finetune, path("uniform_sl.pt"), path("uniform_ft.pt"), ft, problem=p,
              resume=os.path.exists(path("uniform_ft.last.pt")), log=None)
    cfg = AdaptiveConfig(n=n, grid=(0.0, 10.0, 14.0, 16.0), jobs=args.jobs, seed=args.seed, points=101, sl=sl_ada,
                         later_epochs=args.later_epochs, finetune=ft if args.finetune_iters else None)
    meta = timed(times, "adaptive (data + SL + FT)", adaptive, p, path("adaptive"), cfg, quiet=True, log=None)
    for k, v in meta["timings"].items():
        if k.startswith("round"):
            times["adaptive data"] = times.get("adaptive data", 0.0) + v["generate_s"] + v["simulate_s"]
            times["adaptive SL"] = times.get("adaptive SL", 0.0) + v["train_s"]
        elif k == "finetune":
            times["adaptive FT"] = v["seconds"]
    policies = [path("uniform_sl.pt"), path("adaptive/policy_round2.pt")]
    if args.finetune_iters:
        policies[1:1] = [path("uniform_ft.pt")]
        policies.append(path("adaptive/finetuned.pt"))
    ev = timed(times, "evaluation", run_evaluation, policies, path("val.h5"), path("report"),
               baselines=("zero", "lqr"), echo=None, command="benchmarks/adaptive_vs_uniform.py")
    names = {"uniform_sl": "uniform SL", "uniform_ft": "uniform SL + FT", "policy_round2": "adaptive SL",
             "finetuned": "adaptive SL + FT", "zero": "zero control", "lqr": "LQR (u = u_d - K(t) x)"}
    rows = [(names.get(r["controller"], r["controller"]), r["stats"]) for r in ev["results"]]
    with open(path("report/report.json")) as fh:
        dropped = json.load(fh)["meta"]["dropped"]
    return {"domain": domain, "n": n, "rows": rows, "times": times, "dropped": dropped,
            "n_val": len(ev["results"][0]["J"]), "epochs": sl_uni.epochs, "ft": (ft.iters, ft.batch)}


def write(results, args, path):
    lines = ["# Uniform vs adaptive (IVP-enhanced) data, pre-train and fine-tune: quadrotor T=16", "",
             f"Made by `python benchmarks/adaptive_vs_uniform.py {' '.join(sys.argv[1:])}` on "
             f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {platform.machine()}, {os.cpu_count()} cores, "
             f"load average at the end {os.getloadavg()[0]:.1f}.", "",
             "Cost ratio J(closed loop) / J* on held-out initial states (J* from collocation with "
             f"{args.val_restarts} restarts; unconverged references dropped). Evaluation: scipy DOP853, "
             "rtol = atol = 1e-10.", ""]
    for r in results:
        lines += [f"## {r['domain']} domain, n = {r['n']} initial states, {r['n_val']} validation states "
                  f"({r['dropped']} dropped); SL {r['epochs']} epochs, fine-tuning {r['ft'][0]} iterations x "
                  f"batch {r['ft'][1]}", "",
                  "| method | mean | std | max | min | median | paper (mean / max) |", "|---|---|---|---|---|---|---|"]
        for name, st in r["rows"]:
            f = lambda v: "inf" if v == float("inf") else f"{v:.4g}"  # noqa: E731
            lines.append(f"| {name} | {f(st['mean'])} | {f(st['std'])} | {f(st['max'])} | {f(st['min'])} | "
                         f"{f(st['median'])} | {PAPER.get(r['domain'], {}).get(name, '')} |")
        lines += ["", "Compute time of every stage [s] (2-core CPU):", "",
                  "| stage | seconds |", "|---|---|"]
        lines += [f"| {k} | {v:.0f} |" for k, v in r["times"].items()]
        lines.append("")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as fh:
        fh.write("\n".join(lines))
    print("\n".join(lines))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--settings", nargs="+", default=["small", "large"], choices=["small", "large"])
    ap.add_argument("--n", type=int, default=None, help="initial states (default: paper's 500 small / 1000 large)")
    ap.add_argument("--n-val", type=int, default=100)
    ap.add_argument("--val-restarts", type=int, default=4)
    ap.add_argument("--epochs", type=int, default=None, help="SL epochs (default: the paper's)")
    ap.add_argument("--later-epochs", type=int, default=None, help="SL epochs of adaptive rounds > 0")
    ap.add_argument("--finetune-iters", type=int, default=100)
    ap.add_argument("--finetune-batch", type=int, default=2048)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", default="benchmarks/runs/adaptive_vs_uniform")
    ap.add_argument("--out", default="benchmarks/results/adaptive_vs_uniform.md")
    args = ap.parse_args()
    results = []
    for s in args.settings:
        results.append(run_setting(s, args, lambda m: print(m, flush=True)))
        write(results, args, args.out)


if __name__ == "__main__":
    main()
