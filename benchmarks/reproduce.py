"""Every table of the paper, one command each: data, training, evaluation, a Markdown report.

    python -m benchmarks.reproduce --table satellite|quad-small|quad-large|noise|all [--jobs J]
        [--out DIR] [--tiny] [--rows a,b,...] [--horizons 4,8] [--seeds 3] [--do-iters N] [--ppo-timesteps N]
    python -m benchmarks.reproduce --table ... --ship [--models DIR]   # finished rows' policies into models/

Each table is rebuilt from nothing by subprocesses of the command-line tools (``ocfactory
generate``, ``oclearn pretrain / direct / finetune / adaptive / fit / ppo / evaluate``), run as
``python -c "from cli import learn_app; learn_app()" ...``, so the commands printed in the
report are exactly those that ran.  Per table (per horizon T for the small quadrotor) there is
one training set (the paper's size), one validation set (for the supervised checkpoint choice)
and ONE test set of 300 fresh states (seed 12345) solved with 4 restarts, used by every row.

Rows (where the paper has them; ``--rows`` picks some by id and starts them in its order):

    sl          uniform SL, the paper's settings (``Problem.defaults``), ``--seeds`` training seeds
    sl_ft       uniform SL (seed 0) + fine-tuning, the paper's (100 iterations, lr 1e-4, batch
                2048, loss = mean J)
    sl_ft1000   (large quadrotor) 900 more iterations from sl_ft: 1000 in all, as the paper's
    ada, ada_ft, ada_ft1000   (large quadrotor) IVP-enhanced adaptive SL (grid 0 < 10 < 14 < 16)
                and its fine-tuning (100 / 1000 iterations)
    do          direct policy optimisation from a random policy (the paper's settings; fewer
                iterations for the quadrotor unless --do-iters, stated in the table)
    ours        ``oclearn fit`` at the project's defaults (its uniform recipe for these
                problems without control bounds: gain data with restarts, the LQR-residual
                head, anchored log-J fine-tuning), evaluated on the same test set
    ours_large  (large quadrotor) ``oclearn fit`` with the README's large-domain settings
    ours_mined  (large quadrotor) the same plus regret mining (``--mine 4096``); its fit folder
                starts as a copy of ``ours_large``'s finished adaptive stage when there is one
                (the same settings, so fit resumes there and only mines)
    ppo         (satellite, needs stable-baselines3) PPO, control hold 0.1 s, --ppo-timesteps
    zero, lqr   the baselines u = u_d and u = u_d - K(t) x

``--table noise`` evaluates every learned controller of the satellite and large-quadrotor
tables (run those first; of PPO its best model, not the last iterate) under measurement noise
(the paper's sigma levels) on their test sets and draws one CDF figure per problem, one column
per sigma.

Resumable: every row's artefacts go to OUT/<table>/<row>/; a command that finished is recorded
in that folder's ``stages.json`` and not rerun, a row whose ``result.json`` exists is skipped,
and the shared data of a table is generated once (``ocfactory generate`` resumes inside its
file).  ``--tiny`` runs miniature sizes (a smoke test: a few states, epochs and iterations,
3 test states without restarts) and writes its reports into OUT unless ``--results`` is given.

Report: RESULTS/paper_<table>.md (default benchmarks/results/) with our numbers beside the
paper's, the commands, data sizes and seeds, the CPU seconds of all processes per row (rusage
of this process and its waited-for descendants, around each subprocess) and the per-control
inference time of every learned policy (torch at batch 1 and 1024, one thread; ONNX through
onnxruntime when it is installed).
"""
from __future__ import annotations

import argparse
import csv
import importlib.util
import json
import math
import os
import platform
import resource
import shlex
import shutil
import statistics
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import torch

from benchmarks import ship_model
from benchmarks.report import ROOT
from factory.problems import get_problem
from learner.model.policy import Policy
from learner.workflows.fit import FitConfig

TABLES = ("satellite", "quad-small", "quad-large", "noise")
TEST_SEED, VAL_SEED, TRAIN_SEED = 12345, 1, 0
N_TEST, TEST_RESTARTS, N_VAL = 300, 4, 100
NOISE = {"satellite": (0.01, 0.025, 0.05), "quad-large": (0.01, 0.05, 0.1, 0.25)}  # docs/conventions.md
PPO_DEFAULT_STEPS = 16_000_000  # environment steps (its CPU: the rates of benchmarks/results/env_speed.md)
QUAD_SMALL_T = (4, 8, 16)  # the small-domain horizons of the paper's Table 3 [s]
QUAD_DO_ITERS = 1000  # the paper's 3000 with --do-iters 3000 (about 3x the CPU)

# The paper's numbers (cost ratio J / J* on held-out states), typed from docs/conventions.md and
# benchmarks.adaptive_vs_uniform.  Keys: sub-table -> row id -> statistic (or "note").
PAPER: dict[str, dict[str, dict]] = {
    # the paper's satellite table (T = 20): DO, SL, baselines; PPO from its RL comparison (1x the
    # DO sample count; 5x in the note)
    "satellite": {
        "sl": {"mean": 1.003, "max": 1.006, "note": "2 min on one RTX 3090"},
        "do": {"mean": 1.048, "max": 1.180, "note": "87 min"},
        "sl_ft": {"note": "not needed (paper)"},
        "zero": {"mean": 118},
        "lqr": {"mean": 1.03},
        "ppo": {"mean": 12.60, "std": 8.96, "max": 78.52, "min": 4.11, "median": 10.31,
                "note": "1x DO samples; 5x: 1.628 / 4.832, median 1.548"},
    },
    # Table 3: quadrotor, small domain, T = 4 / 8 / 16; the paper's LQR omits u_d
    "quad-small/T4": {"do": {"mean": 1.05, "max": 1.11}, "sl": {"mean": 1.01, "max": 1.03},
                      "sl_ft": {"mean": 1.00, "max": 1.02}, "zero": {"mean": 2246},
                      "lqr": {"mean": 84.5, "note": "u = -K x, without u_d"}},
    "quad-small/T8": {"do": {"mean": 1.63, "max": 3.70}, "sl": {"mean": 1.15, "max": 1.72},
                      "sl_ft": {"mean": 1.03, "max": 1.23}, "zero": {"mean": 229094},
                      "lqr": {"mean": 1603, "note": "u = -K x, without u_d"}},
    "quad-small/T16": {"do": {"mean": 157.7, "max": 420}, "sl": {"mean": 9.59, "max": 51.2},
                       "sl_ft": {"mean": 2.31, "max": 6.93}, "zero": {"mean": 3.5e7},
                       "lqr": {"mean": 74110, "note": "u = -K x, without u_d"}},
    # Table 4: quadrotor, large domain, T = 16, uniform and adaptive data
    "quad-large": {
        "do": {"mean": 9.72, "max": 29.7, "note": "426 min"},
        "sl": {"mean": 6.45, "max": 94.96, "note": "68 min"},
        "sl_ft": {"mean": 3.07, "max": 23.22, "note": "100 it."},
        "sl_ft1000": {"mean": 1.55, "max": 6.89, "note": "1000 it."},
        "ada": {"mean": 2.05, "max": 11.84, "note": "225 min"},
        "ada_ft": {"mean": 1.26, "max": 3.10, "note": "100 it."},
        "ada_ft1000": {"mean": 1.06, "max": 1.28, "note": "1000 it."},
    },
}
STATS = ("mean", "std", "max", "min", "median")


