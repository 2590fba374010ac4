"""Throughput of ``ocfactory generate`` at equal quality: warm-start modes side by side (not a test).

    python -m benchmarks.factory_throughput                      # 300 quad large T=16 + 300 satellite
    python -m benchmarks.factory_throughput --n 40 --variants fallback guarded
    python -m benchmarks.factory_throughput --variants fallback guarded:warm_guard=0.05,warm_checkpoint=8
    python -m benchmarks.factory_throughput --variants fallback fallback:guess=1   # from a shipped policy

Each variant (a ``--warm`` mode, optionally with GenerateOptions fields) runs
``factory.run.generate.generate`` on the same states into a fresh temporary file; its cost is the
CPU time of all processes per trajectory (the machine may be shared: wall time would measure the
other users).  A reference run with 4 restarts (warm off) adds the best cost found per state:
the quality figures are the share of states at the best of all runs (1e-6 relative), the states
worse than the first variant (today's default) by more than 1e-4 relative, successes and
verified rows.  A variant with ``guess=1`` solves every state from the closed loop of the
setting's shipped policy (``POLICIES``; ``ocfactory generate --guess-policy``), its simulation
counted in the CPU; ``guess_guard=G`` sets the guard.  Also: the split of a row's CPU (solve,
verification, resampling, the rest) and, with ``--scaling-jobs``, wall-time scaling over worker processes.  Writes
benchmarks/results/factory_throughput.md (``--out``).

Paper reference: 1000 quadrotor trajectories in 12.8 min on 24 processes, i.e. about
24 * 12.8 * 60 / 1000 = 18.4 core-seconds per trajectory.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time

import h5py
import numpy as np

from benchmarks.report import ROOT
from factory import SolverOptions
from factory.problems import get_problem
from factory.run.generate import chain_order, domain_scale, generate, shutdown_workers
from factory.solver.collocation import solve, verify
from learner.model.policy import Policy
from learner.workflows.guesses import PolicyGuesses

PAPER_CORE_S = 24 * 12.8 * 60 / 1000  # core-seconds per quadrotor trajectory in the paper

#: The shipped policy of each setting used by a ``guess=1`` variant (trained on other states:
#: the fits sample theirs with seed 0, this benchmark with --seed).
POLICIES = {
    "quad-large-T16": "models/quad_large_fit.pt",
    "satellite": "models/paper_satellite_ours.pt",
}

SETTINGS = {
    "quad-large-T16": dict(problem="quad", domain="large", T=16.0),
    "quad-small-T16": dict(problem="quad", domain="small", T=16.0),
    "satellite": dict(problem="sat", domain=None, T=None),
}


def load() -> str:
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:  # pragma: no cover
        return "?"


def run_one(name: str, n: int, jobs: int, warm: str, seed: int) -> dict:
    s = SETTINGS[name]
    prob = get_problem(s["problem"], domain=s["domain"], T=s["T"])
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "bench.h5")
        load0 = load()
        c0 = os.times()
        t = time.perf_counter()
        mode, kw = parse_variant(warm)
        generate(prob, n=n, seed=seed, out=out, jobs=jobs, warm=mode, quiet=True, **kw)
        wall = time.perf_counter() - t
        if jobs > 1:  # stop the loky workers so that their CPU time is accounted (RUSAGE_CHILDREN)
            shutdown_workers()
        c1 = os.times()
        cpu = (c1.user - c0.user) + (c1.system - c0.system) + (c1.children_user - c0.children_user) + \
            (c1.children_system - c0.children_system)
        with h5py.File(out) as f:
            status, st, meth = f["status"][()], f["solve_time"][()], f["method"][()]
            codes = json.loads(f.attrs["method_codes"])
            J = f["J"][()]
    methods = {codes[str(c)]: int((meth == c).sum()) for c in np.unique(meth)}
    ok = status == 0
    return {"setting": name, "n": n, "jobs": jobs, "warm": warm, "wall": wall, "cpu": cpu, "ok": int(ok.sum()),
            "success": float(ok.mean()), "rate": 60.0 * n / wall, "core_s": jobs * wall / n,
            "mean_solve": float(np.mean(st)), "median_solve": float(np.median(st)), "max_solve": float(np.max(st)),
            "J_mean": float(np.nanmean(J[ok])) if ok.any() else float("nan"), "methods": methods,
            "load_before": load0, "load_after": load()}


def _cpu_since(c0) -> float:
    c1 = os.times()
    return (c1.user - c0.user) + (c1.system - c0.system) + (c1.children_user - c0.children_user) + \
        (c1.children_system - c0.children_system)


def parse_variant(v: str) -> tuple[str, dict]:
    """"MODE" or "MODE:key=value,key=value" (GenerateOptions fields, e.g. guarded:warm_guard=0.05)."""
    mode, _, rest = v.partition(":")
    kw = {}
    for item in filter(None, rest.split(",")):
        k, _, val = item.partition("=")
        kw[k] = float(val) if k in ("warm_guard", "guess_guard") else int(val)
    return mode, kw


def _guess_source(name: str, prob, kw: dict):
    """The shipped policy's closed loops for a ``guess=1`` variant (the option removed from kw)."""
    if not kw.pop("guess", 0):
        return None
    path = os.path.join(ROOT, POLICIES[name])
    return PolicyGuesses(Policy.load(path, problem=prob), label=POLICIES[name])


