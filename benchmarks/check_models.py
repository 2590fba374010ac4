"""Re-evaluate the shipped policies of the paper tables on their tables' test sets with the code
as it is now, and compare with the figures their manifest entries hold.

    python -m benchmarks.check_models [--models models] [--runs benchmarks/runs/paper]
        [--only NAME,...] [--jobs 2] [--out benchmarks/results/models_check.md]

Every ``models/paper_<table>[_T<T>]_<row>...`` entry was evaluated by ``benchmarks.reproduce``
on the test set ``RUNS/<table>[/T<T>]/test.h5`` (300 states, seed 12345, 4 restarts) with
``oclearn evaluate``'s defaults (DOP853, rtol = atol = 1e-10).  This script runs the same
evaluation in-process (``learner.evaluation.closed_loop.evaluate_controllers``) and reports, per policy, the
manifest's mean / max / median, today's, and the largest relative difference.  A test set that
is not there (a fresh clone) is named with the command that makes it; entries without a table
(``oclearn fit`` runs, whose test sets live in their own run folders) are listed as not checked.
Exit status 1 when a checked policy's figures differ by more than ``--tol`` (default 1e-9).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import time

import torch
from joblib import Parallel, delayed

from benchmarks.report import ROOT
from factory.problems import from_description
from learner.evaluation.closed_loop import EvalConfig, evaluate_controllers, load_reference, policy_controller
from learner.model.policy import Policy, check_problem

STATS = ("mean", "max", "median")


def test_set(name: str, runs: str) -> tuple[str | None, str]:
    """(path of the test set of entry ``name`` under ``runs``, the reproduce command that makes it);
    (None, reason) for an entry that belongs to no paper table."""
    m = re.match(r"paper_(satellite|quad-large|quad-small)(?:_T(\d+))?_", name)
    if m is None:
        return None, "not a paper-table policy (its test set is made by its own command)"
    table, T = m.group(1), m.group(2)
    sub = os.path.join(table, f"T{T}") if T else table
    hor = f" --horizons {T}" if T else ""
    return os.path.join(runs, sub, "test.h5"), f"python -m benchmarks.reproduce --table {table}{hor} --rows zero"


def _rel_diff(a: float, b: float) -> float:
    """|a - b| / |b|; 0 for equal values (infinities included), inf where it is not defined."""
    if a == b:
        return 0.0
    if not (math.isfinite(a) and math.isfinite(b)) or b == 0:
        return math.inf
    return abs(a - b) / abs(b)


def ppo_controller(path: str, problem):
    """The controller of a PPO model file (``oclearn ppo``; needs the rl extra)."""
    from learner.rl.ppo import PPOController  # the rl extra: gymnasium and stable-baselines3

    return PPOController(path, problem)


def check_one(name: str, entry: dict, models: str, data: str) -> dict:
    """Evaluate one shipped policy on ``data``; returns its figures, today's and the time taken."""
    torch.set_num_threads(1)
    ref = load_reference(data)
    problem = from_description(ref.description)
    path = os.path.join(models, entry["file"])
    if path.endswith(".zip"):
        controller = ppo_controller(path, problem)
    else:
        pi = Policy.load(path, dtype=torch.float64)
        check_problem(pi.problem_desc, problem)
        controller = policy_controller(pi)
    tic = time.process_time()
    res = evaluate_controllers(problem, {name: controller}, ref.x0, ref.t0, ref.J,
                               EvalConfig(baselines=()), defect=ref.defect)["results"][0]
    now = {k: float(res["stats"][k]) for k in STATS}
    then = {k: float(entry["test"][k]) for k in STATS}
    diff = max(_rel_diff(now[k], then[k]) for k in STATS)
    if int(res["stats"]["n_inf"]) != int(entry["test"].get("n_inf", 0)) or int(res["stats"]["n"]) != int(entry["test"]["n"]):
        diff = math.inf  # other counts of states or of blown-up loops
    return {"name": name, "data": data, "then": then, "now": now, "diff": diff, "n": int(res["stats"]["n"]),
            "cpu_s": time.process_time() - tic}


def _rel(path: str) -> str:
    p = os.path.relpath(path, ROOT)
    return path if p.startswith("..") else p


