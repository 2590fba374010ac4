"""Solver noise, captured and counted instead of printed line by line.

CasADi prints a warning each time an evaluation of f, L or M inside IPOPT gives NaN or inf
(``nlp_f failed: NaN detected for output f``): harmless where IPOPT backs off, and hundreds of
lines on a hard problem, among which a real message is lost.  CasADi writes through Python's
``sys.stdout`` / ``sys.stderr``, so :func:`captured` (around each IPOPT call) takes the lines and
counts them by kind in this process; :func:`take` hands the counts over (a worker returns them
with its rows) and :func:`summary` makes the one line a run prints.
"""
from __future__ import annotations

import contextlib
import io
import sys
import threading
from collections import Counter
from typing import Iterator

_COUNTS: Counter = Counter()  # kind -> lines captured in this process since the last take()
_FIRST: dict[str, str] = {}  # kind "other" -> the first such line, shown in the summary
_LOCK = threading.Lock()
_ACTIVE = {"depth": 0, "saved": None, "buffer": None}  # one capture at a time per process (threads nest)

#: kinds of captured lines, by a phrase they contain (the first that matches; else "other")
KINDS = (("NaN detected", "NaN in an evaluation"), ("Inf detected", "inf in an evaluation"))


def kind(line: str) -> str:
    """The kind of a captured line (:data:`KINDS`)."""
    return next((name for phrase, name in KINDS if phrase in line), "other")


@contextlib.contextmanager
def captured() -> Iterator[None]:
    """Inside: what CasADi / IPOPT print through Python is captured and counted, not shown.
    Threads of one process share one capture (sys.stdout is the process's): the first to enter
    swaps the streams, the last to leave restores them and counts the lines."""
    with _LOCK:
        if _ACTIVE["depth"] == 0:
            _ACTIVE["saved"], _ACTIVE["buffer"] = (sys.stdout, sys.stderr), io.StringIO()
            sys.stdout = sys.stderr = _ACTIVE["buffer"]
        _ACTIVE["depth"] += 1
    try:
        yield
    finally:
        with _LOCK:
            _ACTIVE["depth"] -= 1
            if _ACTIVE["depth"] == 0:
                sys.stdout, sys.stderr = _ACTIVE["saved"]
                _count(_ACTIVE["buffer"].getvalue())


def _count(text: str) -> None:
    for line in text.splitlines():
        if line.strip():
            k = kind(line)
            _COUNTS[k] += 1
            if k == "other":
                _FIRST.setdefault(k, line.strip()[:200])


def take() -> dict[str, int]:
    """The counts captured in this process since the last call (then reset); an "other" kind
    is keyed by its first line (``"other (first: ...)"``), so that an unexpected message is seen."""
    with _LOCK:
        out = {(f"other (first: {_FIRST['other']})" if k == "other" and "other" in _FIRST else k): v
               for k, v in _COUNTS.items()}
        _COUNTS.clear()
        _FIRST.clear()
    return out


def summary(counts: dict[str, int]) -> str:
    """``"solver messages (not printed): 290 NaN in an evaluation, 22 inf in an evaluation"``; ""
    when there were none."""
    if not counts:
        return ""
    parts = ", ".join(f"{v} {k}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1]))
    return f"solver messages (not printed): {parts}"