def run_variant(name: str, n: int, seed: int, variant: str, jobs: int = 1, restarts: int = 0) -> dict:
    """One ``generate`` run of a warm-start variant into a fresh file: CPU of all processes, and
    the rows' cost, status, defect, iterations and method (each (n,), in request order)."""
    s = SETTINGS[name]
    prob = get_problem(s["problem"], domain=s["domain"], T=s["T"])
    mode, kw = parse_variant(variant)
    guesses = _guess_source(name, prob, kw)
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "bench.h5")
        load0, c0, t = load(), os.times(), time.perf_counter()
        generate(prob, n=n, seed=seed, out=out, jobs=jobs, warm=mode, quiet=True,
                 options=SolverOptions(restarts=restarts), guesses=guesses, **kw)
        wall = time.perf_counter() - t
        if jobs > 1:  # stop the loky workers so that their CPU time is accounted (RUSAGE_CHILDREN)
            shutdown_workers()
        cpu = _cpu_since(c0)
        with h5py.File(out) as f:
            codes = json.loads(f.attrs["method_codes"])
            idx = np.argsort(f["index"][()])
            rows = {k: f[k][()][idx] for k in ("J", "status", "defect", "iterations", "method", "solve_time")}
            defect_tol = json.loads(f.attrs["solver"])["defect_tol"]
    meth = rows["method"]
    return {"setting": name, "variant": variant, "n": n, "jobs": jobs, "cpu": cpu, "wall": wall, **rows,
            "methods": {codes[str(c)]: int((meth == c).sum()) for c in np.unique(meth)}, "defect_tol": defect_tol,
            "load": f"{load0} -> {load()}"}


def cost_split(name: str, n: int, seed: int) -> dict:
    """CPU-s per trajectory of the default cold solve without verification, of the verification
    (:func:`factory.solver.collocation.verify`) and of resampling onto the output grid, on ``n`` states."""
    s = SETTINGS[name]
    prob = get_problem(s["problem"], domain=s["domain"], T=s["T"])
    xs = prob.sample_x0(n, seed + 1)
    opts = SolverOptions(verify=False)
    solve(prob, xs[0], options=opts)  # build the NLP
    ts = tv = tr = 0.0
    for x in xs:
        c = time.process_time()
        sol = solve(prob, x, options=opts)
        ts += time.process_time() - c
        c = time.process_time()
        verify(prob, sol)
        tv += time.process_time() - c
        c = time.process_time()
        sol.resample(101)
        tr += time.process_time() - c
    return {"solve": ts / n, "verify": tv / n, "resample": tr / n}


def neighbour_distance(name: str, n: int, seed: int) -> float:
    """Median distance (domain box scaled to [0, 1]^n) between consecutive states of the chain."""
    s = SETTINGS[name]
    prob = get_problem(s["problem"], domain=s["domain"], T=s["T"])
    lb, sc = domain_scale(prob)
    z = (prob.sample_x0(n, seed) - lb) / sc
    zo = z[chain_order(z)]
    return float(np.median(np.linalg.norm(np.diff(zo, axis=0), axis=1)))


