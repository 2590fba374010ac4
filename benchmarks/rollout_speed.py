"""Seconds per fine-tuning iteration (closed-loop rollout forward + backward), side by side.

Quadrotor large, T = 16, batch 2048, RK23 (Bogacki-Shampine), rtol = atol = 1e-5, float32, on
the same policy and batch of x0, for
  * torchdiffeq:   odeint(method="bosh3") on the closed-loop right-hand side (plain policy call)
  * ours:          learner.simulation.rollout.rollout, eager (step search under no_grad, accepted steps in
                   the graph)
  * ours-compiled: the same with compile=True (one torch.compile-d graph per whole RK trial)
  (optional: torchdiffeq-fused-rhs, torchdiffeq on our fused right-hand side; torchode)
at each thread count in a fresh process (one fresh inductor cache for the run: the first
compilation is cold),
interleaved (one iteration of each per round, the order rotating) so that the load of a shared
machine hits all of them alike; the median over rounds is reported with the steps each took,
the one-off compilation time and the dynamo frame counts (no recompilation while timing).

    python -m benchmarks.rollout_speed [--batch 2048] [--rounds 5] [--threads 1,2]
        [--policy P.pt] [--impls torchdiffeq,ours,ours-compiled] [--warm-cache]
        [--problem quad] [--out benchmarks/results/rollout_speed.md]

``--problem`` (a name or module:Class, e.g. ``examples.spring_chain:SpringChain`` with its
shipped LQR-residual policy ``--policy models/spring_chain_fit.pt``; ``--T`` applies to a name)
measures another problem and head at that problem's own horizon.

Needs the optional package torchdiffeq (the bench extra; torchode + torchtyping for torchode).
The default policy is a fresh 3 x 64 tanh network (seed 0) whose output layer is scaled by
0.1 (a near-hover controller: a random network at full scale spins the quadrotor up and makes
every integrator take many more steps than a trained policy); pass --policy for a trained one.
"""
from __future__ import annotations

import argparse
import datetime
import gc
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import warnings

import torch

from benchmarks.report import ROOT, load, machine
from factory.problems import get_problem
from learner import Policy
from learner.simulation.rollout import closed_loop_rhs, compile_seconds, rollout


def make_policy(problem, path: str | None):
    if path:
        return Policy.load(path, problem=problem)
    pi = Policy.for_problem(problem, seed=0)
    with torch.no_grad():
        pi.net[-1].weight.mul_(0.1)
        pi.net[-1].bias.mul_(0.1)
    return pi


def plain_rhs(problem, pi):
    """What a user would write for torchdiffeq / torchode: f(t, y) with the policy module."""
    n = problem.n

    def f(t, y):
        x = y[:, :n]
        tt = t.expand(y.shape[0]) if t.dim() == 0 else t
        u = pi(tt, x)
        return torch.cat([problem.f(x, u), problem.L(x, u).unsqueeze(-1)], dim=-1)

    return f


def run_ours(problem, pi, x0, rtol, atol, compile=False):
    r = rollout(pi, problem, x0, method="rk23", rtol=rtol, atol=atol, compile=compile)
    loss = r.J.mean()
    loss.backward()
    return float(loss.detach()), {"steps": r.steps, "rejected": r.rejected, "nfe": r.nfe}


