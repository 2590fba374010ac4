"""Checkpoints of a training run and resuming from them.

For an output path ``out.pt``: ``out.pt`` is the best policy (by validation loss / cost; what
to deploy), ``out.last.pt`` the last state with everything needed to resume (optimiser,
scheduler, random generator, curve), ``out.csv`` the learning curve.  Both .pt files load with
:meth:`learner.Policy.load`; every file is written atomically (``factory.common.files.atomic_write``).
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict
from typing import Any, Callable, NamedTuple

from factory.common.files import check_output

from learner.model.policy import Policy

# settings a resumed run may change: how long it runs and how fast, not what it optimises
RESUMABLE = {"epochs", "iters", "threads", "compile", "val_every"}
# what runs recorded before a setting existed did (their config lacks the key)
_LEGACY = {"loss": "mean", "lr_final": None, "margin": 0.0, "gain_weight": 0.0}
_LEGACY_NET = {"head": "plain"}


class RunPaths(NamedTuple):
    """The files of a run: best policy, last (resumable) state, learning curve (CSV)."""

    best: str
    last: str
    csv: str


def side_paths(out) -> RunPaths:
    """The (best, last, csv) paths of an output path ``out`` (``x.pt`` -> x.pt, x.last.pt, x.csv)."""
    out = os.fspath(out)
    stem = out[:-3] if out.endswith(".pt") else out
    return RunPaths(out, stem + ".last.pt", stem + ".csv")


def checked_paths(out) -> RunPaths:
    """:func:`side_paths`, each refused (ValueError) if it is a device, a directory or in a missing
    folder, before any work starts."""
    paths = side_paths(out)
    for path, what in zip(paths, ("policy", "checkpoint", "learning curve")):
        check_output(path, what)
    return paths


class SettingsMismatch(ValueError):
    """A run would resume from a checkpoint trained with other settings."""


def check_resume(policy: Policy, kind: str, cfg, last_path: str) -> None:
    """Refuse to resume a run recorded with other settings (it would mix two experiments)."""
    old = ((policy.history or {}).get(kind) or {}).get("config")
    if old is None:
        return
    new = json.loads(json.dumps(asdict(cfg)))
    old = {**{k: v for k, v in _LEGACY.items() if k in new}, **old}
    if isinstance(old.get("net"), dict) and isinstance(new.get("net"), dict):
        old["net"] = {**{k: v for k, v in _LEGACY_NET.items() if k in new["net"]}, **old["net"]}
    diff = sorted(k for k in old if k in new and k not in RESUMABLE and old[k] != new[k])
    if diff:
        hint = (" (a pre-training begun before 0.2.0 used the paper's recipe: add --recipe paper)"
                if {"net", "gain_weight", "epochs"} & set(diff) else "")
        raise SettingsMismatch(f"{last_path} was trained with other settings ({', '.join(diff)}); "
                               f"use another output path or the same settings{hint}")


class ResumePoint(NamedTuple):
    """A policy restored from a last checkpoint and its saved training state."""

    policy: Policy
    state: dict[str, Any]


def read_resume(last_path: str, kind: str, problem, cfg) -> ResumePoint:
    """The policy and training state of ``kind`` ("pretrain", "direct", "finetune") saved in
    ``last_path``; ValueError if it holds another kind, another problem or other settings."""
    ck = Policy.read_checkpoint(last_path)
    state = ck.get("train_state")
    if not state or state.get("kind") != kind:
        raise ValueError(f"{last_path} holds no {'pre-training' if kind == 'pretrain' else kind} state to resume")
    policy = Policy.from_checkpoint(ck, problem=problem)
    check_resume(policy, kind, cfg, last_path)
    return ResumePoint(policy, state)


class Checkpointer:
    """Writes the best and last checkpoints of a run.

    ``summary(done)`` gives the run's entry in the policy's history (kept in both files),
    ``state(done)`` the resumable training state; ``done`` counts epochs / iterations."""

    def __init__(self, policy: Policy, paths: RunPaths, kind: str, record: dict[str, Any],
                 summary: Callable[[int], dict[str, Any]], state: Callable[[int], dict[str, Any]]):
        self.policy, self.paths, self.kind, self.record = policy, paths, kind, record
        self.summary, self.state = summary, state
        self.previous = dict(policy.history or {})

    def save(self, which: str, done: int) -> None:
        """Write the ``"best"`` or ``"last"`` checkpoint after ``done`` epochs / iterations."""
        self.policy.history = {**self.previous, self.kind: {**self.record, **self.summary(done)}}
        self.policy.save(self.paths.best if which == "best" else self.paths.last,
                         extra={"train_state": {"kind": self.kind, **self.state(done)}})