@dataclass
class ReproConfig:
    """Settings of a reproduction run.

    table: one of TABLES or "all".  jobs: factory worker processes.  out: run folder (one
    subfolder per table and row).  results: where paper_<table>.md goes (None:
    benchmarks/results, or OUT with ``tiny``).  tiny: miniature sizes for a smoke test.
    rows: row ids to run (None: all; the report lists every row).  seeds: training seeds of the
    uniform SL row.  do_iters: DO iterations (None: the paper's 2000 for the satellite, 1000 for
    the quadrotor).  ppo_timesteps: PPO environment steps (None: PPO_DEFAULT_STEPS).
    horizons: the quad-small horizons to run (None: all of QUAD_SMALL_T); the report still shows
    every horizon, with what earlier runs left.  ship: train nothing, copy the policy of every
    finished learned row into ``models`` (None: models/, or OUT/models with ``tiny``, so that
    smoke-test policies never land in the repository's models/) with a manifest entry (ship_rows).
    """

    table: str = "all"
    jobs: int = 2
    out: str = os.path.join("benchmarks", "runs", "paper")
    results: str | None = None
    tiny: bool = False
    rows: tuple[str, ...] | None = None
    seeds: int = 3
    do_iters: int | None = None
    ppo_timesteps: int | None = None
    parallel: int | None = None
    horizons: tuple[int, ...] | None = None
    ship: bool = False
    models: str | None = None

    def validate(self) -> "ReproConfig":
        """ValueError (one line naming the option) on a bad setting; returns self."""
        if self.table not in TABLES + ("all",):
            raise ValueError(f"--table must be one of {', '.join(TABLES + ('all',))}, got {self.table!r}")
        for name, lo in (("jobs", 1), ("seeds", 1)):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= lo):
                raise ValueError(f"--{name} must be an integer >= {lo}, got {v!r}")
        for name in ("do_iters", "ppo_timesteps", "parallel"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int) and v >= 1):
                raise ValueError(f"--{name.replace('_', '-')} must be an integer >= 1, got {v!r}")
        if self.rows is not None:
            known = set().union(*(row_ids(t) for t in self.tables()))
            bad = [r for r in self.rows if r not in known]
            if bad or not self.rows:
                raise ValueError(f"--rows: unknown row {bad[0] if bad else ''!r} for --table {self.table} "
                                 f"(known: {', '.join(sorted(known))})")
        if self.horizons is not None:
            if self.table != "quad-small":
                raise ValueError(f"--horizons applies to --table quad-small only, not {self.table}")
            bad = [T for T in self.horizons if T not in QUAD_SMALL_T]
            if bad or not self.horizons:
                raise ValueError(f"--horizons: {bad[0] if bad else 'none given'} is not one of "
                                 f"{', '.join(map(str, QUAD_SMALL_T))}")
        if os.path.lexists(self.out) and not os.path.isdir(self.out):
            raise ValueError(f"--out {self.out} exists and is not a directory")
        return self

    def tables(self) -> tuple[str, ...]:
        return TABLES if self.table == "all" else (self.table,)

    def models_dir(self) -> str:
        if self.models is not None:
            return self.models
        return os.path.join(self.out, "models") if self.tiny else "models"

    def results_dir(self) -> str:
        if self.results is not None:
            return self.results
        return self.out if self.tiny else os.path.join("benchmarks", "results")

    @property
    def nparallel(self) -> int:
        """Rows trained at once (None: 2 with ``tiny``, else 1: each row's factory uses --jobs cores)."""
        return self.parallel or (2 if self.tiny else 1)

    def njobs(self) -> int:
        """Worker processes of the factory: 1 with ``tiny`` (starting workers costs more than its solves)."""
        return 1 if self.tiny else self.jobs

    def wants(self, row: str) -> bool:
        return self.rows is None or row in self.rows

    def runs(self, sub: "Sub") -> bool:
        """Whether this run trains rows of ``sub`` (--horizons; other horizons are only reported)."""
        return self.horizons is None or not sub.key.startswith("quad-small/") or int(sub.key[12:]) in self.horizons


def row_ids(table: str) -> set[str]:
    """Row ids of a table (for --rows)."""
    base = {"sl", "sl_ft", "do", "ours", "zero", "lqr"}
    if table == "satellite":
        return base | {"ppo"}
    if table == "quad-large":
        return base | {"sl_ft1000", "ada", "ada_ft", "ada_ft1000", "ours_large", "ours_mined"}
    if table == "noise":
        return {f"{t}.{r}" for t in NOISE for r in row_ids(t) - {"zero", "lqr"}}
    return base


# --------------------------------------------------------------------------- running commands
def cpu_seconds() -> float:
    """CPU [s] of this process and of its waited-for descendants (user + system)."""
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def rel(path: str) -> str:
    """``path`` relative to the repository root when it lies inside it (for the report)."""
    r = os.path.relpath(os.path.abspath(path), ROOT)
    return path if r.startswith("..") else r


APPS = {"ocfactory": "factory_app", "oclearn": "learn_app"}


def command_line(prog: str, args: list[str]) -> str:
    """The command as the user would type it (``ocfactory ...`` / ``oclearn ...``)."""
    return " ".join([prog, *(shlex.quote(a) for a in args)])


def _load(path: str, default):
    if os.path.isfile(path):
        with open(path) as fh:
            return json.load(fh)
    return default


def _save(path: str, obj) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=1)
    os.replace(tmp, path)


_LOCKS: dict[str, threading.Lock] = {}
_LOCKS_LOCK = threading.Lock()


def _folder_lock(folder: str) -> threading.Lock:
    with _LOCKS_LOCK:
        return _LOCKS.setdefault(os.path.abspath(folder), threading.Lock())


def run_stage(folder: str, name: str, prog: str, args: list[str], log=print) -> dict:
    """Run ``prog args`` once (a record in folder/stages.json skips it on reruns); returns its
    record {command, cpu_s, wall_s}.  cpu_s: user + system CPU of the subprocess and of its
    waited-for descendants (its factory workers), from ``os.wait4`` -- the RUSAGE_CHILDREN delta
    around the run, exact also when rows run concurrently.  Output goes to folder/log.txt; a
    failure raises RuntimeError with the last lines of that log.  Stages of one folder run one
    at a time (a row that needs another row's stage waits for it)."""
    os.makedirs(folder, exist_ok=True)
    with _folder_lock(folder):
        return _run_stage(folder, name, prog, args, log)


def _run_stage(folder: str, name: str, prog: str, args: list[str], log) -> dict:
    book = os.path.join(folder, "stages.json")
    done = _load(book, {})
    if name in done:
        return done[name]
    cmd = command_line(prog, args)
    argv = [sys.executable, "-c", f"from cli import {APPS[prog]}; {APPS[prog]}()", *args]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([ROOT] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    # one OpenMP thread per process unless set: on a shared machine a second one made a tiny
    # evaluation 7x more CPU (spinning threads); the training configurations use 1 thread anyway
    env.setdefault("OMP_NUM_THREADS", "1")
    logf = os.path.join(folder, "log.txt")
    log(f"  $ {cmd}")
    t0 = time.perf_counter()
    with open(logf, "a") as fh:
        fh.write(f"$ {cmd}\n")
        fh.flush()
        proc = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=fh, stderr=subprocess.STDOUT)
        try:
            _, status, usage = os.wait4(proc.pid, 0)
        except BaseException:
            proc.terminate()
            proc.wait()
            raise
        proc.returncode = rc = os.waitstatus_to_exitcode(status)
    rec = {"command": cmd, "cpu_s": usage.ru_utime + usage.ru_stime, "wall_s": time.perf_counter() - t0}
    if rc != 0:
        with open(logf) as fh:
            tail = "".join(fh.readlines()[-5:]).strip()
        raise RuntimeError(f"{cmd} failed (exit {rc}); last lines of {rel(logf)}:\n{tail}")
    done = _load(book, {})
    done[name] = rec
    _save(book, done)
    return rec


