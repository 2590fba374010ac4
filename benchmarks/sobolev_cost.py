"""Cost of the gain (Sobolev) SL loss and of the LQR-residual head, side by side in one run.

Times, on in-memory samples of a problem's size (t on a grid of --points per trajectory as in
the factory's files, x in the x0 box; u, K random: the cost does not depend on the values),
with the paper's 3 x 64 tanh network in float32:

- one SL epoch: plain MSE on u (today's loss) / + the gain term with the exact Jacobian of
  ``Policy.jacobian`` (reverse mode by hand when m <= n; ``learner.training.train.sobolev_terms``) /
  + the gain term with ``torch.func.vmap(jacrev)`` (the reference way), for both heads;
- rollout-style policy calls (all states share t, forward + backward), the fused closure of
  each head;
- one closed-loop rollout, forward + backward, fixed-step RK4 (--steps steps, so both heads
  take the same steps), as in a fine-tuning iteration.

Medians of interleaved rounds (the order rotates every round).  Writes a Markdown table.

    python -m benchmarks.sobolev_cost --problem quad --domain small --samples 16384 --batch 4096 \\
        --rollout-batch 512 --steps 200 --calls 20 --rounds 3 --out benchmarks/results/sobolev_cost.md
"""
from __future__ import annotations

import argparse
import copy
import datetime
import platform
import statistics
import time

import numpy as np
import torch

from benchmarks.report import load
from factory.problems import get_problem
from learner.model.policy import Policy
from learner.simulation.rollout import rollout
from learner.training.train import sobolev_terms


def jac_func(policy: Policy, t: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """u (B, m) and du/dx (B, m, n) by torch.func.vmap(jacrev) (reverse mode per sample)."""
    def one(ti, xi):
        u = policy(ti, xi)
        return u, u

    J, u = torch.func.vmap(torch.func.jacrev(one, argnums=1, has_aux=True))(t, x)
    return u, J


def epoch_fn(policy: Policy, data, batch: int, mode: str, gen: torch.Generator):
    T_, X_, U_, K_ = data
    opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    sc = policy.u_scale
    gsc = (0.5 * (policy.x_ub - policy.x_lb)).unsqueeze(0) / sc.unsqueeze(1)

    def run():
        perm = torch.randperm(len(T_), generator=gen)
        for j in range(0, len(T_), batch):
            idx = perm[j:j + batch]
            t, x, u, K = T_[idx], X_[idx], U_[idx], K_[idx]
            if mode == "plain":
                loss = (((policy(t, x) - u) / sc) ** 2).mean()
            elif mode == "gain-exact":
                lu, lg = sobolev_terms(policy, t, x, u, K)
                loss = lu + lg
            else:
                up, J = jac_func(policy, t, x)
                loss = (((up - u) / sc) ** 2).mean() + (((J - K) * gsc) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default="quad")
    ap.add_argument("--domain", default=None, help="the quadrotor's domain (large | small)")
    ap.add_argument("--samples", type=int, default=65536)
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--points", type=int, default=101, help="time points per trajectory")
    ap.add_argument("--rollout-batch", type=int, default=2048)
    ap.add_argument("--calls", type=int, default=50, help="policy calls per rollout-style timing")
    ap.add_argument("--steps", type=int, default=100, help="RK4 steps of the rollout timing")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    p = get_problem(a.problem, domain=a.domain) if a.domain else get_problem(a.problem)
    rng = np.random.default_rng(0)
    S, n, m = a.samples, p.n, p.m
    # t on a common grid of --points per trajectory, as in the factory's files
    data = (torch.as_tensor(np.resize(np.linspace(0, p.T, a.points), S), dtype=torch.float32),
            torch.as_tensor(p.sample_x0(S, 1), dtype=torch.float32),
            torch.as_tensor(rng.normal(size=(S, m)), dtype=torch.float32),
            torch.as_tensor(rng.normal(size=(S, m, n)), dtype=torch.float32))
    pols = {h: Policy.for_problem(p, seed=0, head=h).float() for h in ("plain", "lqr-residual")}
    gen = torch.Generator().manual_seed(0)
    cases = {}
    for h, pi in pols.items():  # each case trains its own copy; the rollouts use the fresh policies
        for mode in ("plain", "gain-exact", "gain-vmap-jacrev"):
            cases[f"SL epoch, head {h}, loss {mode}"] = epoch_fn(copy.deepcopy(pi), data, a.batch, mode, gen)
    xr = torch.as_tensor(p.sample_x0(a.rollout_batch, 2), dtype=torch.float32)
    for h, pi in pols.items():
        def call(pi=pi):
            f = pi.fused()
            tot = 0.0
            for k in range(a.calls):
                u = f(p.T * k / a.calls, xr)
                tot = tot + u.square().mean()
            tot.backward()
        cases[f"{a.calls} rollout calls (B={a.rollout_batch}, shared t, fwd+bwd), head {h}"] = call
    for h, pi in pols.items():
        def ro(pi=pi):
            r = rollout(pi, p, xr, method="rk4", step_size=p.T / a.steps)
            torch.log(r.J).mean().backward()
        cases[f"rollout RK4 {a.steps} steps (B={a.rollout_batch}, fwd+bwd), head {h}"] = ro
    for h, pi in pols.items():  # the fresh policies' closed loops must stay finite at this step
        with torch.no_grad():
            rollout(pi, p, xr, method="rk4", step_size=p.T / a.steps)
    names = list(cases)
    times = {k: [] for k in names}
    load0 = load()
    for r in range(a.rounds):
        order = names[r % len(names):] + names[:r % len(names)]
        for k in order:
            t0 = time.perf_counter()
            cases[k]()
            times[k].append(time.perf_counter() - t0)
    load1 = load()
    med = {k: statistics.median(v) for k, v in times.items()}
    base_sl = names[0]
    lines = [f"# Cost of the gain (Sobolev) SL loss and of the LQR-residual head",
             "",
             f"Command: `python -m benchmarks.sobolev_cost --problem {a.problem}"
             f"{' --domain ' + a.domain if a.domain else ''} --samples {a.samples} "
             f"--batch {a.batch} --points {a.points} --rollout-batch {a.rollout_batch} --calls {a.calls} --steps {a.steps} "
             f"--rounds {a.rounds} --threads {a.threads}`",
             f"Date: {datetime.date.today().isoformat()}; machine: the shared 2-core machine ({platform.machine()}, "
             f"torch {torch.__version__}, {a.threads} thread(s)); problem {p.name} {p.params_json()} (n = {n}, m = {m}), "
             f"3 x 64 tanh, float32, {S} samples, batch {a.batch}.",
             f"Median of {a.rounds} interleaved rounds.",
             "",
             f"- load before: `{load0}`",
             f"- load after: `{load1}`",
             "",
             "\"vs plain\": against the plain head with the plain loss (SL rows) or the plain head's same case.",
             "",
             "| case | median [s] | all rounds [s] | vs plain |",
             "| --- | --- | --- | --- |"]
    for k in names:
        base = base_sl if k.startswith("SL") else (names[names.index(k) - 1] if "lqr-residual" in k else k)
        lines.append(f"| {k} | {med[k]:.3f} | {', '.join(f'{v:.3f}' for v in times[k])} | {med[k] / med[base]:.2f}x |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text)


if __name__ == "__main__":
    main()
