"""Seconds per fine-tuning iteration (closed-loop rollout forward + backward).

Quadrotor, large domain, T = 16, batch 2048, RK23 (Bogacki-Shampine), rtol = atol = 1e-5,
float32, on the same policy and batch of x0, for
  * ours:        learner.rollout.rollout (step search under no_grad, accepted steps in the graph)
  * torchdiffeq: odeint(method="bosh3") on the closed-loop right-hand side (plain policy call)
  * torchode:    AutoDiffAdjoint with a Bosh3 tableau and per-sample step sizes
interleaved (one iteration of each per round) so that the load of a shared machine hits all
of them alike; the median over rounds is reported with the number of steps each took.

    .venv/bin/python benchmarks/rollout_speed.py [--batch 2048] [--rounds 3] [--policy P.pt]
        [--impls ours,torchdiffeq,torchode] [--threads 2] [--out benchmarks/results/rollout_speed.md]

Needs the optional packages torchdiffeq and torchode (+ torchtyping) for the baselines.
The default policy is a fresh 3 x 64 tanh network (seed 0) whose output layer is scaled by
0.1 (a near-hover controller: a random network at full scale spins the quadrotor up and makes
every integrator take many more steps than a trained policy); pass --policy for a trained one.
"""
from __future__ import annotations

import argparse
import gc
import warnings
import os
import platform
import statistics
import subprocess
import sys
import time

import torch

from factory.problems import get_problem
from learner import Policy
from learner.rollout import closed_loop_rhs, rollout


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


NOTES = """## What was profiled and tried

Profile first (cProfile and per-call timings, quadrotor large T=16, 1 thread):

- Per right-hand-side evaluation at batch 2048 (forward + backward): the 3 x 64 tanh MLP is about
  2/3 of the time (about 2.8 ms forward + 2.8 ms backward: 4 addmm + 3 tanh), the quadrotor
  dynamics and running cost (about 100 small element-wise ops through the problem shim) the
  other third.  The integrator's own work (stage combinations, error norm) is a few percent.
  So at the same number of evaluations no integrator can be much more than ~1.6x faster than
  another in eager mode; the gains have to come from fewer ops per evaluation, from not
  back-propagating through what does not need it, and from fusing the small ops.
- torch.profiler, one eager iteration at batch 2048 (self CPU): aten::tanh 23 %, mm (backward)
  22 %, addmm 12 %, mul 9 %, copy_ + _to_copy 8 % (about 8 per evaluation: the problems'
  numpy float64 constants such as `self.u_d[i]` become float64 0-d tensors that are cast to
  float32 on every use; plain Python floats in factory/problems would remove them), the
  autograd engine's small nodes most of the rest.  The library tanh (Sleef, ~5.6 ns per float32
  element on this AVX2 CPU) costs more than the matrix products.
- At batch 256 the shim's `ops.pack` (torch.broadcast_shapes from torch._refs, pure Python)
  was ~20 % of the forward: the closed-loop right-hand side now stacks the (B,) components
  directly (one torch.stack for f and L together) and falls back to the shim only for constants.

Kept:

- Fused policy evaluation: the input scaling, the time input and the output scaling / u_d are
  folded into the first and last layer once per rollout (differentiably), so each evaluation is
  4 addmm + 3 tanh with no cat / scaling ops (`Policy.fused_params`).
- Step-size search under no_grad: the error estimate and the step-size controller are constants
  to autograd and a rejected trial's graph is dropped at once, so the backward pass only visits
  the accepted steps.  torchdiffeq keeps the step-size computation in the graph (its backward
  also runs through the error estimates, rejected trials included).
- Stage combinations with `torch.add(..., alpha=h * a_ij)` (one op per term), FSAL reuse.
- `compile=True` (CLI `--compile`): the whole RK trial (3 stages of policy + dynamics + running
  cost) as one `torch.compile`-d graph (inductor, C++ on CPU): about 1.35x faster than eager
  per iteration but 30-125 s of one-off compilation for this graph on this loaded 2-core
  machine (190 s for the 7-stage RK45 with noise; again for every new batch size; inductor's
  cache makes reruns cheaper), so it is off by default and pays off for long runs (fine-tuning 100+
  iterations, DO).  Inside the compiled graph tanh is a rational approximation (Eigen's 13/6,
  3.6e-7 max abs error, float32 only) made of + and * so that it fuses with its neighbours
  (its gain within the compiled graph was within the noise: ~2.0 -> 1.94 s).  Compiled and
  eager agree to 1.5e-6 in J and 1.3e-5 in the gradient (satellite, float32).
- Memory: the accepted steps' graphs are kept (no torch-ACA-style checkpoint recomputation,
  which would cost one more forward per step); fine at batch 2048 and a few hundred steps.
- Tried and dropped for the eager path: tanh as 2 sigmoid(2x) - 1 (0.56 vs 0.82 ms per
  2048 x 64 layer, ~7 % per iteration, but changes the activation's rounding; not worth it).

Observed, not a code change: with 2 cores shared with other jobs, 2 intra-op threads made these
small-op workloads 5-10x slower and very noisy (OpenMP contention); the table uses 1 thread.

Not tried (no time / no GPU here): CUDA graphs, a hand-written fused MLP backward, PI step
control, per-sample step sizes in our loop (torchode's approach: more total work on CPU here).
"""