def compare(name: str, n: int, seed: int, variants: list[str], jobs: int, ref_jobs: int) -> dict:
    """The variants side by side (the first is the reference default) and the best of (cold,
    every warm variant, a run with 4 restarts) per state; quality figures against both."""
    run_variant(name, 3, seed + 7, "guarded")  # build the NLP and its solvers here first: no variant pays for it
    for v in variants:
        if "guess=1" in v:  # and the policy's first calls (torch's lazy set-up)
            run_variant(name, 3, seed + 7, v)
    runs = [run_variant(name, n, seed, v, jobs) for v in variants]
    for r in runs:
        print(f"{name:15s} n={n} {r['variant']:28s} cpu-s/traj {r['cpu'] / n:.4f}  wall {r['wall']:.1f} s  "
              f"ok {int((r['status'] == 0).sum())}/{n}  it/traj {r['iterations'].mean():.2f}  {r['methods']}",
              flush=True)
    ref = run_variant(name, n, seed, "off", ref_jobs, restarts=4)
    print(f"{name:15s} reference (4 restarts) cpu-s/traj {ref['cpu'] / n:.4f}", flush=True)

    def J_of(r):
        return np.where(r["status"] == 0, r["J"], np.inf)

    best = np.minimum.reduce([J_of(r) for r in runs] + [J_of(ref)])
    base = J_of(runs[0])
    out = []
    for r in runs:
        J = J_of(r)
        rel_best = (J - best) / np.abs(best)
        rel_base = (J - base) / np.abs(base)
        ok = r["status"] == 0
        out.append({**r, "ok": int(ok.sum()), "verified": int((ok & (r["defect"] <= r["defect_tol"])).sum()),
                    "at_best": float(np.mean(rel_best <= 1e-6)), "worse_1e4": int(np.sum(rel_base > 1e-4)),
                    "max_excess": float(np.max(rel_base)), "better": int(np.sum(rel_base < -1e-6))})
    return {"runs": out, "ref_cpu": ref["cpu"] / n, "ref_at_best": float(np.mean((J_of(ref) - best) / np.abs(best)
                                                                               <= 1e-6))}


