"""Uniform vs IVP-enhanced adaptive data, each pre-trained and fine-tuned (paper Table 4).

For each setting (quadrotor small / large domain, T=16): a validation set of held-out initial
states solved with restarts (their J* are the reference optima; unconverged ones are dropped),
a uniform dataset of n trajectories and an adaptive one grown from n initial states on the
grid 0 < 10 < 14 < 16; each is pre-trained with the paper's supervised settings, optionally
polished (--polish-epochs: more epochs at a small, decaying lr) and then fine-tuned; all the
policies, the zero control and the LQR are evaluated on the same states, and on a second,
larger held-out set with --n-test; a reference-free sweep over fresh states (--n-sweep) counts
where each policy diverges.  --finetune-more N continues each fine-tuned policy N more
iterations at the constant --finetune-lr on fresh batches; --width / --depth change every
policy's network.  Every stage resumes (rerun the same command after a kill; other polish /
fine-tuning settings redo only those stages).  Writes a Markdown table.

    python -m benchmarks.adaptive_vs_uniform --settings small large

On two cores, ``--only uniform`` and ``--only adaptive`` (same other arguments) run the two
pipelines' training stages in two processes at once; the same command without ``--only`` then
reuses them, evaluates and writes the table.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import replace

import numpy as np

from factory.problems import get_problem
from factory.run.generate import generate
from factory.solver.options import SolverOptions
from factory.storage.dataset import summarize
from learner.evaluation.closed_loop import EvalConfig, closed_loop_costs, evaluate_policies, policy_controller
from learner.model.policy import Policy
from learner.training.checkpoint import SettingsMismatch
from learner.training.config import FinetuneConfig, SLConfig
from learner.training.train import finetune, pretrain
from learner.workflows.adaptive import AdaptiveConfig, adaptive

PAPER = {  # Table 3 (small, T=16) and Table 4 (large, T=16): mean / max of the cost ratio
    "small": {"uniform SL": "9.59 / 51.2", "uniform SL + FT": "2.31 / 6.93"},
    "large": {"uniform SL": "6.45 / 94.96", "uniform SL + FT": "3.07 / 23.22 (100 it); 1.55 / 6.89 (1000 it)",
              "adaptive SL": "2.05 / 11.84", "adaptive SL + FT": "1.26 / 3.10 (100 it); 1.06 / 1.28 (1000 it)"},
}


def timed(times, key, fn, *a, fresh: bool = True, **kw):
    """Run fn and record its time under key: a fresh stage replaces the recorded time, a resumed
    one (its output existed) adds to it, so a rerun of a finished stage costs ~0 s more.  The
    times are saved after every stage (``times["_path"]``), so a killed run keeps them."""
    tic = time.perf_counter()
    out = fn(*a, **kw)
    if not fresh and key not in times:  # made by an invocation that kept no times
        times.setdefault("_untimed", []).append(key)
    times[key] = (0.0 if fresh else times.get(key, 0.0)) + time.perf_counter() - tic
    if fresh and key in times.get("_untimed", []):
        times["_untimed"].remove(key)
    times.setdefault("_ran", []).append(key)  # what this invocation timed (see load_times)
    with open(times["_path"], "w") as fh:
        json.dump(times, fh, indent=1)
    return out


ADAPTIVE_KEYS = ("adaptive data", "adaptive SL", "adaptive SL polish", "adaptive FT")  # from adaptive.json


def load_times(d: str, only: str | None) -> dict:
    """Stage times of earlier invocations in run directory ``d``: times.json, then what
    ``--only`` processes timed (all of them for an evaluating run, which merges them into
    times.json; its own for an ``--only`` one): they keep their times in times_<only>.json so
    that two of them running at once never overwrite each other's."""
    times: dict = {"_untimed": []}
    extra = [f"times_{only}.json"] if only else [f"times_{o}.json" for o in ("uniform", "adaptive")]
    for name in ["times.json"] + extra:
        f = os.path.join(d, name)
        if not os.path.exists(f):
            continue
        with open(f) as fh:
            got = json.load(fh)
        keep = got.get("_ran", []) if name != "times.json" else [k for k in got if not k.startswith("_")]
        for k in keep:
            if k in got and k not in ADAPTIVE_KEYS and not k.startswith(("evaluation", "domain")):
                times[k] = got[k]
                if k in times["_untimed"] and k not in got.get("_untimed", []):
                    times["_untimed"].remove(k)
        times["_untimed"] += [k for k in got.get("_untimed", []) if k in keep and k not in times["_untimed"]]
        if only and name != "times.json":  # this process's own earlier invocations
            times["_ran"] = list(keep)
    times["_path"] = os.path.join(d, f"times_{only}.json" if only else "times.json")
    if not only:  # merged: the per-process files are spent
        with open(times["_path"], "w") as fh:
            json.dump(times, fh, indent=1)
        for name in extra:
            if os.path.exists(os.path.join(d, name)):
                os.remove(os.path.join(d, name))
    return times


