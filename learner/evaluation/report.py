"""Evaluation reports: Markdown and JSON tables, per-state CSV, CDF and trajectory plots.

The plots are matplotlib Figures (:func:`cdf_figure`, :func:`trajectories_figure`, drawn into a
given Axes / Figure or a new pyplot one); :func:`plot_cdfs` and :func:`plot_trajectories` write
them as PNG files through Figures of their own (no pyplot, no GUI backend: headless).

Every file is written atomically (:func:`factory.common.files.atomic_write`): a reader sees the old
file or the new one, never a part, and a full disk is a one-line :class:`factory.common.files.DiskFull`.
"""
from __future__ import annotations

import csv
import io
import json
import math
import os

import numpy as np

from factory.common.files import atomic_write, check_output_dir, write_text

COLUMNS = ("mean", "std", "max", "min", "median", "p90")


def _fmt(v) -> str:
    if isinstance(v, float) and not math.isfinite(v):
        return "inf"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def markdown_table(results: list[dict]) -> str:
    """One row per (controller, sigma): ratio statistics, blown-up closed loops, states whose
    reference is not optimal (ratio below 1 - (1e-6 + defect)), for a problem with path
    constraints the largest violation and the count of violating loops, states, seconds."""
    constrained = any("max_violation" in r["stats"] for r in results)
    extra = " max violation | violating |" if constrained else ""
    head = ("| controller | sigma | " + " | ".join(COLUMNS)
            + " | blown up | ref. not optimal |" + extra + " states | seconds |")
    sep = "|" + "---|" * (len(COLUMNS) + 6 + (2 if constrained else 0))
    rows = [head, sep]
    for r in results:
        st = r["stats"]
        cells = (f" {_fmt(st['max_violation'])} | {st['n_violating']} |" if constrained else "")
        rows.append(f"| {r['controller']} | {r['sigma']:g} | " + " | ".join(_fmt(st[c]) for c in COLUMNS)
                    + f" | {st['n_inf']} | {st['n_ref_not_optimal']} |" + cells + f" {st['n']} | {r['seconds']:.1f} |")
    return "\n".join(rows)


def _not_optimal_lines(results: list[dict]) -> list[str]:
    bad = [r for r in results if r["stats"]["n_ref_not_optimal"]]
    if not bad:
        return []
    return ["**Reference not optimal**: a closed loop cost less than the reference optimum by more than "
            "1e-6 + the reference's verification defect on these states (a local minimum or an inexact "
            "solve; they are not a better controller):", ""] + [
        f"- {r['controller']}, sigma {r['sigma']:g}: {r['stats']['n_ref_not_optimal']} states, lowest ratio "
        f"{_fmt(float(np.min(r['ratio'])))}" for r in bad] + [""]


def write_report(out_dir: str, evaluation: dict, x0: np.ndarray, J_ref: np.ndarray, meta: dict,
                 trajectories: dict | None = None) -> dict:
    """Write report.md, report.json, costs.csv, cdf_sigma*.png (and trajectories.png).

    Returns {name: path} of the files written."""
    os.makedirs(check_output_dir(out_dir, "report folder"), exist_ok=True)
    results = evaluation["results"]
    paths = {}
    table = markdown_table(results)
    md = [f"# Closed-loop evaluation: {meta.get('problem', '')}", "",
          f"Cost ratio J(closed loop) / J*(open-loop optimum) on {len(x0)} initial states "
          f"({_unscored_line(meta, len(x0))}).", "",
          f"Integrator: scipy solve_ivp DOP853, rtol={evaluation['config']['rtol']:g}, "
          f"atol={evaluation['config']['atol']:g} (one adaptive step size for the whole batch); with noise, "
          f"noise held at {evaluation['config']['noise_rate']:g} Hz and classical RK4 with "
          f"{evaluation['config']['noise_substeps']} steps per hold interval; noise seed "
          f"{evaluation['config']['seed']}.", "", table, "", *_not_optimal_lines(results)]
    if meta.get("command"):
        md += [f"Made by: `{meta['command']}`", ""]
    paths["markdown"] = os.path.join(out_dir, "report.md")
    write_text(paths["markdown"], "\n".join(md), "report")
    paths["json"] = os.path.join(out_dir, "report.json")
    write_text(paths["json"], json.dumps(_finite_or_null({
        "meta": meta, "config": evaluation["config"],
        "results": [{k: v for k, v in r.items() if k not in ("J", "ratio", "violation")} for r in results]}), indent=2,
        default=lambda v: v.tolist() if hasattr(v, "tolist") else str(v)), "report")
    paths["csv"] = os.path.join(out_dir, "costs.csv")
    buf = io.StringIO()
    w = csv.writer(buf)
    constrained = any("violation" in r for r in results)
    w.writerow(["state", *[f"x0_{i}" for i in range(x0.shape[1])], "J_ref", "controller", "sigma", "J", "ratio"]
               + (["violation"] if constrained else []))
    for r in results:
        for i in range(len(x0)):
            w.writerow([i, *x0[i], J_ref[i], r["controller"], r["sigma"], r["J"][i], r["ratio"][i]]
                       + ([r["violation"][i]] if constrained else []))
    write_text(paths["csv"], buf.getvalue(), "per-state costs")
    paths.update(plot_cdfs(out_dir, results, _unscored_line(meta, len(x0)) if meta.get("dropped") else ""))
    if trajectories:
        paths["trajectories"] = plot_trajectories(os.path.join(out_dir, "trajectories.png"), **trajectories)
    return paths


