"""What ``oclearn pretrain`` gives at its defaults (the best recipe) against ``--recipe paper``.

    python -m benchmarks.default_recipe --out benchmarks/results/default_recipe.md

The design card's commands on the satellite, as a new user runs them: ``--n`` trajectories from
``ocfactory generate --gains`` (seed 0), then ``oclearn pretrain`` with no option but the files
(the default recipe, and ``--recipe paper`` beside it, and more ``--seeds`` of each), judged by
``oclearn evaluate`` on ``--n-test`` fresh states (seed ``--test-seed``, solved with 4 restarts,
so that the references are the best optima the factory finds; states whose reference did not
converge are reported unscored by evaluate and counted here).  CPU: the user + system seconds
of the pretrain command (its own process; it runs one torch thread).  Every run folder under
``--run-dir`` is reused: the files resume, a policy recorded in its ``pretrain_runs.json`` is
kept (delete it to redo).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

from benchmarks.report import ROOT, emit, load, machine


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run(cmd: list[str]) -> tuple[float, str]:
    """Run ``cmd`` from the repository root; (CPU seconds, its stdout); SystemExit on failure."""
    before = _cpu()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if p.returncode != 0:
        sys.exit(f"failed ({p.returncode}): {' '.join(cmd)}\n{p.stdout[-2000:]}{p.stderr[-2000:]}")
    return _cpu() - before, p.stdout


def stats(report: str, label: str) -> dict:
    with open(report) as f:
        rep = json.load(f)
    for r in rep["results"]:
        if r["controller"] == label and r["sigma"] == 0:
            return {**r["stats"], "unscored": rep["meta"].get("dropped", "-")}
    raise KeyError(label)


def _train_seconds(curve: str) -> float:
    """The training's own seconds: the last row of the learning curve's ``seconds`` column."""
    with open(curve) as f:
        last = f.read().strip().splitlines()
    head = last[0].split(",")
    return float(last[-1].split(",")[head.index("seconds")])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100, help="training trajectories")
    ap.add_argument("--n-test", type=int, default=100, help="fresh test states")
    ap.add_argument("--test-seed", type=int, default=2026)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds of each recipe")
    ap.add_argument("--also", nargs="*", default=[], help="more pretrain rows, each a string of options "
                    "(e.g. '--epochs 300'), run like the default one")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--run-dir", default=os.path.join("benchmarks", "runs", "default_recipe"))
    ap.add_argument("--out", default=None, help="Markdown report")
    a = ap.parse_args()
    rd = a.run_dir
    os.makedirs(os.path.join(ROOT, rd), exist_ok=True)
    train, test = os.path.join(rd, "train.h5"), os.path.join(rd, "test.h5")
    load_before = load()
    t0 = time.time()
    cmds = [["ocfactory", "-q", "generate", "-p", "sat", "--n", str(a.n), "--seed", "0", "--gains", "--jobs",
             str(a.jobs), "--out", train],
            ["ocfactory", "-q", "generate", "-p", "sat", "--n", str(a.n_test), "--seed", str(a.test_seed),
             "--restarts", "4", "--jobs", str(a.jobs), "--out", test]]
    for cmd in cmds:
        run(cmd)  # resumes (nothing to do) when the file is complete
    rows, lines = [], {}
    book = os.path.join(ROOT, rd, "pretrain_runs.json")  # policy -> its command's CPU and recipe line
    done = json.load(open(book)) if os.path.exists(book) else {}
    variants = {"best": [], "paper": ["--recipe", "paper"], **{f"best {v}": v.split() for v in a.also}}
    for recipe, extra in variants.items():
        for seed in a.seeds:
            pol = os.path.join(rd, recipe.replace(" ", "").replace("-", "_") + f"_seed{seed}.pt")
            cmd = ["oclearn", "pretrain", "--data", train, "--seed", str(seed), "--no-progress", "--out", pol, *extra]
            if pol not in done or not os.path.exists(os.path.join(ROOT, pol)):
                cpu, out = run(cmd)
                done[pol] = {"cpu": cpu, "line": next((ln for ln in out.splitlines() if ln.startswith("recipe ")), "?")}
                with open(book, "w") as f:
                    json.dump(done, f, indent=1)
            lines[recipe] = done[pol]["line"]
            rows.append({"recipe": recipe, "seed": seed, "policy": pol, "cpu": done[pol]["cpu"], "cmd": " ".join(cmd),
                         "train_s": _train_seconds(os.path.join(ROOT, pol[:-3] + ".csv"))})
    ev = ["oclearn", "-q", "evaluate", "--data", test, "--out", os.path.join(rd, "report")]
    for r in rows:
        ev += ["--policy", r["policy"], "--label", f"{r['recipe']} seed {r['seed']}"]
    run(ev)
    rep = os.path.join(ROOT, rd, "report", "report.json")
    for r in rows:
        r.update(stats(rep, f"{r['recipe']} seed {r['seed']}"))
    with open(rep) as f:
        meta = json.load(f)
    L = ["# `oclearn pretrain` at its defaults against the paper's recipe", "",
         f"Made by `python -m benchmarks.default_recipe {' '.join(sys.argv[1:])}` on {machine(load_before)}, "
         f"{time.strftime('%Y-%m-%d')}, {time.time() - t0:.0f} s wall. Satellite, {a.n} training trajectories "
         f"(`{' '.join(cmds[0])}`); test: {a.n_test} fresh states (`{' '.join(cmds[1])}`), cost ratio J / J* "
         f"by `oclearn evaluate` (noise-free). Training: the learning curve's last `seconds` (the epochs "
         f"alone, one torch thread); command CPU: the pretrain command's user + system seconds (start-up, "
         f"data, the LQR gain table and the epochs; recorded when it ran, so a rerun reuses its policies).", "",
         "What the command said:", "", *[f"- `{k}`: {v}" for k, v in lines.items()], "",
         "| recipe | seed | mean | median | max | test states unscored (reference not converged) | training [s] | "
         "pretrain command CPU [s] |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        L.append(f"| {r['recipe']} | {r['seed']} | {r['mean']:.5f} | {r['median']:.5f} | {r['max']:.5f} | "
                 f"{r.get('unscored', '-')} | {r['train_s']:.1f} | {r['cpu']:.1f} |")
    L += ["", f"Evaluation settings: {json.dumps(meta.get('config', {}), sort_keys=True)[:400]}", "",
          "Commands:", "", *[f"- `{r['cmd']}`" for r in rows], f"- `{' '.join(ev)}`", ""]
    emit("\n".join(L), a.out)


if __name__ == "__main__":
    main()