def run_torchdiffeq(problem, pi, x0, rtol, atol, fused=False):
    from torchdiffeq import odeint

    n, B = problem.n, x0.shape[0]
    count = {"nfe": 0}
    if fused:
        rhs = closed_loop_rhs(problem, pi)
        base = lambda t, y: rhs(float(t), y, None)  # noqa: E731
    else:
        base = plain_rhs(problem, pi)

    def f(t, y):
        count["nfe"] += 1
        return base(t, y)

    y0 = torch.cat([x0, x0.new_zeros(B, 1)], dim=1)
    ys = odeint(f, y0, torch.tensor([0.0, problem.T], dtype=x0.dtype), method="bosh3", rtol=rtol, atol=atol)
    yT = ys[-1]
    loss = (yT[:, n] + problem.M(yT[:, :n])).mean()
    loss.backward()
    trials = max(0, (count["nfe"] - 2) // 3)  # bosh3: 1 + 1 (initial step) + 3 per trial (FSAL)
    return float(loss.detach()), {"steps": f"~{trials} trials", "nfe": count["nfe"]}


def run_torchode(problem, pi, x0, rtol, atol):
    import torchode as to
    from torchode.interpolation import ThirdOrderPolynomialInterpolation
    from torchode.single_step_methods.runge_kutta import ButcherTableau, ExplicitRungeKutta

    class Bosh3(ExplicitRungeKutta):
        TABLEAU = ButcherTableau.from_lists(
            c=[0.0, 1 / 2, 3 / 4, 1.0], a=[[], [1 / 2], [0.0, 3 / 4], [2 / 9, 1 / 3, 4 / 9]],
            b=[2 / 9, 1 / 3, 4 / 9, 0.0], b_low_order=[7 / 24, 1 / 4, 1 / 3, 1 / 8])

        def __init__(self, term=None):
            super().__init__(term, Bosh3.TABLEAU)

        def convergence_order(self):
            return 3

        def build_interpolation(self, data):
            return ThirdOrderPolynomialInterpolation.from_k(data.t0, data.dt, data.y0, data.y1, data.k)

    n, B = problem.n, x0.shape[0]
    f = plain_rhs(problem, pi)
    term = to.ODETerm(f)
    solver = to.AutoDiffAdjoint(Bosh3(term), to.IntegralController(atol=atol, rtol=rtol, term=term))
    y0 = torch.cat([x0, x0.new_zeros(B, 1)], dim=1)
    t_eval = torch.tensor([0.0, problem.T], dtype=x0.dtype).repeat(B, 1)
    sol = solver.solve(to.InitialValueProblem(y0=y0, t_eval=t_eval))
    yT = sol.ys[:, -1]
    loss = (yT[:, n] + problem.M(yT[:, :n])).mean()
    loss.backward()
    st = {k: v for k, v in sol.stats.items()}
    acc = st.get("n_accepted")
    return float(loss.detach()), {"steps": f"max {int(acc.max())} / mean {float(acc.float().mean()):.0f} per sample"
                                  if acc is not None else "?", "nfe": int(st.get("n_f_evals", torch.tensor(-1)).max())}


NOTES = """## What the compiled path is, and what was profiled

- Eager, the 3 x 64 tanh MLP is about 2/3 of each right-hand-side evaluation (forward +
  backward; the library tanh costs more than the matrix products), the quadrotor dynamics and
  running cost (about 100 small element-wise ops) the other third; the integrator's own work is
  a few percent.  Every implementation takes about the same number of evaluations (nfe), so
  eager gains are bounded; the compiled path fuses the element-wise work.
- `compile=True` (and `compile=None`, the default, for float32 CPU training rollouts of batch
  >= `learner.simulation.rollout.AUTO_COMPILE_MIN_BATCH`): one `torch.compile`-d graph (inductor, C++ on
  CPU, `dynamic=False`) per whole RK trial: every stage (the fused policy with a rational tanh
  that fuses with its neighbours and has tanh's gradient 1 - y^2, a multiply-add in the
  backward pass instead of the rational's long derivative; dynamics; running cost), the
  stage combinations and the embedded error estimate over the tolerance (a 0-d tensor on
  detached stages: no gradient).
  The step-size control stays in Python: one host sync per trial (the accept / reject
  decision).  t and h enter as 0-d tensors and the first step's y requires grad like every
  later one, so one forward and one backward graph serve the whole rollout (the dynamo frame
  counts above are checked after the warm-up and after the timed rounds).
- Why the former `compile=True` gained only ~6 %: the quadrotor's running cost reads a numpy
  constant (`float(self.u_d[i])`), which dynamo traced as a data-dependent `.item()` and so
  broke every trial into 6 graphs (5 graph breaks) with eager glue in between (the LQ
  problem's `A.tolist()` likewise).  The problem's f and L are now traced once with `make_fx`
  (its numpy constants and Python control flow become graph constants) and that graph is
  inlined into the compiled step: no graph break.  In an earlier run of this script at 1
  thread (same load, before the rational tanh got the 1 - y^2 gradient; not side by side with
  the table above) the compiled step was 1.43x faster than eager and 1.86x faster than
  torchdiffeq (3.79 / 5.40 / 7.05 s).
- Without a working compiler (no C++ compiler, an unsupported Python) the rollout warns once
  and runs eagerly.
- Agreement: compiled and eager give the same steps and agree to round-off (float64: 1e-12 in
  J; float32, rational vs library tanh: ~1e-7 relative in J and the gradient here), tested in
  tests/test_rollout.py with finite differences.
- Memory: the accepted steps' graphs are kept (no checkpoint recomputation); fine at batch 2048
  and a few hundred steps.

Observed: with 2 cores shared with other jobs, 2 intra-op threads make these small-op
workloads much slower (OpenMP threads wait for each other while the other jobs hold the
cores): in a run of this script with --threads 1,2 under a load average of ~11 (stopped for
time), one 2-thread torchdiffeq iteration took 218 s against ~7 s at 1 thread.
"""

IMPLS = {"torchdiffeq": run_torchdiffeq, "ours": run_ours, "ours-compiled": lambda *a: run_ours(*a, compile=True),
         "torchdiffeq-fused-rhs": lambda *a: run_torchdiffeq(*a, fused=True), "torchode": run_torchode}


def graphs() -> int:
    """Frames dynamo has compiled in this process so far (first compilations and recompilations)."""
    from torch._dynamo.utils import counters

    return int(counters["stats"]["unique_graphs"])


def measure(a) -> dict:
    """One thread count, in this process: warm-up (the compiled path's first full iteration
    compiles its forward and backward graphs), then ``a.rounds`` interleaved rounds."""
    torch.set_num_threads(a.threads)
    problem = (get_problem("quad", domain="large", T=a.T or 16.0) if a.problem == "quad"
               else get_problem(a.problem, T=a.T) if a.T else get_problem(a.problem))
    pi = make_policy(problem, a.policy)
    x0 = torch.as_tensor(problem.sample_x0(a.batch, 0), dtype=torch.float32)
    impls = [s.strip() for s in a.impls.split(",") if s.strip()]
    out = {"threads": torch.get_num_threads(), "times": {}, "info": {}, "loss": {}, "skipped": {}}
    for k in list(impls):  # warm-up: lazy imports, allocator, autograd engine, compilation
        try:
            pi.zero_grad(set_to_none=True)
            t0 = time.perf_counter()
            IMPLS[k](problem, pi, x0 if k == "ours-compiled" else x0[:8], a.rtol, a.atol)
            if k == "ours-compiled":
                out["first_compiled"] = time.perf_counter() - t0
                out["compile_forward"] = compile_seconds()
                out["graphs_after_warmup"] = graphs()
                print(f"{a.threads} threads, {k}: first iteration (with compilation) {out['first_compiled']:.1f} s",
                      flush=True)
        except ImportError as e:
            out["skipped"][k] = str(e)
            impls.remove(k)
    out["times"] = {k: [] for k in impls}
    out["load_before"] = load()
    for rnd in range(a.rounds):
        order = impls[rnd % len(impls):] + impls[:rnd % len(impls)]  # rotate: no position bias
        for k in order:
            pi.zero_grad(set_to_none=True)
            gc.collect()
            t0 = time.perf_counter()
            loss, st = IMPLS[k](problem, pi, x0, a.rtol, a.atol)
            dt = time.perf_counter() - t0
            out["times"][k].append(dt)
            out["info"][k], out["loss"][k] = st, loss
            print(f"{a.threads} threads, round {rnd} {k}: {dt:.2f} s  loss {loss:.6g}  {st}", flush=True)
    out["load_after"] = load()
    if "first_compiled" in out:
        out["graphs_after_rounds"] = graphs()
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=2048)
    ap.add_argument("--T", type=float, default=None, help="final time (default: 16 for quad, else the problem's)")
    ap.add_argument("--problem", default="quad", help="quad (the large domain) or another problem")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--rtol", type=float, default=1e-5)
    ap.add_argument("--atol", type=float, default=1e-5)
    ap.add_argument("--threads", default="1,2", help="comma-separated thread counts, each in a fresh process")
    ap.add_argument("--policy", default=None)
    ap.add_argument("--impls", default="torchdiffeq,ours,ours-compiled")
    ap.add_argument("--warm-cache", action="store_true",
                    help="keep inductor's on-disk cache (default: a fresh one per process, a cold compilation)")
    ap.add_argument("--json", default=None, help=argparse.SUPPRESS)  # the child process's result
    ap.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "rollout_speed.md"))
    a = ap.parse_args(argv)
    warnings.filterwarnings("ignore")
    if a.json:  # child: one thread count
        a.threads = int(a.threads)
        with open(a.json, "w") as fh:
            json.dump(measure(a), fh)
        return 0
    runs = []
    cache = tempfile.TemporaryDirectory()  # one fresh inductor cache for the whole run
    for th in [int(s) for s in a.threads.split(",") if s.strip()]:
        with tempfile.TemporaryDirectory() as tmp:
            env = dict(os.environ)
            if not a.warm_cache:
                env["TORCHINDUCTOR_CACHE_DIR"] = cache.name
            cmd = [sys.executable, "-m", "benchmarks.rollout_speed", "--threads", str(th),
                   "--json", os.path.join(tmp, "r.json"), "--batch", str(a.batch), "--T", str(a.T or 0.0),
                   "--rounds", str(a.rounds), "--rtol", str(a.rtol), "--atol", str(a.atol), "--impls", a.impls,
                   "--problem", a.problem] + (["--policy", a.policy] if a.policy else [])
            subprocess.run(cmd, cwd=ROOT, env=env, check=True)
            with open(os.path.join(tmp, "r.json")) as fh:
                runs.append(json.load(fh))
    text = report(a, runs)
    print(text)
    if a.out:
        os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
        with open(a.out, "w") as fh:
            fh.write(text)
    return 0