IMPLS = {"ours": run_ours, "ours-compiled": lambda *a: run_ours(*a, compile=True), "torchdiffeq": run_torchdiffeq,
         "torchdiffeq-fused-rhs": lambda *a: run_torchdiffeq(*a, fused=True), "torchode": run_torchode}


def load() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "?"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=2048)
    ap.add_argument("--T", type=float, default=16.0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--rtol", type=float, default=1e-5)
    ap.add_argument("--atol", type=float, default=1e-5)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--policy", default=None)
    ap.add_argument("--impls", default="ours,torchdiffeq,torchode")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "rollout_speed.md"))
    a = ap.parse_args(argv)
    warnings.filterwarnings("ignore")
    if a.threads:
        torch.set_num_threads(a.threads)
    problem = get_problem("quad", domain="large", T=a.T)
    pi = make_policy(problem, a.policy)
    x0 = torch.as_tensor(problem.sample_x0(a.batch, 0), dtype=torch.float32)
    impls = [s.strip() for s in a.impls.split(",") if s.strip()]
    times = {k: [] for k in impls}
    info, losses = {}, {}
    # warm-up (first-call costs: lazy imports, allocator, autograd engine) on a small batch
    for k in list(impls):
        try:
            t0 = time.perf_counter()
            IMPLS[k](problem, pi, x0 if k == "ours-compiled" else x0[:8], a.rtol, a.atol)
            if k == "ours-compiled":
                print(f"{k}: warm-up with compilation {time.perf_counter() - t0:.1f} s", flush=True)
        except ImportError as e:
            print(f"{k}: skipped ({e})", flush=True)
            impls.remove(k)
    times = {k: [] for k in impls}
    load_before = load()
    print(f"load before: {load_before}", flush=True)
    for rnd in range(a.rounds):
        order = impls[rnd % len(impls):] + impls[:rnd % len(impls)]  # rotate: no position bias
        for k in order:
            pi.zero_grad(set_to_none=True)
            gc.collect()
            t0 = time.perf_counter()
            try:
                loss, st = IMPLS[k](problem, pi, x0, a.rtol, a.atol)
            except ImportError as e:
                print(f"{k}: skipped ({e})", flush=True)
                times[k] = None
                impls = [i for i in impls if i != k]
                continue
            dt = time.perf_counter() - t0
            times[k].append(dt)
            info[k], losses[k] = st, loss
            print(f"round {rnd} {k}: {dt:.2f} s  loss {loss:.6g}  {st}", flush=True)
    load_after = load()
    print(f"load after: {load_after}", flush=True)
    med = {k: statistics.median(v) for k, v in times.items() if v}
    ref = med.get("ours")
    lines = ["# Rollout speed: seconds per fine-tuning iteration (forward + backward)", "",
             f"Quadrotor large, T = {a.T:g}, batch {a.batch}, RK23 / bosh3, rtol = {a.rtol:g}, atol = {a.atol:g}, "
             f"float32, CPU ({platform.processor() or platform.machine()}, torch {torch.__version__}, "
             f"{torch.get_num_threads()} threads), policy: {a.policy or 'fresh 3x64 tanh, output layer x0.1'}.",
             f"Median of {a.rounds} interleaved rounds (the order rotates every round).", "",
             f"- load before: `{load_before}`", f"- load after: `{load_after}`", "",
             "| implementation | s / iteration (median) | all rounds [s] | vs ours | loss | steps | nfe |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for k, m in med.items():
        ratio = f"{m / ref:.2f}x" if ref else "-"
        lines.append(f"| {k} | {m:.2f} | {', '.join(f'{v:.2f}' for v in times[k])} | {ratio} | {losses[k]:.6g} | "
                     f"{info[k].get('steps')} | {info[k].get('nfe')} |")
    tdq = med.get("torchdiffeq")
    for k in ("ours", "ours-compiled"):
        if tdq and k in med:
            sp = tdq / med[k]
            lines.append(f"\n**{k} vs torchdiffeq: {sp:.2f}x faster** (target 2x: {'met' if sp >= 2 else 'not met'}).")
    lines += ["", "Ratios > 1 mean slower than ours.  torchdiffeq: plain closed-loop function with the policy "
              "module; torchdiffeq-fused-rhs: the same integrator on our fused right-hand side (isolates the "
              "integrator); torchode: per-sample step sizes (steps per sample), Bosh3 tableau added here.", "",
              NOTES]
    text = "\n".join(lines)
    print(text)
    if a.out:
        os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
        with open(a.out, "w") as fh:
            fh.write(text)
    return med


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
