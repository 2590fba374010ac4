"""The problem interface: dynamics, costs and domain, written once for every backend."""
from __future__ import annotations

import json
from abc import ABC, abstractmethod
from typing import Any, Sequence

import numpy as np

from factory.problems.ops import Ops, ops_for


class Problem(ABC):
    """A fixed-horizon optimal control problem

        minimise  J = M(x(T)) + int_{t0}^{T} L(x, u) dt   s.t.  x' = f(x, u),  x(t0) = x0.

    Subclasses set the class attributes and implement :meth:`_f`, :meth:`_L` and :meth:`_M` on
    lists of components with the operations of :class:`~factory.problems.ops.Ops` only, so that
    the same code runs on CasADi symbols (the solver), numpy arrays (verification) and batched
    torch tensors (the learner).

    Attributes (all arrays float64):
        name: registry name, e.g. ``"quadrotor"``.
        n, m: state and control dimensions.
        T: final time [s].
        x0_lb, x0_ub: (n,) box of initial states of interest (the training/evaluation domain).
        u_d: (m,) nominal control (the policy network outputs ``u - u_d``).
        u_lb, u_ub: (m,) optional control bounds (``None``: unbounded, as in the paper).
        state_names, control_names, state_units, control_units: labels for plots and files.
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
        """JSON-serialisable constructor keyword arguments that rebuild this instance
        (``type(self)(**self.params())``): domain, T, weights..."""
        return {"T": float(self.T)}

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

    def check(self) -> "Problem":
        """Check the definition once, before any work: one-line ValueError naming the problem and
        the member at fault (dimensions of the box, u_d and the bounds; f with n components, L and
        M scalar per state; finite f, L and M on the box's corners, its centre and random states,
        at u_d). Returns self; a problem that passed is not checked again."""
        if self.__dict__.get("_checked"):
            return self
        name = f"problem {self.name} ({type(self).__name__})"
        _check_sizes(self, name)
        vecs = _checked_vectors(self, name)
        _check_control_bounds(name, vecs, int(self.m))
        xs = _probe_states(vecs["x0_lb"], vecs["x0_ub"])  # (B, n)
        _check_evaluations(self, name, xs, np.tile(vecs["u_d"], (len(xs), 1)))
        self.__dict__["_checked"] = True
        return self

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
        """Everything needed to rebuild this instance: ``{"problem": ..., "params": ...}``."""
        cls = type(self)
        builtin = cls.__module__.startswith("factory.problems.")
        ref = self.name if builtin else f"{cls.__module__}:{cls.__qualname__}"
        return {"problem": ref, "params": self.params()}

    def key(self) -> str:
        """The identity of this problem instance: equal keys mean the same dynamics, costs, horizon,
        domain and bounds. A canonical JSON of :meth:`describe` plus the control bounds, floats
        rounded to 12 significant digits; used for caches, file and checkpoint checks."""
        return problem_key(self.describe(), self.u_lb, self.u_ub)

    def params_json(self) -> str:
        return json.dumps(self.params(), sort_keys=True)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({', '.join(f'{k}={v!r}' for k, v in self.params().items())})"


def _check_sizes(problem: Problem, name: str) -> None:
    """n and m positive integers, T finite and > 0."""
    for attr in ("n", "m"):
        v = getattr(problem, attr, None)
        if not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name}: {attr} must be a positive integer, got {v!r}")
    T = getattr(problem, "T", None)
    if not isinstance(T, (int, float, np.floating)) or not np.isfinite(T) or not T > 0:
        raise ValueError(f"{name}: T must be finite and > 0, got {T!r}")

def _checked_vectors(problem: Problem, name: str) -> dict[str, np.ndarray]:
    """x0_lb, x0_ub (n,), u_d and the bounds that are set (m,) as float arrays of the right
    size (the box and u_d finite, the box ordered)."""
    n, m = int(problem.n), int(problem.m)
    vecs = {}
    for attr, size in (("x0_lb", n), ("x0_ub", n), ("u_d", m), ("u_lb", m), ("u_ub", m)):
        v = getattr(problem, attr, None)
        if v is None and attr in ("u_lb", "u_ub"):
            continue
        try:
            arr = np.asarray(v, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"{name}: {attr} must be {size} numbers, got {v!r}") from None
        if arr.shape != (size,):
            raise ValueError(f"{name}: {attr} has {arr.size} components, expected {size}")
        if attr in ("x0_lb", "x0_ub", "u_d") and not np.all(np.isfinite(arr)):
            raise ValueError(f"{name}: {attr} must be finite")
        vecs[attr] = arr
    if np.any(vecs["x0_lb"] > vecs["x0_ub"]):
        raise ValueError(f"{name}: x0_lb > x0_ub in component {int(np.argmax(vecs['x0_lb'] > vecs['x0_ub']))}")
    return vecs

def _check_evaluations(problem: Problem, name: str, xs: np.ndarray, us: np.ndarray) -> None:
    """f (B, n), L and M (one number per state) evaluate and are finite at xs (B, n), us (B, m)."""
    with np.errstate(all="ignore"):
        try:
            f = np.asarray(problem.f(xs, us), dtype=float)
            L = np.asarray(problem.L(xs, us), dtype=float)
            M = np.asarray(problem.M(xs), dtype=float)
        except Exception as e:  # noqa: BLE001 - a user's code: say where it failed, in one line
            raise ValueError(f"{name}: evaluating f, L or M failed: {type(e).__name__}: {e}".splitlines()[0]) \
                from None
    if f.shape != xs.shape:
        comps = f.shape[-1] if f.ndim == 2 else f.size // max(len(xs), 1)
        raise ValueError(f"{name}: f returns {comps} components per state, expected n = {problem.n}")
    for what, v in (("L", L), ("M", M)):
        if v.size not in (1, len(xs)) or (v.ndim > 1 and v.shape[-1] != 1):
            raise ValueError(f"{name}: {what} must be one number per state, got shape {v.shape}")
    per_state = lambda v: np.broadcast_to(v.reshape(-1), (len(xs),))  # noqa: E731 - (1,) or (B,) -> (B,)
    for what, v in (("f", f), ("L", per_state(L)), ("M", per_state(M))):
        bad = ~np.isfinite(v.reshape(len(xs), -1))
        if bad.any():
            row = int(np.argwhere(bad.any(axis=1))[0, 0])
            raise ValueError(f"{name}: {what} is not finite at x = {np.round(xs[row], 6).tolist()}, u = u_d")


def _check_control_bounds(name: str, vecs: dict, m: int) -> None:
    """u_lb <= u_ub (no NaN; an absent bound is infinite) and u_d between them."""
    lo = vecs.get("u_lb", np.full(m, -np.inf))
    hi = vecs.get("u_ub", np.full(m, np.inf))
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo > hi):
        raise ValueError(f"{name}: control bounds must satisfy u_lb <= u_ub (NaN not allowed)")
    if np.any(vecs["u_d"] < lo) or np.any(vecs["u_d"] > hi):
        raise ValueError(f"{name}: u_d lies outside the control bounds")


def _probe_states(lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
    """States (B, n) where :meth:`Problem.check` evaluates f, L and M: the box's corners in its
    first min(n, 6) components (the others at their middle), its centre and 8 seeded random states."""
    n = len(lb)
    k = min(n, 6)
    corners = np.array([[lb[i] if (c >> i) & 1 else ub[i] for i in range(k)] for c in range(2 ** k)])
    xs = np.tile(0.5 * (lb + ub), (len(corners), 1))
    xs[:, :k] = corners
    return np.vstack([xs, 0.5 * (lb + ub), np.random.default_rng(0).uniform(lb, ub, size=(8, n))])


CANONICAL_NAMES = {"sat": "satellite", "quad": "quadrotor"}  # the one alias table (short -> registry name)


def canonical_name(name: str) -> str:
    """The registry name of a built-in problem alias (``"sat"`` -> ``"satellite"``); others unchanged."""
    return CANONICAL_NAMES.get(name, name)


def _norm(v):
    if isinstance(v, (float, np.floating)):
        return float(f"{float(v):.12g}")
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_norm(i) for i in (v.tolist() if isinstance(v, np.ndarray) else v)]
    if isinstance(v, dict):
        return {str(k): _norm(i) for k, i in sorted(v.items())}
    if isinstance(v, (np.integer,)):
        return int(v)
    return v


def problem_key(desc: dict, u_lb=None, u_ub=None) -> str:
    """Canonical identity string of a problem description ``{"problem": ..., "params": ...}``
    (as stored in files and checkpoints), aliases resolved, floats rounded to 12 digits."""
    body = {"problem": canonical_name(str(desc.get("problem"))), "params": _norm(desc.get("params", {}))}
    if u_lb is not None or u_ub is not None:
        body["bounds"] = [_norm(u_lb), _norm(u_ub)]
    return json.dumps(body, sort_keys=True, separators=(",", ":"))


def quadratic(ops: Ops, v: list, w) -> Any:
    """sum_i w_i v_i**2 for a list of components (w a scalar or a list)."""
    ws = w if isinstance(w, (list, tuple)) else [w] * len(v)
    total = 0.0
    for wi, vi in zip(ws, v):
        total = total + wi * vi * vi
    return total