def _finite_or_null(v):
    """JSON-safe copy: inf / NaN floats become null (valid JSON, unlike json's Infinity)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _finite_or_null(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite_or_null(x) for x in v]
    return v


def _save_figure(fig, path: str, dpi: int) -> None:
    with atomic_write(path, "plot") as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")


def _new_figure(figsize: tuple[float, float]):
    """A Figure outside pyplot (no GUI backend, nothing to close): what the PNG writers draw on."""
    from matplotlib.figure import Figure

    return Figure(figsize=figsize)


def cdf_figure(results: list[dict], sigma: float, ax=None):
    """The CDF of the cost ratio of every controller of ``results`` at noise level ``sigma``;
    returns the Figure.

    The x axis is the excess ratio J / J* - 1 on a log scale (the paper plots J / J* on a log
    axis, which crowds near-optimal controllers at 1 once a baseline is far off); values below
    1e-6, including ratios below 1 (a reference that is not the global optimum), are drawn at
    1e-6.  ax: the matplotlib Axes to draw into (default: a new pyplot figure, laid out tight)."""
    own = ax is None
    if own:
        import matplotlib.pyplot as plt

        _, ax = plt.subplots(figsize=(6, 4))
    for r in results:
        if r["sigma"] != sigma:
            continue
        ratio = np.sort(np.asarray(r["ratio"], float))
        fin = ratio[np.isfinite(ratio)]
        if fin.size:
            ax.step(np.maximum(fin - 1.0, 1e-6), np.arange(1, fin.size + 1) / ratio.size, where="post",
                    label=r["controller"])
    ax.set_xscale("log")
    ax.set_xlabel("excess cost ratio J / J* - 1")
    ax.set_ylabel("fraction of initial states")
    ax.set_title(f"CDF of the cost ratio, sigma = {sigma:g}")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    if own:
        ax.figure.tight_layout()
    return ax.figure


def unscored_text(count: int, total: int, by_reason: dict[str, int]) -> str:
    """``"3 of 100 states unscored: no converged reference (2 not_converged, 1 ipopt)"`` (or
    ``"all N states scored"``)."""
    if not count:
        return f"all {total} states scored"
    why = ", ".join(f"{v} {k}" for k, v in sorted(by_reason.items(), key=lambda kv: -kv[1]))
    return f"{count} of {total} states unscored: no converged reference" + (f" ({why})" if why else "")


def _unscored_line(meta: dict, scored: int) -> str:
    """The report's line on the states it could not score (their reasons from ``meta["unscored"]``)."""
    info = meta.get("unscored") or {}
    return unscored_text(int(meta.get("dropped", 0)), int(info.get("of", scored + int(meta.get("dropped", 0)))),
                         info.get("by_reason", {}))


def plot_cdfs(out_dir: str, results: list[dict], note: str = "") -> dict:
    """Write one CDF plot of the cost ratio per noise level (:func:`cdf_figure`) as
    ``out_dir/cdf_sigma{sigma}.png``, ``note`` (e.g. how many states are unscored) under its
    title; returns {"cdf_{sigma}": path}."""
    paths = {}
    for s in sorted({r["sigma"] for r in results}):
        p = os.path.join(out_dir, f"cdf_sigma{s:g}.png")
        fig = cdf_figure(results, s, _new_figure((6, 4)).subplots())
        if note:
            fig.axes[0].set_title(f"CDF of the cost ratio, sigma = {s:g}\n{note}", fontsize=9)
        fig.tight_layout()
        _save_figure(fig, p, 110)
        paths[f"cdf_{s:g}"] = p
    return paths


def trajectories_figure(problem, t: np.ndarray, curves: dict, fig=None):
    """|x(t)| on a log scale, one panel per initial state, one line per controller; returns the
    Figure.  t (K,) [s]; curves: controller name -> (S, K, n) states of S initial states.
    fig: an empty matplotlib Figure to draw into (default: a new pyplot figure)."""
    S = next(iter(curves.values())).shape[0]
    if fig is None:
        import matplotlib.pyplot as plt

        fig = plt.figure(figsize=(8, 2.6 * S))
    axes = fig.subplots(S, 1, sharex=True, squeeze=False)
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
    axes[-1, 0].set_xlabel(f"t [{getattr(problem, 'time_unit', 's')}]")
    fig.tight_layout()
    return fig


def plot_trajectories(path: str, problem, t: np.ndarray, curves: dict) -> str:
    """Write :func:`trajectories_figure` to the PNG file ``path``; returns ``path``."""
    S = next(iter(curves.values())).shape[0]
    _save_figure(trajectories_figure(problem, t, curves, _new_figure((8, 2.6 * S))), path, 100)
    return path
