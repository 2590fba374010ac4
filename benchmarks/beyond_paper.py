"""Ablation of the beyond-the-paper training options at equal data and at equal CPU.

For each problem: training sets with feedback gains (``ocfactory generate --gains``) at each
``--n``, the same states once more without gains (the gains' CPU is the difference), and one
test set of ``--n-test`` fresh states (seed 12345) solved with ``--restarts``; then, per
training set, the variants

- ``plain``: the paper's SL loss and head;
- ``gain W``: the gain (Sobolev) loss, ``--gain-weight W``;
- ``lqr-residual``: the LQR-residual head, plain loss;
- ``lqr-residual + gain 1``: both;
- ``plain, equal CPU``: the plain SL with ``--equal-cpu-factor`` x the epochs (the gain loss's
  cost per epoch over the plain loss's, benchmarks/results/sobolev_cost.md);

each pre-trained with ``oclearn pretrain`` and evaluated with ``oclearn evaluate`` (DOP853 at
1e-10) on the test set, plus a reference-free divergence count on ``--n-sweep`` fresh states
(seed 54321; :func:`learner.evaluation.closed_loop.closed_loop_costs` at rtol = atol = 1e-7: costs above
10x the median, or infinite). Optionally fine-tuning (``oclearn finetune``, log J) of some
variants. Every step is a subprocess CLI call whose CPU time (resource.getrusage of the
children) is recorded; a finished step is skipped when the script is rerun (state in
``RUN/state.json``, files under ``RUN/``). Writes a Markdown report.

    python -m benchmarks.beyond_paper --problem sat --n 100 300 --restarts 2 \\
        --out benchmarks/results/beyond_paper.md
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import resource
import shlex
import shutil
import subprocess
import sys
import time

import numpy as np
import torch

from benchmarks.report import ROOT, load, machine
from factory.problems import from_description, get_problem
from factory.storage.dataset import read_dataset, read_problem
from learner.evaluation.closed_loop import EvalConfig, closed_loop_costs, policy_controller
from learner.model.policy import Policy
from learner.training.config import SLConfig

PROBLEMS = {  # tag -> (CLI problem arguments, label)
    "sat": (["--problem", "sat"], "satellite"),
    "vdp": (["--problem", "examples.vanderpol:VanDerPol"], "Van der Pol (|u| <= 1)"),
    "quad-small-16": (["--problem", "quad", "--domain", "small", "--T", "16"], "quadrotor, small domain, T = 16"),
    "quad-large-16": (["--problem", "quad", "--domain", "large", "--T", "16"], "quadrotor, large domain, T = 16"),
    "spring": (["--problem", "examples.spring_chain:SpringChain"], "spring chain (n = 8, no control bounds)"),
}
VARIANTS = {  # name -> (extra pretrain arguments, epochs factor)
    "plain": ([], 1.0),
    "gain 1": (["--gain-weight", "1"], 1.0),
    "gain 0.1": (["--gain-weight", "0.1"], 1.0),
    "gain 0.01": (["--gain-weight", "0.01"], 1.0),
    "lqr-residual": (["--head", "lqr-residual"], 1.0),
    "lqr-residual + gain 1": (["--head", "lqr-residual", "--gain-weight", "1"], 1.0),
    "lqr-residual, 4x epochs": (["--head", "lqr-residual"], 4.0),
    "lqr-residual + gain 1, 2x epochs": (["--head", "lqr-residual", "--gain-weight", "1"], 2.0),
    "lqr-residual + gain 1, 3x epochs": (["--head", "lqr-residual", "--gain-weight", "1"], 3.0),
    "lqr-residual + gain 1, 4x epochs": (["--head", "lqr-residual", "--gain-weight", "1"], 4.0),
    "plain, equal CPU": ([], None),  # epochs x --equal-cpu-factor
}


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _self_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


class Runner:
    """Runs and records steps; a step already in the state file is skipped."""

    def __init__(self, run_dir: str, report_only: bool = False):
        self.dir = run_dir
        self.report_only = report_only  # run nothing: report the finished steps
        os.makedirs(run_dir, exist_ok=True)
        self.path = os.path.join(run_dir, "state.json")
        self.state = json.load(open(self.path)) if os.path.isfile(self.path) else {}

    def save(self) -> None:
        """Write the state, keeping the steps another invocation recorded meanwhile."""
        if os.path.isfile(self.path):
            self.state = {**json.load(open(self.path)), **self.state}
        tmp = self.path + f".{os.getpid()}.tmp"
        with open(tmp, "w") as f:
            json.dump(self.state, f, indent=1)
        os.replace(tmp, self.path)

    def cli(self, key: str, argv: list[str]) -> dict:
        """Run the command ``argv`` (program name first) once; {cmd, cpu, wall}."""
        if key in self.state:
            return self.state[key]
        if self.report_only:
            return None
        exe = os.path.join(os.path.dirname(sys.executable), argv[0])
        prog = exe if os.path.exists(exe) else argv[0]
        env = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""),
               "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
        c0, w0 = _children_cpu(), time.perf_counter()
        print("+", shlex.join(argv), flush=True)
        r = subprocess.run([prog, *argv[1:]], cwd=ROOT, env=env, capture_output=True, text=True)
        if r.returncode != 0:
            sys.stderr.write(r.stdout[-3000:] + r.stderr[-3000:])
            raise SystemExit(f"step {key} failed (exit {r.returncode})")
        rec = {"cmd": shlex.join(argv), "cpu": _children_cpu() - c0, "wall": time.perf_counter() - w0}
        print(f"  {rec['cpu']:.1f} CPU-s, {rec['wall']:.1f} s wall", flush=True)
        self.state[key] = rec
        self.save()
        return rec

    def py(self, key: str, fn) -> dict:
        """Run ``fn()`` -> dict in this process once; adds its CPU seconds."""
        if key in self.state:
            return self.state[key]
        if self.report_only:
            return None
        c0, w0 = _self_cpu(), time.perf_counter()
        rec = fn()
        rec.update(cpu=_self_cpu() - c0, wall=time.perf_counter() - w0)
        print(f"  {key}: {rec}", flush=True)
        self.state[key] = rec
        self.save()
        return rec


def _copy_test_set(src: str, dst: str, pargs: list[str], n_test: int, restarts: int) -> dict:
    """Copy a test set solved elsewhere (e.g. by ``oclearn fit``) to ``dst`` after checking that it
    holds this problem's ``n_test`` states of seed 12345, all solved, with >= ``restarts``
    restarts; the step record for the state file."""
    opts = dict(zip(pargs[::2], pargs[1::2]))  # {"--problem": "quad", "--domain": "large", "--T": "16"}
    want = get_problem(opts["--problem"], **({"domain": opts["--domain"]} if "--domain" in opts else {}),
                       **({"T": float(opts["--T"])} if "--T" in opts else {}))
    got = read_problem(src)
    d = read_dataset(src, fields=["x0", "status"])
    x0 = want.sample_x0(n_test, 12345)
    solver = d["attrs"].get("solver") or {}
    if not np.all(d["status"] == 0):
        raise SystemExit(f"--test-from {src}: not every state solved")
    if got.describe() != want.describe() or d["x0"].shape != x0.shape or not np.allclose(d["x0"], x0, rtol=0, atol=1e-12):
        raise SystemExit(f"--test-from {src}: not the {n_test} states of seed 12345 of this problem")
    if int(solver.get("restarts", 0)) < restarts:
        raise SystemExit(f"--test-from {src}: solved with {solver.get('restarts', 0)} restarts, --restarts asks {restarts}")
    shutil.copyfile(src, dst)
    return {"cmd": "copied from RUN/" + os.path.basename(src) + " (--test-from)",
            "cpu": 0.0, "wall": 0.0, "copied_from": f"RUN/{os.path.basename(src)}",
            "restarts": int(solver.get("restarts", 0))}


def _gain_cpu(state: dict, n: int) -> float | None:
    """CPU [s] of the gains of the n-trajectory set: with-gains minus plain generation; None when
    negative (the with-gains run's worker CPU was not collected)."""
    d = state[f"data n{n} gains"]["cpu"] - state[f"data n{n} plain"]["cpu"]
    return d if d >= 0 else None


def _stats(report_json: str, name: str) -> dict:
    with open(report_json) as f:
        rep = json.load(f)
    for r in rep["results"]:
        if r["controller"] == name and r["sigma"] == 0:
            return r["stats"]
    raise KeyError(name)


def divergence(policy_path: str, problem_desc: dict, count: int, seed: int) -> dict:
    """Reference-free sweep: closed-loop costs (DOP853, rtol = atol = 1e-7) from ``count`` fresh
    states; how many are above 10x the median or infinite, and the largest / median ratio."""
    torch.set_num_threads(1)
    p = from_description(problem_desc)
    pi = Policy.load(policy_path, dtype=torch.float64)
    x0 = p.sample_x0(count, seed)
    J = closed_loop_costs(p, policy_controller(pi), x0, 0.0, 0.0, EvalConfig(rtol=1e-7, atol=1e-7))
    med = float(np.median(J[np.isfinite(J)])) if np.isfinite(J).any() else float("inf")
    bad = int(np.sum(~np.isfinite(J) | (J > 10 * med)))
    fin = J[np.isfinite(J)]
    return {"diverged": bad, "inf": int(np.sum(~np.isfinite(J))), "median_J": med,
            "max_over_median": float(fin.max() / med) if fin.size else float("inf")}


def _fmt(v, digits=4) -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and not np.isfinite(v):
        return "inf"
    if isinstance(v, float):
        if digits == 4 and abs(v) < 100:  # ratios near 1: five decimals, so that 1e-5 shows
            return f"{v:.5f}" if abs(v) < 1.1 else f"{v:.4f}"
        return f"{v:.{digits}g}"
    return str(v)


def parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default="sat", choices=sorted(PROBLEMS))
    ap.add_argument("--n", type=int, nargs="+", default=[100, 300], help="training trajectories")
    ap.add_argument("--n-test", type=int, default=300)
    ap.add_argument("--restarts", type=int, default=4, help="restarts of the test set's solves")
    ap.add_argument("--epochs", type=int, default=None, help="SL epochs [the problem's]")
    ap.add_argument("--equal-cpu-factor", type=float, default=3.6)
    ap.add_argument("--variants", nargs="+", default=[v for v in VARIANTS if v != "gain 0.01"],
                    choices=list(VARIANTS))
    ap.add_argument("--n-sweep", type=int, default=4096, help="states of the divergence sweep (0: none)")
    ap.add_argument("--finetune", nargs="*", default=[], help="variants to fine-tune (at every n)")
    ap.add_argument("--ft-iters", type=int, default=100)
    ap.add_argument("--ft-batch", type=int, default=512)
    ap.add_argument("--baselines", default="lqr", help="baselines evaluated once ('' for none)")
    ap.add_argument("--heading", default=None, help="the report section's heading [the problem's label]")
    ap.add_argument("--test-from", default=None,
                    help="use this already solved test set (same states, e.g. an oclearn fit run's RUN/test.h5)")
    ap.add_argument("--run-dir", default=os.path.join("benchmarks", "runs", "beyond"))
    ap.add_argument("--out", default=None, help="Markdown report (appended to if --append)")
    ap.add_argument("--append", action="store_true", help="append this problem's section to --out")
    ap.add_argument("--report-only", action="store_true", help="run nothing; report the finished rows "
                                                               "(the unfinished ones are listed)")
    return ap.parse_args()


