"""The training loop shared by supervised pre-training, direct optimisation and fine-tuning,
and the callbacks that watch it (in the spirit of stable-baselines3's ``learn(callback=...)``).

    learn(step, start, total, [CSVLog(...), ProgressReport(...), PeriodicCheckpoint(...)])

``step(i)`` runs epoch / iteration ``i`` and returns a :class:`StepRecord`; a rejected step
(divergence guard) is retried with the same ``i``.  Ctrl-C or SIGTERM stops the loop at once
and raises :class:`TrainingInterrupted` (a KeyboardInterrupt) with how to resume; the last
checkpoint, written atomically, is kept.
"""
from __future__ import annotations

import contextlib
import csv
import math
import os
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

from factory.common.files import DiskFull, atomic_write, is_disk_full
from factory.common.interrupt import handled
from factory.common.progress import Progress


@dataclass
class StepRecord:
    """What one step reports.  done: epochs / iterations finished after it (for a rejected step:
    the index that will be retried).  row: its CSV row.  fields: progress fields (loss, val).
    accepted: False for a step the divergence guard rejected.  stop: end the run after it."""

    done: int
    row: list
    fields: dict[str, Any] = field(default_factory=dict)
    accepted: bool = True
    stop: bool = False


class Callback:
    """Hooks called by :func:`learn`; override the ones needed."""

    def on_start(self) -> None:
        pass

    def on_step(self, rec: StepRecord) -> None:
        pass

    def on_end(self) -> None:
        """Always called (also after an error or an interruption)."""


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C / SIGTERM stopped a training run; the message says how to resume."""


def learn(step: Callable[[int], StepRecord], start: int, total: int, callbacks: Sequence[Callback],
          resume_hint: str | Callable[[], str], finish: Callable[[int], None] | None = None) -> int:
    """Run ``step(i)`` for i = start, ..., total - 1 (a rejected step is retried with the same i)
    and the callbacks after each, then ``finish(total)`` if every step ran (e.g. a final
    validation and the last save); returns the count done.  Ctrl-C / SIGTERM anywhere in it
    (:func:`factory.common.interrupt.handled`): TrainingInterrupted with ``resume_hint`` (a string, or
    a callable giving it at that moment)."""
    done = start
    try:
        with handled():
            for cb in callbacks:
                cb.on_start()
            while done < total:
                rec = step(done)
                if rec.accepted:
                    done = rec.done
                for cb in callbacks:
                    cb.on_step(rec)
                if rec.stop:
                    break
            if finish is not None and done == total:
                finish(done)
    except KeyboardInterrupt:
        hint = resume_hint() if callable(resume_hint) else resume_hint
        raise TrainingInterrupted(f"interrupted after {done} of {total}; {hint}") from None
    finally:
        for cb in callbacks:
            cb.on_end()
    return done


def _disk_full(path: str, e: OSError):
    return DiskFull(path) if is_disk_full(e) else e


class CSVLog(Callback):
    """The learning curve ``path`` with ``header``: one row per step (flushed), a context manager
    that closes the file.  Resuming (``resume_at`` given) keeps the rows of steps < resume_at
    (those after the last checkpoint were written by a run that was killed and are about to be
    redone), rewriting the file atomically."""

    def __init__(self, path: str, header: list[str], resume_at: float | None = None):
        self.path = path
        exists = resume_at is not None and os.path.exists(path)
        try:
            if exists:
                with open(path, newline="") as fh:
                    rows = list(csv.reader(fh))
                with atomic_write(path, "learning curve") as tmp, open(tmp, "w", newline="") as fh:
                    csv.writer(fh).writerows(rows[:1] + [r for r in rows[1:] if r and float(r[0]) < resume_at])
            self.fh = open(path, "a" if exists else "w", newline="")
            self.w = csv.writer(self.fh)
            if not exists:
                self.w.writerow(header)
            self.fh.flush()
        except OSError as e:
            raise _disk_full(path, e) from e

    def row(self, values: list) -> None:
        """Append a row (floats with 8 significant digits, None empty)."""
        try:
            self.w.writerow(["" if v is None else (f"{v:.8g}" if isinstance(v, float) else v) for v in values])
            self.fh.flush()
        except OSError as e:
            raise _disk_full(self.path, e) from e

    def on_step(self, rec: StepRecord) -> None:
        self.row(rec.row)

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.fh.close()

    def __enter__(self) -> "CSVLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ProgressReport(Callback):
    """factory.common.progress.Progress over the run's epochs / iterations with the step's fields
    (a rich bar on a terminal, plain periodic lines otherwise; nothing with verbosity 0)."""

    def __init__(self, label: str, total: int, done: int, enabled: bool = True):
        self.label, self.total, self.done, self.enabled = label, total, done, enabled
        self.bar: Progress | None = None

    def on_start(self) -> None:
        self.bar = Progress(self.label, self.total, self.done, verbosity=None if self.enabled else 0)

    def on_step(self, rec: StepRecord) -> None:
        if self.bar is not None:
            self.bar.update(1 if rec.accepted else 0, **{k: v for k, v in rec.fields.items() if v is not None})

    def message(self, text: str) -> None:
        """A line above the bar (or plain)."""
        if self.bar is not None:
            self.bar.message(text)

    def on_end(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class PeriodicCheckpoint(Callback):
    """``save(done)`` every ``every`` accepted steps and after the last one (the resumable state;
    ``final=False``: not after the last one, where the run's ``finish`` saves it).  ``saved``:
    the step count of the newest checkpoint (``start``, that of the one resumed from, until the
    first save; 0: none yet)."""

    def __init__(self, save: Callable[[int], None], every: int, total: int, start: int = 0, final: bool = True):
        self._save, self.every, self.total, self.final = save, every, total, final
        self.saved = start

    def save(self, done: int) -> None:
        self._save(done)
        self.saved = done

    def on_step(self, rec: StepRecord) -> None:
        if not rec.accepted:
            return
        if rec.done == self.total:
            if self.final:
                self.save(rec.done)
        elif rec.done % self.every == 0:
            self.save(rec.done)


class BestModel:
    """The best validation value so far; ``offer`` saves the policy when a value improves on it."""

    def __init__(self, save: Callable[[int], None], best: float = math.inf):
        self.save, self.value = save, best

    def offer(self, value: float | None, done: int) -> bool:
        if value is not None and math.isfinite(value) and value < self.value:
            self.value = value
            self.save(done)
            return True
        return False
