"""Reinforcement-learning environments for every :class:`~factory.problems.Problem`.

:class:`ControlEnv` is a gymnasium environment of one closed loop (numpy). The batched versions
step B loops at once in torch on the same conventions: :class:`~learner.rl.vector.ControlVectorEnv`
(a ``gymnasium.vector.VectorEnv``) and :class:`~learner.rl.sb3_env.BatchedControlEnv` (a
stable-baselines3 ``VecEnv``), both over :class:`~learner.rl.loops.TorchLoops`. This module needs
gymnasium (the ``rl`` extra, ``pip install -e .[rl]``); only the public problem API is used:
``f``, ``L``, ``M`` (numpy here, torch in the batched loops), the domain box, ``u_d``, the
bounds, ``T``.

Conventions (:class:`EnvConfig` holds the choices):

* **Time grid and control hold.** The horizon [0, T] is cut into N = ceil(T / dt) hold intervals
  of ``dt`` seconds (default 0.1 s; the last one is shorter when dt does not divide T). The action
  taken at t_k = k dt is held constant on [t_k, t_{k+1}] (zero-order hold). An episode is N steps
  and ends with ``terminated=True`` at t = T (a fixed horizon is part of the problem, not a time
  limit: nothing is bootstrapped past T, and ``truncated`` is always False).
* **Observation** (n + 1,) float64: (t [s], x) in the box [0, T] x [-blowup, blowup]^n (a state
  beyond ``blowup`` ends the episode, so every observation lies in it). With
  ``normalize_obs`` it is (2 t / T - 1, 2 (x - lb) / (ub - lb) - 1), lb, ub the domain box (a
  zero-width component, e.g. the quadrotor's initial body rates, widened to lb +- 0.5), the same
  input scaling as the learner's :class:`~learner.model.policy.Policy`.
* **Action** a in [-1, 1]^m (float32), mapped affinely to the control u = c + s a and held:
  where the problem sets control bounds, c and s are the centre and half-width of [u_lb, u_ub]
  (the action box *is* the control-bounds box, normalised, as SB3 advises for its Gaussian
  policies, which start at std 1 and clip to the box); elsewhere c = u_d (a zero action is the
  nominal control) and s = ``u_half_width`` if given, else ``lqr_margin`` (default 2) times the
  largest LQR control over the domain box, |K(0)| max(|x0_lb - x*|, |x0_ub - x*|) per
  component (:class:`~learner.model.lqr.LQRController`; 1 per component where the problem has no LQR,
  e.g. a running cost without a positive-definite control term). Actions outside [-1, 1] are
  clipped, so u always lies in the box [c - s, c + s].
* **Reward** of step k: -int_{t_k}^{t_{k+1}} L(x, u_k) dt, integrated with ``substeps`` classical
  RK4 steps (default 4) on the augmented state (x, c), c' = L(x, u_k), so the cost and the
  state come from the same integrator; the last step also adds -M(x(T)). The episode return is
  -J of the piecewise-constant closed loop, to the accuracy of RK4 at a step of dt / substeps.
* **Divergence guard**: a step that leaves a non-finite state or cost, or a state component
  beyond ``blowup`` (default 1e6, as the evaluator's), terminates the episode with reward
  ``-divergence_penalty`` (default 1e6) in place of the step's cost, ``info["diverged"] = True``,
  and the observation of the last finite state (its time shown as T: the episode is over).
* **Initial states** uniform in the domain box from the environment's ``np_random`` (seeded by
  ``reset(seed=...)``); ``reset(options={"x0": x0})`` starts from a given (n,) state instead.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any
from factory.common.settings import check, setting

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from factory.problems import Problem

from learner.model.policy import safe_range
from learner.model.lqr import LQRController


@dataclass
class EnvConfig:
    """Settings of the environments (see the module docstring for the conventions)."""

    dt: float = setting(0.1, bounds="(0, inf)", unit="s", help="control hold")
    substeps: int = setting(4, bounds="[1, inf)", help="RK4 steps per hold interval")
    u_half_width: float | tuple[float, ...] | None = setting(
        None, none="lqr_margin x the largest LQR control over the domain box",
        help="action half-width where the problem has no control bounds: a number or one per control "
             "(control units)")
    lqr_margin: float = setting(2.0, bounds="(0, inf)", help="factor on the LQR-based half-width")
    normalize_obs: bool = setting(False, help="observation scaled to [-1, 1] on the domain box instead of raw (t, x)")
    blowup: float = setting(1e6, bounds="(0, inf)", help="a state component beyond this magnitude counts as diverged")
    divergence_penalty: float = setting(1e6, bounds="[0, inf)", help="reward (negated) of the step that diverges")

    def validate(self) -> "EnvConfig":
        """Raise ValueError on a bad setting; return self."""
        check(self)
        if self.u_half_width is not None:
            s = np.asarray(self.u_half_width, dtype=float)
            if not (np.all(np.isfinite(s)) and np.all(s > 0)):
                raise ValueError(f"u_half_width must be positive and finite, got {self.u_half_width}")
        return self

    def to_dict(self) -> dict:
        d = asdict(self)
        if isinstance(d["u_half_width"], tuple):
            d["u_half_width"] = list(d["u_half_width"])
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "EnvConfig":
        d = dict(d)
        if isinstance(d.get("u_half_width"), list):
            d["u_half_width"] = tuple(d["u_half_width"])
        return cls(**d)


def lqr_half_width(problem: Problem) -> np.ndarray:
    """(m,) largest LQR control deviation over the domain box: |K(0)| max(|x0_lb - x*|, |x0_ub - x*|);
    ones where the problem's linearisation has no LQR (singular R, failed Riccati) or gives 0."""

    dx = np.maximum(np.abs(problem.x0_lb - problem.x_target), np.abs(problem.x0_ub - problem.x_target))
    try:
        s = np.abs(LQRController(problem).K(0.0)) @ dx
    except (ValueError, np.linalg.LinAlgError, RuntimeError):
        return np.ones(problem.m)
    return np.where(np.isfinite(s) & (s > 1e-12), s, 1.0)


