"""PPO (stable-baselines3) on the batched control environment, and its policy as a controller.

::

    from factory.problems import get_problem
    from learner.rl.ppo import PPOConfig, PPOController, train_ppo

    sat = get_problem("sat")
    path = train_ppo(sat, PPOConfig(total_timesteps=2_000_000), "ppo_sat.zip", device="cpu")
    c = PPOController(path, sat)       # u = c(t, x): t scalar or (B,) [s], x (B, n) -> u (B, m)

The model is SB3's ``MlpPolicy`` (separate actor and critic, 3 x 64 tanh as the paper's
networks, on the chosen torch device) trained on :class:`~learner.rl.sb3_env.BatchedControlEnv` (observation scaled to [-1, 1] on
the domain box by default, actions in [-1, 1] mapped onto the control box: see
:mod:`learner.rl.env`). The saved file is SB3's zip, with the problem, the environment settings
and this configuration stored in it (the model attribute ``ocfactory_meta``), so a controller
rebuilds exactly the observation and action maps the policy was trained with.

Needs the ``rl`` extra (``pip install -e .[rl]``).
"""
from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import stable_baselines3 as sb3
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger

from factory.common.files import atomic_write, check_output
from factory.common.interrupt import handled
from factory.problems import Problem
from factory.common.progress import Progress

from factory.common.settings import check, setting
from learner.evaluation.closed_loop import EvalConfig, simulate
from learner.model.device import resolve_device
from learner.model.policy import ACTIVATIONS, versions
from learner.rl.env import EnvConfig, control_spec
from learner.rl.sb3_env import BatchedControlEnv

MODEL_FORMAT = "ocfactory-ppo"
MODEL_VERSION = 1


