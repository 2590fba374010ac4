"""Throughput of ``ocfactory generate``: trajectories per minute, success, scaling (not a test).

    .venv/bin/python benchmarks/factory_throughput.py                 # 100 quad large T=16 + 100 satellite
    .venv/bin/python benchmarks/factory_throughput.py --n 30 --jobs 1 2 --warm both

Each setting runs ``factory.generate.generate`` into a fresh temporary file (the wall time
includes starting the worker processes and building the NLP in each; nothing is cached between
settings).  Writes a markdown table to benchmarks/results/factory_throughput.md (``--out``).

Paper reference: 1000 quadrotor trajectories in 12.8 min on 24 processes, i.e. about
24 * 12.8 * 60 / 1000 = 18.4 core-seconds per trajectory.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

PAPER_CORE_S = 24 * 12.8 * 60 / 1000  # core-seconds per quadrotor trajectory in the paper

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
    import h5py

    from factory.generate import generate
    from factory.problems import get_problem

    s = SETTINGS[name]
    prob = get_problem(s["problem"], domain=s["domain"], T=s["T"])
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "bench.h5")
        load0 = load()
        c0 = os.times()
        t = time.perf_counter()
        generate(prob, n=n, seed=seed, out=out, jobs=jobs, warm=warm, quiet=True)
        wall = time.perf_counter() - t
        if jobs > 1:  # stop the loky workers so that their CPU time is accounted (RUSAGE_CHILDREN)
            from joblib.externals.loky import get_reusable_executor

            get_reusable_executor().shutdown(wait=True)
        c1 = os.times()
        cpu = (c1.user - c0.user) + (c1.system - c0.system) + (c1.children_user - c0.children_user) + \
            (c1.children_system - c0.children_system)
        with h5py.File(out) as f:
            status, st, meth = f["status"][()], f["solve_time"][()], f["method"][()]
            import json

            codes = json.loads(f.attrs["method_codes"])
            J = f["J"][()]
    methods = {codes[str(c)]: int((meth == c).sum()) for c in np.unique(meth)}
    ok = status == 0
    return {"setting": name, "n": n, "jobs": jobs, "warm": warm, "wall": wall, "cpu": cpu, "ok": int(ok.sum()),
            "success": float(ok.mean()), "rate": 60.0 * n / wall, "core_s": jobs * wall / n,
            "mean_solve": float(np.mean(st)), "median_solve": float(np.median(st)), "max_solve": float(np.max(st)),
            "J_mean": float(np.nanmean(J[ok])) if ok.any() else float("nan"), "methods": methods,
            "load_before": load0, "load_after": load()}


def warm_study(name: str, n: int, seed: int, modes=("fallback", "first", "best"), chunk: int = 10) -> list[dict]:
    """Warm-start modes compared in one process, chunk by chunk in alternating order (so that
    the load of other users hits all modes alike): CPU time and IPOPT iterations per
    trajectory, successes, and how often the cost differs from the cold ("fallback") one."""
    import json
    from dataclasses import asdict

    from factory import SolverOptions
    from factory.generate import ChunkSpec, chain_order, domain_scale, solve_chunk
    from factory.problems import get_problem

    s = SETTINGS[name]
    prob = get_problem(s["problem"], domain=s["domain"], T=s["T"])
    xs = prob.sample_x0(n, seed)
    lb, sc = domain_scale(prob)
    order = chain_order((xs - lb) / sc)

    def spec(mode):
        return ChunkSpec(problem=json.dumps(prob.describe(), sort_keys=True), options=asdict(SolverOptions()),
                         points=101, warm=mode, warm_radius=1.0, warm_max_iter=60)

    for mode in modes:  # build every NLP first
        solve_chunk(spec(mode), [(int(i), xs[i], 0.0) for i in order[:4]])
    acc = {m: {"cpu": 0.0, "it": 0, "ok": 0, "J": {}} for m in modes}
    for k, st in enumerate(range(0, n, chunk)):
        for mode in (modes if k % 2 == 0 else modes[::-1]):
            c = time.process_time()
            rows = solve_chunk(spec(mode), [(int(i), xs[i], 0.0) for i in order[st:st + chunk]])
            a = acc[mode]
            a["cpu"] += time.process_time() - c
            a["it"] += sum(r["iterations"] for r in rows)
            a["ok"] += sum(r["status"] == "ok" for r in rows)
            a["J"].update({r["index"]: r.get("J", np.nan) for r in rows})
    ref = np.array([acc[modes[0]]["J"][i] for i in range(n)])
    out = []
    for mode in modes:
        J = np.array([acc[mode]["J"][i] for i in range(n)])
        rel = (J - ref) / ref
        out.append({"setting": name, "n": n, "mode": mode, "cpu": acc[mode]["cpu"] / n, "it": acc[mode]["it"] / n,
                    "ok": acc[mode]["ok"], "lower": int(np.sum(rel < -1e-6)), "higher": int(np.sum(rel > 1e-6)),
                    "worst": float(np.nanmax(rel)) if np.isfinite(rel).any() else float("nan"),
                    "mean_J": float(np.nanmean(J))})
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--settings", nargs="+", default=["quad-large-T16", "satellite"], choices=list(SETTINGS))
    ap.add_argument("--jobs", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--warm", nargs="+", choices=["fallback", "first", "off"], default=["fallback"])
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--repeat", type=int, default=1, help="runs per setting; the fastest is reported")
    ap.add_argument("--warm-study", nargs="*", default=[], choices=list(SETTINGS),
                    help="also compare the warm-start modes on these settings (interleaved, CPU time)")
    ap.add_argument("--warm-study-n", type=int, default=100)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "factory_throughput.md"))
    args = ap.parse_args(argv)
    warms = args.warm
    rows = []
    for name in args.settings:
        for warm in warms:
            for jobs in args.jobs:
                runs = [run_one(name, args.n, jobs, warm, args.seed) for _ in range(args.repeat)]
                r = min(runs, key=lambda q: q["wall"])
                r["walls"] = [q["wall"] for q in runs]
                rows.append(r)
                print(f"{name:15s} n={r['n']} jobs={jobs} warm={warm:8s} wall {r['wall']:6.1f} s  "
                      f"{r['rate']:7.1f} traj/min  ok {r['ok']}/{r['n']}  mean solve {r['mean_solve']:.3f} s  "
                      f"core-s/traj {r['core_s']:.3f}  cpu-s/traj {r['cpu'] / r['n']:.3f}  walls {r['walls']}  load {r['load_before']} -> {r['load_after']}  "
                      f"{r['methods']}", flush=True)
    lines = [
        "# Factory throughput (`ocfactory generate`)",
        "",
        f"Command: `.venv/bin/python benchmarks/factory_throughput.py {' '.join(argv or sys.argv[1:])}`".rstrip(),
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} logical CPUs, "
        f"Python {platform.python_version()}; run {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}. "
        "Wall time includes starting the workers and building the NLP in each. Load average "
        "(1, 5, 15 min) before -> after each run is shown: the machine is shared, so numbers are noisy.",
        "",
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
        paper = PAPER_CORE_S / r["core_s"]
        cpu_n = r["cpu"] / r["n"]
        cpu_eff = (base["cpu"] / base["n"]) / cpu_n if base else float("nan")
        lines.append(
            f"| {r['setting']} | {r['n']} | {r['jobs']} | {r['warm']} | {r['wall']:.1f} | "
            f"{r['rate']:.1f} | {100 * r['success']:.1f}% | {sp:.2f}x | {100 * eff:.0f}% | {r['core_s']:.3f} | "
            f"{paper:.0f}x | {cpu_n:.3f} | {100 * cpu_eff:.0f}% | {r['mean_solve']:.3f} / {r['median_solve']:.3f} / {r['max_solve']:.2f} | "
            f"{r['J_mean']:.4g} | {', '.join(f'{k} {v}' for k, v in r['methods'].items())} | "
            f"{r['load_before']} -> {r['load_after']} |")
    lines += ["", f"Paper: {PAPER_CORE_S:.1f} core-seconds per quadrotor trajectory (1000 in 12.8 min on 24 "
              "processes); 'x paper per core' = that / our core-seconds per trajectory (jobs x wall / n).",
              "CPU-s/traj: user + system CPU time of the main process and its workers per trajectory; "
              "'CPU efficiency' = CPU-s/traj at 1 job / at this many jobs: the parallel overhead (worker start, "
              "NLP built in each worker, transfers) without the effect of cores taken by other users.",
              f"Runs per setting: {args.repeat} (the fastest wall time is reported; all walls: "
              + "; ".join(f"{r['setting']} j{r['jobs']} {r['warm']}: {', '.join(f'{w:.1f}' for w in r['walls'])}"
                          for r in rows) + ")."]
    if args.warm_study:
        lines += ["", "## Warm-start modes (one process, chunks of 10 chained states, modes interleaved)", "",
                  "| setting | n | warm | CPU-s/traj | IPOPT it/traj | ok | J lower / higher than cold | "
                  "worst J vs cold | mean J |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for name in args.warm_study:
            for r in warm_study(name, args.warm_study_n, args.seed):
                print(f"warm study {name:15s} {r['mode']:8s} cpu/traj {r['cpu']:.4f} it/traj {r['it']:.2f} "
                      f"ok {r['ok']}/{r['n']} lower {r['lower']} higher {r['higher']} worst {r['worst']:+.3%}",
                      flush=True)
                lines.append(f"| {name} | {r['n']} | {r['mode']} | {r['cpu']:.4f} | {r['it']:.2f} | {r['ok']}/{r['n']} | "
                             f"{r['lower']} / {r['higher']} | {100 * r['worst']:+.2f}% | {r['mean_J']:.4g} |")
        lines += ["", "'J lower / higher than cold': trajectories whose optimal cost differs by more than 1e-6 "
                  "(relative) from the cold-started one: a different local minimum."]
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
