"""The training loop shared by supervised pre-training, direct optimisation and fine-tuning,
and the hooks of the callbacks that watch it.

    Trainer(steps, total, [Interruption(last, "epoch"), CSVLog(...), BestModel(...), last, ...], start).run()

``steps`` (a :class:`Steps`) does the work of one epoch / iteration: it computes the loss and
steps the optimiser and scheduler.  Everything around it (the learning curve, the progress bar,
the best and last checkpoints, the divergence guard's reports, Ctrl-C / SIGTERM:
:mod:`learner.training.callbacks`, :mod:`learner.training.guard`) is a :class:`Callback`.

Hooks, in the order the trainer calls them:

* ``on_start()``: before the first step (``callback.trainer`` is set from the trainer's creation);
* ``on_validation(done, value)``: a validation value of the policy after ``done`` steps;
* ``on_step_end(rec)``: after each step (also a rejected one); returning False ends the run;
* ``on_train_end(final)``: every step ran; ``final`` the record of the run's last validation
  (direct optimisation) or None;
* ``on_interrupt()``: Ctrl-C / SIGTERM stopped the run (it may raise another exception instead);
* ``on_end()``: always, last (also after an error or an interruption).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, Sequence

__all__ = ["StepRecord", "Callback", "Steps", "Trainer"]


@dataclass
class StepRecord:
    """What one step reports.  done: epochs / iterations finished after it (for a rejected step:
    the index that will be retried).  row: its CSV row.  fields: progress fields (loss, val).
    accepted: False for a step the divergence guard rejected; event: why (with details).
    validation: the value that picks the best model after it, None if none."""

    done: int
    row: list
    fields: dict[str, Any] = field(default_factory=dict)
    accepted: bool = True
    event: str = ""
    validation: float | None = None


class Callback:
    """Hooks called by the trainer (see the module's docstring); override the ones needed.

    ``on_step`` is the per-step hook of callbacks written for the earlier loop: the default
    ``on_step_end`` calls it."""

    trainer: "Trainer | None" = None  # set by the trainer that runs it

    def on_start(self) -> None:
        pass

    def on_validation(self, done: int, value: float) -> None:
        pass

    def on_step_end(self, rec: StepRecord) -> bool | None:
        return self.on_step(rec)

    def on_step(self, rec: StepRecord) -> bool | None:
        pass

    def on_train_end(self, final: StepRecord | None) -> None:
        pass

    def on_interrupt(self) -> None:
        pass

    def on_end(self) -> None:
        """Always called (also after an error or an interruption)."""


class Steps(Protocol):
    """The work of a run, one step (an epoch, an iteration) at a time; ``done`` counts the steps
    finished so far."""

    def validate(self, done: int) -> float | None:
        """A validation value of the policy before the step at ``done``, None for none."""

    def step(self, done: int) -> StepRecord:
        """Run the step at ``done`` (loss, optimiser and scheduler step); a rejected step is
        retried with the same ``done``."""

    def final(self, done: int) -> StepRecord | None:
        """The record of a last validation after every step ran, None for none."""


class Trainer:
    """Runs ``steps`` from ``start`` to ``total`` with ``callbacks`` (their ``trainer`` is set to
    this one).  ``done``: the steps finished so far."""

    def __init__(self, steps: Steps, total: int, callbacks: Sequence[Callback] = (), start: int = 0):
        self.steps, self.total, self.callbacks = steps, total, list(callbacks)
        self.start = self.done = start
        for cb in self.callbacks:
            cb.trainer = self

    def run(self) -> int:
        """Validate, step and call the hooks until ``total`` steps are done (or a hook returns
        False from ``on_step_end``), then the final validation; returns the count done."""
        try:
            self._emit("on_start")
            while self.done < self.total:
                self._validated(self.steps.validate(self.done))
                rec = self.steps.step(self.done)
                if rec.accepted:
                    self.done = rec.done
                self._validated(rec.validation)
                if any(r is False for r in self._emit("on_step_end", rec)):
                    break
            if self.done == self.total:
                final = self.steps.final(self.done)
                self._validated(None if final is None else final.validation)
                self._emit("on_train_end", final)
        except KeyboardInterrupt:
            self._emit("on_interrupt")
            raise
        finally:
            self._emit("on_end")
        return self.done

    def _emit(self, hook: str, *args) -> list:
        """Call ``hook`` of every callback, in order; their return values."""
        return [getattr(cb, hook)(*args) for cb in self.callbacks]

    def _validated(self, value: float | None) -> None:
        if value is not None:
            self._emit("on_validation", self.done, value)
