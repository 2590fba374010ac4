"""Environment steps per second: one gymnasium ControlEnv (numpy) against BatchedControlEnv (torch).

Satellite by default (T = 20, dt = 0.1 s, 4 RK4 sub-steps per hold: 200 steps an episode), the
same random actions (uniform in [-0.2, 0.2]) for every implementation, interleaved rounds so
that the load of a shared machine hits all alike; the median over rounds is reported. One
"environment step" is one hold interval of one closed loop: the batched rate counts B per call.
``--ppo-steps N`` adds the end-to-end rate of ``train_ppo`` (rollouts + PPO updates) with the
default PPOConfig (B = 64) over N environment steps.

    python -m benchmarks.env_speed [--problem sat] [--batch 64,1024] [--steps 200]
        [--rounds 3] [--threads 1] [--ppo-steps 20480] [--out benchmarks/results/env_speed.md]

Needs the ``rl`` extra.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time

import numpy as np
import torch

from benchmarks.report import load
from factory.problems import get_problem
from learner.rl.env import ControlEnv
from learner.rl.sb3_env import BatchedControlEnv
from learner.rl.ppo import PPOConfig, train_ppo


def single_rate(problem, steps: int, rng: np.random.Generator) -> float:
    """Steps per second of one ControlEnv over ``steps`` steps (resetting at episode ends)."""
    env = ControlEnv(problem)
    env.reset(seed=0)
    actions = rng.uniform(-0.2, 0.2, size=(steps, problem.m)).astype(np.float32)
    t = time.perf_counter()
    for a in actions:
        if env.step(a)[2]:
            env.reset()
    return steps / (time.perf_counter() - t)


def batched_rate(problem, B: int, steps: int, rng: np.random.Generator, dtype: torch.dtype) -> float:
    """Environment steps per second (B per call) of BatchedControlEnv over ``steps`` calls."""
    env = BatchedControlEnv(problem, B, dtype=dtype)
    env.seed(0)
    env.reset()
    actions = rng.uniform(-0.2, 0.2, size=(steps, B, problem.m)).astype(np.float32)
    t = time.perf_counter()
    for a in actions:
        env.step(a)
    return B * steps / (time.perf_counter() - t)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default="sat")
    ap.add_argument("--batch", default="64,1024", help="comma-separated batch sizes B")
    ap.add_argument("--steps", type=int, default=200, help="steps (calls) per measurement")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--ppo-steps", type=int, default=0, help="also time train_ppo over this many env steps")
    ap.add_argument("--out", default="benchmarks/results/env_speed.md")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    problem = get_problem(args.problem)
    batches = [int(b) for b in args.batch.split(",")]
    impls = [("ControlEnv (numpy, 1 env)", lambda rng: single_rate(problem, args.steps, rng))]
    for B in batches:
        for name, dt in (("float64", torch.float64), ("float32", torch.float32)):
            impls.append((f"BatchedControlEnv (torch {name}, B = {B})",
                          lambda rng, B=B, dt=dt: batched_rate(problem, B, args.steps, rng, dt)))
    before = load()
    rates: dict[str, list[float]] = {name: [] for name, _ in impls}
    for r in range(args.rounds):
        order = impls[r % len(impls):] + impls[:r % len(impls)]
        for name, fn in order:
            rates[name].append(fn(np.random.default_rng(r)))
            print(f"round {r}: {name}: {rates[name][-1]:.4g} steps/s", file=sys.stderr)
    ppo_rate = None
    if args.ppo_steps:
        cfg = PPOConfig(total_timesteps=args.ppo_steps, threads=args.threads)
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            train_ppo(problem, cfg, os.path.join(tmp, "ppo.zip"), verbosity=0)
            ppo_rate = args.ppo_steps / (time.perf_counter() - t)
    after = load()
    base = statistics.median(rates[impls[0][0]])
    cmd = "python -m benchmarks.env_speed " + " ".join(argv if argv is not None else sys.argv[1:])
    lines = [
        "# Environment speed: single gymnasium env vs batched torch env",
        "",
        f"`{cmd}`",
        "",
        f"{problem!r}, dt = 0.1 s, 4 RK4 sub-steps per hold, {args.steps} steps (calls) per measurement, "
        f"median of {args.rounds} interleaved rounds; CPU ({platform.machine()}, torch {torch.__version__}, "
        f"{args.threads} thread(s)).",
        "",
        f"- load before: `{before}`",
        f"- load after: `{after}`",
        "",
        "| implementation | env steps / s (median) | all rounds | vs single |",
        "| --- | --- | --- | --- |",
    ]
    for name, _ in impls:
        med = statistics.median(rates[name])
        lines.append(f"| {name} | {med:.4g} | {', '.join(f'{v:.4g}' for v in rates[name])} | {med / base:.1f}x |")
    if ppo_rate is not None:
        lines += ["", f"train_ppo end to end (default PPOConfig: B = 64, n_steps 32, batch 64, 1 epoch, "
                  f"float64 env), {args.ppo_steps} env steps: **{ppo_rate:.4g} env steps / s** "
                  f"({ppo_rate * 3600 / 1e6:.3g} M steps per CPU-hour at {args.threads} thread(s))."]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text)


if __name__ == "__main__":
    main()
