"""Rebuilding a problem from its parameters, whatever its constructor looks like.

A problem is described by a reference (a registry name or ``module:attribute``) and a dict of
JSON parameters (:meth:`Problem.params`).  :func:`instantiate` passes the constructor the
parameters it takes and sets the others that are :data:`SETTABLE` (the horizon ``T``) on the new
instance, so that a class without a constructor, or with one that does not take ``T``, is
rebuilt as faithfully as one that takes everything.
"""
from __future__ import annotations

import inspect
from typing import Any

import numpy as np

#: attributes a description may carry although the constructor does not take them
SETTABLE = ("T",)


def constructor_parameters(cls: type) -> dict[str, inspect.Parameter]:
    """The named parameters of ``cls.__init__`` that a keyword can give (``self`` excluded);
    ``{}`` for a class without a constructor of its own (``object.__init__``)."""
    init = getattr(cls, "__init__", object.__init__)
    if init is object.__init__:
        return {}
    params = list(inspect.signature(init).parameters.values())[1:]
    return {p.name: p for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}


def takes_any_keyword(cls: type) -> bool:
    """Whether the constructor of ``cls`` has a ``**kwargs`` parameter."""
    init = getattr(cls, "__init__", object.__init__)
    if init is object.__init__:
        return False
    return any(p.kind == p.VAR_KEYWORD for p in inspect.signature(init).parameters.values())


def json_value(value: Any, what: str) -> Any:
    """``value`` as a JSON value (arrays and tuples as lists, numpy scalars as Python numbers);
    ValueError naming ``what`` for anything else."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple)):
        return [json_value(v, what) for v in value]
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        return {k: json_value(v, what) for k, v in value.items()}
    raise ValueError(f"{what} = {value!r} is not a JSON value (numbers, strings, lists, dicts): define params() "
                     f"returning JSON keyword arguments that rebuild the problem")


def constructor_params(problem: Any) -> dict[str, Any]:
    """The constructor's parameters of ``problem``'s class, each read from the attribute of the
    same name, as JSON values; ValueError naming a parameter that is not stored so."""
    out = {}
    for name in constructor_parameters(type(problem)):
        if name not in problem.__dict__ and not hasattr(type(problem), name):
            raise ValueError(f"constructor parameter {name!r} of {type(problem).__name__} is not stored as self.{name}: "
                             f"store it under that name, or define params() (the keyword arguments that rebuild "
                             f"the problem)")
        out[name] = json_value(getattr(problem, name), f"parameter {name}")
    return out


def instantiate(cls: type, params: dict[str, Any], ref: str) -> Any:
    """``cls`` built from ``params``: the constructor gets those it takes, the :data:`SETTABLE`
    others are set on the instance afterwards.  ValueError (naming ``ref``) for a parameter the
    class neither takes nor can set, or a constructor that refuses its arguments."""
    accepted = constructor_parameters(cls)
    any_keyword = takes_any_keyword(cls)
    kwargs = {k: v for k, v in params.items() if k in accepted or any_keyword}
    later = {k: v for k, v in params.items() if k not in kwargs}
    unknown = [k for k in later if k not in SETTABLE]
    if unknown:
        takes = ", ".join(accepted) or "no parameters"
        raise ValueError(f"problem {ref!r} has no parameter {unknown[0]!r} (its constructor takes {takes}; "
                         f"{', '.join(SETTABLE)} can always be given)")
    try:
        prob = cls(**kwargs)
    except TypeError as e:
        raise ValueError(f"bad parameters for problem {ref!r}: {e}") from None
    for k, v in later.items():
        setattr(prob, k, v)
    return prob
