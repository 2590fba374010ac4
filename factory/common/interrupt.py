"""Stopping a run on SIGINT / SIGTERM within a second, also in the middle of an IPOPT solve.

Inside :func:`handled` the two signals set a flag.  Outside native code the handler raises
:class:`Interrupted` at once; during an IPOPT solve (:func:`native`) it only sets the flag,
which IPOPT's per-iteration callback (:func:`stop_callback`) reads to stop the solve, and
:func:`native` raises :class:`Interrupted` when the solve returns.  IPOPT alone would swallow
the interrupt (Python runs its handlers only between bytecodes).
"""
from __future__ import annotations

import contextlib
import signal
import threading
from typing import Iterator

import casadi as ca

_state = {"signal": None, "native": 0, "installed": 0}


class Interrupted(KeyboardInterrupt):
    """A run stopped by SIGINT or SIGTERM (a KeyboardInterrupt, so plain ``except Exception`` lets it pass)."""

    def __init__(self, signum: int):
        super().__init__(f"interrupted by {signal.Signals(signum).name}")
        self.signum = signum


def requested() -> bool:
    """Whether a stop signal arrived inside :func:`handled`."""
    return _state["signal"] is not None


def check() -> None:
    """Raise :class:`Interrupted` if a stop signal arrived."""
    if _state["signal"] is not None:
        raise Interrupted(_state["signal"])


def _handler(signum, frame):
    _state["signal"] = signum
    if _state["native"] == 0:
        raise Interrupted(signum)


@contextlib.contextmanager
def handled() -> Iterator[None]:
    """SIGINT and SIGTERM stop the enclosed work with :class:`Interrupted` (main thread only; nestable)."""
    if threading.current_thread() is not threading.main_thread() or _state["installed"]:
        yield
        return
    _state["signal"] = None
    old = {s: signal.signal(s, _handler) for s in (signal.SIGINT, signal.SIGTERM)}
    _state["installed"] = 1
    try:
        yield
    finally:
        _state["installed"] = 0
        _state["signal"] = None  # a stop belongs to the work it interrupted, not to later solves
        for s, h in old.items():
            signal.signal(s, h)


@contextlib.contextmanager
def native() -> Iterator[None]:
    """Around a native solve: signals only set the flag (read by :func:`stop_callback`); on exit
    a pending stop raises :class:`Interrupted`."""
    _state["native"] += 1
    try:
        yield
    finally:
        _state["native"] -= 1
    check()


class _StopCallback(ca.Callback):
    """IPOPT iteration callback: returns 1 (stop the solve) once a stop signal arrived
    (:func:`requested`, looked up at every call)."""

    def __init__(self, name: str, nx: int, ng: int, np_: int):
        ca.Callback.__init__(self)
        self._sizes = {"x": nx, "lam_x": nx, "g": ng, "lam_g": ng, "lam_p": np_, "f": 1}
        self.construct(name, {})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "ret"

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self._sizes.get(ca.nlpsol_out(i), 0), 1)

    def eval(self, arg):
        return [1 if requested() else 0]


def stop_callback(nx: int, ng: int, np_: int) -> ca.Callback:
    """A new iteration callback for an NLP with nx variables, ng constraints and np_ parameters
    (keep a reference to it as long as the solver lives)."""
    return _StopCallback(f"stop_{nx}_{ng}", nx, ng, np_)
