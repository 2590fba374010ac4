"""The problem interface: dynamics, costs and domain, written once for every backend.

:class:`Problem` is the base class of every problem; :class:`FunctionProblem` is what
:meth:`Problem.from_functions` makes of three plain functions.
"""
from __future__ import annotations

import copy
import inspect
import itertools
import json
import sys
import weakref
from abc import ABC, abstractmethod
from typing import Any, Callable, Sequence

import numpy as np

from factory.problems.build import constructor_params, instantiate
from factory.problems.checks import announce, check_definition
from factory.problems.identity import CANONICAL_NAMES, canonical_name, problem_key
from factory.problems.nominal import nominal_control
from factory.problems.ops import Ops, ops_for

__all__ = ["Problem", "FunctionProblem", "quadratic", "unreferenced_problem", "is_placeholder", "UNREFERENCED_HINT",
           "CANONICAL_NAMES", "canonical_name", "problem_key"]


class Problem(ABC):
    """A fixed-horizon optimal control problem

        minimise  J = M(x(T)) + int_{t0}^{T} L(x, u) dt   s.t.  x' = f(x, u),  x(t0) = x0.

    Subclasses set the attributes (on the class, or in a constructor) and implement :meth:`_f`,
    :meth:`_L` and :meth:`_M` on lists of components with the operations of
    :class:`~factory.problems.ops.Ops` only, so that the same code runs on CasADi symbols (the
    solver), numpy arrays (verification) and batched torch tensors (the learner).
    :meth:`from_functions` makes one from three functions instead.

    Attributes (all arrays float64):
        name: registry name, e.g. ``"quadrotor"`` (default: the class name in lower case).
        n, m: state and control dimensions.
        T: final time [s].
        x0_lb, x0_ub: (n,) box of initial states of interest (the training/evaluation domain).
        u_d: (m,) nominal control at the target (the policy network outputs ``u - u_d``); when
            not set, the control that holds the target (``f(x_target, u_d) = 0``), with a note.
        u_lb, u_ub: (m,) optional control bounds (``None``: unbounded, as in the paper).
        state_names, control_names, state_units, control_units: labels for plots and files.
        time_unit: the unit of t and T in plots, reports and files (default ``"s"``; the
            docstrings' [s] stand for it).
        x_lb, x_ub: (n,) optional bounds on the state along the whole trajectory (``None`` or
            +-inf components: free); each finite component is a path constraint.
        constraint_names, constraint_units: labels of the entries of :meth:`_g`.

    Path constraints (optional): :meth:`_g` returns entries that must be <= 0 along the whole
    trajectory, written like ``_f``; :meth:`g` adds one entry per finite state bound.  A
    problem without them is unconstrained.
    """

    name: str = "problem"
    n: int
    m: int
    T: float
    x0_lb: np.ndarray
    x0_ub: np.ndarray
    u_d: np.ndarray
    u_lb: np.ndarray | None = None
    u_ub: np.ndarray | None = None
    state_names: Sequence[str] = ()
    control_names: Sequence[str] = ()
    state_units: Sequence[str] = ()
    control_units: Sequence[str] = ()
    time_unit: str = "s"
    x_lb: np.ndarray | None = None
    x_ub: np.ndarray | None = None
    constraint_names: Sequence[str] = ()
    constraint_units: Sequence[str] = ()

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "name" not in vars(cls) and cls.name == "problem":
            cls.name = cls.__name__.lower()

    # ---- to implement -------------------------------------------------------------------
    @abstractmethod
    def _f(self, x: list, u: list, ops: Ops) -> list:
        """Right-hand side as a list of n components."""

    @abstractmethod
    def _L(self, x: list, u: list, ops: Ops) -> Any:
        """Running cost (one component)."""

    @abstractmethod
    def _M(self, x: list, ops: Ops) -> Any:
        """Terminal cost (one component)."""

    def _g(self, x: list, u: list, ops: Ops) -> list:
        """Path constraints: a list of entries that must be <= 0 along the whole trajectory
        (default: none)."""
        return []

    def defaults(self, section: str) -> dict[str, Any]:
        """Problem-owned defaults of one options section, as ``{field: value}``.

        Sections: ``"solver"`` (``SolverOptions``; plus ``h``, the collocation interval length
        [s]), ``"sl"`` / ``"sl_adaptive"`` (``SLConfig`` for uniform / adaptive data), ``"do"``
        (``DOConfig``), ``"finetune"`` (``FinetuneConfig``), ``"eval"`` (``EvalConfig``). The
        options layer starts from the dataclass defaults, applies these, then the user's
        choices. A problem that declares nothing gets ``{}`` here.
        """
        return {}

    def params(self) -> dict:
        """JSON keyword arguments that rebuild this instance (files, checkpoints and workers
        rebuild it from them): the constructor's parameters, each read from the attribute of the
        same name, plus ``T`` (set on the new instance when the constructor does not take it).
        A class without a constructor gets ``{"T": T}``.  Override it when the constructor's
        parameters are not stored under their own names."""
        out = constructor_params(self)
        out.setdefault("T", float(self.T))
        return out

    def replace(self, **changes) -> "Problem":
        """A new instance with some parameters changed (``T``, ``domain``, weights...): built
        from this class with ``params()`` updated by ``changes`` (not checked yet)."""
        return instantiate(type(self), {**self.params(), **changes}, self.describe()["problem"])

    def rebuilt(self) -> "Problem":
        """A new instance from :meth:`describe`'s parameters, as a worker or a file rebuilds
        this one (not checked yet)."""
        return self.replace()

    # ---- public, backend-dispatched -----------------------------------------------------
    def f(self, x, u):
        """Dynamics. x: (batch, n) or casadi (n, 1); u: (batch, m) or (m, 1) -> like x."""
        ops = ops_for(x)
        return ops.pack(self._f(ops.unpack(x), ops.unpack(u), ops))

    def L(self, x, u):
        """Running cost. x: (batch, n), u: (batch, m) -> (batch,); casadi -> scalar."""
        ops = ops_for(x)
        return self._L(ops.unpack(x), ops.unpack(u), ops)

    def M(self, x):
        """Terminal cost. x: (batch, n) -> (batch,); casadi -> scalar."""
        ops = ops_for(x)
        return self._M(ops.unpack(x), ops)

    def g(self, x, u):
        """Path constraints, <= 0 where satisfied: the entries of :meth:`_g`, then x_i - x_ub_i and
        x_lb_i - x_i for each finite state bound (:meth:`constraint_labels` names them).
        x: (batch, n), u: (batch, m) -> (batch, n_g); casadi -> (n_g, 1).  Only for n_g > 0."""
        ops = ops_for(x)
        return ops.pack(self.g_entries(ops.unpack(x), ops.unpack(u), ops))

    def g_entries(self, x: list, u: list, ops: Ops) -> list:
        """The entries of :meth:`g` on lists of components (as :meth:`_g`): those of ``_g``,
        then one per finite state bound."""
        out = list(self._g(x, u, ops))
        lb, ub = self._state_bounds()
        out += [x[i] - float(ub[i]) for i in range(self.n) if np.isfinite(ub[i])]
        out += [float(lb[i]) - x[i] for i in range(self.n) if np.isfinite(lb[i])]
        return out

    def _state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lb = np.full(self.n, -np.inf) if self.x_lb is None else np.asarray(self.x_lb, float).reshape(-1)
        ub = np.full(self.n, np.inf) if self.x_ub is None else np.asarray(self.x_ub, float).reshape(-1)
        return lb, ub

    @property
    def n_g(self) -> int:
        """The number of path constraints (0: unconstrained)."""
        return len(self.constraint_labels())

    def constraint_labels(self) -> list[str]:
        """One label per entry of :meth:`g`: ``constraint_names`` (or g1, g2, ...) for the
        entries of :meth:`_g`, then ``<state> <= ub`` / ``<state> >= lb`` for the state bounds."""
        ops = ops_for(np.zeros(1))
        # counted at a box corner and u = 0 (not u_d: a missing one would be solved for just to count)
        k = len(self._g(ops.unpack(np.asarray(self.x0_lb, float)), ops.unpack(np.zeros(self.m)), ops))
        names = list(self.constraint_names) if len(self.constraint_names) == k else [f"g{i + 1}" for i in range(k)]
        lb, ub = self._state_bounds()
        sn = list(self.state_names) if len(self.state_names) == self.n else [f"x{i + 1}" for i in range(self.n)]
        names += [f"{sn[i]} <= {ub[i]:g}" for i in range(self.n) if np.isfinite(ub[i])]
        names += [f"{sn[i]} >= {lb[i]:g}" for i in range(self.n) if np.isfinite(lb[i])]
        return names

    # ---- helpers ------------------------------------------------------------------------
    def sample_x0(self, count: int, rng: np.random.Generator | int | None = None) -> np.ndarray:
        """Uniform initial states from the domain box, shape (count, n)."""
        rng = np.random.default_rng(rng)
        return rng.uniform(self.x0_lb, self.x0_ub, size=(count, self.n))

    def check_x0(self, x0) -> np.ndarray:
        """Validate an initial state; return it as a float64 (n,) array or raise ValueError."""
        try:
            arr = np.asarray(x0, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"x0 must be {self.n} numbers for problem {self.name}") from None
        if arr.shape != (self.n,):
            raise ValueError(f"x0 has {arr.size} components but problem {self.name} has n={self.n}")
        if not np.all(np.isfinite(arr)):
            raise ValueError("x0 contains NaN or inf")
        return arr

    def label(self) -> str:
        """How messages name this problem: ``problem <name> (<class>)``."""
        return f"problem {self.name} ({type(self).__name__})"

    def check(self) -> "Problem":
        """Check the definition once, before any work: one-line ValueError naming the problem, the
        member at fault and what would fix it (n, m, T and the box set; the three methods; the
        sizes of the box, u_d, the bounds, names and units; f with n components, L and M one
        number per state, all finite on the box's corners, its centre and random states at u_d;
        a user's class rebuilt from :meth:`params` the same problem).  A missing u_d is filled
        in (see :mod:`factory.problems.nominal`), noted in :attr:`definition_notes`.  Returns
        self; a problem that passed is not checked again."""
        if self.__dict__.get("_checked"):
            return self
        builtin = type(self).__module__.startswith("factory.problems.")
        notes = check_definition(self, self.label(), None if builtin else self.rebuilt)
        self.__dict__["definition_notes"] = notes
        self.__dict__["_checked"] = True
        return self

    @property
    def definition_notes(self) -> list[str]:
        """The defaults :meth:`check` filled in, one line each (``[]`` before the check)."""
        return list(self.__dict__.get("definition_notes", []))

    def saturate(self, u: np.ndarray) -> np.ndarray:
        """Controls u (B, m) or (m,) (numpy) clipped to the control bounds ``u_lb`` / ``u_ub`` where
        they are set (``np.clip``; an infinite component leaves that side free); ``u`` itself when
        the problem has no bounds."""
        if self.u_lb is None and self.u_ub is None:
            return u
        return np.clip(u, self.u_lb, self.u_ub)

    @property
    def x_target(self) -> np.ndarray:
        """An equilibrium (x, u_d) with zero cost, the easy end of space-marching (n,)."""
        return np.zeros(self.n)

    def describe(self) -> dict:
        """Everything needed to rebuild this instance: ``{"problem": ..., "params": ...}``, the
        registry name of a built-in problem or ``module:Class``."""
        cls = type(self)
        builtin = cls.__module__.startswith("factory.problems.")
        ref = self.name if builtin else f"{cls.__module__}:{cls.__qualname__}"
        return {"problem": ref, "params": self.params()}

    def definition_source(self) -> str:
        """The source text of the module that defines this problem ("" where it cannot be read),
        whose hash a file records to say which code made it."""
        return module_source(type(self))

    def key(self) -> str:
        """The identity of this problem instance: equal keys mean the same dynamics, costs, horizon,
        domain and bounds. A canonical JSON of :meth:`describe` plus the control bounds, floats
        rounded to 12 significant digits; used for caches, file and checkpoint checks."""
        return problem_key(self.describe(), self.u_lb, self.u_ub, self.x_lb, self.x_ub)

    def params_json(self) -> str:
        return json.dumps(self.params(), sort_keys=True)

    def __repr__(self) -> str:
        try:
            shown = ", ".join(f"{k}={v!r}" for k, v in self.params().items())
        except (AttributeError, ValueError):  # an incomplete definition: check() names what is missing
            shown = "..."
        return f"{type(self).__name__}({shown})"

    def __getattr__(self, attr: str):
        # Called only when the usual lookup fails: a u_d that neither the class nor the instance
        # sets, asked for before check() filled it in.
        if attr == "u_d":
            u_d, note = nominal_control(self, self.label())
            self.__dict__["u_d"] = u_d
            announce([note])
            return u_d
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {attr!r}")

    @staticmethod
    def from_functions(f: Callable, L: Callable, M: Callable, *, n: int, m: int, T: float, x0_box,
                       u_bounds=None, u_d=None, x_target=None, name: str = "problem", state_names=(),
                       control_names=(), state_units=(), control_units=(), time_unit: str = "s",
                       defaults: dict[str, dict] | None = None, reference: str | None = None) -> "Problem":
        """A checked problem made of three functions, ``f(x, u, ops)`` (n components),
        ``L(x, u, ops)`` and ``M(x, ops)`` (one number per state; ``ops`` may be left out of
        their signatures), written on lists of components as :meth:`_f`, :meth:`_L`, :meth:`_M`.

        ``x0_box = (lb, ub)``: the box of initial states; ``u_bounds = (lb, ub)``: optional
        control bounds; ``u_d`` and ``x_target`` as the attributes (default: the control that
        holds the target, and 0); ``defaults``: ``{section: {field: value}}`` for
        :meth:`defaults`.  Workers and files rebuild it by importing ``reference``
        (``"module:attribute"``, an instance or a zero-argument function that returns one);
        without it, the module-level name that holds it in the module that called this (or that
        defines ``f``), or the name it was loaded by (``--problem module:attribute``)."""
        caller = inspect.currentframe().f_back
        home = caller.f_globals.get("__name__") if caller is not None else None
        return FunctionProblem(
            (f, L, M), n=n, m=m, T=T, x0_box=x0_box, u_bounds=u_bounds, u_d=u_d, x_target=x_target, name=name,
            labels=(state_names, control_names, state_units, control_units), time_unit=time_unit, defaults=defaults,
            reference=reference, home=home).check()


