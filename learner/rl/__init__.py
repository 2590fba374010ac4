"""Reinforcement-learning baseline: gymnasium environments (single and batched) and PPO.

Importing this package registers the environments with gymnasium (:mod:`learner.rl.registration`):
``gymnasium.make("oclearn/satellite-v0")``, ``"oclearn/quadrotor-v0"``,
``"oclearn/quadrotor-small-v0"``, ``"oclearn/lq-v0"``, ``"oclearn/Control-v0"`` (with
``problem="module:Class"``), and any problem through :func:`register_problem`;
``gymnasium.make_vec`` gives the torch-batched :class:`ControlVectorEnv`. Needs gymnasium (the ``rl``
extra); :mod:`learner.rl.ppo` and :mod:`learner.rl.sb3_env` also need stable-baselines3.

May import the rest of the learner; nothing imports it but the CLI and the tests.
"""
from learner.rl.env import ControlEnv, EnvConfig
from learner.rl.registration import BUILTIN_ENVS, make_env, make_vector_env, register_builtin_envs, register_problem
from learner.rl.vector import ControlVectorEnv

__all__ = ["BUILTIN_ENVS", "ControlEnv", "ControlVectorEnv", "EnvConfig", "make_env", "make_vector_env",
           "register_problem"]

register_builtin_envs()
