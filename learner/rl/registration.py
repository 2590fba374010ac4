"""The environments registered with gymnasium: ``gymnasium.make("oclearn/satellite-v0")``.

Importing :mod:`learner.rl` registers one id per built-in problem and a generic one
(:data:`BUILTIN_ENVS`); ``gymnasium.make("learner.rl:oclearn/satellite-v0")`` imports it first
(gymnasium's ``module:id`` form), so no import is needed in the caller's code. Each id makes a
:class:`~learner.rl.env.ControlEnv` and, through ``gymnasium.make_vec``, a batched
:class:`~learner.rl.vector.ControlVectorEnv` (its ``vector_entry_point``)::

    import gymnasium as gym
    import learner.rl  # noqa: F401  (registers the ids)

    env = gym.make("oclearn/satellite-v0", dt=0.05, normalize_obs=True)    # EnvConfig fields
    envs = gym.make_vec("oclearn/quadrotor-small-v0", num_envs=256, device="cuda")
    env = gym.make("oclearn/Control-v0", problem="mypkg.problems:Pendulum", problem_params={"T": 5.0})
    env_id = learner.rl.register_problem("mypkg.problems:Pendulum")      # "oclearn/Pendulum-v0"

Keyword arguments of ``make`` / ``make_vec``: ``problem`` (a name ``get_problem`` resolves:
built-in, ``"module:Class"``, an ``ocfactory.problems`` entry point, or a ``Problem`` instance),
``domain``, ``T`` [s], ``problem_params`` (the problem class's other arguments), ``config`` (an
:class:`~learner.rl.env.EnvConfig`) and any ``EnvConfig`` field, which overrides ``config``'s;
``make_vec`` also takes ``dtype`` ("float64" or "float32"), ``device`` and ``autoreset_mode``.
"""
from __future__ import annotations

import re
from dataclasses import fields, replace
from typing import Any

import gymnasium as gym
import torch

from factory.problems import Problem, get_problem

from learner.rl.env import ControlEnv, EnvConfig
from learner.rl.vector import ControlVectorEnv

NAMESPACE = "oclearn"
# id -> the make() keyword arguments it fixes (the problem and its settings)
BUILTIN_ENVS: dict[str, dict[str, Any]] = {
    f"{NAMESPACE}/satellite-v0": {"problem": "satellite"},
    f"{NAMESPACE}/quadrotor-v0": {"problem": "quadrotor", "domain": "large"},
    f"{NAMESPACE}/quadrotor-small-v0": {"problem": "quadrotor", "domain": "small"},
    f"{NAMESPACE}/lq-v0": {"problem": "lq"},
    f"{NAMESPACE}/Control-v0": {},  # problem= given to make()
}
ENTRY_POINT = "learner.rl.registration:make_env"
VECTOR_ENTRY_POINT = "learner.rl.registration:make_vector_env"
DTYPES = {"float64": torch.float64, "float32": torch.float32}


def env_problem(problem: "str | Problem | None", domain: str | None = None, T: float | None = None,
                problem_params: dict[str, Any] | None = None) -> Problem:
    """The problem an environment id's keyword arguments name (ValueError when none is given)."""
    if problem is None:
        raise ValueError("give the problem: gymnasium.make('oclearn/Control-v0', problem='module:Class')")
    return get_problem(problem, domain=domain, T=T, **(problem_params or {}))


def env_config(config: EnvConfig | None = None, **options: Any) -> EnvConfig:
    """``config`` (default ``EnvConfig()``) with the given fields replaced, validated."""
    known = {f.name for f in fields(EnvConfig)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ValueError(f"unknown environment option(s) {unknown} (EnvConfig fields: {sorted(known)})")
    return replace(config or EnvConfig(), **options).validate()


def make_env(problem: "str | Problem | None" = None, *, domain: str | None = None, T: float | None = None,
             problem_params: dict[str, Any] | None = None, config: EnvConfig | None = None,
             **options: Any) -> ControlEnv:
    """The ``entry_point`` of the registered ids: a :class:`~learner.rl.env.ControlEnv`."""
    return ControlEnv(env_problem(problem, domain, T, problem_params), env_config(config, **options))


def make_vector_env(num_envs: int = 1, problem: "str | Problem | None" = None, *, domain: str | None = None,
                    T: float | None = None, problem_params: dict[str, Any] | None = None,
                    config: EnvConfig | None = None, dtype: "str | torch.dtype" = "float64",
                    device: "str | torch.device" = "cpu", autoreset_mode: Any = "NextStep",
                    **options: Any) -> ControlVectorEnv:
    """The ``vector_entry_point`` of the registered ids: a :class:`~learner.rl.vector.ControlVectorEnv`."""
    if isinstance(dtype, str):
        if dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
        dtype = DTYPES[dtype]
    return ControlVectorEnv(env_problem(problem, domain, T, problem_params), num_envs, env_config(config, **options),
                            dtype=dtype, device=device, autoreset_mode=autoreset_mode)


def register_env(env_id: str, **kwargs: Any) -> str:
    """Register ``env_id`` for :func:`make_env` / :func:`make_vector_env` with these default keyword
    arguments (those given to ``make`` override them); returns ``env_id``."""
    gym.register(id=env_id, entry_point=ENTRY_POINT, vector_entry_point=VECTOR_ENTRY_POINT, kwargs=kwargs)
    return env_id


def register_problem(problem: "str | Problem", env_id: str | None = None, *, domain: str | None = None,
                     T: float | None = None, problem_params: dict[str, Any] | None = None,
                     **options: Any) -> str:
    """Register a (user's) problem with gymnasium; returns its id.

    problem: as ``get_problem`` takes it ("module:Class", a registered name or a ``Problem``
        instance); it is built once here, so a bad one fails now.
    env_id: default ``"oclearn/<Name>-v0"``, Name the class name for a ``"module:Class"`` string,
        else the problem's ``name``.
    domain, T, problem_params, options: fixed defaults of the id (``make`` may override them);
        options are ``EnvConfig`` fields.
    """
    built = env_problem(problem, domain, T, problem_params)
    env_config(**options)  # bad options fail now too
    if env_id is None:
        name = problem.rpartition(":")[2] if isinstance(problem, str) and ":" in problem else built.name
        env_id = f"{NAMESPACE}/{re.sub(r'[^A-Za-z0-9_.-]+', '_', name)}-v0"
    fixed = {"problem": problem, "domain": domain, "T": T, "problem_params": problem_params, **options}
    return register_env(env_id, **{k: v for k, v in fixed.items() if v is not None})


def register_builtin_envs() -> list[str]:
    """Register the ids of :data:`BUILTIN_ENVS` not registered yet; returns them all."""
    for env_id, kwargs in BUILTIN_ENVS.items():
        if env_id not in gym.registry:
            register_env(env_id, **kwargs)
    return list(BUILTIN_ENVS)
