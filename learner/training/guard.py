"""Divergence guard of direct policy optimisation / fine-tuning.

A NaN loss, an exploding loss (a batch cost above ``explode_factor`` x the median of the recent
accepted ones), a NaN gradient or a failed rollout rejects the step: the last good parameters
and optimiser state are restored and the learning rate is multiplied by ``backoff``.

The judgement and the restore sit inside the step (between its loss and its optimiser update:
:meth:`DivergenceGuard.loss_event`, :meth:`~DivergenceGuard.reject`,
:meth:`~DivergenceGuard.accept`); as a callback the guard reports each rejected step and ends
the run after more than ``max_rejects`` consecutive ones.
"""
from __future__ import annotations

import copy
import math
import statistics
from collections import deque
from typing import Callable, Iterable

import torch

from learner.training.trainer import Callback, StepRecord

__all__ = ["DivergenceGuard"]


class DivergenceGuard(Callback):
    """Keeps the last good (parameters, optimiser state) and judges each step's loss.

    cost_scale: map from a loss value to a cost (mean J: identity; mean log J: exp).
    recent: the costs of the last 20 accepted steps (saved with the run to resume exactly).
    lr: the learning rate before the schedule, multiplied by ``backoff`` at each rejection
    (saved with the run).  log: where the reports of rejected steps go."""

    def __init__(self, policy: torch.nn.Module, opt: torch.optim.Optimizer, explode_factor: float,
                 backoff: float, max_rejects: int, cost_scale: Callable[[float], float],
                 recent: Iterable[float] = (), rejects: int = 0, lr: float = math.nan,
                 log: Callable[[str], None] = lambda s: None):
        self.policy, self.opt = policy, opt
        self.explode_factor, self.backoff, self.max_rejects = explode_factor, backoff, max_rejects
        self.cost_scale, self.lr, self.log = cost_scale, lr, log
        self.recent: deque = deque(recent, maxlen=20)
        self.rejects, self.consecutive = rejects, 0
        self.good = self._snapshot()

    def _snapshot(self):
        return copy.deepcopy(self.policy.state_dict()), copy.deepcopy(self.opt.state_dict())

    def loss_event(self, loss: float) -> str:
        """"" for a sane loss, else why it is rejected."""
        med = statistics.median(self.recent) if len(self.recent) >= 3 else math.inf
        if not math.isfinite(loss):
            return "nan-loss"
        if self.cost_scale(loss) > self.explode_factor * med:
            return f"exploding-loss({self.cost_scale(loss):.3g}>{self.explode_factor:g}x{med:.3g})"
        return ""

    def reject(self) -> float:
        """Restore the last good state and back off the learning rate; returns the new ``lr``."""
        self.rejects += 1
        self.consecutive += 1
        self.policy.load_state_dict(self.good[0])
        self.opt.load_state_dict(self.good[1])
        self.lr = self.lr * self.backoff
        return self.lr

    @property
    def gave_up(self) -> bool:
        return self.consecutive > self.max_rejects

    def accept(self) -> None:
        """The current parameters produced a sane loss and gradient: keep them (before opt.step)."""
        self.consecutive = 0
        self.good = self._snapshot()

    def record(self, loss: float) -> None:
        """The accepted step's loss joins the recent costs."""
        self.recent.append(self.cost_scale(loss))

    def on_step_end(self, rec: StepRecord) -> bool | None:
        """Report a rejected step; False (end the run) after too many in a row."""
        if rec.accepted:
            return None
        self.log(f"iteration {rec.done}: {rec.event}; step rejected, parameters restored, lr -> {self.lr:.3g}")
        if self.gave_up:
            self.log(f"giving up after {self.consecutive} consecutive rejected steps")
            return False
        return None