# ------------------------------------------------------------------------------------------ functions
_SERIALS = itertools.count(1)
_UNREFERENCED: "weakref.WeakValueDictionary[str, FunctionProblem]" = weakref.WeakValueDictionary()
_PLACEHOLDER = "<from_functions {name} #{serial}>"  # the reference of one no module-level name holds
#: how to make a problem of functions rebuildable in other processes and from files
UNREFERENCED_HINT = ("assign it to a module-level name and give that (--problem module:attribute), or pass "
                     "reference='module:attribute' to from_functions")


def is_placeholder(ref: str) -> bool:
    """Whether a problem reference is the placeholder of a :class:`FunctionProblem` that no
    module-level name holds (only the process that made it resolves it)."""
    return ref.startswith("<from_functions ")


def unreferenced_problem(ref: str) -> "FunctionProblem | None":
    """The :class:`FunctionProblem` of this process that describes itself as ``ref`` (a
    placeholder: no module-level name holds it), or None."""
    return _UNREFERENCED.get(ref)


def _pair(value, what: str) -> tuple[Any, Any]:
    try:
        lb, ub = value
    except (TypeError, ValueError):
        raise ValueError(f"from_functions: {what} must be a pair (lower, upper), got {value!r}") from None
    return lb, ub


def _takes_ops(fn: Callable, args: int) -> bool:
    """Whether ``fn`` takes ``ops`` after its ``args`` positional arguments."""
    try:
        params = list(inspect.signature(fn).parameters.values())
    except (TypeError, ValueError):
        return True
    if any(p.kind == p.VAR_POSITIONAL for p in params):
        return True
    return len([p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]) > args