# --------------------------------------------------------------------------- table definitions
@dataclass
class Sub:
    """One (sub-)table: a problem setting with its data, rows and the paper's numbers."""

    key: str  # "satellite", "quad-small/T4", ..., "quad-large"
    title: str
    problem: list[str]  # CLI problem options
    T: float  # horizon [s]
    n_train: int
    folder: str
    rows: list[tuple[str, str]] = field(default_factory=list)  # (row id, label)

    def path(self, *parts: str) -> str:
        return rel(os.path.join(self.folder, *parts))


def problem_of(args: list[str]):
    """The Problem named by a sub-table's ``-p NAME [--domain D] [--T T]`` arguments."""
    kw = {"domain": args[args.index("--domain") + 1]} if "--domain" in args else {}
    if "--T" in args:
        kw["T"] = float(args[args.index("--T") + 1])
    return get_problem(args[1], **kw)


def fit_note(args: list[str]) -> str:
    """What ``oclearn fit`` runs at its defaults on the sub-table's problem (its resolved recipe)."""
    c = FitConfig().resolved(problem_of(args))
    if c.recipe == "uniform":
        how = (f"{c.n} uniform initial states with feedback gains, {c.restarts} restart per solve, "
               f"{c.head} head with the gain loss, {c.epochs} SL epochs, {c.finetune_iters} "
               "fine-tuning iterations of log J anchored on the training optima, cosine decay")
    else:
        grid = " < ".join(f"{g:g}" for g in c.grid)
        how = (f"{c.n} initial states, adaptive rounds on {grid}, {c.polish_epochs} polish epochs, "
               f"{c.finetune_iters} log-J fine-tuning iterations with a cosine decay")
    return f"recipe {c.recipe!r}: {how}"


def make_subs(table: str, cfg: ReproConfig) -> list[Sub]:
    """The sub-tables of ``table`` (three horizons for quad-small), with their rows."""
    tiny = cfg.tiny
    base = [("sl", f"uniform SL ({cfg.seeds} seeds)"), ("sl_ft", "uniform SL + fine-tuning (100 it.)"),
            ("do", "DO from scratch")]
    tail = [("ours", "ours: oclearn fit (project defaults)"), ("zero", "zero control"),
            ("lqr", "LQR (u = u_d - K(t) x)")]
    out = os.path.join(cfg.out, table)
    # tiny: a short horizon (barely trained policies are slow to integrate over the full one)
    hor = (lambda T: T / 8) if tiny else (lambda T: float(T))  # noqa: E731
    note = " (tiny: T = {:g})" if tiny else ""
    if table == "satellite":
        T = hor(20)
        return [Sub("satellite", "Satellite, T = 20" + note.format(T), ["-p", "sat", "--T", f"{T:g}"], T,
                    6 if tiny else 100, out, base + tail[:1] + [("ppo", "PPO (stable-baselines3)")] + tail[1:])]
    if table == "quad-small":
        return [Sub(f"quad-small/T{T}", f"Quadrotor, small domain, T = {T}" + note.format(hor(T)),
                    ["-p", "quad", "--domain", "small", "--T", f"{hor(T):g}"], hor(T), 6 if tiny else 500,
                    os.path.join(out, f"T{T}"), base + tail) for T in QUAD_SMALL_T]
    if table == "quad-large":
        rows = base[:2] + [("sl_ft1000", "uniform SL + fine-tuning (1000 it.)"), ("ada", "adaptive SL"),
                           ("ada_ft", "adaptive SL + fine-tuning (100 it.)"),
                           ("ada_ft1000", "adaptive SL + fine-tuning (1000 it.)"), base[2]] + tail[:1] + [
            ("ours_large", "ours: oclearn fit, the README's large-domain settings"),
            ("ours_mined", "ours: the large-domain settings + regret mining (--mine 4096)")] + tail[1:]
        # the full horizon even in tiny: landing from 40 m in T/8 = 2 s is a hard open-loop problem
        return [Sub("quad-large", "Quadrotor, large domain, T = 16", ["-p", "quad", "--domain", "large", "--T", "16"],
                    16.0, 6 if tiny else 1000, out, rows)]
    raise ValueError(f"no sub-tables for {table}")


def shared_data(sub: Sub, cfg: ReproConfig, log) -> None:
    """Generate the training, validation and test sets of a sub-table (once: recorded stages)."""
    j = str(cfg.njobs())

    def one(item):
        name, (n, seed, restarts) = item
        extra = ["--n", str(n), "--seed", str(seed)] + (["--restarts", str(restarts)] if name == "test" else [])
        # each set in its own folder lock (they are independent): OUT/<table>/data_<name>/
        return run_stage(os.path.join(sub.folder, f"data_{name}"), f"data {name}", "ocfactory",
                         ["generate", *sub.problem, *extra, "--jobs", j, "--out", sub.path(f"{name}.h5")], log)

    with ThreadPoolExecutor(cfg.nparallel) as pool:
        list(pool.map(one, data_sizes(sub, cfg).items()))


def data_sizes(sub: Sub, cfg: ReproConfig) -> dict:
    """{set: (states, seed, restarts)} of a sub-table's training, validation and test sets."""
    n_val, n_test, restarts = (3, 3, 0) if cfg.tiny else (N_VAL, N_TEST, TEST_RESTARTS)
    return {"train": (sub.n_train, TRAIN_SEED, 0), "val": (n_val, VAL_SEED, 0), "test": (n_test, TEST_SEED, restarts)}


def _resume(policy_out: str) -> list[str]:
    """``--resume`` when a killed run left its last checkpoint (so that it continues)."""
    return ["--resume"] if os.path.exists(os.path.join(ROOT, policy_out[:-3] + ".last.pt")) else []