def newer(a: str, b: str) -> bool:
    """Whether file a was written after file b (or b is missing): b's stage must be redone."""
    return not os.path.exists(b) or os.path.getmtime(a) > os.path.getmtime(b)


def stage(times, key, out: str, run, redo: bool = False) -> bool:
    """A training stage into ``out``: ``run(resume)`` resumes it from ``out``'s .last.pt, unless
    ``redo`` (its input was made afresh) or it was recorded with other settings; then its files
    are removed and it starts afresh.  Returns whether it ran afresh."""
    last = out[:-3] + ".last.pt"
    if os.path.exists(last) and not redo:
        try:
            timed(times, key, run, True, fresh=False)
            return False
        except SettingsMismatch:
            pass
    for f in (out, last, out[:-3] + ".csv"):
        if os.path.exists(f):
            os.remove(f)
    timed(times, key, run, False)
    return True


NAMES = {"uniform_sl": "uniform SL", "uniform_polished": "uniform SL", "uniform_ft": "uniform SL + FT",
         "policy_round2": "adaptive SL", "polished": "adaptive SL", "finetuned": "adaptive SL + FT",
         "zero": "zero control", "lqr": "LQR (u = u_d - K(t) x)"}  # policy file stem -> row label


class Setting:
    """One quadrotor setting (a domain, T = 16): its configurations, its resumable stages in the
    run folder ``args.work/quad_<domain>_T16`` and their times."""

    def __init__(self, domain: str, args, log):
        self.domain, self.args = domain, args
        self.p = get_problem("quad", domain=domain, T=16.0)
        self.d = os.path.join(args.work, f"quad_{domain}_T16")
        os.makedirs(self.d, exist_ok=True)
        self.n = args.n or (500 if domain == "small" else 1000)
        self.times = load_times(self.d, args.only)
        sl_uni = SLConfig.for_problem("quadrotor", domain, sampling="uniform")
        sl_ada = SLConfig.for_problem("quadrotor", domain, sampling="adaptive")
        if args.epochs:
            sl_uni, sl_ada = replace(sl_uni, epochs=args.epochs), replace(sl_ada, epochs=args.epochs)
        self.net = replace(sl_uni.net, **{k: v for k, v in (("width", args.width), ("depth", args.depth)) if v})
        self.sl_uni, sl_ada = replace(sl_uni, net=self.net), replace(sl_ada, net=self.net)
        self.ft = FinetuneConfig.for_problem("quadrotor", domain, iters=args.finetune_iters,
                                             batch=args.finetune_batch, lr=args.finetune_lr,
                                             lr_final=args.finetune_lr_final, loss=args.finetune_loss,
                                             margin=args.finetune_margin)
        log(f"== quadrotor {domain} T=16: n={self.n}, network {self.net.depth} x {self.net.width}, SL epochs "
            f"{self.sl_uni.epochs}, fine-tune {self.ft.iters} x {self.ft.batch}")
        self.cfg = AdaptiveConfig(n=self.n, grid=(0.0, 10.0, 14.0, 16.0), jobs=args.jobs, seed=args.seed, points=101,
                                  sl=sl_ada, later_epochs=args.later_epochs,
                                  polish=sl_ada.polish(args.polish_epochs, args.polish_lr) if args.polish_epochs
                                  else None,
                                  finetune=self.ft if args.finetune_iters else None)
        # a second fine-tuning phase (--finetune-more): fresh batches, constant lr, from the fine-tuned policy
        self.ft2 = replace(self.ft, iters=args.finetune_more, lr_final=None, seed=self.ft.seed + 1)

    def path(self, s: str) -> str:
        return os.path.join(self.d, s)

    def exists(self, s: str) -> bool:
        return os.path.exists(self.path(s))

    def more(self, key: str, src: str, dst: str) -> None:
        """--finetune-more from src into dst (redone when its input is newer than its checkpoint)."""
        if self.args.finetune_more:
            stage(self.times, key, self.path(dst),
                  lambda r: finetune(self.path(src), self.path(dst), self.ft2, problem=self.p, resume=r, log=None),
                  redo=newer(self.path(src), self.path(dst[:-3] + ".last.pt")))

    def data(self) -> None:
        """The validation set, the optional second held-out set and the uniform training set."""
        a, path = self.args, self.path
        timed(self.times, "validation data", generate, self.p, out=path("val.h5"), n=a.n_val, seed=10_000 + a.seed,
              jobs=a.jobs, options=SolverOptions(restarts=a.val_restarts), quiet=True,
              fresh=not self.exists("val.h5"))
        if a.n_test:  # a second, larger held-out set (only x0 and J* are used)
            timed(self.times, "test data", generate, self.p, out=path("test.h5"), n=a.n_test, seed=a.test_seed,
                  points=11, jobs=a.jobs, options=SolverOptions(restarts=a.val_restarts), quiet=True,
                  fresh=not self.exists("test.h5"))
        timed(self.times, "uniform data", generate, self.p, out=path("uniform.h5"), n=self.n, seed=a.seed,
              jobs=a.jobs, quiet=True, fresh=not self.exists("uniform.h5"))

    def uniform(self) -> str:
        """The uniform pipeline's training stages; returns the file of its SL policy (polished or not)."""
        a, path, times = self.args, self.path, self.times
        redo = stage(times, "uniform SL", path("uniform_sl.pt"), lambda r: pretrain(
            path("uniform.h5"), path("uniform_sl.pt"), self.sl_uni, resume=r, log=None))
        uni_sl = "uniform_sl.pt"
        if self.cfg.polish:  # the same last pass as the adaptive run's
            uni_sl = "uniform_polished.pt"
            redo = stage(times, "uniform SL polish", path(uni_sl), lambda r: pretrain(
                path("uniform.h5"), path(uni_sl), self.sl_uni.polish(a.polish_epochs, a.polish_lr),
                init=path("uniform_sl.pt"), resume=r, log=None), redo=redo)
        if a.finetune_iters:
            stage(times, "uniform FT", path("uniform_ft.pt"), lambda r: finetune(
                path(uni_sl), path("uniform_ft.pt"), self.ft, problem=self.p, resume=r, log=None), redo=redo)
            self.more("uniform FT, more", "uniform_ft.pt", "uniform_ft_more.pt")
        return uni_sl

    def adaptive(self) -> None:
        """The adaptive pipeline (it keeps its own stage times in adaptive.json: copied into ours)."""
        meta = adaptive(self.p, self.path("adaptive"), self.cfg, quiet=True, log=None)
        times = self.times
        for k in ADAPTIVE_KEYS:
            times[k] = 0.0
        for k, v in meta["timings"].items():
            if k.startswith("round"):
                times["adaptive data"] += v["generate_s"] + v["simulate_s"]
                times["adaptive SL"] += v["train_s"]
            elif k == "finetune":
                times["adaptive FT"] = v["seconds"]
            elif k == "polish":
                times["adaptive SL polish"] = v["seconds"]
        if not self.cfg.polish:
            times.pop("adaptive SL polish")
        if self.args.finetune_iters:
            self.more("adaptive FT, more", "adaptive/finetuned.pt", "adaptive/finetuned_more.pt")

    def policies(self, uni_sl: str) -> list[str]:
        """The files of every trained policy: the uniform pipeline's, then the adaptive one's."""
        a, path, polish = self.args, self.path, self.cfg.polish
        uni = [path("uniform_sl.pt")] + ([path(uni_sl)] if polish else [])
        ada = [path("adaptive/policy_round2.pt")] + ([path("adaptive/polished.pt")] if polish else [])
        if a.finetune_iters:
            uni.append(path("uniform_ft.pt"))
            ada.append(path("adaptive/finetuned.pt"))
            if a.finetune_more:
                uni.append(path("uniform_ft_more.pt"))
                ada.append(path("adaptive/finetuned_more.pt"))
        return uni + ada

    def names(self) -> dict[str, str]:
        """Row label of each policy file stem and baseline."""
        before = " (before the polish)" if self.cfg.polish else ""
        more = self.args.finetune_more
        return {**NAMES, "uniform_sl": "uniform SL" + before, "policy_round2": "adaptive SL" + before,
                "uniform_ft_more": f"uniform SL + FT + {more} it.", "finetuned_more": f"adaptive SL + FT + {more} it."}

    def evaluate(self, policies: list[str]) -> list[dict]:
        """Every policy, the zero control and the LQR on the validation set (and the test set)."""
        names = self.names()
        sets = [("val.h5", "report")] + ([("test.h5", "report_test")] if self.args.n_test else [])
        tables = []
        for data, rep in sets:
            ev = timed(self.times, f"evaluation ({data})", evaluate_policies, policies, self.path(data),
                       self.path(rep), echo=None, command="python -m benchmarks.adaptive_vs_uniform")
            with open(self.path(f"{rep}/report.json")) as fh:
                dropped = json.load(fh)["meta"]["dropped"]
            tables.append({"data": data, "n_states": len(ev["results"][0]["J"]), "dropped": dropped,
                           "rows": [(names.get(r["controller"], r["controller"]), r["stats"]) for r in ev["results"]]})
        return tables

    def sweep(self, policies: list[str]) -> list[tuple]:
        """The whole domain, no references (--n-sweep fresh states): where does a policy diverge?"""
        names, sweep = self.names(), []
        if not self.args.n_sweep:
            return sweep
        xs = self.p.sample_x0(self.args.n_sweep, self.args.test_seed + 1)
        for pol_path in policies:
            ctl = policy_controller(Policy.load(pol_path, problem=self.p))
            J = timed(self.times, "domain sweep", closed_loop_costs, self.p, ctl, xs, 0.0, 0.0,
                      EvalConfig(rtol=1e-7, atol=1e-7), fresh=not sweep)  # blown-up closed loops: inf
            med = float(np.nanmedian(J))
            sweep.append((names.get(os.path.basename(pol_path)[:-3]), med, float(np.nanquantile(J, 0.99)),
                          float(np.nanmax(J)), int(np.sum(~(J <= 10 * med)))))
        return sweep

    def result(self, uni_sl: str) -> dict:
        """The evaluated setting: its tables, sweep, data solve times, stage times and settings."""
        a, ft = self.args, self.ft
        policies = self.policies(uni_sl)
        tables, sweep = self.evaluate(policies), self.sweep(policies)
        solve_times = {k: summarize(self.path(f))["solve_time_total"]
                       for k, f in [("validation data", "val.h5"), ("test data", "test.h5"),
                                    ("uniform data", "uniform.h5")] if self.exists(f)}
        return {"domain": self.domain, "n": self.n, "tables": tables, "sweep": sweep, "solve_times": solve_times,
                "times": self.times, "epochs": self.sl_uni.epochs, "later_epochs": a.later_epochs,
                "net": (self.net.depth, self.net.width), "polish": (a.polish_epochs, a.polish_lr),
                "ft": (ft.iters, ft.batch, ft.lr, ft.loss, ft.lr_final, ft.margin), "more": a.finetune_more}


