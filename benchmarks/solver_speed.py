"""Speed and accuracy of the collocation solver against the indirect BVP baseline (the paper's method).

For n random initial states of each setting (satellite T=20, quadrotor small T=16, quadrotor large
T=16) this measures, on the SAME states:
  * collocation (``factory.solve``, cold, default options, after one warm-up solve so that the
    once-per-process NLP build is excluded; the build time is reported separately);
  * the indirect PMP/solve_bvp baseline with space-marching (``factory.solver.indirect.solve_indirect``,
    per-state wall-clock cap ``--bvp-timeout``, a timeout counts as a failure);
  * median / p90 wall time per solve, success rates, ratio of medians, cost agreement;
  * collocation warm-started from the neighbouring solution vs cold on a state perturbed by
    ``--perturb`` (fraction of the domain width, default 2%);
  * the convergence of J in N (default N vs 2N) on ``--conv-states`` states per setting.

Usage:  python -m benchmarks.solver_speed --n 50 --seed 0
Writes a Markdown report to --out and prints it.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

import factory
from factory.problems import get_problem
from factory.solver import collocation as col
from factory.solver.indirect import pmp_functions, solve_indirect

SETTINGS = {
    "sat": ("satellite T=20", lambda: get_problem("sat", T=20.0)),
    "quad-small": ("quadrotor small T=16", lambda: get_problem("quad", domain="small", T=16.0)),
    "quad-large": ("quadrotor large T=16", lambda: get_problem("quad", domain="large", T=16.0)),
}
REL = 1e-4  # cost-agreement threshold (relative)


def _q(a, p):
    a = np.asarray(a, float)
    return float(np.percentile(a, p)) if a.size else float("nan")


def _build_time(prob) -> float:
    """Wall time of building the collocation NLP and its solvers (done once per process)."""
    opts = col.SolverOptions()
    t = time.perf_counter()
    tr = col.transcription(prob, *col.grid_of(prob, opts))
    tr.solver("cold", opts), tr.solver("warm", opts), tr.sim_chain(opts.verify_rtol)
    return time.perf_counter() - t


def run_setting(key: str, n: int, seed: int, bvp_timeout: float, perturb: float, conv_states: int, log):
    label, make = SETTINGS[key]
    prob = make()
    rng = np.random.default_rng(seed)
    X = prob.sample_x0(n, rng)
    width = prob.x0_ub - prob.x0_lb
    Xp = X + perturb * width * rng.uniform(-1, 1, size=X.shape)

    build = _build_time(prob)
    t = time.perf_counter()
    pmp_functions(prob)
    bvp_build = time.perf_counter() - t
    warm_x = prob.sample_x0(1, rng)[0]
    factory.solve(prob, warm_x)  # warm-up: first IPOPT call, CVODES, allocations
    solve_indirect(prob, 0.1 * warm_x, time_limit=bvp_timeout)

    def cpu(fn, *a, **k):  # (result, process CPU seconds): robust to the load of a shared machine
        c = time.process_time()
        r = fn(*a, **k)
        return r, time.process_time() - c

    rows = []
    for i, (x0, xp) in enumerate(zip(X, Xp)):
        d, d_cpu = cpu(factory.solve, prob, x0)
        b, b_cpu = cpu(solve_indirect, prob, x0, time_limit=bvp_timeout)
        c = factory.solve(prob, xp)  # cold on the neighbour
        w = factory.solve(prob, xp, warm_start=d) if d.success else None
        rows.append(dict(d_cpu=d_cpu, b_cpu=b_cpu, d_t=d.solve_time, d_ok=d.success, d_J=d.J, b_t=b.solve_time, b_ok=b.success, b_J=b.J,
                         b_status=b.status, c_t=c.solve_time, c_ok=c.success,
                         w_t=np.nan if w is None else w.solve_time, w_ok=w is not None and w.success,
                         w_method="-" if w is None else w.method, c_it=c.iterations,
                         w_it=np.nan if w is None else w.iterations))
        log(f"  [{key} {i + 1}/{n}] colloc {d.solve_time:.3f}s {d.status}  bvp {b.solve_time:.2f}s {b.status}  "
            f"dJ={(d.J - b.J) / abs(b.J) if d.success and b.success else float('nan'):.1e}  "
            f"warm {rows[-1]['w_t']:.3f}s vs cold {c.solve_time:.3f}s")

    conv = []
    N0 = col.SolverOptions().intervals(prob)
    for x0 in X[:conv_states]:
        a, b2 = factory.solve(prob, x0), factory.solve(prob, x0, N=2 * N0)
        if np.isfinite(a.J) and b2.success:  # J at N even where N fails the verification
            conv.append((abs(a.J - b2.J) / abs(b2.J), a.success))
    return dict(key=key, label=label, n=n, rows=rows, build=build, bvp_build=bvp_build, N=N0, conv=conv)


def summarise(res) -> dict:
    r = res["rows"]
    g = lambda k: np.array([x[k] for x in r], dtype=float)  # noqa: E731
    d_ok, b_ok, w_ok, c_ok = (np.array([x[k] for x in r], bool) for k in ("d_ok", "b_ok", "w_ok", "c_ok"))
    d_t, b_t, c_t, w_t = g("d_t"), g("b_t"), g("c_t"), g("w_t")
    both = d_ok & b_ok
    rel = (g("d_J") - g("b_J")) / np.abs(g("b_J"))
    both_w = w_ok & c_ok
    d_cpu, b_cpu = g("d_cpu"), g("b_cpu")
    return dict(
        d_med=_q(d_t, 50), d_p90=_q(d_t, 90), d_ok=d_ok.mean(),
        b_med=_q(b_t, 50), b_p90=_q(b_t, 90), b_ok=b_ok.mean(),
        b_timeouts=sum(x["b_status"] == "failed:timeout" for x in r),
        ratio=_q(b_t, 50) / _q(d_t, 50),
        max_rel=float(np.max(np.abs(rel[both]))) if both.any() else float("nan"),
        d_worse=int(np.sum(rel[both] > REL)), b_worse=int(np.sum(rel[both] < -REL)),
        cold_med=_q(c_t[both_w], 50), warm_med=_q(w_t[both_w], 50),
        warm_ratio=_q(c_t[both_w], 50) / _q(w_t[both_w], 50),
        warm_ratio_per=_q(c_t[both_w] / w_t[both_w], 50), warm_ok=w_ok.sum(), warm_tried=d_ok.sum(),
        c_it=_q(g("c_it")[both_w], 50), w_it=_q(g("w_it")[both_w], 50),
        warm_direct=sum(x["w_method"] == "warm" for x in r),
        d_cpu=_q(d_cpu, 50), b_cpu=_q(b_cpu, 50), cpu_ratio=_q(b_cpu, 50) / _q(d_cpu, 50),
        d_cpu_both=_q(d_cpu[both], 50), b_cpu_both=_q(b_cpu[both], 50),
    )


def report(results, args) -> str:
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    lines = [
        "# Solver speed: collocation (CasADi + IPOPT) vs indirect BVP baseline (PMP + scipy solve_bvp)",
        "",
        f"Generated by `python -m benchmarks.solver_speed --n {args.n} --seed {args.seed} "
        f"--bvp-timeout {args.bvp_timeout} "
        f"--perturb {args.perturb}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores (shared: load average "
        f"{load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} at the end), one process, sequential solves.",
        "",
        "Collocation: `factory.solve` with default `SolverOptions` (Legendre degree 4, h = 0.5 s, IPOPT tol 1e-9, "
        "MUMPS, CVODES verification), cold start (linear state guess, u = u_d), NLP built once per process "
        "(build time below, excluded). Baseline: `factory.solver.indirect.solve_indirect` (CasADi-derived PMP "
        "system with analytic Jacobians, solve_bvp tol 1e-6, space-marching from the target with a secant "
        "predictor, march tol 1e-3 then a polish at 1e-6), timeouts count as failures. Times are wall "
        "seconds per trajectory.",
        "",
        "## Speed and cost agreement (same states)",
        "",
        "| setting | n | colloc median [s] | colloc p90 [s] | colloc success | BVP median [s] | BVP p90 [s] | "
        "BVP success (timeouts) | median ratio BVP/colloc | max rel. ΔJ (both ok) | colloc worse > 1e-4 | "
        "BVP worse > 1e-4 |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    S = {r["key"]: summarise(r) for r in results}
    for r in results:
        s = S[r["key"]]
        lines.append(f"| {r['label']} | {r['n']} | {s['d_med']:.3f} | {s['d_p90']:.3f} | {100 * s['d_ok']:.0f}% | "
                     f"{s['b_med']:.2f} | {s['b_p90']:.2f} | {100 * s['b_ok']:.0f}% ({s['b_timeouts']}) | "
                     f"{s['ratio']:.1f}x | {s['max_rel']:.1e} | {s['d_worse']} | {s['b_worse']} |")
    lines += ["", "Process CPU time per solve (less sensitive to the shared machine's load than wall time):", "",
              "| setting | colloc median CPU [s] | BVP median CPU [s] | ratio | same, states where both succeed |",
              "| --- | --- | --- | --- | --- |"]
    for r in results:
        s = S[r["key"]]
        lines.append(f"| {r['label']} | {s['d_cpu']:.3f} | {s['b_cpu']:.2f} | {s['cpu_ratio']:.1f}x | "
                     f"{s['b_cpu_both'] / s['d_cpu_both']:.1f}x |")
    lines += ["", f"## Warm start from a neighbour (state perturbed by {100 * args.perturb:g}% of the domain width)", "",
              "| setting | cold median [s] | warm median [s] | ratio of medians | median per-state ratio | "
              "warm success (of the states whose neighbour solved) | solved by the warm NLP alone | "
              "median IPOPT iterations cold / warm |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        s = S[r["key"]]
        lines.append(f"| {r['label']} | {s['cold_med']:.3f} | {s['warm_med']:.3f} | {s['warm_ratio']:.2f}x | "
                     f"{s['warm_ratio_per']:.2f}x | {s['warm_ok']}/{s['warm_tried']} | {s['warm_direct']}/{s['warm_tried']} | "
                     f"{s['c_it']:.0f} / {s['w_it']:.0f} |")
    lines += ["", "## Convergence of J in N and one-off build times", "",
              "| setting | N (default) | states | max rel. change of J, N -> 2N | of them failing verification at N | "
              "NLP build [s] | BVP functions build [s] |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        c = f"{max(c[0] for c in r['conv']):.1e} | {sum(not c[1] for c in r['conv'])}" if r["conv"] else "n/a | n/a"
        lines.append(f"| {r['label']} | {r['N']} | {len(r['conv'])} | {c} | {r['build']:.2f} | {r['bvp_build']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=50, help="initial states per setting")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="benchmarks/results/solver_speed.md")
    ap.add_argument("--settings", default="sat,quad-small,quad-large",
                    help=f"comma-separated subset of {','.join(SETTINGS)}")
    ap.add_argument("--bvp-timeout", type=float, default=60.0, help="per-state wall-clock cap of the BVP [s]")
    ap.add_argument("--perturb", type=float, default=0.02, help="warm-start neighbour distance (domain fraction)")
    ap.add_argument("--conv-states", type=int, default=8, help="states per setting for the N vs 2N check")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    keys = [k.strip() for k in args.settings.split(",") if k.strip()]
    bad = [k for k in keys if k not in SETTINGS]
    if bad or args.n < 1:
        ap.error(f"unknown settings {bad} (choose from {', '.join(SETTINGS)})" if bad else "--n must be >= 1")
    log = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    results = []
    for k in keys:
        t = time.perf_counter()
        results.append(run_setting(k, args.n, args.seed, args.bvp_timeout, args.perturb, args.conv_states, log))
        log(f"{k}: {time.perf_counter() - t:.0f} s")
    text = report(results, args)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