def train_row(sub: Sub, row: str, cfg: ReproConfig, log) -> tuple[dict[str, str], list[dict]]:
    """Run a row's training commands; returns ({label: policy path}, [command records])."""
    tiny, d = cfg.tiny, lambda *p: sub.path(row, *p)  # noqa: E731
    is_quad = sub.problem[1] == "quad"
    # tiny: a fixed-step RK4 (40 steps per horizon) keeps the rollouts of barely trained policies cheap
    ft_tiny = ["--iters", "2", "--batch", "8", "--n-val", "4", "--val-every", "1", "--method", "rk4",
               "--step-size", f"{sub.T / 40:g}"]
    grid_tiny = f"0,{sub.T / 16:g},{sub.T:g}"  # tiny adaptive rounds: junk policies simulated briefly
    recs: list[dict] = []
    folder = os.path.join(sub.folder, row)

    def stage(name, prog, args, where=folder):
        recs.append(run_stage(where, name, prog, args, log))

    def sl_seed(k: int) -> str:
        out = sub.path("sl", f"seed{k}", "policy.pt")
        os.makedirs(os.path.join(sub.folder, "sl", f"seed{k}"), exist_ok=True)
        recs.append(run_stage(os.path.join(sub.folder, "sl", f"seed{k}"), "pretrain", "oclearn",
                              ["pretrain", "--data", sub.path("train.h5"), "--val-data", sub.path("val.h5"),
                               "--recipe", "paper", "--seed", str(k), *(["--epochs", "30"] if tiny else []), "--out", out, *_resume(out)],
                              log))
        return out

    def finetune(src: str, out: str, iters: int, seed: int = 0) -> str:
        os.makedirs(os.path.join(ROOT, os.path.dirname(out)), exist_ok=True)
        args = ["finetune", "--policy", src, "--loss", "mean", "--seed", str(seed)]
        args += (["--iters", str(min(iters, 2))] + ft_tiny[2:]) if tiny else ["--iters", str(iters)]
        # recorded in the output's folder: a row that continues another's fine-tuning reuses it
        stage("finetune", "oclearn", args + ["--out", out, *_resume(out)], where=os.path.join(ROOT, os.path.dirname(out)))
        return out

    def adaptive_policy() -> str:
        args = ["adaptive", *sub.problem, "--grid", grid_tiny if tiny else "0,10,14,16",
                "--n", str(4 if tiny else 1000), "--jobs", str(cfg.njobs()), "--out", sub.path("ada", "run")]
        if tiny:
            args += ["--epochs", "30", "--later-epochs", "5"]
        recs.append(run_stage(os.path.join(sub.folder, "ada"), "adaptive", "oclearn", args, log))
        return sub.path("ada", "run", "final.pt")

    os.makedirs(folder, exist_ok=True)
    if row == "sl":
        return {f"uniform SL, seed {k}": sl_seed(k) for k in range(cfg.seeds)}, recs
    if row == "sl_ft":
        return {"uniform SL + FT": finetune(sl_seed(0), d("policy.pt"), 100)}, recs
    if row == "sl_ft1000":
        src = finetune(sl_seed(0), sub.path("sl_ft", "policy.pt"), 100)
        return {"uniform SL + FT 1000": finetune(src, d("policy.pt"), 900, seed=1)}, recs
    if row == "ada":
        return {"adaptive SL": adaptive_policy()}, recs
    if row == "ada_ft":
        return {"adaptive SL + FT": finetune(adaptive_policy(), d("policy.pt"), 100)}, recs
    if row == "ada_ft1000":
        src = finetune(adaptive_policy(), sub.path("ada_ft", "policy.pt"), 100)
        return {"adaptive SL + FT 1000": finetune(src, d("policy.pt"), 900, seed=1)}, recs
    if row == "do":
        iters = cfg.do_iters or (QUAD_DO_ITERS if is_quad else 2000)
        args = ["direct", *sub.problem, *(ft_tiny if tiny else ["--iters", str(iters)]), "--out", d("policy.pt")]
        if sub.key == "quad-large":  # 2048 random-policy rollouts of 800+ rk23 steps need > 24 GB at once
            args += ["--chunk", "512"]
        stage("direct", "oclearn", args + _resume(d("policy.pt")))
        return {"DO": d("policy.pt")}, recs
    if row == "ours":
        args = ["fit", *sub.problem, "--out", d("fit"), "--jobs", str(cfg.njobs()), "--n-sweep", "0",
                "--n-test", "1" if tiny else "3", "--test-restarts", "0"]
        if tiny:
            args += ["--n", "4", "--grid", grid_tiny, "--epochs", "30", "--later-epochs", "5", "--polish-epochs", "5",
                     "--finetune-iters", "0"]
        stage("fit", "oclearn", args)
        return {"ours (fit)": d("fit", "adaptive", "final.pt")}, recs
    if row in ("ours_large", "ours_mined"):  # the README's commands for this domain
        args = ["fit", *sub.problem, "--out", d("fit"), "--jobs", str(cfg.njobs()), "--n-sweep", "0",
                "--n-test", "1" if tiny else "3", "--test-restarts", "0", "--n", "4" if tiny else "1000",
                "--grid", grid_tiny if tiny else f"0,{sub.T:g}", "--epochs", "30" if tiny else "500",
                "--polish-epochs", "0", "--finetune-iters", "0" if tiny else "200", "--restarts", "0", "--no-anchors"]
        if row == "ours_large":
            stage("fit", "oclearn", args)
            return {"ours (fit, large-domain settings)": d("fit", "adaptive", "final.pt")}, recs
        args += ["--mine", "12", "--mine-top", "3", "--mine-iters", "2"] if tiny else ["--mine", "4096"]
        start_from_large_fit(sub, d("fit"), log)
        stage("fit", "oclearn", args)
        return {"ours (fit + regret mining)": d("fit", "mining", "final.pt")}, recs
    if row == "ppo":
        steps = 256 if tiny else (cfg.ppo_timesteps or PPO_DEFAULT_STEPS)
        args = ["ppo", *sub.problem, "--timesteps", str(steps), "--dt", "0.1", "--out", d("model.zip")]
        if tiny:
            args += ["--envs", "8"]
        if os.path.exists(os.path.join(ROOT, d("model.last.zip"))):
            args.append("--resume")
        stage("ppo", "oclearn", args)
        # the model of the best validation (oclearn ppo's default) and the last one
        return {"PPO": d("model.zip"), "PPO, last iterate": d("model.last.zip")}, recs
    raise ValueError(f"row {row!r} has no training")


def start_from_large_fit(sub: Sub, fit_dir: str, log) -> None:
    """Copy ours_large's finished adaptive stage into ``fit_dir`` (ours_mined's fit folder, relative
    to the repository root) unless that folder exists: the same settings, so fit resumes after it."""
    src, dst = os.path.join(ROOT, sub.path("ours_large", "fit", "adaptive")), os.path.join(ROOT, fit_dir)
    large = os.path.join(sub.folder, "ours_large")
    with _folder_lock(large):  # ours_large's fit, recorded once it succeeded, not running now
        finished = "fit" in _load(os.path.join(large, "stages.json"), {}) and os.path.isdir(src)
        if finished and not os.path.exists(dst):
            tmp = dst + ".copying"
            shutil.rmtree(tmp, ignore_errors=True)  # a copy interrupted earlier
            shutil.copytree(src, os.path.join(tmp, "adaptive"))
            os.rename(tmp, dst)
            log(f"  (copied {rel(src)} -> {os.path.join(fit_dir, 'adaptive')}: fit resumes after it)")


def ppo_available() -> bool:
    return importlib.util.find_spec("stable_baselines3") is not None


