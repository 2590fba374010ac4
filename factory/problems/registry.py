"""Problems by name, and their rebuilding from descriptions (files, checkpoints, workers).

A name is a built-in one (``sat``/``satellite``, ``quad``/``quadrotor``, ``lq``), a reference
``"package.module:attribute"`` or a name registered under the ``ocfactory.problems`` entry-point
group.  The attribute may be a :class:`Problem` subclass (built with the parameters given), a
Problem instance (e.g. one made by :meth:`Problem.from_functions`) or a function of no arguments
that returns one.
"""
from __future__ import annotations

import importlib
import inspect
import math
from importlib.metadata import entry_points
from typing import Any

from factory.problems.base import UNREFERENCED_HINT, FunctionProblem, Problem, is_placeholder, unreferenced_problem
from factory.problems.build import constructor_parameters, instantiate
from factory.problems.checks import announce, missing_method
from factory.problems.identity import CANONICAL_NAMES
from factory.problems.lq import LinearQuadratic
from factory.problems.quadrotor import Quadrotor
from factory.problems.satellite import Satellite

BUILTIN = {"satellite": Satellite, "quadrotor": Quadrotor, "lq": LinearQuadratic}  # registry name -> class
ALIASES = {**BUILTIN, **{short: BUILTIN[full] for short, full in CANONICAL_NAMES.items()}}


def _import_attribute(name: str) -> Any:
    mod_name, _, path = name.partition(":")
    try:
        obj = importlib.import_module(mod_name)
        for part in path.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as e:
        raise ValueError(f"cannot load problem {name!r}: {e}") from None
    return obj


def load_reference(name: str) -> Any:
    """What a problem name refers to: a class, an instance or a zero-argument function."""
    if name in ALIASES:
        return ALIASES[name]
    if is_placeholder(name):
        obj = unreferenced_problem(name)
        if obj is None:
            raise ValueError(f"problem {name} was made by Problem.from_functions and no module-level name holds it, "
                             f"so it cannot be rebuilt in this process: {UNREFERENCED_HINT}")
        return obj
    if ":" in name:
        return _import_attribute(name)
    for ep in entry_points(group="ocfactory.problems"):
        if ep.name == name:
            return ep.load()
    known = ", ".join(sorted(ALIASES))
    raise ValueError(f"unknown problem {name!r} (built-in: {known}; or 'module:Class' / 'module:attribute')")


def _from_class(cls: type, ref: str, changes: dict) -> Problem:
    if not issubclass(cls, Problem):
        raise ValueError(f"{ref!r} is not a factory.problems.Problem")
    missing = missing_method(cls)
    if missing:
        raise ValueError(f"problem {ref!r} ({cls.__name__}): {missing}")
    if "domain" in changes and "domain" not in constructor_parameters(cls):
        raise ValueError(f"problem {ref!r} has no domain option")
    return instantiate(cls, changes, ref)


def _from_factory(fn: Any, ref: str) -> Problem:
    try:
        inspect.signature(fn).bind()
    except TypeError:
        raise ValueError(f"{ref!r} is a function that needs arguments: give a Problem subclass, a Problem "
                         f"instance or a function of no arguments that returns one") from None
    except ValueError:  # no signature to inspect (a builtin): just call it
        pass
    made = fn()
    if not isinstance(made, Problem):
        raise ValueError(f"{ref!r} returned {type(made).__name__}, not a factory.problems.Problem")
    return made


def _from_instance(prob: Problem, changes: dict) -> Problem:
    if "domain" in changes and "domain" not in constructor_parameters(type(prob)):
        raise ValueError(f"{prob.label()} has no domain option")
    current = prob.params()
    if all(k in current and current[k] == v for k, v in changes.items()):
        return prob
    return prob.replace(**changes)


def make_problem(name: "str | Problem", changes: dict) -> Problem:
    """The problem ``name`` refers to with its parameters ``changes``, not checked yet."""
    if isinstance(name, Problem):
        return _from_instance(name, changes)
    ref = str(name)
    obj = load_reference(ref)
    if inspect.isclass(obj):
        return _from_class(obj, ref, changes)
    if not isinstance(obj, Problem):
        if not callable(obj):
            raise ValueError(f"{ref!r} is not a factory.problems.Problem (got {type(obj).__name__})")
        obj = _from_factory(obj, ref)
    if isinstance(obj, FunctionProblem) and obj.reference is None:
        obj.reference = ref  # the name it was loaded by is where workers and files find it again
    return _from_instance(obj, changes)


def get_problem(name: "str | Problem", domain: str | None = None, T: float | None = None, **params) -> Problem:
    """Build a checked problem from a name (or pass an instance through, re-timed if T given);
    the defaults its check filled in are noted on stderr (once per process)."""
    if T is not None and not (isinstance(T, (int, float)) and math.isfinite(T) and T > 0):
        raise ValueError(f"T must be > 0 and finite, got {T}")
    changes = dict(params)
    if T is not None:
        changes["T"] = float(T)
    if domain is not None:
        changes["domain"] = domain
    prob = make_problem(name, changes).check()
    announce(prob.definition_notes)
    return prob


def from_description(desc: dict) -> Problem:
    """Inverse of :meth:`Problem.describe` (HDF5 files, checkpoints, workers); checked, and
    silent (the defaults were noted where the problem was first made)."""
    return make_problem(desc["problem"], dict(desc.get("params", {}) or {})).check()


def require_rebuildable(problem: Problem, where: str = "workers") -> None:
    """ValueError unless other processes (``where``) can rebuild ``problem`` from its description:
    a problem of functions that no module-level name holds can only be used where it was made."""
    ref = problem.describe()["problem"]
    if is_placeholder(ref):
        raise ValueError(f"{problem.label()}: no module-level name holds it, so {where} cannot rebuild it: "
                         f"{UNREFERENCED_HINT}")
    if ref.startswith("__main__:"):
        raise ValueError(f"{problem.label()} is defined in the script or notebook that runs ({ref}), which {where} "
                         f"cannot import: define it in an importable module (then --problem module:attribute), or "
                         f"use one process (jobs=1)")
