"""oclearn: neural feedback controllers for optimal control problems (torch).

Deployment API::

    from learner import Policy
    pi = Policy.load("ft.pt")
    u = pi(t, x)          # numpy or torch; t (B,), x (B, n) -> u (B, m); or unbatched

Training entry points live in :mod:`learner.train` (``pretrain``, ``direct``, ``finetune``),
rollouts in :mod:`learner.rollout`, configurations in :mod:`learner.config`; they are imported
lazily so that ``import learner`` only needs torch and numpy.
"""
from .policy import Policy

__all__ = ["Policy", "rollout", "pretrain", "direct", "finetune", "SLConfig", "DOConfig", "FinetuneConfig"]

_LAZY = {"rollout": "rollout", "RolloutResult": "rollout", "evaluate_cost": "rollout",
         "pretrain": "train", "direct": "train", "finetune": "train",
         "SLConfig": "config", "DOConfig": "config", "FinetuneConfig": "config",
         "export_policy": "export"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'learner' has no attribute {name!r}")