class FunctionProblem(Problem):
    """A problem made of three functions by :meth:`Problem.from_functions`.

    Its description is ``{"problem": reference, "params": {"T": T}}``: a worker or a file
    rebuilds it by importing the reference (``module:attribute``) and setting T.
    """

    def __init__(self, functions: tuple[Callable, Callable, Callable], *, n, m, T, x0_box, u_bounds=None, u_d=None,
                 x_target=None, name: str = "problem", labels=((), (), (), ()), time_unit: str = "s", defaults=None,
                 reference: str | None = None, home: str | None = None):
        for what, fn in zip(("f", "L", "M"), functions):
            if not callable(fn):
                raise ValueError(f"from_functions: {what} must be a function, got {fn!r}")
        self.functions = tuple(functions)
        self.calls_with_ops = tuple(_takes_ops(fn, k) for fn, k in zip(functions, (2, 2, 1)))
        self.name, self.n, self.m, self.T = str(name), n, m, T
        self.x0_lb, self.x0_ub = _pair(x0_box, "x0_box")
        if u_bounds is not None:
            self.u_lb, self.u_ub = (None if v is None else np.asarray(v, dtype=float)
                                    for v in _pair(u_bounds, "u_bounds"))
        if u_d is not None:
            self.u_d = u_d
        self.target = None if x_target is None else np.asarray(x_target, dtype=float)
        self.state_names, self.control_names, self.state_units, self.control_units = (tuple(v) for v in labels)
        self.time_unit = str(time_unit)
        self.section_defaults = {k: dict(v) for k, v in (defaults or {}).items()}
        self.reference, self.home, self.serial = reference, home, next(_SERIALS)

    def _call(self, which: int, args: tuple, ops: Ops):
        fn = self.functions[which]
        return fn(*args, ops) if self.calls_with_ops[which] else fn(*args)

    def _f(self, x, u, ops):
        return self._call(0, (x, u), ops)

    def _L(self, x, u, ops):
        return self._call(1, (x, u), ops)

    def _M(self, x, ops):
        return self._call(2, (x,), ops)

    def defaults(self, section: str) -> dict[str, Any]:
        return dict(self.section_defaults.get(section, {}))

    def label(self) -> str:
        return f"problem {self.name} (from_functions)"

    @property
    def x_target(self) -> np.ndarray:
        return np.zeros(self.n) if self.target is None else self.target

    def params(self) -> dict:
        return {"T": float(self.T)}

    def replace(self, **changes) -> "FunctionProblem":
        """A copy with ``T`` changed (the only parameter of a problem made of functions)."""
        unknown = [k for k in changes if k != "T"]
        if unknown:
            raise ValueError(f"{self.label()} has no parameter {unknown[0]!r} (only T can be given)")
        new = copy.copy(self)
        for k in ("_checked", "definition_notes"):
            new.__dict__.pop(k, None)
        if "T" in changes:
            new.T = changes["T"]
        return new

    def source(self) -> str:
        """Where workers and files find this problem: its ``module:attribute`` reference (found
        once among the module-level names of the module that made it or defines ``f``), or a
        placeholder that only this process resolves."""
        if self.reference is None:
            self.reference = self._module_name()
        if self.reference is not None:
            return self.reference
        ref = _PLACEHOLDER.format(name=self.name, serial=self.serial)
        _UNREFERENCED[ref] = self
        return ref

    def _module_name(self) -> str | None:
        homes = [self.home, *(getattr(fn, "__module__", None) for fn in self.functions)]
        for mod_name in dict.fromkeys(h for h in homes if h):
            for attr, value in list(getattr(sys.modules.get(mod_name), "__dict__", {}).items()):
                if value is self and not attr.startswith("_"):
                    return f"{mod_name}:{attr}"
        return None

    def describe(self) -> dict:
        return {"problem": self.source(), "params": self.params()}

    def definition_source(self) -> str:
        """The source text of the module that defines ``f``."""
        return module_source(self.functions[0])


def module_source(obj: Any) -> str:
    """The source text of the module that defines ``obj`` ("" where it cannot be read)."""
    try:
        return inspect.getsource(inspect.getmodule(obj))
    except (OSError, TypeError):
        return ""


def quadratic(ops: Ops, v: list, w) -> Any:
    """sum_i w_i v_i**2 for a list of components (w a scalar or a list)."""
    ws = w if isinstance(w, (list, tuple)) else [w] * len(v)
    total = 0.0
    for wi, vi in zip(ws, v):
        total = total + wi * vi * vi
    return total
