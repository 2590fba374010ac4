"""Checks of a problem's definition, run once before any work (:meth:`Problem.check`).

Every failure is one ValueError line that names the problem, the member at fault and what would
fix it.  One default is filled in instead of refused: a missing ``u_d`` (the nominal control at
the target) becomes the control that holds the target, found from ``f(x_target, u) = 0``, and
the check returns a note saying so.
"""
from __future__ import annotations

import json
import sys
from typing import Any, Callable

import numpy as np

from factory.problems.nominal import nominal_control
from factory.problems.ops import get_ops

#: what each required attribute is, for the "is not set" messages
REQUIRED = {
    "n": "the state dimension (an integer >= 1)",
    "m": "the control dimension (an integer >= 1)",
    "T": "the final time [s], a number > 0 (or give T, --T on the command line)",
    "x0_lb": "the lower corner of the box of initial states (n numbers)",
    "x0_ub": "the upper corner of the box of initial states (n numbers)",
}

#: the methods a problem implements, with their signatures and what they return
METHODS = {
    "_f": "def _f(self, x, u, ops): the dynamics, a list of n components",
    "_L": "def _L(self, x, u, ops): the running cost, one number per state",
    "_M": "def _M(self, x, ops): the terminal cost, one number per state",
}

#: labels whose length must match a dimension: attribute -> (dimension attribute)
LABELS = {"state_names": "n", "state_units": "n", "control_names": "m", "control_units": "m"}


def missing_method(cls: type) -> str | None:
    """The one-line message for the first of ``_f``, ``_L``, ``_M`` that ``cls`` does not
    define (None when it defines all three)."""
    missing = [m for m in METHODS if m in getattr(cls, "__abstractmethods__", ())]
    if not missing:
        return None
    meth = missing[0]
    public = meth[1:]
    hint = (f" (the class defines {public}: rename it {meth}; {public} is the wrapper that picks the backend)"
            if public in vars(cls) else "")
    return f"{meth} is not defined: {METHODS[meth]}{hint}"


def is_unset(problem: Any, attr: str) -> bool:
    """Whether ``attr`` is neither set on the instance nor on its class (or is None)."""
    if attr in problem.__dict__:
        return problem.__dict__[attr] is None
    return getattr(type(problem), attr, None) is None


def check_required(problem: Any, name: str) -> None:
    """Each of :data:`REQUIRED` is set; n and m positive integers, T finite and > 0."""
    for attr, meaning in REQUIRED.items():
        if is_unset(problem, attr):
            raise ValueError(f"{name}: {attr} is not set: {meaning}")
    for attr in ("n", "m"):
        v = getattr(problem, attr)
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{name}: {attr} must be a positive integer, got {v!r}")
    T = problem.T
    if not isinstance(T, (int, float, np.integer, np.floating)) or not np.isfinite(T) or not T > 0:
        raise ValueError(f"{name}: T must be finite and > 0, got {T!r}")


def checked_vectors(problem: Any, name: str) -> dict[str, np.ndarray]:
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
            dim = "n" if attr.startswith("x") else "m"
            raise ValueError(f"{name}: {attr} has {arr.size} components, expected {size} ({dim} = {size})")
        if attr in ("x0_lb", "x0_ub", "u_d") and not np.all(np.isfinite(arr)):
            raise ValueError(f"{name}: {attr} must be finite")
        vecs[attr] = arr
    if np.any(vecs["x0_lb"] > vecs["x0_ub"]):
        raise ValueError(f"{name}: x0_lb > x0_ub in component {int(np.argmax(vecs['x0_lb'] > vecs['x0_ub']))}")
    return vecs


def check_labels(problem: Any, name: str) -> None:
    """Names and units, where given, have one entry per state / control."""
    for attr, dim in LABELS.items():
        labels = getattr(problem, attr, ()) or ()
        size = int(getattr(problem, dim))
        if len(labels) not in (0, size):
            raise ValueError(f"{name}: {attr} has {len(labels)} entries, {dim} = {size}")


def check_constraints(problem: Any, name: str, xs: np.ndarray, us: np.ndarray) -> None:
    """The state bounds (n,) each, x_lb <= x_ub, no NaN; ``constraint_names`` / ``units`` one
    per entry of ``_g``; g one row of n_g numbers per state, finite at the probe states."""
    n = int(problem.n)
    for attr in ("x_lb", "x_ub"):
        v = getattr(problem, attr, None)
        if v is None:
            continue
        try:
            arr = np.asarray(v, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"{name}: {attr} must be {n} numbers (inf for none), got {v!r}") from None
        if arr.shape != (n,) or np.any(np.isnan(arr)):
            raise ValueError(f"{name}: {attr} must be {n} numbers (inf for none), got {arr.size} (n = {n})")
        problem.__dict__[attr] = arr
    lb, ub = problem._state_bounds()
    if np.any(lb > ub):
        raise ValueError(f"{name}: x_lb > x_ub in component {int(np.argmax(lb > ub))}")
    try:
        with np.errstate(all="ignore"):
            ops = get_ops("numpy")
            k = len(problem._g(ops.unpack(xs), ops.unpack(us), ops))
    except Exception as e:  # noqa: BLE001 - the user's code: one line naming it
        raise ValueError(f"{name}: _g failed on numpy arrays: {type(e).__name__}: {e}") from None
    for attr in ("constraint_names", "constraint_units"):
        labels = getattr(problem, attr, ()) or ()
        if len(labels) not in (0, k):
            raise ValueError(f"{name}: {attr} has {len(labels)} entries, _g returns {k}")
    if problem.n_g:
        with np.errstate(all="ignore"):
            g = np.asarray(problem.g(xs, us), dtype=float)
        if g.shape != (len(xs), problem.n_g) or not np.all(np.isfinite(g)):
            raise ValueError(f"{name}: g must give {problem.n_g} finite numbers per state (shape "
                             f"{(len(xs), problem.n_g)}), got shape {g.shape}" + ("" if g.shape != (len(xs), problem.n_g)
                                                                                 else " with NaN or inf"))


