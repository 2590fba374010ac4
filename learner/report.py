"""Evaluation reports: Markdown and JSON tables, per-state CSV, CDF and trajectory plots."""
from __future__ import annotations

import csv
import json
import math
import os

import numpy as np

COLUMNS = ("mean", "std", "max", "min", "median", "p90")


def _fmt(v) -> str:
    if isinstance(v, float) and not math.isfinite(v):
        return "inf"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def markdown_table(results: list[dict]) -> str:
    head = "| controller | sigma | " + " | ".join(COLUMNS) + " | blown up | states | seconds |"
    sep = "|" + "---|" * (len(COLUMNS) + 5)
    rows = [head, sep]
    for r in results:
        st = r["stats"]
        rows.append(f"| {r['controller']} | {r['sigma']:g} | " + " | ".join(_fmt(st[c]) for c in COLUMNS)
                    + f" | {st['n_inf']} | {st['n']} | {r['seconds']:.1f} |")
    return "\n".join(rows)


def write_report(out_dir: str, evaluation: dict, x0: np.ndarray, J_ref: np.ndarray, meta: dict,
                 trajectories: dict | None = None) -> dict:
    """Write report.md, report.json, costs.csv, cdf_sigma*.png (and trajectories.png).

    Returns {name: path} of the files written."""
    os.makedirs(out_dir, exist_ok=True)
    results = evaluation["results"]
    paths = {}
    table = markdown_table(results)
    md = [f"# Closed-loop evaluation: {meta.get('problem', '')}", "",
          f"Cost ratio J(closed loop) / J*(open-loop optimum) on {len(x0)} initial states "
          f"({meta.get('dropped', 0)} reference solutions dropped: not converged).", "",
          f"Integrator: scipy solve_ivp DOP853, rtol={evaluation['config']['rtol']:g}, "
          f"atol={evaluation['config']['atol']:g} (one adaptive step size for the whole batch); with noise, "
          f"noise held at {evaluation['config']['noise_rate']:g} Hz and classical RK4 with "
          f"{evaluation['config']['noise_substeps']} steps per hold interval; noise seed "
          f"{evaluation['config']['seed']}.", "", table, ""]
    if meta.get("command"):
        md += [f"Made by: `{meta['command']}`", ""]
    paths["markdown"] = os.path.join(out_dir, "report.md")
    with open(paths["markdown"], "w") as f:
        f.write("\n".join(md))
    paths["json"] = os.path.join(out_dir, "report.json")
    with open(paths["json"], "w") as f:
        json.dump({"meta": meta, "config": evaluation["config"],
                   "results": [{k: v for k, v in r.items() if k not in ("J", "ratio")} for r in results]},
                  f, indent=2, default=lambda v: None if isinstance(v, float) and not math.isfinite(v) else v)
    paths["csv"] = os.path.join(out_dir, "costs.csv")
    with open(paths["csv"], "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["state", *[f"x0_{i}" for i in range(x0.shape[1])], "J_ref", "controller", "sigma", "J", "ratio"])
        for r in results:
            for i in range(len(x0)):
                w.writerow([i, *x0[i], J_ref[i], r["controller"], r["sigma"], r["J"][i], r["ratio"][i]])
    paths.update(plot_cdfs(out_dir, results))
    if trajectories:
        paths["trajectories"] = plot_trajectories(os.path.join(out_dir, "trajectories.png"), **trajectories)
    return paths


def plot_cdfs(out_dir: str, results: list[dict]) -> dict:
    """One CDF plot of the cost ratio per noise level.

    The x axis is the excess ratio J / J* - 1 on a log scale (the paper plots J / J* on a log
    axis, which crowds near-optimal controllers at 1 once a baseline is 100x off); values
    below 1e-6, including ratios below 1 (a reference that is not the global optimum), are
    drawn at 1e-6."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = {}
    for s in sorted({r["sigma"] for r in results}):
        fig, ax = plt.subplots(figsize=(6, 4))
        for r in results:
            if r["sigma"] != s:
                continue
            ratio = np.sort(np.asarray(r["ratio"], float))
            fin = ratio[np.isfinite(ratio)]
            if fin.size:
                ax.step(np.maximum(fin - 1.0, 1e-6), np.arange(1, fin.size + 1) / ratio.size, where="post",
                        label=r["controller"])
        ax.set_xscale("log")
        ax.set_xlabel("excess cost ratio J / J* - 1")
        ax.set_ylabel("fraction of initial states")
        ax.set_title(f"CDF of the cost ratio, sigma = {s:g}")
        ax.grid(alpha=0.3, which="both")
        ax.legend()
        fig.tight_layout()
        p = os.path.join(out_dir, f"cdf_sigma{s:g}.png")
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths[f"cdf_{s:g}"] = p
    return paths


def plot_trajectories(path: str, problem, t: np.ndarray, curves: dict) -> str:
    """curves: controller name -> (S, K, n) states of a few initial states."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    S = next(iter(curves.values())).shape[0]
    fig, axes = plt.subplots(S, 1, figsize=(8, 2.6 * S), sharex=True, squeeze=False)
    for s in range(S):
        ax = axes[s, 0]
        for ci, (name, X) in enumerate(curves.items()):
            style = ["-", "--", ":", "-."][ci % 4]
            norm = np.linalg.norm(X[s], axis=1)
            ax.plot(t, norm, style, label=name)
        ax.set_ylabel(f"|x(t)|, state {s}")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
