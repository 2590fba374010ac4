"""B closed loops of a problem as a stable-baselines3 ``VecEnv``, stepped in torch.

SB3's ``PPO`` consumes a ``VecEnv`` directly; it wraps anything else, gymnasium's ``VectorEnv``
included, into a ``DummyVecEnv`` that loops over single environments in Python, which is what
this batched version exists to avoid. Needs stable-baselines3 (the ``rl`` extra).
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch
from stable_baselines3.common.vec_env import VecEnv

from factory.problems import Problem

from learner.rl.env import EnvConfig
from learner.rl.loops import TorchLoops, options_per_loop


class BatchedControlEnv(VecEnv):
    """B closed loops of ``problem`` stepped at once in torch: a stable-baselines3 ``VecEnv``.

    The same environment as :class:`~learner.rl.env.ControlEnv` (same spaces, rewards, seeding:
    environment i seeded with ``seed + i`` by :meth:`seed` draws the initial states of a
    ``ControlEnv`` reset with that seed), with SB3's conventions: ``step`` returns (obs (B, n + 1),
    rewards (B,), dones (B,), infos); a finished environment is reset at once, its last observation
    in ``infos[i]["terminal_observation"]`` and its episode cost in ``infos[i]["J"]``.
    ``set_options`` ({"x0": (n,)} per environment, or a list) applies to the next :meth:`reset`.

    dtype: torch dtype of the integration (float64 default; float32 is faster, less exact).
    device: where the states live and the dynamics run (:class:`~learner.rl.loops.TorchLoops`).
    """

    def __init__(self, problem: Problem, num_envs: int, config: EnvConfig | None = None,
                 dtype: torch.dtype = torch.float64, device: "str | torch.device" = "cpu"):
        self.loops = TorchLoops(problem, num_envs, config, dtype, device)
        self.problem, self.config, self.control_spec = problem, self.loops.config, self.loops.spec
        self.dtype = dtype
        self.render_mode = None
        super().__init__(self.loops.num_envs, self.control_spec.observation_space(problem, self.config.blowup),
                         self.control_spec.action_space())
        self.actions: np.ndarray | None = None  # (B, m) of step_async, until step_wait

    def reset(self) -> np.ndarray:
        """Reset every environment (seeds and options set since the last reset apply)."""
        for i, s in enumerate(self._seeds):
            if s is not None:
                self.loops.seed(i, s)
        self.loops.restart(np.arange(self.num_envs), options_per_loop(self._options, self.num_envs))
        self._reset_seeds()
        self._reset_options()
        return self.loops.observe()

    def step_async(self, actions: np.ndarray) -> None:
        self.actions = np.asarray(actions).reshape(self.num_envs, -1)

    def step_wait(self):
        if self.actions is None:
            raise RuntimeError("step_async() first")
        tr = self.loops.advance(self.actions)
        self.actions = None
        dones = tr.terminated
        obs = self.loops.observe()
        infos: list[dict] = [{"diverged": bool(d)} for d in tr.diverged]
        ended = np.flatnonzero(dones)
        for i in ended:
            infos[i].update({"terminal_observation": obs[i].copy(), "J": float(self.loops.J[i]),
                             "TimeLimit.truncated": False})
        if ended.size:
            self.loops.restart(ended)
            obs = self.loops.observe()
        return obs, tr.rewards, dones, infos

    # ---- VecEnv bookkeeping (one batched object: attributes are shared by all environments) ----
    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [getattr(self, attr_name)] * len(list(self._get_indices(indices)))

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        out = getattr(self, method_name)(*method_args, **method_kwargs)
        return [out] * len(list(self._get_indices(indices)))

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False] * len(list(self._get_indices(indices)))

    def states(self) -> np.ndarray:
        """The current states x (B, n)."""
        return self.loops.states()
