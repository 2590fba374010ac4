"""oclearn: neural feedback controllers for optimal control problems (torch).

Deployment::

    from learner import Policy
    pi = Policy.load("ft.pt")
    u = pi(t, x)          # numpy or torch; t (B,), x (B, n) -> u (B, m); or unbatched

Training and evaluation::

    from learner import pretrain, finetune, evaluate, SLConfig, FinetuneConfig
    pi = pretrain("data.h5", "sl.pt", SLConfig(epochs=200))
    cfg, why = pretrain_config("data.h5")   # what oclearn pretrain uses: the best recipe for the data
    ft = finetune("sl.pt", "ft.pt", FinetuneConfig(iters=100))
    evaluate(["sl.pt", "ft.pt"], "test.h5", "report")

The names below are the public API; the subpackages (``model``, ``simulation``, ``training``,
``evaluation``, ``workflows``, ``rl``; docs/design.md) are private.  ``Policy`` is bound at
import; the rest on first use (PEP 562), so that ``import learner`` for deployment needs torch,
numpy and the problem definitions only, not CasADi, h5py or scipy.
"""
from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from learner.model.policy import Policy

#: public name -> the module that defines it
_EXPORTS = {
    "rollout": "learner.simulation.rollout", "rollout_cost": "learner.simulation.rollout",
    "RolloutResult": "learner.simulation.rollout",
    "pretrain": "learner.training.train", "direct": "learner.training.train",
    "finetune": "learner.training.train",
    "NetConfig": "learner.training.config", "SLConfig": "learner.training.config",
    "DOConfig": "learner.training.config", "FinetuneConfig": "learner.training.config",
    "pretrain_config": "learner.training.recipe", "finetune_config": "learner.training.recipe",
    "EvalConfig": "learner.evaluation.closed_loop", "simulate": "learner.evaluation.closed_loop",
    "evaluate_policies": "learner.evaluation.closed_loop",
    "evaluate_controllers": "learner.evaluation.closed_loop",
    "adaptive": "learner.workflows.adaptive", "AdaptiveConfig": "learner.workflows.adaptive",
    "fit": "learner.workflows.fit", "FitConfig": "learner.workflows.fit",
    "DemoConfig": "learner.workflows.pipeline", "run_pipeline_demo": "learner.workflows.pipeline",
    "export_policy": "learner.model.export", "resolve_device": "learner.model.device",
    "SafetyFilter": "learner.model.safety",
}
#: public aliases: name -> (module, name there)
_ALIASES = {"evaluate": ("learner.evaluation.closed_loop", "evaluate_policies")}
__all__ = ["Policy", *_EXPORTS, *_ALIASES]

if TYPE_CHECKING:  # for type checkers and IDEs; at run time the names load on first use
    from learner.evaluation.closed_loop import EvalConfig, evaluate_controllers, evaluate_policies, simulate
    from learner.evaluation.closed_loop import evaluate_policies as evaluate
    from learner.model.device import resolve_device
    from learner.model.export import export_policy
    from learner.model.safety import SafetyFilter
    from learner.simulation.rollout import RolloutResult, rollout, rollout_cost
    from learner.training.config import DOConfig, FinetuneConfig, NetConfig, SLConfig
    from learner.training.recipe import finetune_config, pretrain_config
    from learner.training.train import direct, finetune, pretrain
    from learner.workflows.adaptive import AdaptiveConfig, adaptive
    from learner.workflows.fit import FitConfig, fit
    from learner.workflows.pipeline import DemoConfig, run_pipeline_demo


def __getattr__(name: str):
    module, attr = _ALIASES.get(name) or (_EXPORTS.get(name), name)
    if module is None:
        raise AttributeError(f"module 'learner' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