# --------------------------------------------------------------------------- evaluation
def evaluate(folder: str, data: str, controllers: dict[str, str], baselines: list[str], noises, log,
             tiny: bool = False) -> tuple[dict, dict]:
    """One ``oclearn evaluate`` of several controllers (label -> path) and baselines on ``data``
    into a fresh folder; returns ({label: {sigma: stats}}, {label: {sigma: ratios}}) and the
    command record under key "_record" of the first dict."""
    k = 0
    while os.path.exists(os.path.join(folder, f"eval{k}")):
        k += 1
    rep = rel(os.path.join(folder, f"eval{k}"))
    args = ["evaluate", "--data", data, "--baselines", ",".join(baselines), "--out", rep]
    for label, path in controllers.items():
        args += ["--policy", path, "--label", label]
    if noises:
        args += ["--noise", ",".join(f"{s:g}" for s in noises)]
    if tiny:  # barely trained policies make DOP853 at 1e-10 crawl; noise held 10x longer
        args += ["--rtol", "1e-6"] + (["--noise-rate", "5"] if noises else [])
    os.makedirs(folder, exist_ok=True)
    record = run_stage(folder, f"evaluate {k}", "oclearn", args, log)
    with open(os.path.join(ROOT, rep, "report.json")) as fh:
        results = json.load(fh)["results"]
    stats: dict = {}
    for r in results:
        st = {key: (math.inf if r["stats"].get(key) is None else r["stats"][key]) for key in STATS}
        st.update(n=r["stats"]["n"], n_inf=r["stats"]["n_inf"], n_ref_not_optimal=r["stats"]["n_ref_not_optimal"])
        stats.setdefault(r["controller"], {})[f"{r['sigma']:g}"] = st
    ratios: dict = {}
    with open(os.path.join(ROOT, rep, "costs.csv")) as fh:
        for line in csv.DictReader(fh):
            ratios.setdefault(line["controller"], {}).setdefault(f"{float(line['sigma']):g}", []).append(
                float(line["ratio"]))
    stats["_record"] = record
    return stats, ratios