def _ok(row: dict, tol: float) -> bool:
    return row["diff"] <= tol  # False for NaN too


def report(rows: list[dict], skipped: list[tuple[str, str]], tol: float, commit: str) -> str:
    out = ["# Shipped policies re-evaluated with today's code", "",
           f"Command: `python -m benchmarks.check_models` (code of commit {commit}). Each paper-table policy "
           "in `models/` evaluated again on its table's test set (300 states, seed 12345, 4 restarts; "
           "DOP853 at rtol = atol = 1e-10, as `benchmarks.reproduce` evaluated it) and compared with "
           f"the figures in `models/manifest.json`; a policy passes when mean, max and median agree to {tol:g} "
           "relative.", "",
           "| policy | test set | manifest mean / max / median | today | largest rel. difference | CPU-s |",
           "|---|---|---|---|---|---|"]
    for r in rows:
        t, n = r["then"], r["now"]
        out.append(f"| {r['name']} | `{_rel(r['data'])}` | {t['mean']:.6g} / {t['max']:.6g} / {t['median']:.6g} | "
                   f"{n['mean']:.6g} / {n['max']:.6g} / {n['median']:.6g} | {r['diff']:.1e}"
                   f"{'' if _ok(r, tol) else ' **differs**'} | {r['cpu_s']:.0f} |")
    bad = [r["name"] for r in rows if not _ok(r, tol)]
    out += ["", f"{len(rows) - len(bad)} of {len(rows)} checked policies reproduce their manifest figures"
            + (f"; differing: {', '.join(bad)}." if bad else "."),
            f"CPU: {sum(r['cpu_s'] for r in rows):.0f} s of evaluation in all."]
    if skipped:
        out += ["", "Not checked:", ""] + [f"- {n}: {why}" for n, why in skipped]
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default=os.path.join(ROOT, "models"))
    ap.add_argument("--runs", default=os.path.join(ROOT, "benchmarks", "runs", "paper"),
                    help="run folder of benchmarks.reproduce (its test sets)")
    ap.add_argument("--only", default=None, help="comma-separated manifest names")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--tol", type=float, default=1e-9)
    ap.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "models_check.md"))
    a = ap.parse_args(argv)
    manifest_path = os.path.join(a.models, "manifest.json")
    if not os.path.isfile(manifest_path):
        sys.stderr.write(f"error: no manifest at {manifest_path}\n")
        return 2
    manifest = json.load(open(manifest_path))
    names = sorted(manifest) if a.only is None else [n.strip() for n in a.only.split(",") if n.strip()]
    unknown = [n for n in names if n not in manifest]
    if unknown:
        sys.stderr.write(f"error: not in the manifest: {', '.join(unknown)}\n")
        return 2
    if a.jobs < 1:
        sys.stderr.write(f"error: --jobs must be >= 1, got {a.jobs}\n")
        return 2
    todo, skipped = [], []
    for n in names:
        data, why = test_set(n, a.runs)
        if data is None or "test" not in manifest[n]:
            skipped.append((n, why if data is None else "no test figures in its entry"))
        elif not os.path.isfile(data):
            skipped.append((n, f"test set {_rel(data)} not here: `{why}` makes it"))
        else:
            todo.append((n, data))
    # the slowest first (a policy far from optimal makes DOP853 at 1e-10 take many steps)
    todo.sort(key=lambda nd: -float(manifest[nd[0]]["test"]["mean"]))
    rows = Parallel(n_jobs=a.jobs)(delayed(check_one)(n, manifest[n], a.models, d) for n, d in todo)
    rows.sort(key=lambda r: r["name"])
    for r in rows:
        print(f"{r['name']:>32}  mean {r['now']['mean']:.6g}  max {r['now']['max']:.6g}  diff {r['diff']:.1e}"
              f"  ({r['cpu_s']:.0f} CPU-s)", flush=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                            text=True).stdout.strip() or "unknown"
    if subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "*.py"], cwd=ROOT,
                      capture_output=True, text=True).stdout.strip():
        commit += " with uncommitted code changes"
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as fh:
        fh.write(report(rows, skipped, a.tol, commit))
    print(f"report written to {a.out}")
    return 1 if not all(_ok(r, a.tol) for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