def _scaling_lines(rows: list[dict]) -> list[str]:
    lines = [
        "| setting | n | jobs | warm | wall [s] | traj/min | success | speed-up vs 1 job | efficiency | "
        "core-s/traj | x paper per core | CPU-s/traj | CPU efficiency | mean / median / max solve [s] | mean J | "
        "methods | load |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        base = next((b for b in rows if b["setting"] == r["setting"] and b["warm"] == r["warm"] and b["jobs"] == 1),
                    None)
        sp = r["rate"] / base["rate"] if base else float("nan")
        eff = sp / r["jobs"] if base else float("nan")
        cpu_n = r["cpu"] / r["n"]
        cpu_eff = (base["cpu"] / base["n"]) / cpu_n if base else float("nan")
        lines.append(
            f"| {r['setting']} | {r['n']} | {r['jobs']} | {r['warm']} | {r['wall']:.1f} | "
            f"{r['rate']:.1f} | {100 * r['success']:.1f}% | {sp:.2f}x | {100 * eff:.0f}% | {r['core_s']:.3f} | "
            f"{PAPER_CORE_S / r['core_s']:.0f}x | {cpu_n:.3f} | {100 * cpu_eff:.0f}% | {r['mean_solve']:.3f} / "
            f"{r['median_solve']:.3f} / {r['max_solve']:.2f} | {r['J_mean']:.4g} | "
            f"{', '.join(f'{k} {v}' for k, v in r['methods'].items())} | {r['load_before']} -> {r['load_after']} |")
    return lines


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--settings", nargs="+", default=["quad-large-T16", "satellite"], choices=list(SETTINGS))
    ap.add_argument("--n", type=int, default=300, help="states per setting")
    ap.add_argument("--n-quad", type=int, default=None, help="states of the quadrotor settings (default --n)")
    ap.add_argument("--variants", nargs="+", default=["fallback", "first", "guarded"],
                    help="warm modes compared, MODE or MODE:option=value,...; the first is the reference default")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes of each compared run")
    ap.add_argument("--ref-jobs", type=int, default=2, help="worker processes of the 4-restart reference run")
    ap.add_argument("--split-n", type=int, default=30, help="states of the solve / verify / resample split")
    ap.add_argument("--scaling-jobs", type=int, nargs="*", default=[],
                    help="also the old scaling table (wall time, speed-up) of every variant at these job counts")
    ap.add_argument("--repeat", type=int, default=1, help="scaling table: runs per setting, the fastest reported")
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "factory_throughput.md"))
    args = ap.parse_args(argv)
    t_begin = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    lines = [
        "# Factory throughput (`ocfactory generate`): warm-start modes at equal quality",
        "",
        f"Command: `python -m benchmarks.factory_throughput {' '.join(argv or sys.argv[1:])}`".rstrip(),
        "",
        f"Machine: the shared 2-core machine, under load from other processes ({platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} logical CPUs, Python {platform.python_version()}); run {t_begin}. Because the machine is "
        "shared, costs are CPU time (user + system of the main process and its workers), not wall time.",
        "",
        "| setting | n | warm | CPU-s/traj | traj per core-min | vs first row | IPOPT it/traj | ok | verified | "
        "J at best (1e-6) | worse than first row by > 1e-4 | max excess vs first row | lower than first row | "
        "methods | load |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    notes, splits = [], []
    for name in args.settings:
        n = args.n_quad if (args.n_quad and name.startswith("quad")) else args.n
        res = compare(name, n, args.seed, args.variants, args.jobs, args.ref_jobs)
        c0 = res["runs"][0]["cpu"] / n
        for r in res["runs"]:
            c = r["cpu"] / n
            lines.append(
                f"| {name} | {n} | {r['variant']} | {c:.4f} | {60.0 / c:.0f} | {c0 / c:.2f}x | "
                f"{r['iterations'].mean():.2f} | {r['ok']}/{n} | {r['verified']}/{n} | {100 * r['at_best']:.1f}% | "
                f"{r['worse_1e4']} | {100 * r['max_excess']:+.3f}% | {r['better']} | "
                f"{', '.join(f'{k} {v}' for k, v in r['methods'].items())} | {r['load']} |")
        notes.append(f"{name}: the 4-restart reference run cost {res['ref_cpu']:.3f} CPU-s/traj and is itself at the "
                     f"best on {100 * res['ref_at_best']:.1f}% of the states; median distance between consecutive "
                     f"states of the chain (box scaled to [0, 1]^n): {neighbour_distance(name, n, args.seed):.3f}.")
        sp = cost_split(name, args.split_n, args.seed)
        tot = res["runs"][0]["cpu"] / n
        rest = tot - sp["solve"] - sp["verify"] - sp["resample"]
        splits.append(f"| {name} | {sp['solve']:.4f} | {sp['verify']:.4f} ({100 * sp['verify'] / tot:.1f}%) | "
                      f"{sp['resample']:.4f} | {tot:.4f} | {rest:+.4f} |")
    lines += ["", "'J at best': share of the states whose cost is within 1e-6 (relative) of the best of every run "
              "of the table and a run with 4 restarts (warm off) on the same states. 'worse than first row': "
              "states whose cost exceeds the first row's (today's default) by more than 1e-4 relative. "
              "'vs first row': CPU-s/traj of the first row / of this row. Quality figures count failed rows as "
              "infinitely expensive.", ""] + [f"- {x}" for x in notes]
    lines += ["", "## Where a row's CPU goes (default cold solve)", "",
              f"Separate solves of {args.split_n} other states in this process: the NLP solve without "
              "verification, the verification (every interval integrated by CVODES), resampling onto 101 "
              "points; 'total' is the first row's CPU-s/traj above and 'rest' that minus the three (planning, "
              "writer, commits, the strategy's other stages such as refinement; approximate: other states).", "",
              "| setting | solve [CPU-s] | verify [CPU-s] (of total) | resample [CPU-s] | total [CPU-s/traj] | "
              "rest [CPU-s/traj] |", "| --- | --- | --- | --- | --- | --- |"] + splits
    if args.scaling_jobs:
        rows = []
        for name in args.settings:
            n = args.n_quad if (args.n_quad and name.startswith("quad")) else args.n
            for warm in args.variants:
                for jobs in args.scaling_jobs:
                    runs = [run_one(name, n, jobs, warm, args.seed) for _ in range(args.repeat)]
                    r = min(runs, key=lambda q: q["wall"])
                    rows.append(r)
        lines += ["", "## Scaling with worker processes (wall time: noisy on a shared machine)", ""] + \
            _scaling_lines(rows) + ["", f"Paper: {PAPER_CORE_S:.1f} core-seconds per quadrotor trajectory (1000 in "
                                    "12.8 min on 24 processes); 'x paper per core' = that / jobs x wall / n."]
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