def inference_times(path: str, problem_args: list[str], folder: str, tiny: bool, log) -> dict:
    """Per-control inference time of a learned policy: torch (one thread, float32, no grad) at
    batch 1 [us per call] and batch 1024 [ms per call], medians of repeated calls; ONNX through
    onnxruntime when installed (else None), after ``oclearn export``."""
    torch.set_num_threads(1)
    reps = 20 if tiny else 200
    if path.endswith(".zip"):
        from learner.rl.ppo import PPOController  # the rl extra: gymnasium and stable-baselines3

        prob = problem_of(problem_args)
        ctl = PPOController(os.path.join(ROOT, path), prob)
        lb, ub = np.asarray(prob.x0_lb, float), np.asarray(prob.x0_ub, float)
        call = lambda x: ctl(0.0, x)  # noqa: E731
        make = lambda B: lb + (ub - lb) * np.random.default_rng(0).random((B, len(lb)))  # noqa: E731
        onnx_ok = False
    else:
        pi = Policy.load(os.path.join(ROOT, path), dtype=torch.float32).eval()

        def call(x):
            with torch.no_grad():
                return pi(torch.zeros(len(x)), x)

        def make(B):
            g = torch.Generator().manual_seed(0)
            return pi.x_lb + (pi.x_ub - pi.x_lb) * torch.rand(B, pi.n, generator=g)
        onnx_ok = True

    def per_call(B: int, n: int) -> float:
        x = make(B)
        call(x)
        groups = []
        for _ in range(5):
            tic = time.perf_counter()
            for _ in range(n):
                call(x)
            groups.append((time.perf_counter() - tic) / n)
        return statistics.median(groups)

    out = {"torch_b1_us": 1e6 * per_call(1, reps), "torch_b1024_ms": 1e3 * per_call(1024, max(2, reps // 20)),
           "onnx_b1_us": None, "onnx_b1024_ms": None, "onnx": "n/a (onnxruntime not installed)"}
    if not onnx_ok:
        out["onnx"] = "n/a (PPO model)"
    elif importlib.util.find_spec("onnxruntime") is not None:
        import onnxruntime as ort

        onnx_path = path[:-3] + ".onnx"
        rec = run_stage(os.path.join(ROOT, folder), f"export {onnx_path}", "oclearn",  # one stage per policy
                        ["export", "--policy", path, "--format", "onnx", "--out", onnx_path], log)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = opts.inter_op_num_threads = 1
        sess = ort.InferenceSession(os.path.join(ROOT, onnx_path), opts, providers=["CPUExecutionProvider"])
        torch_make = make

        def call(x):  # noqa: F811 - the ONNX model on the same states
            return sess.run(None, {"t": np.zeros(len(x), np.float32), "x": x})

        make = lambda B: torch_make(B).numpy().astype(np.float32)  # noqa: E731
        out.update(onnx_b1_us=1e6 * per_call(1, reps), onnx_b1024_ms=1e3 * per_call(1024, max(2, reps // 20)),
                   onnx=rec["command"])
    return out


def run_sub(sub: Sub, cfg: ReproConfig, log) -> dict:
    """Data, training and evaluation of every requested, unfinished row of a sub-table; the
    results of all its rows (finished earlier or now)."""
    log(f"== {sub.title} ({rel(sub.folder)})")
    os.makedirs(sub.folder, exist_ok=True)
    if not cfg.runs(sub):  # another horizon (--horizons): report what earlier runs left, generate nothing
        return _collected(sub, cfg)
    # rows in the order --rows gives them (they start in that order with --parallel), else the table's
    order = [r for r in dict.fromkeys(cfg.rows) if r in dict(sub.rows)] if cfg.rows is not None else [r for r, _ in sub.rows]
    wanted = [r for r in order if not os.path.isfile(os.path.join(sub.folder, r, "result.json"))]
    if "ppo" in wanted and not ppo_available():
        wanted.remove("ppo")
    shared_data(sub, cfg, log)  # recorded stages: skipped on reruns
    pending: dict[str, tuple[dict, list, float]] = {}

    def train(row):
        log(f"-- row {row}")
        return row, train_row(sub, row, cfg, log)

    trained = [r for r in wanted if r not in ("zero", "lqr")]
    with ThreadPoolExecutor(cfg.nparallel) as pool:  # rows at once (--parallel); stages of a folder in turn
        done = dict(pool.map(train, trained))
    for row in wanted:
        policies, recs = done.get(row, ({}, []))
        pending[row] = (policies, recs, 0.0)
    if pending:
        controllers = {lab: p for pol, _, _ in pending.values() for lab, p in pol.items()}
        baselines = [r for r in ("zero", "lqr") if r in pending]
        stats, ratios = evaluate(sub.folder, sub.path("test.h5"), controllers, baselines, None, log, cfg.tiny)
        ev = stats.pop("_record")
        n_ctl = len(controllers) + len(baselines)
        for row, (policies, recs, cpu) in pending.items():
            labels = list(policies) or [row]
            share = ev["cpu_s"] * len(labels) / n_ctl
            res = {"row": row, "policies": policies, "stats": {lab: stats[lab]["0"] for lab in labels},
                   "ratios": {lab: ratios[lab]["0"] for lab in labels},
                   "commands": [r["command"] for r in recs] + [ev["command"]],
                   "train_cpu_s": sum(r["cpu_s"] for r in recs), "train_wall_s": sum(r["wall_s"] for r in recs),
                   "eval_cpu_s": share, "eval_note": f"one evaluation of {n_ctl} controllers, CPU shared by count",
                   "inference": {lab: inference_times(p, sub.problem, os.path.join(sub.folder, row), cfg.tiny, log)
                                 for lab, p in policies.items()}}
            os.makedirs(os.path.join(sub.folder, row), exist_ok=True)
            _save(os.path.join(sub.folder, row, "result.json"), res)
    return _collected(sub, cfg)


def _collected(sub: Sub, cfg: ReproConfig) -> dict:
    """What the folders of a sub-table hold: every row's result (None if not run), the data sets'
    command records and sizes."""
    return {"sub": sub, "results": {r: _load(os.path.join(sub.folder, r, "result.json"), None) for r, _ in sub.rows},
            "data": {k: v for name in ("train", "val", "test")
                     for k, v in _load(os.path.join(sub.folder, f"data_{name}", "stages.json"), {}).items()},
            "sizes": data_sizes(sub, cfg)}


# --------------------------------------------------------------------------- noise table
def run_noise(cfg: ReproConfig, log) -> list[dict]:
    """Every learned controller of the satellite and large-quadrotor tables under the paper's
    noise levels, on those tables' test sets."""
    out = []
    for table, sigmas in NOISE.items():
        sub = make_subs(table, cfg)[0]
        nsub = Sub(f"noise/{table}", f"{sub.title}: measurement noise", sub.problem, sub.T, sub.n_train,
                   os.path.join(cfg.out, "noise", table), [(r, lab) for r, lab in sub.rows if r not in ("zero", "lqr")])
        log(f"== noise: {sub.title}, sigma = {', '.join(f'{s:g}' for s in sigmas)}")
        missing = {}
        pending = {}
        for row, _ in nsub.rows:
            if not cfg.wants(f"{table}.{row}") or os.path.isfile(os.path.join(nsub.folder, row, "result.json")):
                continue
            src = _load(os.path.join(sub.folder, row, "result.json"), None)
            if src is None:
                missing[row] = f"not run: run --table {table} --rows {row} first"
                continue
            # PPO: its best model only (the diverged last iterate, ~1e6 x optimal, is in the table)
            pending[row] = dict(list(src["policies"].items())[:1]) if row == "ppo" else src["policies"]
        if pending:
            controllers = {lab: p for pol in pending.values() for lab, p in pol.items()}
            stats, ratios = evaluate(nsub.folder, sub.path("test.h5"), controllers, [], sigmas, log, cfg.tiny)
            ev = stats.pop("_record")
            for row, pol in pending.items():
                os.makedirs(os.path.join(nsub.folder, row), exist_ok=True)
                _save(os.path.join(nsub.folder, row, "result.json"),
                      {"row": row, "policies": pol, "stats": {lab: stats[lab] for lab in pol},
                       "ratios": {lab: ratios[lab] for lab in pol}, "commands": [ev["command"]],
                       "eval_cpu_s": ev["cpu_s"] * len(pol) / len(controllers)})
        results = {r: _load(os.path.join(nsub.folder, r, "result.json"), None) for r, _ in nsub.rows}
        out.append({"sub": nsub, "table": table, "sigmas": sigmas, "results": results, "missing": missing})
    return out


def cdf_figure(entry: dict, path: str) -> str | None:
    """The paper's layout: one column per sigma, the CDF of J / J* (log axis) of every learned
    controller.  None without matplotlib or without results."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.ticker import FuncFormatter, NullFormatter
    except ImportError:
        return None
    done = {r: res for r, res in entry["results"].items() if res}
    if not done:
        return None
    sig = entry["sigmas"]
    fig, axes = plt.subplots(1, len(sig), figsize=(3.6 * len(sig), 3.4), squeeze=False, sharey=True)
    for ax, s in zip(axes[0], sig):
        for res in done.values():
            for lab, per in res["ratios"].items():
                r = np.sort(np.asarray(per.get(f"{s:g}", []), float))
                fin = r[np.isfinite(r)]
                if fin.size:
                    ax.step(np.maximum(fin, 1.0), np.arange(1, fin.size + 1) / r.size, where="post", label=lab)
        ax.set_xscale("log")
        ax.tick_params(axis="x", which="both", labelsize=6)
        plain = FuncFormatter(lambda v, _: f"{v:.3g}")  # 1.02, not 1.02x10^0
        ax.xaxis.set_major_formatter(plain)
        lo, hi = ax.get_xlim()
        # minor labels only where the axis spans less than a decade (else they overlap)
        ax.xaxis.set_minor_formatter(plain if hi / max(lo, 1e-300) < 10 else NullFormatter())
        ax.set_title(f"sigma = {s:g}")
        ax.set_xlabel("cost ratio J / J*")
        ax.grid(alpha=0.3, which="both")
    axes[0][0].set_ylabel("fraction of test states")
    axes[0][-1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------- report
def fmt(v, ratio: bool = True) -> str:
    """A table cell: "-" for None, "inf", a ratio near 1 (``ratio``) with up to five decimals, else
    four significant digits."""
    if v is None:
        return "-"
    if isinstance(v, float) and math.isinf(v):
        return "inf"
    if ratio and isinstance(v, float) and 0.5 <= v < 2:  # a ratio near 1: five decimals, so 1.00003 is not "1"
        return f"{v:.5f}".rstrip("0").rstrip(".")
    return f"{v:.4g}"


def _stat_cells(st: dict) -> list[str]:
    return [fmt(st.get(k)) for k in STATS]


def max_per_100(ratios: list[float]) -> float | None:
    """The median over the disjoint 100-state blocks of the test set of each block's max ratio
    (the paper's tables report the max over 100 test states; ours has 300, and a max grows
    with the number of states).  None below two blocks."""
    blocks = [ratios[i:i + 100] for i in range(0, len(ratios) - len(ratios) % 100, 100)]
    return statistics.median(max(b) for b in blocks) if len(blocks) >= 2 else None


def header(cfg: ReproConfig) -> list[str]:
    argv = " ".join(shlex.quote(a) for a in sys.argv[1:])
    return [f"Made by `python -m benchmarks.reproduce {argv}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
            f"the shared 2-core machine ({platform.machine()}, {os.cpu_count()} cores, load average at the end "
            f"{os.getloadavg()[0]:.1f})" + (" -- a --tiny smoke run: miniature sizes, the numbers mean nothing" if cfg.tiny
                                             else "") + "; rows finished by earlier runs into the same folder "
            "keep their results, and every row lists the commands that made it.", "",
            "Cost ratio J(closed loop) / J*(open-loop optimum with restarts) on the table's test set; evaluation by "
            f"`oclearn evaluate` (scipy DOP853, rtol = atol = {'1e-6 (tiny)' if cfg.tiny else '1e-10'}; controls "
            "saturated to the problem's bounds). "
            "CPU: seconds of all processes (rusage of each command's process and its waited-for workers, "
            "os.wait4); a stage shared by rows (e.g. the SL policy a fine-tuning starts from) runs once and "
            "counts in each row that needs it. Subprocesses run with OMP_NUM_THREADS="
            f"{os.environ.get('OMP_NUM_THREADS', '1')}.", ""]


def sub_notes(sub: Sub, cfg: ReproConfig) -> list[str]:
    """How the rows of a sub-table were made, where they differ from the paper's (the report's notes)."""
    notes = []
    if any(r == "do" for r, _ in sub.rows):
        iters = "2 (tiny)" if cfg.tiny else str(cfg.do_iters or (QUAD_DO_ITERS if sub.problem[1] == "quad" else 2000))
        notes.append(f"DO from scratch: {iters} iterations (paper: {3000 if sub.problem[1] == 'quad' else 2000}), "
                     "otherwise the paper's settings (Problem.defaults: batch, lr 1e-2, integrator, loss = mean J).")
    notes.append("Fine-tuning rows: the paper's settings (lr 1e-4, batch 2048, loss = mean J via --loss mean); "
                 "the 1000-iteration rows continue the 100-iteration policy for 900 more on fresh batches (seed 1). "
                 "Uniform SL + fine-tuning starts from seed 0's SL policy.")
    notes.append("ours: `oclearn fit` at the project's defaults" + (" (tiny: miniature sizes)" if cfg.tiny else "")
                 + f" ({fit_note(sub.problem)}), its own test set reduced to a few states "
                 "(--n-test) and no sweep, evaluated here on the table's test set.")
    if any(r == "ours_large" for r, _ in sub.rows):
        notes.append("ours_large: `oclearn fit --n 1000 --grid 0,16 --epochs 500 --polish-epochs 0 --finetune-iters 200 "
                     "--restarts 0 --no-anchors`, the README's command for the large domain (models/quad_large_fit.pt): "
                     "uniform data without restarts, 500 SL epochs, 200 fine-tuning iterations of plain log J.")
    if any(r == "ours_mined" for r, _ in sub.rows):
        notes.append("ours_mined: the same command with `--mine 4096` (learner.workflows.mining: 4096 fresh states, seed 777, "
                     "solved from the fine-tuned policy's loops; the 256 of highest regret J_pi / J as anchors of 100 "
                     "more fine-tuning iterations, whose last iterate is the policy); when ours_large had finished, "
                     "its fit folder's adaptive stage was copied first, so this row's CPU is what its fit command ran "
                     "after the copy (add ours_large's for the whole).")
    if any(r == "ppo" for r, _ in sub.rows):
        steps = 256 if cfg.tiny else (cfg.ppo_timesteps or PPO_DEFAULT_STEPS)
        one_x = 2000 * 1024 * 200  # DO iterations x batch x steps per episode (T = 20 s, hold 0.1 s)
        per_ep = max(1, round(sub.T / 0.1))
        notes.append(f"PPO: {steps:,} environment steps (hold 0.1 s, {per_ep} steps per episode: {steps // per_ep:,} "
                     f"episodes); the paper's 1x = the DO sample count = 2000 x 1024 = 2.05 M episodes "
                     f"({one_x:.2e} steps), so this run has {100 * steps / one_x:.2g}% of the paper's 1x "
                     f"({20 * steps / one_x:.2g}% of its 5x). \"PPO\" is the best-validating model (`oclearn ppo`'s "
                     "default: the deterministic policy's closed loops from 64 fixed states every 500,000 steps, "
                     "history in model.csv), \"PPO, last iterate\" the model at the end of training.")
    return notes


def sub_section(res: dict, cfg: ReproConfig) -> list[str]:
    """A sub-table's report: its rows beside the paper's, data, notes, compute and commands."""
    sub: Sub = res["sub"]
    paper = PAPER.get(sub.key, {})
    L = [f"## {sub.title}", ""]
    data = res["data"]
    L += ["| controller | mean | std | max | min | median | inf | max per 100 | paper mean | paper std | paper max | "
          "paper min | paper median | paper note |", "|" + "---|" * 14]
    for row, label in sub.rows:
        r = res["results"].get(row)
        p = paper.get(row, {})
        pc = [fmt(p.get(k)) for k in STATS] + [p.get("note", "")]
        if r is None:
            why = ("not run: stable-baselines3 is not installed" if row == "ppo" and not ppo_available()
                   else "not run (rerun with this row)")
            L.append(f"| {label} [{row}] | {why} | | | | | | | " + " | ".join(pc) + " |")
            continue
        labs = list(r["stats"])
        if row == "sl" and len(labs) > 1:
            cells = []
            for k in STATS:
                vals = [r["stats"][lab][k] for lab in labs]
                fin = [v for v in vals if math.isfinite(v)]
                cells.append(f"{fmt(statistics.mean(vals)) if len(fin) == len(vals) else 'inf'} "
                             f"({fmt(min(vals))}-{fmt(max(vals))})")
            m100 = [max_per_100(r["ratios"][lab]) for lab in labs]
            m100_cell = "-" if None in m100 else f"{fmt(statistics.mean(m100))} ({fmt(min(m100))}-{fmt(max(m100))})"
            L.append(f"| {label} [{row}]: mean (range) over seeds | " + " | ".join(cells)
                     + f" | {sum(r['stats'][lab]['n_inf'] for lab in labs)} | {m100_cell} | " + " | ".join(pc) + " |")
            for lab, m in zip(labs, m100):
                L.append(f"| &nbsp;&nbsp;{lab} | " + " | ".join(_stat_cells(r["stats"][lab]))
                         + f" | {r['stats'][lab]['n_inf']} | {fmt(m)} | | | | | | |")
        else:
            for i, lab in enumerate(labs):  # a row's further policies (PPO's last iterate) by their labels
                L.append(f"| {label if i == 0 else label + ': ' + lab} [{row}] | " + " | ".join(_stat_cells(r["stats"][lab]))
                         + f" | {r['stats'][lab]['n_inf']} | {fmt(max_per_100(r['ratios'][lab]))} | "
                         + " | ".join(pc) + " |")
    L.append("")
    L += ["max per 100: the median, over the test set's disjoint blocks of 100 states, of each block's max "
          "(the paper's test sets have 100 states, and a max grows with the number of states).", ""]
    n = next((len(next(iter(r["ratios"].values()))) for r in res["results"].values() if r), None)
    sizes = res["sizes"]
    if sizes:
        L += ["Data: " + "; ".join(f"{k} {v[0]} states (seed {v[1]}, {v[2]} restarts)" for k, v in sizes.items())
              + (f"; {n} test states with a converged reference" if n is not None else "") + ".", ""]
    L += [f"- {x}" for x in sub_notes(sub, cfg)] + [""]
    L += ["Compute and inference per row (CPU s of all processes; inference: per call, one thread, float32):", "",
          "| row | training CPU [s] | training wall [s] | evaluation CPU [s] | policy | torch batch 1 [us] | "
          "torch batch 1024 [ms] | ONNX batch 1 [us] | ONNX batch 1024 [ms] |", "|" + "---|" * 9]
    for row, _ in sub.rows:
        r = res["results"].get(row)
        if r is None:
            continue
        inf = r.get("inference") or {}
        first = True
        for lab in (list(inf) or [None]):
            it = inf.get(lab, {}) if lab else {}
            lead = (f"| {row} | {r['train_cpu_s']:.1f} | {r['train_wall_s']:.1f} | {r['eval_cpu_s']:.1f} |" if first
                    else "| | | | |")
            first = False
            onnx = (f"{fmt(it.get('onnx_b1_us'), False)} | {fmt(it.get('onnx_b1024_ms'), False)}" if it.get("onnx_b1_us") is not None
                    else f"{(it.get('onnx') or 'n/a')} | n/a" if lab else " | ")
            L.append(f"{lead} {lab or '-'} | {fmt(it.get('torch_b1_us'), False)} | {fmt(it.get('torch_b1024_ms'), False)} | {onnx} |")
    L.append("")
    L += ["Commands (in the order they ran; relative to the repository root):", "", "```"]
    L += [v["command"] + f"   # CPU {v['cpu_s']:.1f} s" for k, v in data.items() if k.startswith("data ")]
    for row, _ in sub.rows:
        r = res["results"].get(row)
        if r is not None:
            L += [f"# {row}"] + r["commands"]
    L += ["```", ""]
    return L


def noise_section(entry: dict, fig: str | None, results_dir: str) -> list[str]:
    sub: Sub = entry["sub"]
    sig = entry["sigmas"]
    L = [f"## {sub.title}", "", "The paper shows these as CDF figures (no numbers in docs/conventions.md); the "
         "controller sees x + n, n uniform in [-sigma, sigma] per component, held for 1/50 s (seed 0).", "",
         "| controller | sigma | mean | std | max | min | median | inf |", "|" + "---|" * 8]
    for row, label in sub.rows:
        r = entry["results"].get(row)
        if r is None:
            L.append(f"| {label} [{row}] | {entry['missing'].get(row, 'not run')} | | | | | | |")
            continue
        for lab, per in r["stats"].items():
            for s in sig:
                st = per.get(f"{s:g}", {})
                L.append(f"| {lab} [{row}] | {s:g} | " + " | ".join(_stat_cells(st)) + f" | {st.get('n_inf', '-')} |")
    L.append("")
    if fig:
        L += [f"![CDF of the cost ratio]({os.path.relpath(fig, results_dir)})", ""]
    cmds = sorted({c for r in entry["results"].values() if r for c in r["commands"]})
    if cmds:
        L += ["Commands:", "", "```", *cmds, "```", ""]
    return L


def write_md(path: str, title: str, body: list[str], cfg: ReproConfig) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as fh:
        fh.write("\n".join([f"# {title}", "", *header(cfg), *body]))


TITLES = {"satellite": "The paper's satellite table (T = 20)", "quad-small": "The paper's Table 3: quadrotor, "
          "small domain, T = 4 / 8 / 16", "quad-large": "The paper's Table 4: quadrotor, large domain, T = 16",
          "noise": "Noise robustness: satellite and large-domain quadrotor"}


def model_name(sub: Sub, row: str, policy: str) -> str:
    """models/ file stem of a row's policy: paper_<sub-table>_<row>[_seed<k>] (letters, digits, - and _)."""
    seed = os.path.basename(os.path.dirname(policy)) if row == "sl" else ""
    return "_".join(p for p in ("paper", sub.key.replace("/", "_"), row, seed) if p)


def ship_rows(cfg: ReproConfig, log=print) -> list[str]:
    """Copy the policy of every finished learned row (a ``.pt`` policy, or PPO's best-validation
    ``.zip``; its last iterate is evaluated, not shipped) into ``cfg.models_dir()`` with a manifest entry: the command that reproduces the row, the commands
    that made the policy, the data seeds, its test-set figures and training CPU.  Returns the
    names shipped."""
    shipped = []
    for table in cfg.tables():
        if table == "noise":
            continue
        for sub in make_subs(table, cfg):
            results = _collected(sub, cfg)["results"]
            for row, label in sub.rows:
                res = results.get(row)
                if res is None or not cfg.wants(row):
                    continue
                for lab, path in res["policies"].items():
                    if not (path.endswith(".pt") or path.endswith("model.zip")):
                        continue
                    name = model_name(sub, row, path)
                    hor = ["--horizons", sub.key.split("/T")[1]] if sub.key.startswith("quad-small/") else []
                    st = res["stats"][lab]
                    extra = {"table": f"benchmarks/results/paper_{table}.md", "row": row, "label": lab,
                             "stages": [c for c in res["commands"] if not c.startswith("oclearn evaluate")
                                        and (row != "sl" or path in c)],  # an SL seed: its own command
                             "seeds": {"train_data": TRAIN_SEED, "val_data": VAL_SEED, "test_data": TEST_SEED,
                                       "test_restarts": TEST_RESTARTS},
                             "test": {k: st.get(k) for k in ("n", "mean", "max", "median", "n_inf")},
                             "cpu_seconds": res.get("train_cpu_s")}
                    cmd = command_line("python", ["-m", "benchmarks.reproduce", "--table", table, *hor, "--rows", row])
                    ship_model.ship(name, os.path.join(ROOT, path) if not os.path.isabs(path) else path, cmd,
                                 note=f"{sub.title}: {lab}", extra=extra, run=os.path.join(ROOT, cfg.out),
                                 models=cfg.models_dir())
                    log(f"shipped {name} ({lab}: mean {fmt(st.get('mean'))}, max {fmt(st.get('max'))})")
                    shipped.append(name)
    return shipped


def run(cfg: ReproConfig, log=print) -> list[str]:
    """Run the requested tables; returns the paths of the reports written."""
    cfg.validate()
    os.makedirs(cfg.out, exist_ok=True)
    written = []
    for table in cfg.tables():
        md = os.path.join(cfg.results_dir(), f"paper_{table}.md")
        if table == "noise":
            body = []
            for entry in run_noise(cfg, log):
                fig = cdf_figure(entry, os.path.join(cfg.results_dir(), f"paper_noise_{entry['table']}.png"))
                body += noise_section(entry, fig, cfg.results_dir())
        else:
            body = []
            for sub in make_subs(table, cfg):
                body += sub_section(run_sub(sub, cfg, log), cfg)
        write_md(md, TITLES[table], body, cfg)
        log(f"report written to {md}")
        written.append(md)
    return written


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit code 2
        sys.stderr.write(f"error: {message}\n")
        sys.exit(2)


def main(argv=None) -> int:
    ap = _Parser(description=__doc__.splitlines()[0])
    ap.add_argument("--table", required=True, help=f"{'|'.join(TABLES)}|all")
    ap.add_argument("--jobs", type=int, default=2, help="factory worker processes")
    ap.add_argument("--out", default=ReproConfig.out, help="run folder (resumable)")
    ap.add_argument("--results", default=None, help="folder of paper_<table>.md (default benchmarks/results; "
                                                    "with --tiny: OUT)")
    ap.add_argument("--tiny", action="store_true", help="miniature sizes (smoke test)")
    ap.add_argument("--rows", default=None, help="comma-separated row ids, started in this order (default: all)")
    ap.add_argument("--horizons", default=None, help="quad-small: comma-separated horizons to run (default 4,8,16)")
    ap.add_argument("--seeds", type=int, default=3, help="training seeds of the uniform SL row")
    ap.add_argument("--do-iters", type=int, default=None, help="DO iterations (default: satellite 2000, quadrotor 1000)")
    ap.add_argument("--parallel", type=int, default=None,
                    help="rows (and data sets) run at once (default 1; with --tiny 2)")
    ap.add_argument("--ppo-timesteps", type=int, default=None, help=f"PPO steps (default {PPO_DEFAULT_STEPS:,})")
    ap.add_argument("--ship", action="store_true",
                    help="train nothing: copy every finished learned row's policy into --models with a manifest entry")
    ap.add_argument("--models", default=None, help="folder of the shipped policies and manifest.json (--ship; "
                                                   "default models/, with --tiny OUT/models)")
    a = ap.parse_args(argv)
    cfg = ReproConfig(table=a.table, jobs=a.jobs, out=a.out, results=a.results, tiny=a.tiny,
                      rows=tuple(r.strip() for r in a.rows.split(",") if r.strip()) if a.rows is not None else None,
                      seeds=a.seeds, do_iters=a.do_iters, ppo_timesteps=a.ppo_timesteps,
                      parallel=a.parallel, ship=a.ship, models=a.models)
    try:
        if a.horizons is not None:
            try:
                cfg.horizons = tuple(int(h) for h in a.horizons.split(",") if h.strip())
            except ValueError:
                raise ValueError(f"--horizons must be comma-separated integers, got {a.horizons!r}") from None
        cfg.validate()
        log = lambda m: print(m, flush=True)  # noqa: E731
        if cfg.ship:
            if not ship_rows(cfg, log):
                raise ValueError(f"--ship: no finished learned row under {cfg.out} (run the table first)")
        else:
            run(cfg, log)
    except ValueError as e:
        sys.stderr.write(f"error: {e}\n")
        return 2
    except RuntimeError as e:
        sys.stderr.write(f"error: {e}\n")
        return 1
    except KeyboardInterrupt:
        sys.stderr.write("error: interrupted; rerun the same command to resume\n")
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
