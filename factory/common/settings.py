"""Settings declared once: a dataclass field that carries its type, default, bounds, choices,
unit, help and command-line spelling, and the validation driven by that metadata.

A settings dataclass declares each field with :func:`setting`::

    @dataclass
    class SLConfig:
        lr: float = setting(1e-2, help="Adam learning rate", bounds="(0, inf)")
        batch: int = setting(1024, help="samples per step", bounds="[1, inf)")
        dtype: str = setting("float32", help="torch dtype", choices=("float32", "float64"))

The field's type is its annotation (``int | None``: None allowed; what None means is told by
``none=``).  Bounds are an interval in the usual notation, ``"(0, 1]"`` (open or closed ends,
``inf`` for none).  :func:`check` validates an instance against its declarations: booleans that
are booleans, integers that are integers (bools refused), finite numbers, bounds and choices,
each failure one ``ValueError`` line naming the field (with an optional prefix such as
``"sl."``)::

    epochs must be an integer >= 1, got 0
    lr must be a finite number, got nan
    T must be > 0 and finite, got inf
    anchor_tail must be > 0 and <= 1, got 1.5
    loss must be one of mean, log (unknown loss 'median')

A ``validate()`` method then keeps only the checks that combine several fields.  The command
line (``cli.py``) builds its options from the same declarations (``cli``, ``short``, ``old``:
the option's name, its short flag, deprecated spellings still accepted; ``argument``: a
positional argument), and ``docs/generate.py`` the reference pages.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import re
import types
import typing
from dataclasses import dataclass
from typing import Any

__all__ = ["REQUIRED", "Bounds", "Setting", "Declared", "setting", "declared", "check", "check_value",
           "default_text", "type_text", "value_text"]

META_KEY = "setting"  # the key of a field's metadata that holds its Setting
SCALARS = {bool: "bool", int: "int", float: "float", str: "str"}


class _Required:
    """The marker of a setting without a default (a required command-line option)."""

    def __repr__(self) -> str:
        return "REQUIRED"


REQUIRED: Any = _Required()

_INTERVAL = re.compile(r"^\s*([\[(])\s*([^,\s]+)\s*,\s*([^\s\])]+)\s*([\])])\s*$")


@dataclass(frozen=True)
class Bounds:
    """An interval of allowed values: ``lo`` .. ``hi`` (``-inf`` / ``inf`` for none), each end
    open or closed."""

    lo: float = -math.inf
    hi: float = math.inf
    lo_open: bool = True
    hi_open: bool = True

    @classmethod
    def parse(cls, text: "str | Bounds") -> "Bounds":
        """``"(0, inf)"``, ``"[1, 9]"``, ``"[0, 1)"``... -> Bounds (ValueError otherwise)."""
        if isinstance(text, Bounds):
            return text
        m = _INTERVAL.match(text)
        if not m:
            raise ValueError(f"bounds must be an interval such as '(0, 1]', got {text!r}")
        lo, hi = float(m.group(2)), float(m.group(3))
        if not lo <= hi or math.isnan(lo) or math.isnan(hi):
            raise ValueError(f"empty bounds {text!r}")
        return cls(lo, hi, m.group(1) == "(", m.group(4) == ")")

    def __contains__(self, v: float) -> bool:
        above = v > self.lo if self.lo_open else v >= self.lo
        below = v < self.hi if self.hi_open else v <= self.hi
        return above and below

    def allows_infinite(self, v: float) -> bool:
        """Whether the infinite ``v`` is allowed: a closed infinite end (``"(0, inf]"``)."""
        return v in self and math.isinf(v)

    def describe(self) -> str:
        """The interval as a condition: ``"> 0"``, ``">= 1"``, ``"> 0 and <= 1"``."""
        parts = []
        if self.lo > -math.inf:
            parts.append(f"{'>' if self.lo_open else '>='} {self.lo:g}")
        if self.hi < math.inf:
            parts.append(f"{'<' if self.hi_open else '<='} {self.hi:g}")
        return " and ".join(parts)

    def __str__(self) -> str:
        return f"{'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"


@dataclass(frozen=True)
class Setting:
    """The declaration of one field beyond its type and default (see :func:`setting`)."""

    help: str
    bounds: Bounds | None = None
    choices: tuple | None = None
    unit: str | None = None
    none: str | None = None
    cli: str | None = None
    short: str | None = None
    old: tuple[str, ...] = ()
    argument: bool = False


def setting(default: Any = REQUIRED, *, help: str, bounds: "str | Bounds | None" = None,
            choices: typing.Iterable | None = None, unit: str | None = None, none: str | None = None,
            cli: str | None = None, short: str | None = None, old: typing.Iterable[str] = (),
            argument: bool = False, factory: typing.Callable[[], Any] | None = None) -> Any:
    """A dataclass field declared with everything the checks, the command line and the docs need.

    default: the value (REQUIRED: none, the field must be given; ``factory``: a callable that
    makes a fresh default, for mutable values and nested settings).  help: one phrase, no unit
    and no default (both are added where shown).  bounds: allowed interval of a number,
    ``"(0, inf)"``.  choices: the allowed values.  unit: shown as ``[unit]``.  none: what the
    value None means (the field's type must allow None).  cli: the option's name (default
    ``--field-name``); short: a short flag (``"-p"``); old: deprecated spellings, still accepted
    with a warning; argument: a positional command-line argument instead of an option.
    """
    spec = Setting(help=help, bounds=None if bounds is None else Bounds.parse(bounds),
                   choices=None if choices is None else tuple(choices), unit=unit, none=none, cli=cli,
                   short=short, old=tuple(old), argument=argument)
    meta = {META_KEY: spec}
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=meta)
    if default is REQUIRED:
        return dataclasses.field(metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


@dataclass(frozen=True)
class Declared:
    """One declared field of a settings dataclass: its name, resolved type, default (REQUIRED if
    none; a factory's fresh value) and :class:`Setting`."""

    name: str
    type: Any
    default: Any
    setting: Setting

    @property
    def optional(self) -> bool:
        """Whether None is an allowed value (the type is ``X | None``, or Any)."""
        return self.type is Any or type(None) in _members(self.type)

    @property
    def base(self) -> Any:
        """The type without None (``int | None`` -> int); the union itself when several remain."""
        rest = [t for t in _members(self.type) if t is not type(None)]
        return rest[0] if len(rest) == 1 else typing.Union[tuple(rest)]

    @property
    def kind(self) -> str | None:
        """``"bool"``, ``"int"``, ``"float"`` or ``"str"`` for a scalar setting, else None."""
        return SCALARS.get(self.base)


def _members(tp: Any) -> tuple:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return typing.get_args(tp)
    return (tp,)


@functools.lru_cache(maxsize=None)
def declared(cls: type) -> tuple[Declared, ...]:
    """The declared fields of the settings dataclass ``cls`` (those made by :func:`setting`), in
    field order."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        spec = f.metadata.get(META_KEY)
        if spec is None:
            continue
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = REQUIRED
        out.append(Declared(f.name, hints[f.name], default, spec))
    return tuple(out)


def check(obj: Any, prefix: str = "") -> Any:
    """Validate every declared scalar field of the dataclass instance ``obj`` (type, finiteness,
    bounds, choices); ValueError, one line naming ``prefix + field``, at the first bad one.
    Returns ``obj``."""
    for d in declared(type(obj)):
        check_value(prefix + d.name, getattr(obj, d.name), d.base, d.setting.bounds, d.setting.choices,
                    optional=d.optional)
    return obj


def check_value(name: str, value: Any, kind: Any, bounds: "str | Bounds | None" = None,
                choices: typing.Iterable | None = None, optional: bool = False) -> None:
    """Validate one value as :func:`check` does (``kind``: bool, int, float or str; other kinds
    are checked for their choices only); ValueError naming ``name``."""
    if value is None and optional:
        return
    b = None if bounds is None else Bounds.parse(bounds)
    if kind is bool and not isinstance(value, bool):
        raise ValueError(f"{name} must be true or false, got {value!r}")
    if kind is int:
        _check_int(name, value, b)
    elif kind is float:
        _check_float(name, value, b)
    elif kind is str and choices is None and not isinstance(value, str):
        raise ValueError(f"{name} must be a string, got {value!r}")
    if choices is not None and value not in tuple(choices):
        raise ValueError(f"{name} must be one of {', '.join(map(str, choices))} (unknown {name} {value!r})")


def _check_int(name: str, value: Any, b: Bounds | None) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or (b is not None and value not in b):
        cond = f" {b.describe()}" if b is not None else ""
        raise ValueError(f"{name} must be an integer{cond}, got {value!r}")


def _check_float(name: str, value: Any, b: Bounds | None) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or math.isnan(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if math.isinf(value) and not (b is not None and b.allows_infinite(value)):
        cond = b.describe() if b is not None else ""
        raise ValueError(f"{name} must be {cond} and finite, got {value!r}" if cond else
                         f"{name} must be a finite number, got {value!r}")
    if b is not None and value not in b:
        raise ValueError(f"{name} must be {b.describe()}, got {value!r}")


# ----------------------------------------------------------------------------- text for help and docs
def value_text(v: Any) -> str:
    """A value as the command line spells it: numbers with ``:g``, sequences comma-joined,
    booleans on / off."""
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, float):
        return re.sub(r"e([+-])0*(\d)", lambda m: "e" + m.group(1).replace("+", "") + m.group(2), f"{v:g}")
    if isinstance(v, (tuple, list)):
        return ",".join(value_text(x) for x in v)
    return str(v)


def default_text(d: Declared) -> str:
    """The default of ``d`` for help and docs: the value, what None means, or ``required``."""
    if d.default is REQUIRED:
        return "required"
    if d.default is None or (isinstance(d.default, (list, tuple)) and not d.default):
        return d.setting.none or "none"
    if dataclasses.is_dataclass(d.default):
        return type(d.default).__name__ + "()"
    return value_text(d.default)


def type_text(d: Declared) -> str:
    """The type of ``d`` in words: ``int``, ``float``, the choices ``a|b``, ``tuple[float, ...]``,
    ``str | list[str]``... (None, where allowed, is told by the default)."""
    if d.setting.choices is not None:
        return "|".join(map(str, d.setting.choices))
    return _type_name(d.base)


def _type_name(tp: Any) -> str:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return " | ".join(_type_name(a) for a in args)
    if origin is not None:
        inner = ", ".join("..." if a is Ellipsis else _type_name(a) for a in args)
        return f"{origin.__name__}[{inner}]" if inner else origin.__name__
    return getattr(tp, "__name__", str(tp).replace("typing.", ""))
