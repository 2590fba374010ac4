"""One progress reporter for every long-running command.

On a terminal it draws a rich bar; when the output is not a terminal (nohup, a batch
scheduler, a pipe) it prints a plain line every ``interval`` seconds (and at the end) with the
elapsed time, the count done, the rate, the ETA and the command's own fields (a loss, ok /
failed counts); with ``verbosity=0`` it prints nothing.

    with Progress("generate", total=1000, done=120) as bar:
        for rows in results:
            bar.update(len(rows), ok=n_ok, failed=n_failed)

The process-wide verbosity (0 quiet, 1 normal, 2 verbose) is set once by the command line
(``-q`` / ``-v``) with :func:`set_verbosity` and read by every reporter that is not given one.
The environment variable ``OCFACTORY_PROGRESS_INTERVAL`` (seconds, default 30; a user setting
for batch jobs, documented in the README) sets the default ``interval``, read once at import.
"""
from __future__ import annotations

import math
import os
import sys
import time
from typing import Any, TextIO

_VERBOSITY = 1
#: Seconds between plain lines when the output is not a terminal (``OCFACTORY_PROGRESS_INTERVAL``).
DEFAULT_INTERVAL = float(os.environ.get("OCFACTORY_PROGRESS_INTERVAL", "30"))


def set_verbosity(level: int) -> None:
    """0 = quiet (errors only), 1 = normal, 2 = verbose."""
    global _VERBOSITY
    _VERBOSITY = int(level)


def verbosity() -> int:
    return _VERBOSITY


def _hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


class Progress:
    """Progress of ``total`` units of work, ``done`` of which were finished before this run.

    Args:
        label: what is running (``"generate"``, ``"pretrain"``, ...).
        total: units of work in all (trajectories, epochs, iterations, controllers).
        done: units already finished (a resumed run).
        verbosity: 0 silent, >= 1 report; None takes the process-wide level.
        interval: seconds between plain lines when the stream is not a terminal.
        stream: where to report (stderr by default, so stdout stays for results).
        tty: force terminal (rich bar) or plain mode; None detects it from the stream.
    """

    def __init__(self, label: str, total: int, done: int = 0, *, verbosity: int | None = None,
                 interval: float | None = None, stream: TextIO | None = None, tty: bool | None = None):
        self.label, self.total, self.done = label, int(total), int(done)
        self._start_done = self.done
        self.fields: dict[str, Any] = {}
        self.enabled = (_VERBOSITY if verbosity is None else verbosity) > 0
        self.interval = DEFAULT_INTERVAL if interval is None else float(interval)
        self.stream = stream if stream is not None else sys.stderr
        self.tty = (hasattr(self.stream, "isatty") and self.stream.isatty()) if tty is None else tty
        self.t0 = time.monotonic()
        self._last_line = -math.inf
        self._bar = None
        if self.enabled and self.tty:
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn,
                                       TimeRemainingColumn)
            from rich.progress import Progress as _Rich

            self._bar = _Rich(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                              TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                              TextColumn("{task.fields[info]}"),
                              console=Console(file=self.stream, force_terminal=True), transient=False)
            self._bar.start()
            self._task = self._bar.add_task(label, total=self.total, completed=self.done, info="")

    # ------------------------------------------------------------------ reporting
    def update(self, advance: int = 1, **fields: Any) -> None:
        """``advance`` more units done; ``fields`` (e.g. ``loss=1e-3``) replace the shown ones."""
        self.done += int(advance)
        self.fields.update(fields)
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(self._task, advance=int(advance), info=self._info())
        elif time.monotonic() - self._last_line >= self.interval:
            self._line()

    def message(self, text: str) -> None:
        """A line of its own (above the bar on a terminal)."""
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.console.print(text, markup=False, highlight=False)
        else:
            print(text, file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None
        elif self.enabled and self.done != self._start_done:
            self._line()  # the final state, always

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    def _info(self) -> str:
        return " ".join(f"{k} {_fmt(v)}" for k, v in self.fields.items())

    def rate(self) -> float:
        """Units per second in this run."""
        dt = time.monotonic() - self.t0
        return (self.done - self._start_done) / dt if dt > 0 else 0.0

    def _line(self) -> None:
        self._last_line = time.monotonic()
        elapsed = self._last_line - self.t0
        rate = self.rate()
        eta = (self.total - self.done) / rate if rate > 0 else math.inf
        pct = 100.0 * self.done / self.total if self.total else 100.0
        info = self._info()
        print(f"{self.label}: {self.done}/{self.total} ({pct:.0f}%) elapsed {_hms(elapsed)} "
              f"rate {rate:.3g}/s ETA {_hms(eta)}" + (f" {info}" if info else ""), file=self.stream, flush=True)
