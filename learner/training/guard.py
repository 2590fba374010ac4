"""Divergence guard of direct policy optimisation / fine-tuning.

A NaN loss, an exploding loss (a batch cost above ``explode_factor`` x the median of the recent
accepted ones), a NaN gradient or a failed rollout rejects the step: the last good parameters
and optimiser state are restored and the learning rate is multiplied by ``backoff``.
"""
from __future__ import annotations

import copy
import math
import statistics
from collections import deque
from typing import Callable, Iterable

import torch


class DivergenceGuard:
    """Keeps the last good (parameters, optimiser state) and judges each step's loss.

    cost_scale: map from a loss value to a cost (mean J: identity; mean log J: exp).
    recent: the costs of the last 20 accepted steps (saved with the run to resume exactly)."""

    def __init__(self, policy: torch.nn.Module, opt: torch.optim.Optimizer, explode_factor: float,
                 backoff: float, max_rejects: int, cost_scale: Callable[[float], float],
                 recent: Iterable[float] = (), rejects: int = 0):
        self.policy, self.opt = policy, opt
        self.explode_factor, self.backoff, self.max_rejects = explode_factor, backoff, max_rejects
        self.cost_scale = cost_scale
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

    def reject(self, lr: float) -> float:
        """Restore the last good state; returns the backed-off learning rate."""
        self.rejects += 1
        self.consecutive += 1
        self.policy.load_state_dict(self.good[0])
        self.opt.load_state_dict(self.good[1])
        return lr * self.backoff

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
