"""Problems, each defined once (dynamics, costs, domain) for the solver and the learner.

``get_problem(name, domain=None, T=None)`` resolves:
  * built-in names: ``sat``/``satellite``, ``quad``/``quadrotor`` (domain ``large``/``small``),
    ``lq`` (linear-quadratic toy);
  * ``"package.module:ClassName"`` for a user's own :class:`Problem` subclass, or
    ``"package.module:attribute"`` for an instance (e.g. made by :meth:`Problem.from_functions`)
    or a function of no arguments that returns one;
  * names registered under the ``ocfactory.problems`` entry-point group.
"""
from __future__ import annotations

from factory.problems.base import FunctionProblem, Problem, canonical_name, problem_key
from factory.problems.lq import LinearQuadratic
from factory.problems.ops import get_ops, ops_for
from factory.problems.quadrotor import Quadrotor
from factory.problems.registry import ALIASES, BUILTIN, from_description, get_problem, require_rebuildable
from factory.problems.satellite import Satellite

__all__ = ["Problem", "FunctionProblem", "canonical_name", "problem_key", "Satellite", "Quadrotor", "LinearQuadratic",
           "get_problem", "from_description", "require_rebuildable", "get_ops", "ops_for", "BUILTIN", "ALIASES"]
