"""B closed loops of a problem as one ``gymnasium.vector.VectorEnv`` (gymnasium >= 1.0 API), in torch.

:class:`ControlVectorEnv` behaves as ``gymnasium.vector.SyncVectorEnv`` over B
:class:`~learner.rl.env.ControlEnv` (same observations, rewards, flags and infos, with the same
seeds) while stepping all loops at once with :class:`~learner.rl.loops.TorchLoops` (states on
any torch device). ``metadata["autoreset_mode"]`` states how finished episodes restart
(``gymnasium.vector.AutoresetMode``):

* ``NEXT_STEP`` (default, as gymnasium's own vector environments): the step that ends an episode
  returns its last observation; the next ``step`` call resets that environment (its action is
  ignored, reward 0, ``terminated`` False) and returns the new episode's first observation.
* ``SAME_STEP``: the ending step resets at once and returns the new first observation, the last
  one in ``infos["final_obs"]`` (an object array, None elsewhere) and the ending step's infos in
  ``infos["final_info"]``, masks ``infos["_final_obs"]``, ``infos["_final_info"]``.
* ``DISABLED``: finished environments wait for ``reset(options={"reset_mask": mask})``; stepping
  one before raises RuntimeError.

``infos`` holds arrays over the environments with a mask ``"_key"`` each (gymnasium's layout):
``"t"`` [s] and ``"diverged"`` always, ``"J"`` (the episode's cost) where an episode ended.
``reset(seed=s)`` seeds environment i with s + i (or takes a list of B seeds);
``reset(options={"x0": x0})`` starts every environment from the (n,) state x0, or environment i
from row i of a (B, n) array.
"""
from __future__ import annotations

from typing import Any, Sequence

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from factory.problems import Problem

from learner.rl.env import EnvConfig
from learner.rl.loops import TorchLoops, Transition, options_per_loop


def seeds_per_env(seed: "int | Sequence[int | None] | None", num_envs: int) -> list[int | None]:
    """Gymnasium's vector seeding: None for none, s -> s, s + 1, ..., or one seed per environment."""
    if seed is None:
        return [None] * num_envs
    if isinstance(seed, (int, np.integer)):
        return [int(seed) + i for i in range(num_envs)]
    seeds = list(seed)
    if len(seeds) != num_envs:
        raise ValueError(f"{len(seeds)} seeds for {num_envs} environments")
    return seeds


def reset_mask(options: dict | None, num_envs: int) -> np.ndarray:
    """The (B,) bool mask of the environments a reset concerns (``options["reset_mask"]``, else all)."""
    mask = None if options is None else options.get("reset_mask")
    if mask is None:
        return np.ones(num_envs, dtype=bool)
    if not (isinstance(mask, np.ndarray) and mask.dtype == np.bool_ and mask.shape == (num_envs,)):
        raise ValueError(f"options['reset_mask'] must be a numpy bool array of shape ({num_envs},)")
    if not mask.any():
        raise ValueError("options['reset_mask'] selects no environment")
    return mask


