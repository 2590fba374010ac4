"""oclearn: neural feedback controllers for optimal control problems (torch).

Deployment API::

    from learner import Policy
    pi = Policy.load("ft.pt")
    u = pi(t, x)          # numpy or torch; t (B,), x (B, n) -> u (B, m); or unbatched

The package face: ``Policy``; the functions ``rollout``, ``rollout_cost``, ``pretrain``,
``direct``, ``finetune``, ``export_policy``, ``adaptive``, ``run_pipeline_demo``, ``resolve_device``;
the result ``RolloutResult``; the configurations ``NetConfig``, ``SLConfig``, ``DOConfig``,
``FinetuneConfig``, ``AdaptiveConfig``, ``DemoConfig``.  ``rollout`` and ``adaptive`` share their
module's name, so they are bound here at import (a later ``import learner.simulation.rollout`` then leaves
the function in place); the rest is imported lazily, so that ``import learner`` only needs torch
and numpy.  The modules themselves: ``sys.modules["learner.simulation.rollout"]``, ``learner.training.train``, ...
"""
from learner.workflows.adaptive import AdaptiveConfig, adaptive
from learner.model.policy import Policy
from learner.simulation.rollout import RolloutResult, rollout, rollout_cost

_EAGER = ["Policy", "rollout", "rollout_cost", "RolloutResult", "adaptive", "AdaptiveConfig"]
_LAZY = {"pretrain": "train", "direct": "train", "finetune": "train",
         "NetConfig": "config", "SLConfig": "config", "DOConfig": "config", "FinetuneConfig": "config",
         "DemoConfig": "pipeline", "run_pipeline_demo": "pipeline",
         "export_policy": "export", "resolve_device": "device"}

__all__ = [*_EAGER, *_LAZY]


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'learner' has no attribute {name!r}")