@dataclass(frozen=True)
class ControlSpec:
    """The maps between a problem and its environments (one per (problem, EnvConfig)).

    u_center, u_half: (m,) u = u_center + u_half a for an action a in [-1, 1]^m (inside the
        problem's control bounds; a controller saturates with :meth:`Problem.saturate`).
    obs_center, obs_half: (n + 1,) obs = ((t, x) - obs_center) / obs_half (0 and 1 when raw).
    times: (N + 1,) the hold grid 0 = t_0 < ... < t_N = T [s].
    """

    u_center: np.ndarray
    u_half: np.ndarray
    obs_center: np.ndarray
    obs_half: np.ndarray
    times: np.ndarray

    @property
    def steps(self) -> int:
        """N, the number of hold intervals of an episode."""
        return len(self.times) - 1

    def observe(self, t, x: np.ndarray) -> np.ndarray:
        """Observations (B, n + 1) of times t (scalar or (B,)) [s] and states x (B, n)."""
        x = np.asarray(x, dtype=np.float64)
        t = np.broadcast_to(np.asarray(t, dtype=np.float64), x.shape[:1])
        return (np.concatenate([t[:, None], x], axis=1) - self.obs_center) / self.obs_half

    def control(self, a: np.ndarray) -> np.ndarray:
        """Controls u (B, m) of actions a (B, m), clipped to [-1, 1] (so u is saturated to the bounds)."""
        return self.u_center + self.u_half * np.clip(np.asarray(a, dtype=np.float64), -1.0, 1.0)

    def observation_space(self, problem: Problem, blowup: float) -> spaces.Box:
        """(t, x) in [0, T] x [-blowup, blowup]^n (states beyond end the episode), in observation units."""
        low = (np.concatenate([[0.0], np.full(problem.n, -blowup)]) - self.obs_center) / self.obs_half
        high = (np.concatenate([[problem.T], np.full(problem.n, blowup)]) - self.obs_center) / self.obs_half
        return spaces.Box(low=low, high=high, dtype=np.float64)

    def action_space(self) -> spaces.Box:
        return spaces.Box(low=-1.0, high=1.0, shape=self.u_center.shape, dtype=np.float32)


def control_spec(problem: Problem, config: EnvConfig) -> ControlSpec:
    """The :class:`ControlSpec` of a problem under ``config`` (validated)."""
    config.validate()
    m, n, T = problem.m, problem.n, float(problem.T)
    lb = np.full(m, -np.inf) if problem.u_lb is None else np.asarray(problem.u_lb, dtype=float)
    ub = np.full(m, np.inf) if problem.u_ub is None else np.asarray(problem.u_ub, dtype=float)
    bounded = np.isfinite(lb) & np.isfinite(ub)
    if bounded.all():
        free_half = np.ones(m)  # unused
    elif config.u_half_width is not None:
        free_half = np.broadcast_to(np.asarray(config.u_half_width, dtype=float), (m,))
    else:
        free_half = config.lqr_margin * lqr_half_width(problem)
    u_d = np.asarray(problem.u_d, dtype=float)
    center = np.where(bounded, 0.5 * (np.where(bounded, lb, 0.0) + np.where(bounded, ub, 0.0)), u_d)
    half = np.where(bounded, 0.5 * (np.where(bounded, ub, 0.0) - np.where(bounded, lb, 0.0)), free_half)
    # a one-sided bound: the box around u_d is cut at it
    lo, hi = np.maximum(center - half, lb), np.minimum(center + half, ub)
    center, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    if np.any(half <= 0):
        raise ValueError(f"empty action box for problem {problem.name}: u_d outside its control bounds")
    if config.normalize_obs:
        xl, xu = safe_range(problem.x0_lb, problem.x0_ub)
        obs_center = np.concatenate([[T / 2], (xl + xu) / 2])
        obs_half = np.concatenate([[T / 2], (xu - xl) / 2])
    else:
        obs_center, obs_half = np.zeros(n + 1), np.ones(n + 1)
    ratio = T / config.dt
    N = max(1, int(round(ratio)) if abs(ratio - round(ratio)) < 1e-9 * max(1.0, ratio) else math.ceil(ratio))
    times = np.minimum(np.arange(N + 1) * config.dt, T)
    times[-1] = T
    return ControlSpec(center, half, obs_center, obs_half, times)


