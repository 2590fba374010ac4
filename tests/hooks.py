"""Test hooks, installed by patching (the production code has none).

:func:`at_stop_checks`: a hook called at every interrupt check of IPOPT's iteration callback
(e.g. to send a signal in the middle of a solve).

:func:`act_after_commits`: every :class:`factory.storage.dataset.TrajectoryWriter` of this
process commits each batch as it comes and, after each commit of rows, acts.  Run as a script,
this module installs it and then runs the factory command line, for the tests that kill or
interrupt a real run right after a commit::

    python tests/hooks.py ACTION generate ...

ACTION: a path (write the committed row count there, then wait until the test removes it; the
test kills the run meanwhile), or ``signal:INT`` / ``signal:TERM`` (send that signal to this
process).
"""
from __future__ import annotations

import contextlib
import os
import signal
import sys
import time
from typing import Callable, Iterator

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if __name__ == "__main__":
    sys.path.insert(0, ROOT)  # this checkout's code, as ``python -c`` from the repository root

from cli import factory_app  # noqa: E402
from factory.common import interrupt  # noqa: E402
from factory.common.files import write_text  # noqa: E402
from factory.storage.dataset import TrajectoryWriter  # noqa: E402

#: The command line prefix that runs the factory CLI with ACTION after each commit.
AFTER_COMMIT_CLI = [sys.executable, os.path.abspath(__file__)]


@contextlib.contextmanager
def at_stop_checks(hook: Callable[[], None]) -> Iterator[None]:
    """Call ``hook()`` at each interrupt check of the IPOPT iteration callback while inside."""
    real = interrupt.requested

    def requested() -> bool:
        hook()
        return real()

    interrupt.requested = requested
    try:
        yield
    finally:
        interrupt.requested = real


def _act(action: str, rows: int) -> None:
    if action.startswith("signal:"):
        os.kill(os.getpid(), getattr(signal, f"SIG{action[len('signal:'):]}"))
        return
    write_text(action, f"{rows}\n")  # atomic: the test sees the whole count at once
    while os.path.exists(action):
        time.sleep(0.01)


def act_after_commits(action: str) -> None:
    """Patch the dataset writer: commit every batch, then ``action`` (see the module doc)."""
    flush, maybe_flush = TrajectoryWriter.flush, TrajectoryWriter.maybe_flush

    def flush_then_act(self) -> None:
        before = self.committed_rows
        flush(self)
        if self.committed_rows > before:
            _act(action, self.committed_rows)

    def commit_each_batch(self) -> bool:
        if self.rows > self.committed_rows:
            self.flush()
            return True
        return maybe_flush(self)

    TrajectoryWriter.flush = flush_then_act
    TrajectoryWriter.maybe_flush = commit_each_batch


def main(argv: list[str]) -> None:
    """``hooks.py ACTION ARGS...``: the factory CLI with ARGS, ACTION after each commit."""
    act_after_commits(argv[0])
    sys.argv = ["ocfactory", *argv[1:]]
    factory_app()


if __name__ == "__main__":
    main(sys.argv[1:])