def report(a, runs: list[dict]) -> str:
    env = "".join(f"{k}={os.environ[k]} " for k in ("OMP_WAIT_POLICY",) if k in os.environ)
    cmd = env + "python -m benchmarks.rollout_speed" + "".join(
        f" --{k} {v}" for k, v in [("batch", a.batch), ("rounds", a.rounds), ("threads", a.threads)]
        + [("problem", a.problem)] * (a.problem != "quad") + [("policy", a.policy)] * bool(a.policy)
        + [("impls", a.impls)] * (a.impls != "torchdiffeq,ours,ours-compiled"))
    lines = ["# Rollout speed: seconds per fine-tuning iteration (forward + backward)", "",
             f"Command: `{cmd}` ({datetime.date.today().isoformat()}), on "
             f"{machine(runs[0].get('load_before', '?') if runs else '?')} when the first thread count started.", "",
             (f"Quadrotor large, T = {a.T or 16.0:g}" if a.problem == "quad" else f"`{a.problem}`")
             + f", batch {a.batch}, RK23 / bosh3, rtol = {a.rtol:g}, atol = {a.atol:g}, "
             f"float32, CPU ({platform.processor() or platform.machine()}, torch {torch.__version__}), "
             f"policy: {a.policy or 'fresh 3x64 tanh, output layer x0.1'}"
             + "".join(f", {k}={os.environ[k]}" for k in ("OMP_WAIT_POLICY",) if k in os.environ)
             + ".  Each thread count runs in a fresh "
             f"process; there, after a warm-up, {a.rounds} interleaved rounds (one iteration of each "
             "implementation per round, the order rotating every round); the median is reported.", ""]
    for r in runs:
        times = r["times"]
        med = {k: statistics.median(v) for k, v in times.items() if v}
        tdq = med.get("torchdiffeq")
        lines += [f"## {r['threads']} thread{'s' if r['threads'] > 1 else ''}", "",
                  f"- load before: `{r['load_before']}`", f"- load after: `{r['load_after']}`", "",
                  "| implementation | s / iteration (median) | all rounds [s] | speed-up vs torchdiffeq | loss | steps | nfe |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for k, m in med.items():
            sp = f"{tdq / m:.2f}x" if tdq else "-"
            lines.append(f"| {k} | {m:.2f} | {', '.join(f'{v:.2f}' for v in times[k])} | {sp} | "
                         f"{r['loss'][k]:.6g} | {r['info'][k].get('steps')} | {r['info'][k].get('nfe')} |")
        if "first_compiled" in r and "ours-compiled" in med:
            fc = r["first_compiled"]
            cold = "the kept inductor cache" if a.warm_cache else (
                "a cold inductor cache" if r is runs[0] else "the inductor cache of the run's first process")
            lines += ["", f"Compilation ({cold}): the "
                      f"first compiled iteration took {fc:.1f} s, i.e. about {fc - med['ours-compiled']:.0f} s of "
                      f"one-off compilation (forward graph {r['compile_forward']:.1f} s, the rest the backward graph); "
                      f"dynamo frames compiled: {r['graphs_after_warmup']} after the warm-up, "
                      f"{r['graphs_after_rounds']} after the timed rounds (no recompilation while timing)."
                      if r["graphs_after_rounds"] == r["graphs_after_warmup"] else
                      f"; RECOMPILED during the timed rounds ({r['graphs_after_warmup']} -> {r['graphs_after_rounds']} frames)."]
            if "ours" in med:
                gain = med["ours"] - med["ours-compiled"]
                if gain > 0:
                    lines.append(f"It pays for itself after about {(fc - med['ours-compiled']) / gain:.0f} iterations "
                                 f"(saving {gain:.2f} s per iteration against eager).")
        for k in ("ours", "ours-compiled"):
            if tdq and k in med:
                sp = tdq / med[k]
                lines.append(f"\n**{k} vs torchdiffeq: {sp:.2f}x faster** (target 2x: {'met' if sp >= 2 else 'not met'}).")
        if r["skipped"]:
            lines.append("\nSkipped: " + "; ".join(f"{k} ({v})" for k, v in r["skipped"].items()))
        lines.append("")
    lines += ["torchdiffeq: `odeint(method=\"bosh3\")` on a plain closed-loop function with the policy module "
              "(what a user would write); ours: `learner.simulation.rollout.rollout` eagerly; ours-compiled: the same with "
              "`compile=True` (one torch.compile-d graph per whole RK trial).", "", NOTES]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