def check_control_bounds(name: str, vecs: dict, m: int) -> None:
    """u_lb <= u_ub (no NaN; an absent bound is infinite) and u_d between them."""
    lo = vecs.get("u_lb", np.full(m, -np.inf))
    hi = vecs.get("u_ub", np.full(m, np.inf))
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo > hi):
        raise ValueError(f"{name}: control bounds must satisfy u_lb <= u_ub (NaN not allowed)")
    if np.any(vecs["u_d"] < lo) or np.any(vecs["u_d"] > hi):
        raise ValueError(f"{name}: u_d lies outside the control bounds")


def evaluate(problem: Any, name: str, xs: np.ndarray, us: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """f, L and M (numpy) at states xs (B, n) and controls us (B, m); a failure of the user's
    code is one line naming where."""
    with np.errstate(all="ignore"):
        try:
            return (np.asarray(problem.f(xs, us), dtype=float), np.asarray(problem.L(xs, us), dtype=float),
                    np.asarray(problem.M(xs), dtype=float))
        except Exception as e:  # noqa: BLE001 - a user's code: say where it failed, in one line
            raise ValueError(f"{name}: evaluating f, L or M failed: {type(e).__name__}: {e}".splitlines()[0]) \
                from None


def check_evaluations(problem: Any, name: str, xs: np.ndarray, us: np.ndarray) -> None:
    """f (B, n), L and M (one number per state) evaluate and are finite at xs (B, n), us (B, m)."""
    f, L, M = evaluate(problem, name, xs, us)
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


def probe_states(lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
    """States (B, n) where the check evaluates f, L and M: the box's corners in its first
    min(n, 6) components (the others at their middle), its centre and 8 seeded random states."""
    n = len(lb)
    k = min(n, 6)
    corners = np.array([[lb[i] if (c >> i) & 1 else ub[i] for i in range(k)] for c in range(2 ** k)])
    xs = np.tile(0.5 * (lb + ub), (len(corners), 1))
    xs[:, :k] = corners
    return np.vstack([xs, 0.5 * (lb + ub), np.random.default_rng(0).uniform(lb, ub, size=(8, n))])


def _same(a, b) -> bool:
    """Both None, or arrays of one shape equal to 12 significant digits (NaN equal to NaN)."""
    if a is None or b is None:
        return a is None and b is None
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=1e-12, atol=0.0, equal_nan=True))


def check_rebuild(problem: Any, name: str, rebuild: Callable[[], Any], xs: np.ndarray, us: np.ndarray) -> None:
    """``rebuild()`` (the problem as workers and files rebuild it from its class and params())
    has the same horizon, box, controls and the same f, L and M at xs (B, n), us (B, m)."""
    try:
        params = problem.params()
        other = rebuild()
    except ValueError as e:
        raise ValueError(f"{name}: it cannot be rebuilt from params(): {e}".splitlines()[0]) from None
    if is_unset(other, "u_d"):
        other.__dict__["u_d"] = nominal_control(other, name)[0]
    members = [(attr, getattr(problem, attr, None), getattr(other, attr, None))
               for attr in ("T", "x0_lb", "x0_ub", "u_d", "u_lb", "u_ub")]
    members += list(zip(("f", "L", "M"), evaluate(problem, name, xs, us), evaluate(other, name, xs, us)))
    for attr, mine, theirs in members:
        if not _same(mine, theirs):
            shown = json.dumps(params, sort_keys=True)
            shown = shown if len(shown) <= 120 else shown[:117] + "..."
            raise ValueError(f"{name}: rebuilt from its class and params() = {shown} it has another {attr}, so "
                             f"workers and files would get another problem: store each constructor parameter "
                             f"under its own name and set the attributes in the class or the constructor, or "
                             f"define params() returning the keyword arguments that rebuild it")


def check_definition(problem: Any, name: str, rebuild: Callable[[], Any] | None = None) -> list[str]:
    """Every check of a problem's definition (one-line ValueError at the first failure); fills in
    a missing u_d (and returns the notes that say so), and stores the box, u_d and the bounds as
    float (n,) / (m,) arrays where they were given as lists.  ``rebuild``: how workers and files rebuild
    the problem (None: trusted, not compared)."""
    check_required(problem, name)
    notes = []
    if is_unset(problem, "u_d"):
        u_d, note = nominal_control(problem, name)
        problem.__dict__["u_d"] = u_d
        notes.append(note)
    vecs = checked_vectors(problem, name)
    for attr, arr in vecs.items():  # lists and tuples become the float arrays the rest expects
        value = getattr(problem, attr)
        if not (isinstance(value, np.ndarray) and value.dtype == np.float64 and value.ndim == 1):
            problem.__dict__[attr] = arr
    check_labels(problem, name)
    check_control_bounds(name, vecs, int(problem.m))
    xs = probe_states(vecs["x0_lb"], vecs["x0_ub"])  # (B, n)
    us = np.tile(vecs["u_d"], (len(xs), 1))  # (B, m)
    check_evaluations(problem, name, xs, us)
    check_constraints(problem, name, xs, us)
    if rebuild is not None:
        check_rebuild(problem, name, rebuild, xs, us)
    return notes


_ANNOUNCED: set[str] = set()


def announce(notes: list[str]) -> None:
    """Print each note on stderr as ``note: ...``, once per process."""
    for note in notes:
        if note not in _ANNOUNCED:
            _ANNOUNCED.add(note)
            print(f"note: {note}", file=sys.stderr, flush=True)