def shown_command(argv: list[str]) -> str:
    """The arguments that run the steps (without those that only say how the report is rendered)."""
    shown, skip = [], False
    for x in argv:
        if skip:
            skip = False
        elif x in ("--out", "--append", "--report-only", "--heading"):
            skip = x in ("--out", "--heading")
        else:
            shown.append(x)
    return " ".join(shlex.quote(x) for x in shown)


class Ablation:
    """One problem's section: its steps (data, baselines, variants) and its report."""

    def __init__(self, a: argparse.Namespace):
        self.a = a
        self.pargs, self.plabel = PROBLEMS[a.problem]
        self.R = Runner(os.path.join(ROOT, a.run_dir, a.problem), a.report_only)
        self.missing: list[str] = []  # the steps not finished (--report-only)
        os.makedirs(os.path.join(self.R.dir, "pol"), exist_ok=True)
        self.test = self.rel("test.h5")

    def rel(self, *p: str) -> str:
        """A path of the run folder, relative to the repository root (as the commands name it)."""
        return os.path.relpath(os.path.join(self.R.dir, *p), ROOT)

    def data(self) -> None:
        """The test set (or its copy, --test-from) and the training sets with and without gains."""
        a, R = self.a, self.R
        if a.test_from and "data test" not in R.state and not a.report_only:
            R.state["data test"] = _copy_test_set(a.test_from, os.path.join(ROOT, self.test), self.pargs, a.n_test,
                                                  a.restarts)
            R.save()
        R.cli("data test", ["ocfactory", "-q", "generate", *self.pargs, "--n", str(a.n_test), "--seed", "12345",
                            "--restarts", str(a.restarts), "--jobs", "1", "--out", self.test])
        for n in a.n:
            R.cli(f"data n{n} gains", ["ocfactory", "-q", "generate", *self.pargs, "--n", str(n), "--seed", "0",
                                       "--gains", "--jobs", "1", "--out", self.rel(f"train_n{n}_gains.h5")])
            R.cli(f"data n{n} plain", ["ocfactory", "-q", "generate", *self.pargs, "--n", str(n), "--seed", "0",
                                       "--jobs", "1", "--out", self.rel(f"train_n{n}_plain.h5")])
        prob = read_problem(os.path.join(ROOT, self.test))
        d = read_dataset(os.path.join(ROOT, self.test), fields=["status"])["problem"]
        self.desc = {"problem": str(d["problem"]), "params": d["params"] or {}}
        self.epochs = a.epochs or SLConfig.for_problem(prob).epochs

    def baselines(self) -> list[tuple]:
        """(name, stats, CPU [s]) of each baseline, evaluated once."""
        a, R = self.a, self.R
        rows = []
        if a.baselines:
            rep = self.rel("eval_baselines")
            R.cli("eval baselines", ["oclearn", "-q", "evaluate", "--data", self.test, "--baselines", a.baselines,
                                     "--out", rep])
            for b in a.baselines.split(","):
                rows.append((b, _stats(os.path.join(ROOT, rep, "report.json"), b), R.state["eval baselines"]["cpu"]))
        return rows

    def variants(self) -> list[dict]:
        """Every variant at every n: trained (and fine-tuned where asked), evaluated and swept."""
        rows = []
        for n in self.a.n:
            for v in self.a.variants:
                rows += self.variant(n, v)
        return rows

    def variant(self, n: int, v: str) -> list[dict]:
        """The rows of one variant at n: its SL policy and, with --finetune, its fine-tuned one."""
        a, R = self.a, self.R
        extra, fac = VARIANTS[v]
        ep = int(round(self.epochs * (a.equal_cpu_factor if fac is None else fac)))
        tag = f"n{n}_" + v.replace(" ", "").replace(",", "_").replace("+", "_")
        pol = self.rel("pol", tag + ".pt")
        if a.report_only and f"pretrain {tag}" not in R.state:
            self.missing.append(f"n = {n} {v}")
            return []
        tr = R.cli(f"pretrain {tag}", ["oclearn", "-q", "pretrain", "--recipe", "paper", "--data", self.rel(f"train_n{n}_gains.h5"),
                                      "--epochs", str(ep), *extra, "--no-progress", "--out", pol])
        stages = [("SL", pol, tr["cpu"], ep)]
        if v in a.finetune and a.report_only and f"finetune {tag}" not in R.state:
            self.missing.append(f"n = {n} {v} SL + FT {a.ft_iters}")
        elif v in a.finetune:
            ft = self.rel("pol", tag + "_ft.pt")
            fr = R.cli(f"finetune {tag}", ["oclearn", "-q", "finetune", "--policy", pol, "--iters",
                                          str(a.ft_iters), "--batch", str(a.ft_batch), "--loss", "log",
                                          "--no-progress", "--out", ft])
            stages.append((f"SL + FT {a.ft_iters}", ft, tr["cpu"] + fr["cpu"], ep))
        rows = []
        gain_cpu = _gain_cpu(R.state, n) if "gain" in v else 0.0
        for stage, path, cpu, ep_ in stages:
            key = os.path.splitext(os.path.basename(path))[0]
            rep = self.rel("eval_" + key)
            if a.report_only and f"eval {key}" not in R.state:
                self.missing.append(f"n = {n} {v} {stage}")
                continue  # (a row whose sweep alone is missing is shown, its sweep "not run")
            ev = R.cli(f"eval {key}", ["oclearn", "-q", "evaluate", "--policy", path, "--label", "policy",
                                      "--data", self.test, "--baselines", "", "--out", rep])
            st = _stats(os.path.join(ROOT, rep, "report.json"), "policy")
            sw = (R.py(f"sweep {key}", lambda path=path: divergence(os.path.join(ROOT, path), self.desc, a.n_sweep,
                                                                    54321))
                  if a.n_sweep else None)
            rows.append({"n": n, "variant": v, "stage": stage, "epochs": ep_, "cpu": cpu, "gain_cpu": gain_cpu,
                         "stats": st, "sweep": sw, "eval_cpu": ev["cpu"], "cmd": R.state[f"pretrain {tag}"]["cmd"]})
        return rows

    def header(self, load0: str, load1: str) -> list[str]:
        """The section's heading, command, machine, and how the data and the figures were made."""
        a, R = self.a, self.R
        return [
            f"## {a.heading or self.plabel} (`{' '.join(self.pargs)}`)", "",
            f"Command: `python -m benchmarks.beyond_paper {shown_command(sys.argv[1:])}`"
            + (" (this table rendered from its finished steps with `--report-only`)" if a.report_only else ""),
            f"Date: {datetime.datetime.utcnow().strftime('%Y-%m-%d %H:%M')} UTC; machine: {machine(load0)} at the "
            f"start of this invocation ({platform.machine()}; every step one process, one thread).",
            f"- load before: `{load0}`", f"- load after: `{load1}`", "",
            f"Test set: {a.n_test} fresh states (seed 12345) solved with `--restarts {a.restarts}`, shared by all "
            f"rows. Training sets: seed 0, n = {', '.join(map(str, a.n))} trajectories, with `--gains`; every variant "
            f"trains on the same file (the plain loss ignores the gains). SL epochs: {self.epochs} "
            f"({'--epochs' if a.epochs else 'the problem' + chr(39) + 's default'}) "
            f"or the variant's multiple of it (x{a.equal_cpu_factor:g} for the equal-CPU row). "
            f"Cost ratios: `oclearn evaluate` (DOP853, rtol = atol = 1e-10). "
            + (f"Divergence: {a.n_sweep} further fresh states (seed 54321), closed loops at rtol = atol = 1e-7, "
               f"count of costs > 10x the median or inf (no reference needed)." if a.n_sweep else
               "No divergence sweep for this problem."), "",
            "Data CPU [s] (`ocfactory generate --jobs 1`, whole command incl. start-up and the NLP build): "
            + "; ".join(f"n = {n}: {R.state[f'data n{n} gains']['cpu']:.1f} with gains, "
                        f"{R.state[f'data n{n} plain']['cpu']:.1f} without (gains: "
                        + (f"{_gain_cpu(R.state, n):.1f})" if _gain_cpu(R.state, n) is not None else
                           "not captured: the with-gains run counted less CPU than the plain one, i.e. its "
                           "workers' CPU was lost; benchmarks/results/gains.md has the gains' cost)")
                        for n in a.n)
            + (f"; test set: {R.state['data test']['cpu']:.1f}." if "copied_from" not in R.state["data test"] else
               f"; test set: copied from `{R.state['data test']['copied_from']}` (`--test-from`: the same states, "
               f"seed 12345, solved with {R.state['data test']['restarts']} restarts by another command; its CPU "
               "is not in this section)."), "",
            "CPU [s]: the training command (`oclearn pretrain`, plus `oclearn finetune` where fine-tuned), "
            "start-up included; \"+ gains\" adds the gains' share of the data generation for the rows that use them.",
            ""]

    def table(self, rows: list[dict], base_rows: list[tuple]) -> list[str]:
        """One line per variant row and baseline."""
        n_sweep = self.a.n_sweep
        L = ["| n | variant | stage | epochs | train CPU [s] | + gains CPU [s] | mean | max | median | blown up | "
             "ref. not optimal | diverged (sweep) | sweep max / median |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            st, sw = r["stats"], r["sweep"]
            nosweep = "not run" if n_sweep else "-"
            with_gains = f"{r['cpu'] + r['gain_cpu']:.1f}" if r["gain_cpu"] is not None else "n/a"
            L.append(f"| {r['n']} | {r['variant']} | {r['stage']} | {r['epochs']} | {r['cpu']:.1f} | "
                     f"{with_gains} | {_fmt(st['mean'])} | {_fmt(st['max'])} | {_fmt(st['median'])} | "
                     f"{st['n_inf']} | {st['n_ref_not_optimal']} | "
                     f"{nosweep if sw is None else str(sw['diverged']) + ' / ' + str(n_sweep)} | "
                     f"{nosweep if sw is None else _fmt(sw['max_over_median'], 3)} |")
        for b, st, cpu in base_rows:
            L.append(f"| - | baseline {b} | - | - | - | - | {_fmt(st['mean'])} | {_fmt(st['max'])} | "
                     f"{_fmt(st['median'])} | {st['n_inf']} | {st['n_ref_not_optimal']} | - | - |")
        return L

    def write(self, text: str) -> None:
        """The section into RUN/section.md and, with --out, into the report (a new one, or appended)."""
        with open(os.path.join(self.R.dir, "section.md"), "w") as f:
            f.write(text)
        if self.a.out:
            head = "" if self.a.append else (
                "# Beyond the paper: gain (Sobolev) SL loss and LQR-residual head, an ablation\n\n"
                "Made by `python -m benchmarks.beyond_paper` (one section per problem, each with its command). "
                "Every row trains on the same training file and is judged on the same test set; \"equal CPU\" gives "
                "the plain loss the epochs the gain loss's CPU would buy (x3.6 per epoch, "
                "benchmarks/results/sobolev_cost.md).\n\n")
            with open(self.a.out, "a" if self.a.append else "w") as f:
                f.write(head + text)


def main() -> None:
    ab = Ablation(parse_args())
    load0 = load()
    cpu_start = _children_cpu() + _self_cpu()
    ab.data()
    base_rows = ab.baselines()
    rows = ab.variants()
    cpu_total = sum(r["cpu"] for r in ab.R.state.values())
    L = ab.header(load0, load()) + ab.table(rows, base_rows)
    if ab.missing:
        L += ["", f"Not finished within the time of this run: {'; '.join(ab.missing)}."]
    L += ["", f"CPU of all steps of this section (data, training, evaluation, sweeps): {cpu_total:.0f} s "
              f"({cpu_total / 60:.1f} CPU-minutes); this invocation: "
              f"{_children_cpu() + _self_cpu() - cpu_start:.0f} s.", ""]
    text = "\n".join(L) + "\n"
    print(text)
    ab.write(text)


if __name__ == "__main__":
    main()
