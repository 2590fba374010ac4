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
from collections import Counter
from typing import Iterator

_COUNTS: Counter = Counter()  # kind -> lines captured in this process since the last take()

#: kinds of captured lines, by a phrase they contain (the first that matches; else "other")
KINDS = (("NaN detected", "NaN in an evaluation"), ("Inf detected", "inf in an evaluation"))


def kind(line: str) -> str:
    """The kind of a captured line (:data:`KINDS`)."""
    return next((name for phrase, name in KINDS if phrase in line), "other")


@contextlib.contextmanager
def captured() -> Iterator[None]:
    """Inside: what CasADi / IPOPT print through Python is captured and counted, not shown."""
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
            yield
    finally:
        for line in buf.getvalue().splitlines():
            if line.strip():
                _COUNTS[kind(line)] += 1


def take() -> dict[str, int]:
    """The counts captured in this process since the last call (then reset)."""
    out = dict(_COUNTS)
    _COUNTS.clear()
    return out


def summary(counts: dict[str, int]) -> str:
    """``"solver messages (not printed): 290 NaN in an evaluation, 22 inf in an evaluation"``; ""
    when there were none."""
    if not counts:
        return ""
    parts = ", ".join(f"{v} {k}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1]))
    return f"solver messages (not printed): {parts}"
