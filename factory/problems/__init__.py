"""Problems, each defined once (dynamics, costs, domain) for the solver and the learner.

``get_problem(name, domain=None, T=None)`` resolves:
  * built-in names: ``sat``/``satellite``, ``quad``/``quadrotor`` (domain ``large``/``small``),
    ``lq`` (linear-quadratic toy);
  * ``"package.module:ClassName"`` for a user's own :class:`Problem` subclass;
  * names registered under the ``ocfactory.problems`` entry-point group.
"""
from __future__ import annotations

import importlib
import inspect
import math
from importlib.metadata import entry_points

from factory.problems.base import CANONICAL_NAMES, Problem, canonical_name, problem_key
from factory.problems.lq import LinearQuadratic
from factory.problems.ops import get_ops, ops_for
from factory.problems.quadrotor import Quadrotor
from factory.problems.satellite import Satellite

BUILTIN = {"satellite": Satellite, "quadrotor": Quadrotor, "lq": LinearQuadratic}  # registry name -> class
ALIASES = {**BUILTIN, **{short: BUILTIN[full] for short, full in CANONICAL_NAMES.items()}}

__all__ = ["Problem", "canonical_name", "problem_key", "Satellite", "Quadrotor", "LinearQuadratic", "get_problem", "get_ops", "ops_for"]


def _resolve_class(name: str):
    if name in ALIASES:
        return ALIASES[name]
    if ":" in name:
        mod_name, _, attr = name.partition(":")
        try:
            obj = getattr(importlib.import_module(mod_name), attr)
        except (ImportError, AttributeError) as e:
            raise ValueError(f"cannot load problem {name!r}: {e}") from None
        return obj
    for ep in entry_points(group="ocfactory.problems"):
        if ep.name == name:
            return ep.load()
    known = ", ".join(sorted(ALIASES))
    raise ValueError(f"unknown problem {name!r} (built-in: {known}; or 'module:Class')")


def get_problem(name: "str | Problem", domain: str | None = None, T: float | None = None, **params) -> Problem:
    """Build a problem instance from a name (or pass an instance through, re-timed if T given)."""
    if T is not None and not (isinstance(T, (int, float)) and math.isfinite(T) and T > 0):
        raise ValueError(f"T must be > 0 and finite, got {T}")
    if isinstance(name, Problem):
        if T is None and domain is None and not params:
            return name.check()
        merged = {**name.params(), **params}
        if T is not None:
            merged["T"] = T
        if domain is not None:
            merged["domain"] = domain
        return type(name)(**merged).check()
    cls = _resolve_class(str(name))
    kwargs = dict(params)
    if T is not None:
        kwargs["T"] = float(T)
    if domain is not None:
        if "domain" not in inspect.signature(cls).parameters:
            raise ValueError(f"problem {name!r} has no domain option")
        kwargs["domain"] = domain
    try:
        prob = cls(**kwargs) if inspect.isclass(cls) else cls
    except TypeError as e:
        raise ValueError(f"bad parameters for problem {name!r}: {e}") from None
    if not isinstance(prob, Problem):
        raise ValueError(f"{name!r} is not a factory.problems.Problem")
    return prob.check()


def from_description(desc: dict) -> Problem:
    """Inverse of :meth:`Problem.describe` (used for HDF5 files and checkpoints)."""
    return get_problem(desc["problem"], **desc.get("params", {}))
