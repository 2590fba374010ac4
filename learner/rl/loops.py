"""B closed loops of one problem stepped at once in torch: the state behind the batched environments.

:class:`TorchLoops` holds the states (B, n) as one torch tensor on a chosen device and steps every
loop by one hold interval with the same RK4 code as :class:`~learner.rl.env.ControlEnv`
(:func:`~learner.rl.env.hold_step` runs on numpy arrays and torch tensors alike), so loop i
seeded with s gives the rewards of a ``ControlEnv`` reset with seed s, to rounding.
:class:`~learner.rl.vector.ControlVectorEnv` (gymnasium) and
:class:`~learner.rl.sb3_env.BatchedControlEnv` (stable-baselines3) add their APIs' conventions.
Observations, rewards and flags leave as numpy arrays (the spaces' type).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
from gymnasium.utils import seeding

from factory.problems import Problem

from learner.model.device import resolve_device
from learner.rl.env import EnvConfig, control_spec, hold_step, initial_state


@dataclass(frozen=True)
class Transition:
    """What one hold interval of the loops gave, numpy (B,) each.

    rewards: -int L dt (and -M(x(T)) at the last step; -divergence_penalty where the loop
        diverged; 0 where the loop was not stepped). terminated: the episode ended (t = T or
        diverged). diverged: the divergence guard ended it.
    """

    rewards: np.ndarray
    terminated: np.ndarray
    diverged: np.ndarray


def options_per_loop(options: "dict | Sequence[dict | None] | None", num_envs: int) -> list[dict | None]:
    """One reset-options dict per loop: a list of B dicts as it is; one dict for all loops, its
    ``"x0"`` either one (n,) state for all or a (B, n) array of one state per loop."""
    if options is None or isinstance(options, dict):
        x0 = None if options is None else options.get("x0")
        if x0 is not None and np.ndim(x0) == 2:
            if len(x0) != num_envs:
                raise ValueError(f"options['x0'] has {len(x0)} states for {num_envs} environments")
            return [{**options, "x0": row} for row in np.asarray(x0, dtype=float)]
        return [options] * num_envs
    options = list(options)
    if len(options) != num_envs:
        raise ValueError(f"{len(options)} reset options for {num_envs} environments")
    return options


class TorchLoops:
    """B closed loops of ``problem`` under ``config`` (:mod:`learner.rl.env` conventions).

    x: (B, n) states, ``dtype`` on ``device`` (a diverged loop keeps its last finite state).
    k: (B,) numpy int64, hold intervals done (N = ``spec.steps``: the episode is over).
    J: (B,) numpy float64, the episode's cost so far (-return).
    rngs: one numpy generator per loop, drawing its initial states.
    """

    def __init__(self, problem: Problem, num_envs: int, config: EnvConfig | None = None,
                 dtype: torch.dtype = torch.float64, device: "str | torch.device" = "cpu"):
        if not (isinstance(num_envs, (int, np.integer)) and not isinstance(num_envs, bool) and num_envs >= 1):
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if dtype not in (torch.float64, torch.float32):
            raise ValueError(f"dtype must be torch.float64 or torch.float32, got {dtype}")
        self.problem, self.num_envs = problem, int(num_envs)
        self.config = config or EnvConfig()
        self.spec = control_spec(problem, self.config)
        self.dtype, self.device = dtype, resolve_device(device)
        self.rngs = [seeding.np_random(None)[0] for _ in range(self.num_envs)]
        self.x = torch.zeros(self.num_envs, problem.n, dtype=dtype, device=self.device)
        self.k = np.zeros(self.num_envs, dtype=np.int64)
        self.J = np.zeros(self.num_envs)
        self.times = self.tensor(self.spec.times)  # (N + 1,) [s]
        self.u_center, self.u_half = self.tensor(self.spec.u_center), self.tensor(self.spec.u_half)  # (m,)

    def tensor(self, a: Any) -> torch.Tensor:
        """``a`` as a tensor of the loops' dtype and device."""
        return torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=self.dtype, device=self.device)

    def seed(self, i: int, seed: int | None) -> None:
        """Reseed loop i's generator (``seeding.np_random(seed)``, as ``gymnasium.Env.reset``)."""
        self.rngs[i] = seeding.np_random(seed)[0]

    def restart(self, indices: Sequence[int] | np.ndarray, options: Sequence[dict | None] | None = None) -> None:
        """Start the loops ``indices`` afresh at t = 0: x0 from their ``options[j]["x0"]`` if given,
        else drawn from their own generator (``options`` aligned with ``indices``)."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size == 0:
            return
        opts = [None] * idx.size if options is None else list(options)
        x0 = np.stack([initial_state(self.problem, o, self.rngs[i], self.config.blowup) for i, o in zip(idx, opts)])
        self.x[torch.as_tensor(idx, device=self.device)] = self.tensor(x0)
        self.k[idx], self.J[idx] = 0, 0.0

    def states(self) -> np.ndarray:
        """The current states x (B, n), float64 numpy."""
        return self.x.detach().cpu().numpy().astype(np.float64)

    def times_now(self) -> np.ndarray:
        """The loops' current times t_k (B,) [s] (T for a finished episode)."""
        return self.spec.times[self.k]

    def observe(self) -> np.ndarray:
        """Observations (B, n + 1) of the loops' current (t, x)."""
        return self.spec.observe(self.times_now(), self.states())

    def advance(self, actions: np.ndarray, active: np.ndarray | None = None) -> Transition:
        """One hold interval of every loop, or of those where the (B,) bool mask ``active`` is set
        (the others keep their state, reward 0). ``actions`` (B, m), clipped to [-1, 1]."""
        B, sp, cfg = self.num_envs, self.spec, self.config
        on = np.ones(B, dtype=bool) if active is None else np.asarray(active, dtype=bool)
        a = self.tensor(np.asarray(actions).reshape(B, -1)).clamp(-1.0, 1.0)  # (B, m)
        kk = np.minimum(self.k, sp.steps - 1)  # a finished loop that is not stepped indexes the last interval
        k = torch.as_tensor(kk, device=self.device)
        h = self.times[k + 1] - self.times[k]  # (B,) [s]
        x, c = hold_step(self.problem, self.x, self.u_center + self.u_half * a, h, cfg.substeps)
        last = kk + 1 == sp.steps
        if last.any():
            c = c + torch.where(torch.as_tensor(last, device=self.device), self.problem.M(x), 0.0)
        c, xn = c.cpu().numpy().astype(np.float64), x.cpu().numpy()  # rewards are float64 in any dtype
        with np.errstate(invalid="ignore"):
            finite = np.isfinite(xn).all(axis=1) & np.isfinite(c) & (np.abs(xn).max(axis=1) <= cfg.blowup)
        diverged = on & ~finite
        rewards = np.where(on, np.where(diverged, -cfg.divergence_penalty, -c), 0.0)
        keep = torch.as_tensor(on & finite, device=self.device)
        self.x = torch.where(keep[:, None], x, self.x)
        self.k = np.where(on, np.where(diverged, sp.steps, kk + 1), self.k)
        self.J = self.J - rewards
        return Transition(rewards, on & (self.k >= sp.steps), diverged)
