"""A problem's path constraints as a penalty in the running cost, for the rollouts of direct
optimisation and fine-tuning.

:class:`Penalised` is the problem with L + w sum_j max(g_j, 0)^2, a quadratic exterior penalty
of fixed weight w (``DOConfig.constraint_weight``; no schedule): its minimisers violate an
active constraint by about lambda / (2 w), lambda the constraint's multiplier, so the weight
sets how close a fine-tuned loop stays; the evaluation reports what it reached
(:func:`learner.evaluation.closed_loop.evaluate_controllers`).
"""
from __future__ import annotations

from factory.problems.ops import ops_for

__all__ = ["Penalised", "penalised"]


class Penalised:
    """``problem`` with the running cost L(x, u) + ``weight`` sum_j max(g_j(x, u), 0)^2 (g:
    :meth:`factory.problems.Problem.g_entries`); every other member is the problem's own, and
    the key says the weight (caches keep the two apart)."""

    def __init__(self, problem, weight: float):
        self._base, self.weight = problem, float(weight)

    def __getattr__(self, name):
        return getattr(self._base, name)

    def key(self) -> str:
        return f"{self._base.key()}|penalty={self.weight!r}"

    def _L(self, x, u, ops):
        L = self._base._L(x, u, ops)
        for gj in self._base.g_entries(x, u, ops):
            v = ops.maximum(gj, 0.0)
            L = L + self.weight * v * v
        return L

    def L(self, x, u):
        """Running cost with the penalty: x (batch, n), u (batch, m) -> (batch,)."""
        ops = ops_for(x)
        return self._L(ops.unpack(x), ops.unpack(u), ops)


def penalised(problem, weight: float):
    """``problem`` itself without path constraints (or with weight 0), else :class:`Penalised`."""
    return Penalised(problem, weight) if problem.n_g and weight > 0 else problem