def masked_info(values: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One info entry in gymnasium's vector layout: the values (zero where unset) and the mask."""
    return np.where(mask, values, np.zeros_like(values)), mask.copy()


class ControlVectorEnv(gym.vector.VectorEnv):
    """B closed loops of ``problem`` as a gymnasium ``VectorEnv`` stepped in torch (module docstring).

    num_envs: B. config: the environments' settings (:class:`~learner.rl.env.EnvConfig`).
    dtype: torch dtype of the integration (float64 default; float32 is faster, less exact).
    device: where the states live and the dynamics run ("cpu", "cuda", ...).
    autoreset_mode: a ``gymnasium.vector.AutoresetMode`` or its value ("NextStep", "SameStep", "Disabled").
    """

    def __init__(self, problem: Problem, num_envs: int, config: EnvConfig | None = None, *,
                 dtype: torch.dtype = torch.float64, device: "str | torch.device" = "cpu",
                 autoreset_mode: "AutoresetMode | str" = AutoresetMode.NEXT_STEP):
        self.loops = TorchLoops(problem, num_envs, config, dtype, device)
        self.problem, self.config, self.control_spec = problem, self.loops.config, self.loops.spec
        self.num_envs = self.loops.num_envs
        self.autoreset_mode = AutoresetMode(autoreset_mode)
        self.metadata = {"render_modes": [], "autoreset_mode": self.autoreset_mode}
        self.render_mode = None
        self.single_observation_space = self.control_spec.observation_space(problem, self.config.blowup)
        self.single_action_space = self.control_spec.action_space()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.ended = np.zeros(self.num_envs, dtype=bool)  # (B,) episodes that ended and await their reset

    def reset(self, *, seed: "int | Sequence[int | None] | None" = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset the environments (all, or those of ``options["reset_mask"]``): (obs (B, n + 1), infos)."""
        mask = reset_mask(options, self.num_envs)
        seeds = seeds_per_env(seed, self.num_envs)
        if isinstance(seed, (int, np.integer)):
            super().reset(seed=int(seed))  # the vector's own np_random, as gymnasium's base class
        per_env = options_per_loop(options, self.num_envs)
        idx = np.flatnonzero(mask)
        for i in idx:
            if seeds[i] is not None:
                self.loops.seed(int(i), seeds[i])
        self.loops.restart(idx, [per_env[i] for i in idx])
        self.ended[mask] = False
        infos: dict[str, Any] = {}
        infos["t"], infos["_t"] = masked_info(self.loops.times_now(), mask)
        infos["diverged"], infos["_diverged"] = masked_info(np.zeros(self.num_envs, dtype=bool), mask)
        return self.loops.observe(), infos

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One hold interval of every environment: (obs, rewards, terminated, truncated, infos),
        arrays over the B environments (``truncated`` always False: the horizon is fixed)."""
        mode, waiting = self.autoreset_mode, np.flatnonzero(self.ended)
        if mode == AutoresetMode.DISABLED and waiting.size:
            raise RuntimeError(f"environments {waiting.tolist()} ended: reset them with "
                               "options={'reset_mask': mask} before stepping")
        active = None
        if mode == AutoresetMode.NEXT_STEP and waiting.size:
            self.loops.restart(waiting)
            active = ~self.ended
        tr = self.loops.advance(actions, active)
        infos = self.step_infos(tr)
        if mode == AutoresetMode.SAME_STEP and tr.terminated.any():
            infos = self.restart_ended(tr.terminated, infos)
            self.ended[:] = False
        else:
            self.ended = tr.terminated.copy()
        return self.loops.observe(), tr.rewards, tr.terminated.copy(), np.zeros(self.num_envs, dtype=bool), infos

    def step_infos(self, tr: Transition) -> dict[str, Any]:
        """The infos of a step: t and diverged of every environment, J of those whose episode ended."""
        everyone = np.ones(self.num_envs, dtype=bool)
        infos: dict[str, Any] = {}
        infos["t"], infos["_t"] = masked_info(self.loops.times_now(), everyone)
        infos["diverged"], infos["_diverged"] = masked_info(tr.diverged, everyone)
        if tr.terminated.any():
            infos["J"], infos["_J"] = masked_info(self.loops.J, tr.terminated)
        return infos

    def restart_ended(self, ended: np.ndarray, infos: dict[str, Any]) -> dict[str, Any]:
        """SAME_STEP: the infos with the ended episodes' last observations and infos moved to
        ``final_obs`` / ``final_info``, those environments restarted (their infos now the reset's)."""
        obs = self.loops.observe()
        final_obs = np.full(self.num_envs, None, dtype=object)
        for i in np.flatnonzero(ended):
            final_obs[i] = obs[i].copy()
        final_info = {key: (value & ended if key.startswith("_") else value.copy()) for key, value in infos.items()}
        for key in ("t", "diverged"):
            final_info[key] = np.where(ended, final_info[key], np.zeros_like(final_info[key]))
        self.loops.restart(np.flatnonzero(ended))
        reset_infos = {"t": self.loops.times_now(), "_t": np.ones(self.num_envs, dtype=bool),
                       "diverged": np.where(ended, False, infos["diverged"]),
                       "_diverged": np.ones(self.num_envs, dtype=bool)}
        return {**reset_infos, "final_obs": final_obs, "_final_obs": ended.copy(),
                "final_info": final_info, "_final_info": ended.copy()}

    def states(self) -> np.ndarray:
        """The current states x (B, n)."""
        return self.loops.states()

    def close_extras(self, **kwargs: Any) -> None:
        """Nothing to release (no subprocesses)."""