@dataclass
class PPOConfig:
    """Every PPO hyper-parameter (names as stable-baselines3's ``PPO`` arguments).

    The paper's appendix settings: ``gae_lambda=0.98`` and one epoch per batch (``n_epochs=1``).
    SB3's defaults for the rest: ``learning_rate=3e-4``, ``gamma=0.99``, ``clip_range=0.2``,
    ``batch_size=64``, ``normalize_advantage=True``, ``ent_coef=0``, ``vf_coef=0.5``,
    ``max_grad_norm=0.5``, ``target_kl=None``, ``log_std_init=0`` (std 1 in action units, i.e.
    the half-width of the control box), orthogonal initialisation. ``n_steps=32`` per environment
    with ``n_envs=64`` makes SB3's default rollout of 2048 transitions per update.

    A validation (every ``eval_every`` environment steps) runs the closed loops of
    ``eval_states`` initial states drawn from the problem's box (``eval_seed``) through
    :func:`learner.evaluation.closed_loop.simulate` (DOP853 at ``eval_rtol``) and scores them by
    the mean of J (a blown-up loop scores inf); OUT is the best-scoring model, kept meanwhile
    as ``OUT.best.zip``.  PPO's training cost (stochastic actions) is a poor guide: it can rise
    by orders of magnitude late in a run while the deterministic policy improves.
    """

    total_timesteps: int = setting(1_000_000, bounds="[1, inf)", cli="--timesteps",
                                   help="environment steps in all (summed over the environments; one step is one "
                                        "hold interval env.dt)")
    n_envs: int = setting(64, bounds="[1, inf)", cli="--envs", help="environments stepped at once (batched torch)")
    n_steps: int = setting(32, bounds="[1, inf)", help="steps per environment and update")
    batch_size: int = setting(64, bounds="[1, inf)", help="minibatch size")
    n_epochs: int = setting(1, bounds="[1, inf)", help="passes over each rollout")
    learning_rate: float = setting(3e-4, bounds="(0, inf)", cli="--lr", help="Adam learning rate")
    gamma: float = setting(0.99, bounds="(0, 1]", help="discount factor")
    gae_lambda: float = setting(0.98, bounds="(0, 1]", help="GAE lambda")
    clip_range: float = setting(0.2, bounds="(0, inf)", help="PPO clip range")
    normalize_advantage: bool = setting(True, help="normalise the advantages of each minibatch")
    ent_coef: float = setting(0.0, bounds="[0, inf)", help="entropy coefficient")
    vf_coef: float = setting(0.5, bounds="[0, inf)", help="value-function coefficient")
    max_grad_norm: float = setting(0.5, bounds="(0, inf]", help="largest gradient norm")
    target_kl: float | None = setting(None, bounds="(0, inf)", none="no limit",
                                      help="stop an update's epochs beyond this KL divergence")
    log_std_init: float = setting(0.0, help="initial log standard deviation of the actions")
    width: int = setting(64, bounds="[1, inf)", help="hidden units per layer of the actor and the critic")
    depth: int = setting(3, bounds="[1, inf)", help="hidden layers of the actor and the critic")
    activation: str = setting("tanh", choices=tuple(ACTIVATIONS), help="activation of the hidden layers")
    env: EnvConfig = setting(factory=lambda: EnvConfig(normalize_obs=True),
                             help="the environment (observation scaled to [-1, 1], the rest as EnvConfig())")
    env_dtype: str = setting("float64", choices=("float64", "float32"), help="the environments' integration precision")
    seed: int = setting(0, bounds="[0, inf)", help="seed of the networks, the action noise and the initial states")
    threads: int | None = setting(1, bounds="[1, inf)", none="torch's default", help="torch CPU threads")
    checkpoint_every: int = setting(200_000, bounds="[1, inf)", help="environment steps between saves of OUT.last.zip")
    eval_every: int = setting(500_000, bounds="[0, inf)", cli="--val-every", old=("--eval-every",),
                              help="environment steps between validations of the deterministic policy; OUT is the "
                                   "best one (0: none, OUT is the last)")
    eval_states: int = setting(64, bounds="[1, inf)", cli="--n-val", help="initial states of a validation")
    eval_seed: int = setting(1, bounds="[0, inf)", cli="--val-seed", help="seed of the validation's initial states")
    eval_rtol: float = setting(1e-6, bounds="(0, 1)", cli="--val-rtol", help="tolerance of the validation's closed loops")

    def validate(self) -> "PPOConfig":
        """Raise ValueError on a bad setting; return self."""
        check(self)
        rollout = self.n_steps * self.n_envs
        if rollout < 2 or rollout % self.batch_size:
            raise ValueError(f"n_steps * n_envs = {rollout} must be >= 2 and a multiple of batch_size = {self.batch_size}")
        self.env.validate()
        return self

    def to_dict(self) -> dict:
        d = asdict(self)
        d["env"] = self.env.to_dict()
        return d

    def sb3_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``stable_baselines3.PPO`` (policy network included)."""
        layers = [self.width] * self.depth
        return dict(learning_rate=self.learning_rate, n_steps=self.n_steps, batch_size=self.batch_size,
                    n_epochs=self.n_epochs, gamma=self.gamma, gae_lambda=self.gae_lambda,
                    clip_range=self.clip_range, normalize_advantage=self.normalize_advantage,
                    ent_coef=self.ent_coef, vf_coef=self.vf_coef, max_grad_norm=self.max_grad_norm,
                    target_kl=self.target_kl, seed=self.seed,
                    policy_kwargs=dict(net_arch=dict(pi=layers, vf=layers), activation_fn=ACTIVATIONS[self.activation],
                                       log_std_init=self.log_std_init))


def last_path(out: str) -> str:
    """The resumable checkpoint beside ``out``: ``ppo.zip`` -> ``ppo.last.zip``."""
    root, ext = os.path.splitext(out)
    return root + ".last" + (ext or ".zip")


def best_path(out: str) -> str:
    """The best-validation model so far beside ``out``: ``ppo.zip`` -> ``ppo.best.zip``."""
    root, ext = os.path.splitext(out)
    return root + ".best" + (ext or ".zip")


@dataclass(frozen=True)
class RunFiles:
    """The files of one training run: the model ``out``, its resumable checkpoint ``last``, the
    best-validating model so far ``best`` and the validation history ``history`` (.csv)."""

    out: str
    last: str
    best: str
    history: str

    @classmethod
    def beside(cls, out: str) -> "RunFiles":
        """The files of a run writing ``out`` (ValueError for a path that cannot be written)."""
        out = check_output(out, "PPO model")
        return cls(out, check_output(last_path(out), "PPO checkpoint"), check_output(best_path(out), "PPO best model"),
                   os.path.splitext(out)[0] + ".csv")


class _Validation:
    """The deterministic policy's closed loops from fixed initial states: mean J (inf if any
    loop blows up), by the same evaluator as every controller."""

    def __init__(self, problem: Problem, cfg: PPOConfig):
        self.problem = problem
        self.x0 = problem.sample_x0(cfg.eval_states, cfg.eval_seed)  # (eval_states, n)
        self.config = EvalConfig(rtol=cfg.eval_rtol, atol=cfg.eval_rtol)

    def __call__(self, model: PPO) -> float:
        J = simulate(self.problem, PPOController(model, self.problem), self.x0, config=self.config).J
        return float(np.mean(J)) if np.all(np.isfinite(J)) else float("inf")


class _Report(BaseCallback):
    """Progress (environment steps, mean cost J of the last 100 finished episodes), periodic
    saves and validations (``validate(model)`` every ``eval_every`` steps, the best model kept
    by ``keep(model)``; history rows (steps, validation mean J, training J) in ``self.state``)."""

    def __init__(self, bar: Progress, save, every: int, validate=None, eval_every: int = 0, keep=None,
                 state: dict | None = None):
        super().__init__()
        self.bar, self.save, self.every = bar, save, every
        self.validate, self.eval_every, self.keep = validate, eval_every, keep
        self.state = state if state is not None else {"best": None, "best_steps": None, "history": []}
        self.costs: list[float] = []
        self.next_save = every
        self.next_eval = eval_every

    def _on_training_start(self) -> None:
        self.next_save = self.num_timesteps + self.every
        self.next_eval = self.num_timesteps + self.eval_every

    def check(self, model: PPO) -> None:
        """Validate ``model`` now; keep it if it is the best so far."""
        score = self.validate(model)
        train = float(np.mean(self.costs)) if self.costs else float("nan")
        self.state["history"].append([int(model.num_timesteps), score, train])
        best = self.state["best"]
        model.ocfactory_meta["validation"] = self.state  # saved with every model from here on
        if best is None or score < best:
            self.state.update(best=score, best_steps=int(model.num_timesteps))
            self.keep(model)
        self.bar.message(f"validation at {model.num_timesteps} steps: mean J {score:.6g} "
                         f"(best {self.state['best']:.6g} at {self.state['best_steps']})")

    def _on_step(self) -> bool:
        self.costs.extend(i["J"] for i in self.locals["infos"] if "J" in i)
        self.costs = self.costs[-100:]
        fields = {"J": float(np.mean(self.costs))} if self.costs else {}
        self.bar.update(self.training_env.num_envs, **fields)
        if self.validate is not None and self.num_timesteps >= self.next_eval:
            self.check(self.model)
            self.next_eval = self.num_timesteps + self.eval_every
        if self.num_timesteps >= self.next_save:
            self.save(self.model)
            self.next_save = self.num_timesteps + self.every
        return True


def save_model(model: PPO, path: str) -> None:
    """Write ``model`` to ``path`` (SB3's zip, atomically)."""
    with atomic_write(path, "PPO model") as tmp:
        with open(tmp, "wb") as fh:
            model.save(fh)


def load_model(path: str, device: "str | torch.device" = "cpu") -> PPO:
    """The SB3 PPO model of a file written by :func:`train_ppo`, its policy on ``device``.

    Raises ValueError for a missing, unreadable or foreign file (no ocfactory settings in it).
    """
    if not os.path.isfile(path):
        raise ValueError(f"no PPO model at {path}")
    dev = resolve_device(device)
    try:
        model = PPO.load(path, device=dev)
    except Exception as e:  # SB3 raises many kinds on a corrupt or foreign zip
        raise ValueError(f"cannot read PPO model {path}: {type(e).__name__}: {e}".splitlines()[0]) from None
    meta = getattr(model, "ocfactory_meta", None)
    if not isinstance(meta, dict) or meta.get("format") != MODEL_FORMAT:
        raise ValueError(f"{path} is not an ocfactory PPO model (no problem and environment settings in it)")
    return model


def model_metadata(problem: Problem, cfg: PPOConfig) -> dict[str, Any]:
    """What a model file records (``model.ocfactory_meta``): its format, the problem, the
    environment and PPO settings, the package versions."""
    return {"format": MODEL_FORMAT, "format_version": MODEL_VERSION, "problem": problem.describe(),
            "problem_key": problem.key(), "env": cfg.env.to_dict(), "ppo": cfg.to_dict(),
            "versions": {**versions(), "stable_baselines3": sb3.__version__, "gymnasium": gym.__version__}}


def _same_run(a: dict, b: dict) -> bool:
    """Equal configurations apart from the run's length, threads and checkpoint spacing."""
    skip = {"total_timesteps", "threads", "checkpoint_every", "eval_every"}
    return {k: v for k, v in a.items() if k not in skip} == {k: v for k, v in b.items() if k not in skip}


def new_model(env: BatchedControlEnv, cfg: PPOConfig, meta: dict[str, Any], device: torch.device) -> PPO:
    """A fresh SB3 PPO model of ``cfg`` on ``env``, its networks on ``device``."""
    model = PPO("MlpPolicy", env, device=device, verbose=0, **cfg.sb3_kwargs())
    model.ocfactory_meta = meta
    return model


def resumed_model(files: RunFiles, env: BatchedControlEnv, meta: dict[str, Any],
                  device: torch.device) -> tuple[PPO, dict | None]:
    """The checkpoint ``files.last`` continued on ``env`` with ``meta``, and its validation state
    (None if it has none or the best model's file is gone). ValueError when it was trained with
    other settings (see :func:`train_ppo`) or on another problem."""
    model = load_model(files.last, device)
    old = model.ocfactory_meta
    if old.get("problem_key") != meta["problem_key"] or not _same_run(old["ppo"], meta["ppo"]):
        raise ValueError(f"{files.last} was trained with other settings or another problem; "
                         "delete it or train without resume")
    model.set_env(env)
    state = old.get("validation")
    if state is not None and state.get("best_steps") is not None and not os.path.isfile(files.best):
        state = None  # the best model's file is gone: validation starts afresh
    model.ocfactory_meta = meta
    return model, state


def _learn(model: PPO, total: int, report: _Report, files: RunFiles, bar: Progress) -> None:
    """Train ``model`` up to ``total`` environment steps; on Ctrl-C / SIGTERM save
    ``files.last`` and re-raise the KeyboardInterrupt."""
    done = int(model.num_timesteps)
    try:
        if done < total:
            model.learn(total - done, callback=report, reset_num_timesteps=not done)
    except KeyboardInterrupt:
        save_model(model, files.last)
        bar.message(f"interrupted at {model.num_timesteps} steps; saved {files.last}; rerun with resume to continue")
        raise


def _write_outputs(model: PPO, report: _Report, files: RunFiles) -> None:
    """The end of a run: ``files.last`` and ``files.out`` (the best-validating model, after a last
    validation of the final one, with the history written, or the final model without validation)."""
    if report.validate is not None:
        hist = report.state["history"]
        if not hist or hist[-1][0] != model.num_timesteps:
            report.check(model)  # the last model competes too
        _write_history(files.history, hist)
        save_model(model, files.last)
        with atomic_write(files.out, "PPO model") as tmp:
            shutil.copyfile(files.best, tmp)
    else:
        save_model(model, files.out)
        save_model(model, files.last)


def train_ppo(problem: Problem, config: PPOConfig | None = None, out: str = "ppo.zip", *,
              resume: bool = False, verbosity: int | None = None, device: "str | torch.device" = "cpu") -> str:
    """Train SB3 PPO on ``problem`` and save the model to ``out`` (SB3's zip, written atomically).

    ``OUT.last.zip`` is saved every ``config.checkpoint_every`` environment steps and on Ctrl-C or
    SIGTERM (:func:`factory.common.interrupt.handled`; the KeyboardInterrupt is re-raised after it);
    ``resume=True`` continues from it up to ``config.total_timesteps`` (refused if it was made
    with other settings: anything but ``total_timesteps``, ``threads``, ``checkpoint_every`` and
    ``eval_every``). A resumed run starts fresh episodes and rollouts, so it is not bit-identical
    to an uninterrupted one. With ``config.eval_every`` the deterministic policy is validated
    every so many steps and at the end; OUT is the best-validating model (kept meanwhile as
    ``OUT.best.zip``; the validation history in ``OUT`` with the extension ``.csv`` and in the
    model's ``ocfactory_meta["validation"]``), otherwise the last one. ``device``: where the
    policy and value networks train (:func:`learner.model.device.resolve_device`; the
    environments integrate on the CPU). Returns ``out``. Raises ValueError on a bad
    configuration, output path or device.
    """
    cfg = (config or PPOConfig()).validate()
    files = RunFiles.beside(out)
    dev = resolve_device(device)
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    env = BatchedControlEnv(problem, cfg.n_envs, cfg.env, dtype=getattr(torch, cfg.env_dtype))
    env.seed(cfg.seed)
    meta = model_metadata(problem, cfg)
    if resume and os.path.exists(files.last):
        model, state = resumed_model(files, env, meta, dev)
    else:
        model, state = new_model(env, cfg, meta, dev), None
    model.set_logger(Logger(folder=None, output_formats=[]))  # SB3's default makes a folder at every learn()
    validate = _Validation(problem, cfg) if cfg.eval_every else None
    with handled(), Progress("ppo", cfg.total_timesteps, int(model.num_timesteps), verbosity=verbosity) as bar:
        report = _Report(bar, lambda m: save_model(m, files.last), cfg.checkpoint_every, validate, cfg.eval_every,
                         lambda m: save_model(m, files.best), state)
        if state is not None:
            model.ocfactory_meta["validation"] = report.state
        _learn(model, cfg.total_timesteps, report, files, bar)
        _write_outputs(model, report, files)
    return files.out


def _write_history(path: str, rows: list) -> None:
    with atomic_write(path, "PPO validation history") as tmp:
        with open(tmp, "w") as fh:
            fh.write("steps,val_mean_J,train_J\n")
            fh.writelines(f"{s},{v:.9g},{t:.9g}\n" for s, v, t in rows)


class PPOController:
    """A trained PPO policy as a feedback controller ``u = c(t, x)`` (deterministic action).

    ``c(t, x)``: t a scalar or (B,) [s], x (B, n) numpy -> u (B, m) (or x (n,) -> u (m,)): the mean
    action of the policy on the observation of (t, x), mapped to the control box and saturated to
    the problem's bounds, as in training (:class:`~learner.rl.env.ControlSpec`). Usable by
    :func:`learner.evaluation.closed_loop.simulate` like any other controller;
    ``PPOController(path, problem)`` is the loader of PPO model files for the evaluator.

    path_or_model: a file written by :func:`train_ppo` or an SB3 ``PPO`` model from it.
    problem: must be the problem it was trained on (ValueError otherwise).
    device: where a model read from a file runs (a given model stays where it is).
    """

    name = "ppo"
    saturates = True  # learner.evaluation.closed_loop.simulate need not

    def __init__(self, path_or_model: "str | os.PathLike | PPO", problem: Problem,
                 device: "str | torch.device" = "cpu"):
        model = path_or_model if isinstance(path_or_model, PPO) else load_model(os.fspath(path_or_model), device)
        meta = getattr(model, "ocfactory_meta", None)
        if not isinstance(meta, dict):
            raise ValueError("the PPO model has no ocfactory settings (train it with learner.rl.ppo.train_ppo)")
        if meta["problem_key"] != problem.key():
            raise ValueError(f"the PPO model was trained on {json.dumps(meta['problem'])}, not on {problem!r}")
        self.model, self.problem, self.meta = model, problem, meta
        self.spec = control_spec(problem, EnvConfig.from_dict(meta["env"]))

    def __call__(self, t, x) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        single = x.ndim == 1
        X = np.atleast_2d(x)
        obs = self.spec.observe(t, X).astype(np.float32)
        a, _ = self.model.predict(obs, deterministic=True)
        u = self.problem.saturate(self.spec.control(a))
        return u[0] if single else u
