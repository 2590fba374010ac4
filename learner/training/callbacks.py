"""The callbacks that watch a training run of :class:`learner.training.trainer.Trainer`, in the
spirit of stable-baselines3's ``learn(callback=...)``: the learning-curve CSV, the progress bar,
the best and last checkpoints, and the handling of Ctrl-C / SIGTERM
(:class:`TrainingInterrupted`).  Their base :class:`Callback` (the hooks) and
:class:`StepRecord` (what a step reports) come from :mod:`learner.training.trainer` and are
importable from here too.
"""
from __future__ import annotations

import contextlib
import csv
import math
import os
from typing import Any

from factory.common.files import DiskFull, atomic_write, is_disk_full
from factory.common.interrupt import handled
from factory.common.progress import Progress

from learner.training.checkpoint import Checkpointer
from learner.training.trainer import Callback, StepRecord

__all__ = ["StepRecord", "Callback", "TrainingInterrupted", "CSVLog", "ProgressReport", "BestModel",
           "LastCheckpoint", "Interruption"]


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C / SIGTERM stopped a training run; the message says how to resume."""


def _disk_full(path: str, e: OSError):
    return DiskFull(path) if is_disk_full(e) else e


def _cell(v) -> Any:
    """A CSV cell: floats with 8 significant digits, None empty."""
    return "" if v is None else (f"{v:.8g}" if isinstance(v, float) else v)


class CSVLog(Callback):
    """The learning curve ``path`` with ``header``: one row per step and the final record's row
    (each flushed), opened at the start and closed at the end of the run.  Resuming
    (``resume_at`` given) keeps the rows of steps < resume_at (those after the last checkpoint
    were written by a run that was killed and are about to be redone), rewriting the file
    atomically."""

    def __init__(self, path: str, header: list[str], resume_at: float | None = None):
        self.path, self.header, self.resume_at = path, header, resume_at
        self.fh = self.w = None

    def on_start(self) -> None:
        exists = self.resume_at is not None and os.path.exists(self.path)
        try:
            if exists:
                with open(self.path, newline="") as fh:
                    rows = list(csv.reader(fh))
                kept = rows[:1] + [r for r in rows[1:] if r and float(r[0]) < self.resume_at]
                with atomic_write(self.path, "learning curve") as tmp, open(tmp, "w", newline="") as fh:
                    csv.writer(fh).writerows(kept)
            self.fh = open(self.path, "a" if exists else "w", newline="")
            self.w = csv.writer(self.fh)
            if not exists:
                self.w.writerow(self.header)
            self.fh.flush()
        except OSError as e:
            raise _disk_full(self.path, e) from e

    def row(self, values: list) -> None:
        """Append a row (floats with 8 significant digits, None empty)."""
        try:
            self.w.writerow([_cell(v) for v in values])
            self.fh.flush()
        except OSError as e:
            raise _disk_full(self.path, e) from e

    def on_step_end(self, rec: StepRecord) -> None:
        self.row(rec.row)

    def on_train_end(self, final: StepRecord | None) -> None:
        if final is not None:
            self.row(final.row)

    def on_end(self) -> None:
        if self.fh is not None:
            with contextlib.suppress(OSError):
                self.fh.close()
            self.fh = None


class ProgressReport(Callback):
    """factory.common.progress.Progress over the run's epochs / iterations with the step's fields
    (a rich bar on a terminal, plain periodic lines otherwise; nothing with verbosity 0 or
    ``enabled`` False)."""

    def __init__(self, label: str, enabled: bool = True):
        self.label, self.enabled = label, enabled
        self.bar: Progress | None = None

    def on_start(self) -> None:
        self.bar = Progress(self.label, self.trainer.total, self.trainer.done,
                            verbosity=None if self.enabled else 0)

    def on_step_end(self, rec: StepRecord) -> None:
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


class BestModel(Callback):
    """The best validation value so far (``value``, ``best`` at the start); a validation that
    improves on it writes the best checkpoint.  ``first``: the step count of a fresh run's first
    validation, whose policy is written even without an improvement (so that a fresh run never
    leaves the best file of an earlier run behind); None for none."""

    def __init__(self, ckpt: Checkpointer, best: float = math.inf, first: int | None = None):
        self.ckpt, self.value, self.first = ckpt, best, first

    def offer(self, value: float | None, done: int) -> bool:
        """Save the policy if ``value`` improves on the best; whether it did."""
        if value is not None and math.isfinite(value) and value < self.value:
            self.value = value
            self.ckpt.save("best", done)
            return True
        return False

    def on_validation(self, done: int, value: float) -> None:
        if not self.offer(value, done) and done == self.first:
            self.ckpt.save("best", done)


class LastCheckpoint(Callback):
    """The resumable last checkpoint: written every ``every`` accepted steps before the last one,
    and once at the end of a run whose steps all ran (after its final validation, if any; not
    when neither a step nor a final validation ran since the newest one).  ``saved``: the step
    count of the newest last checkpoint (the trainer's start, that of the one resumed from,
    until the first save; 0: none yet)."""

    def __init__(self, ckpt: Checkpointer, every: int):
        self.ckpt, self.every = ckpt, every
        self._saved: int | None = None

    @property
    def path(self) -> str:
        return self.ckpt.paths.last

    @property
    def saved(self) -> int:
        if self._saved is not None:
            return self._saved
        return self.trainer.start if self.trainer is not None else 0

    def save(self, done: int) -> None:
        self.ckpt.save("last", done)
        self._saved = done

    def on_step_end(self, rec: StepRecord) -> None:
        if rec.accepted and rec.done != self.trainer.total and rec.done % self.every == 0:
            self.save(rec.done)

    def on_train_end(self, final: StepRecord | None) -> None:
        if final is not None or self.trainer.done != self.saved:
            self.save(self.trainer.done)


class Interruption(Callback):
    """Ctrl-C / SIGTERM during the run (:func:`factory.common.interrupt.handled`, installed from
    ``on_start`` to ``on_end``; put it first) raises :class:`TrainingInterrupted` saying how to go
    on from ``last`` (its ``unit``: "epoch" or "iteration")."""

    def __init__(self, last: LastCheckpoint, unit: str):
        self.last, self.unit = last, unit
        self.signals = contextlib.ExitStack()

    def on_start(self) -> None:
        self.signals.enter_context(handled())

    def hint(self) -> str:
        """How to go on after an interruption at this moment."""
        if not self.last.saved:
            return "no checkpoint saved yet: rerun to start over"
        return (f"rerun with --resume (Python: resume=True) to continue from the last checkpoint at {self.unit} "
                f"{self.last.saved} ({self.last.path})")

    def on_interrupt(self) -> None:
        t = self.trainer
        raise TrainingInterrupted(f"interrupted after {t.done} of {t.total}; {self.hint()}") from None

    def on_end(self) -> None:
        self.signals.close()


class TensorBoardLog(Callback):
    """The learning curve in TensorBoard's format besides the CSV (needs the ``tensorboard``
    package: ``pip install -e .[tensorboard]``): after each step, every numeric progress field
    (``train/loss``, ``train/val``, ...) and, with ``header`` (the CSV's columns, e.g.
    ``learner.training.train.SL_COLUMNS``), every numeric column of the step's row
    (``curve/<column>``); each validation as ``validation``; the step is the epoch / iteration
    count.  ``tensorboard --logdir DIR`` shows them."""

    def __init__(self, logdir: str, header: list[str] | None = None):
        try:
            from torch.utils.tensorboard import SummaryWriter  # optional heavy dependency (tensorboard)
        except ImportError:
            raise ValueError("TensorBoard logs need the tensorboard package (pip install -e .[tensorboard])") from None
        self.logdir, self.header = os.fspath(logdir), header
        self._writer_class = SummaryWriter
        self.writer = None

    def on_start(self) -> None:
        self.writer = self._writer_class(log_dir=self.logdir)

    @staticmethod
    def _number(v) -> float | None:
        try:
            f = float(v)
        except (TypeError, ValueError):
            return None
        return f if math.isfinite(f) else None

    def on_step_end(self, rec: StepRecord) -> None:
        for k, v in rec.fields.items():
            if (f := self._number(v)) is not None:
                self.writer.add_scalar(f"train/{k}", f, rec.done)
        for k, v in zip(self.header or (), rec.row):
            if (f := self._number(v)) is not None:
                self.writer.add_scalar(f"curve/{k}", f, rec.done)

    def on_validation(self, done: int, value: float) -> None:
        if (f := self._number(value)) is not None:
            self.writer.add_scalar("validation", f, done)

    def on_end(self) -> None:
        if self.writer is not None:
            self.writer.close()