def hold_step(problem: Problem, x, u, h, substeps: int):
    """Integrate x' = f(x, u) with u held, and its running cost, over h seconds.

    x (B, n), u (B, m), h (B,) [s]: numpy arrays or torch tensors (the same code runs on both).
    Returns (x(t + h) (B, n), int_t^{t+h} L dt (B,)), by ``substeps`` classical RK4 steps of h /
    substeps on the augmented state (x, c), c' = L(x, u).
    """
    hs = h / substeps
    hx = hs[:, None]
    cost = 0.0 * hs
    for _ in range(substeps):
        k1, l1 = problem.f(x, u), problem.L(x, u)
        x2 = x + 0.5 * hx * k1
        k2, l2 = problem.f(x2, u), problem.L(x2, u)
        x3 = x + 0.5 * hx * k2
        k3, l3 = problem.f(x3, u), problem.L(x3, u)
        x4 = x + hx * k3
        k4, l4 = problem.f(x4, u), problem.L(x4, u)
        x = x + hx / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        cost = cost + hs / 6.0 * (l1 + 2.0 * l2 + 2.0 * l3 + l4)
    return x, cost


def initial_state(problem: Problem, options: dict[str, Any] | None, rng: np.random.Generator,
                  blowup: float) -> np.ndarray:
    """x0 (n,) of a reset: ``options["x0"]`` if given (validated), else uniform in the domain box."""
    if options and options.get("x0") is not None:
        x0 = problem.check_x0(options["x0"])
        if np.abs(x0).max() > blowup:
            raise ValueError(f"x0 has a component beyond the divergence bound {blowup:g}")
        return x0
    return problem.sample_x0(1, rng)[0]


class ControlEnv(gym.Env):
    """One closed loop of ``problem`` as a gymnasium environment (numpy, float64).

    Observation (n + 1,), action (m,) in [-1, 1], reward -int L dt per hold interval and
    -M(x(T)) at the last step (module docstring). ``info``: ``"t"`` [s], ``"diverged"``; at the end
    of an episode also ``"J"``, the episode's cost (-return).
    """

    metadata = {"render_modes": []}

    def __init__(self, problem: Problem, config: EnvConfig | None = None):
        self.problem = problem
        self.config = config or EnvConfig()
        self.control_spec = control_spec(problem, self.config)
        self.observation_space = self.control_spec.observation_space(problem, self.config.blowup)
        self.action_space = self.control_spec.action_space()
        self.render_mode = None
        self._x: np.ndarray | None = None  # (1, n)
        self._k = 0
        self._J = 0.0

    @property
    def state(self) -> np.ndarray:
        """The current state x (n,)."""
        if self._x is None:
            raise RuntimeError("call reset() first")
        return self._x[0].copy()

    def _obs(self) -> np.ndarray:
        return self.control_spec.observe(self.control_spec.times[self._k], self._x)[0]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        x0 = initial_state(self.problem, options, self.np_random, self.config.blowup)
        self._x, self._k, self._J = x0[None, :].copy(), 0, 0.0
        return self._obs(), {"t": 0.0, "diverged": False}

    def step(self, action):
        if self._x is None or self._k >= self.control_spec.steps:
            raise RuntimeError("episode over: call reset()")
        sp, cfg = self.control_spec, self.config
        u = sp.control(np.reshape(action, (1, -1)))
        h = np.array([sp.times[self._k + 1] - sp.times[self._k]])
        last = self._k + 1 == sp.steps
        with np.errstate(all="ignore"):
            x, c = hold_step(self.problem, self._x, u, h, cfg.substeps)
            cost = float(c[0]) + (float(self.problem.M(x)[0]) if last else 0.0)
        diverged = not (np.all(np.isfinite(x)) and math.isfinite(cost) and np.abs(x).max() <= cfg.blowup)
        if diverged:
            self._J += cfg.divergence_penalty
            self._k = sp.steps  # no further steps before reset
            obs = sp.observe(sp.times[-1], self._x)[0]
            return obs, -cfg.divergence_penalty, True, False, {"t": float(sp.times[-1]), "diverged": True, "J": self._J}
        self._x, self._k, self._J = x, self._k + 1, self._J + cost
        info = {"t": float(sp.times[self._k]), "diverged": False}
        if last:
            info["J"] = self._J
        return self._obs(), -cost, last, False, info