def run_setting(domain: str, args, log) -> dict | None:
    """Train and evaluate one setting (None with --only: that pipeline's stages only)."""
    s = Setting(domain, args, log)
    if args.only == "adaptive":  # the loop keeps its stage times in its own adaptive.json
        adaptive(s.p, s.path("adaptive"), s.cfg, quiet=True, log=None)
        if args.finetune_iters:
            s.more("adaptive FT, more", "adaptive/finetuned.pt", "adaptive/finetuned_more.pt")
        return None
    s.data()
    uni_sl = s.uniform()
    if args.only == "uniform":
        return None
    s.adaptive()
    return s.result(uni_sl)


def write(results, args, path):
    lines = ["# Uniform vs adaptive (IVP-enhanced) data, pre-train and fine-tune: quadrotor T=16", "",
             f"Made by `python -m benchmarks.adaptive_vs_uniform {' '.join(sys.argv[1:])}` on "
             f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {platform.machine()}, {os.cpu_count()} cores, "
             f"load average at the end {os.getloadavg()[0]:.1f}.", "",
             "Cost ratio J(closed loop) / J* on held-out initial states (J* from collocation with "
             f"{args.val_restarts} restarts; unconverged references dropped). Evaluation: scipy DOP853, "
             "rtol = atol = 1e-10.", ""]
    for r in results:
        it, bs, lr, loss, lr_final, margin = r["ft"]
        lines += [f"## {r['domain']} domain, n = {r['n']} initial states; network {r['net'][0]} x {r['net'][1]} tanh; "
                  f"SL {r['epochs']} epochs (later adaptive "
                  f"rounds {r['later_epochs'] or r['epochs']})"
                  + (f" + a polish of {r['polish'][0]} epochs from lr {r['polish'][1]:g} (halved every "
                     f"{max(1, r['polish'][0] // 4)})" if r["polish"][0] else "")
                  + f", fine-tuning {it} iterations x batch {bs}, lr {lr:g}"
                  + (f" (cosine down to {lr_final:g})" if lr_final else "") + f", loss {loss}"
                  + (f", x0 drawn from the box widened by {margin:g} of its width per side" if margin else "")
                  + (f"; then {r['more']} more iterations at the constant lr {lr:g} on fresh batches"
                     if r.get("more") else ""), ""]
        for tb in r["tables"]:
            what = "validation" if tb["data"] == "val.h5" else "test (a second held-out set)"
            lines += [f"{tb['n_states']} {what} states ({tb['dropped']} dropped):", "",
                      "| method | mean | std | max | min | median | paper (mean / max) |",
                      "|---|---|---|---|---|---|---|"]
            for name, st in tb["rows"]:
                f = lambda v: "inf" if v == float("inf") else f"{v:.4g}"  # noqa: E731
                lines.append(f"| {name} | {f(st['mean'])} | {f(st['std'])} | {f(st['max'])} | {f(st['min'])} | "
                             f"{f(st['median'])} | {PAPER.get(r['domain'], {}).get(name, '')} |")
            lines.append("")
        if r["sweep"]:
            lines += [f"Closed-loop J from {args.n_sweep} fresh uniform initial states (no references; DOP853, "
                      "rtol 1e-7; a blown-up closed loop counts as inf): a policy that diverges somewhere in the "
                      "domain shows here first.", "",
                      "| method | median J | 99% quantile | max J | states with J > 10 x median |",
                      "|---|---|---|---|---|"]
            lines += [f"| {nm} | {a:.4g} | {b:.4g} | {c:.4g} | {k} |" for nm, a, b, c, k in r["sweep"]]
            lines.append("")
        lines += ["Compute time of every stage [s] (2-core CPU; summed over resumed invocations):", "",
                  "| stage | seconds |", "|---|---|"]
        untimed = r["times"].get("_untimed", [])
        lines += [f"| {k} | {v:.0f}{' + an earlier untimed run' if k in untimed else ''} |"
                  for k, v in r["times"].items() if not k.startswith("_")]
        lines += [f"| {k}: summed solve times in the file | {v:.0f} |" for k, v in r["solve_times"].items()]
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
    ap.add_argument("--finetune-lr", type=float, default=None, help="default: 1e-4 (the paper's)")
    ap.add_argument("--finetune-lr-final", type=float, default=None, help="cosine decay down to this lr")
    ap.add_argument("--finetune-margin", type=float, default=None, help="widen the FT sampling box (fraction)")
    ap.add_argument("--finetune-loss", default=None, choices=["mean", "log"], help="default: FinetuneConfig's")
    ap.add_argument("--finetune-more", type=int, default=0,
                    help="then fine-tune each fine-tuned policy this many more iterations at the constant "
                         "--finetune-lr, on fresh batches (0: no)")
    ap.add_argument("--polish-epochs", type=int, default=0, help="last SL pass at a decaying lr (0: none)")
    ap.add_argument("--polish-lr", type=float, default=1e-3)
    ap.add_argument("--n-test", type=int, default=0, help="size of a second held-out set (0: none)")
    ap.add_argument("--test-seed", type=int, default=31337)
    ap.add_argument("--n-sweep", type=int, default=4096, help="fresh states of the reference-free sweep (0: none)")
    ap.add_argument("--width", type=int, default=None, help="hidden units per layer of every policy (64)")
    ap.add_argument("--depth", type=int, default=None, help="hidden layers of every policy (3)")
    ap.add_argument("--only", choices=["uniform", "adaptive"], default=None,
                    help="run one pipeline's stages and stop (two such processes use two cores); "
                         "a run without it reuses them and evaluates")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", default="benchmarks/runs/adaptive_vs_uniform")
    ap.add_argument("--out", default="benchmarks/results/adaptive_vs_uniform.md")
    args = ap.parse_args()
    if args.finetune_more < 0 or (args.finetune_more and not args.finetune_iters):
        ap.error("--finetune-more needs --finetune-iters >= 1 and must be >= 0")
    if any(v is not None and v < 1 for v in (args.width, args.depth)):
        ap.error("--width and --depth must be >= 1")
    results = []
    for s in args.settings:
        r = run_setting(s, args, lambda m: print(m, flush=True))
        if r is not None:
            results.append(r)
            write(results, args, args.out)


if __name__ == "__main__":
    main()
