"""Resumable workflow stages: one record of what ran, with which settings, and what is done.

A workflow is a list of :class:`Stage` s that share one JSON record file::

    {"settings": {...},        the run's settings, one flat dict (each stage depends on some keys)
     "timings": {"pool": {"done": true, "seconds": 12.3, ...what the stage returned}, ...},
     ...}                      fields the workflow adds (a summary, the input's path)

and :class:`Workflow` runs them::

    wf = Workflow(os.path.join(folder, "stage.json"), settings,
                  [Stage("pool", outputs=(pool,), keys=("pool", "seed")),
                   Stage("regret", outputs=(regret,), keys=("rtol",))], log=print)
    if wf.redo:                          # other settings than the record's
        print(f"settings changed: redoing {', '.join(wf.redo)}")
    wf.begin()                           # drop what they made stale, record the settings
    wf.run("pool", lambda: generate(...), start="solving the pool")   # skipped once done
    wf.run("regret", score)

The rules:

* **done**: a stage is done when its entry says so and its ``outputs`` exist; :meth:`Workflow.run`
  then skips it and returns its entry.
* **resume**: a stage that raises (or is stopped: inside :meth:`Workflow.run` SIGINT / SIGTERM
  raise :class:`factory.common.interrupt.Interrupted`) records nothing, so the next run runs it
  again; its function resumes from what it left (a dataset's committed rows, a last
  checkpoint), so it must write its outputs atomically or resumably.
* **atomic**: the record is replaced atomically (:func:`factory.common.files.write_text`) after
  the stage's function returned, so "done" implies complete outputs; it is written only when
  its content changed.
* **settings**: a stage depends on the settings it names (``keys``; :data:`OTHERS` stands for
  every setting that no stage names, which belong to the first stage where no stage names
  :data:`OTHERS`) and on the stages it ``needs`` (default: the one before it).  A stage whose
  settings differ from the record's, or that needs such a stage, is redone (:meth:`Workflow.begin`
  drops its entry and removes its ``outputs`` and ``resume_files``); a ``refuse`` stage instead
  makes :class:`Workflow` raise :class:`SettingsChanged`.  A stage that runs again also redoes
  the stages that need it.
* **older records**: ``added`` names settings introduced since runs were recorded, with the value
  that behaves as before (a record without the key counts as holding it, at any depth);
  ``upgrade`` turns the content of an older version's record file into this format.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

from factory.common import interrupt
from factory.common.files import write_text

__all__ = ["OTHERS", "SettingsChanged", "Stage", "Workflow", "same_settings"]

#: In :attr:`Stage.keys`: every setting of the run that no stage names.
OTHERS = "*"

_RESERVED = ("settings", "timings")
_MISSING = object()  # a key absent from one record and not listed as added: never equal


class SettingsChanged(ValueError):
    """A record holds other settings for a stage that refuses to be redone (one-line message)."""


@dataclass(frozen=True)
class Stage:
    """One resumable step of a :class:`Workflow`.

    name: its key in the record.  outputs: the files (or folders) it makes; it is done only when
    they exist, and they are removed when it is redone.  resume_files: what it leaves while it
    runs (checkpoints, shards, locks): removed when it is redone, not required.  keys: the
    settings it depends on (:data:`OTHERS`: those no stage names).  needs: the stages whose
    results it uses (None: the stage before it; ``()``: none).  refuse: other settings refuse
    the run (:class:`SettingsChanged`) instead of redoing the stage.
    """

    name: str
    outputs: tuple[str, ...] = ()
    resume_files: tuple[str, ...] = ()
    keys: tuple[str, ...] = ()
    needs: tuple[str, ...] | None = None
    refuse: bool = False

    def files(self) -> tuple[str, ...]:
        """Everything it makes: outputs and resume files."""
        return tuple(self.outputs) + tuple(self.resume_files)


def same_settings(a: Any, b: Any, added: Mapping[str, Any] | None = None) -> bool:
    """Whether two recorded settings agree; a key of ``added`` that only one of them has (at any
    depth of nested dicts) counts as its listed value, any other key present in only one never
    agrees."""
    added = added or {}
    if isinstance(a, dict) and isinstance(b, dict):
        return all(same_settings(a[k] if k in a else added.get(k, _MISSING),
                                 b[k] if k in b else added.get(k, _MISSING), added) for k in set(a) | set(b))
    return a == b


def _plain(obj: Any) -> Any:
    """``obj`` as it reads back from JSON (tuples as lists; unknown types as strings)."""
    return json.loads(json.dumps(obj, default=str))


def _remove(path: str) -> None:
    if os.path.isdir(path) and not os.path.islink(path):
        shutil.rmtree(path)
    elif os.path.lexists(path):
        os.remove(path)


class Workflow:
    """The stages of one run and their record file ``path`` (module docstring).

    Creating it reads the record and compares its settings with ``settings`` (nothing is
    written; :class:`SettingsChanged` if a ``refuse`` stage would be redone, ``what`` naming the
    run in that message, e.g. "an adaptive run").  Then :attr:`changed` lists the settings that
    differ, :attr:`redo` the stages that :meth:`begin` will redo and :attr:`stale_files` the
    existing files it will remove.  ``log`` receives the stages' start / skip lines.
    """

    def __init__(self, path: str | os.PathLike, settings: Mapping[str, Any], stages: Sequence[Stage], *,
                 what: str = "a run", added: Mapping[str, Any] | None = None,
                 upgrade: Callable[[dict], dict] | None = None, log: Callable[[str], None] | None = None):
        self.path = os.fspath(path)
        self.stages = list(stages)
        self._index = {s.name: i for i, s in enumerate(self.stages)}
        if len(self._index) != len(self.stages):
            raise ValueError("stage names must be unique")
        for st in self.stages:
            self.needs(st.name)  # only earlier stages
        self.added = dict(added or {})
        self.log = log or (lambda s: None)
        raw = self._read()
        self._saved = _plain(raw) if raw is not None else None  # the file's content, to write only changes
        old = {} if raw is None else (upgrade(_plain(raw)) if upgrade is not None else raw)
        prev = self._prev = old.get("settings")
        self.record: dict = {**old, "settings": _plain(dict(settings)), "timings": dict(old.get("timings") or {})}
        self.changed = [] if prev is None else self._changed(prev, self.record["settings"])
        self.redo = [] if prev is None else self._stale(set(self.changed))
        refused = [n for n in self.redo if self.stage(n).refuse]
        if refused:
            raise SettingsChanged(f"{os.path.dirname(self.path) or '.'} holds {what} with other settings "
                                  f"({', '.join(self.changed)}); use another --out")
        self.stale_files = [p for n in self.redo for p in self.stage(n).files() if os.path.lexists(p)]

    # ------------------------------------------------------------------ reading and comparing
    def _read(self) -> dict | None:
        if not os.path.exists(self.path):
            return None
        try:
            with open(self.path) as fh:
                old = json.load(fh)
        except (OSError, ValueError) as e:
            raise ValueError(f"cannot read the record {self.path}: {e}") from None
        if not isinstance(old, dict):
            raise ValueError(f"{self.path} is not a record of stages (a JSON object)")
        return old

    def _changed(self, prev: dict, new: dict) -> list[str]:
        keys = list(new) + [k for k in prev if k not in new]
        return [k for k in keys if not same_settings(prev.get(k, self.added.get(k, _MISSING)),
                                                     new.get(k, self.added.get(k, _MISSING)), self.added)]

    def _keys(self, i: int) -> set[str]:
        """The settings stage i depends on (OTHERS resolved)."""
        named = {k for s in self.stages for k in s.keys if k != OTHERS}
        anyone = any(OTHERS in s.keys for s in self.stages)
        own = {k for k in self.stages[i].keys if k != OTHERS}
        if OTHERS in self.stages[i].keys or (i == 0 and not anyone):
            settings = set(self.record["settings"]) | set(self._prev or {})
            own |= settings - named
        return own

    def needs(self, name: str) -> tuple[str, ...]:
        """The stages that ``name`` uses (its ``needs``, or the stage before it)."""
        i = self._index[name]
        s = self.stages[i]
        if s.needs is not None:
            bad = [n for n in s.needs if self._index.get(n, i) >= i]
            if bad:
                raise ValueError(f"stage {name} needs {', '.join(bad)}, which is not an earlier stage")
            return tuple(s.needs)
        return (self.stages[i - 1].name,) if i else ()

    def _stale(self, changed: set[str], start: Sequence[str] = ()) -> list[str]:
        """The stages to redo when the settings ``changed`` differ or the stages ``start`` run again."""
        out: list[str] = []
        for i, s in enumerate(self.stages):
            if s.name in start:
                continue
            if self._keys(i) & changed or any(n in out or n in start for n in self.needs(s.name)):
                out.append(s.name)
        return out

    # ------------------------------------------------------------------ state
    def stage(self, name: str) -> Stage:
        return self.stages[self._index[name]]

    def entry(self, name: str) -> dict:
        """What the stage recorded ({} if nothing)."""
        return dict(self.record["timings"].get(name) or {})

    def done(self, name: str) -> bool:
        """Whether the stage is recorded done and its outputs exist."""
        return self.entry(name).get("done") is True and all(os.path.exists(p) for p in self.stage(name).outputs)

    # ------------------------------------------------------------------ writing
    def _reset(self, names: Sequence[str]) -> None:
        for n in names:
            self.record["timings"].pop(n, None)
            for p in self.stage(n).files():
                _remove(p)

    def save(self) -> None:
        """Write the record atomically, if its content changed (stages in their order)."""
        t = self.record["timings"]
        order = [s.name for s in self.stages if s.name in t] + [n for n in t if n not in self._index]
        rec = _plain({**self.record, "timings": {n: t[n] for n in order}})
        if rec == self._saved:
            return
        write_text(self.path, json.dumps(rec, indent=1), "record of the stages")
        self._saved = rec

    def begin(self, **fields: Any) -> None:
        """Redo what :attr:`redo` lists (entries dropped, files removed), add ``fields`` to the
        record and write it (its folder is created)."""
        bad = set(fields) & set(_RESERVED)
        if bad:
            raise ValueError(f"{', '.join(sorted(bad))}: reserved in a record")
        self._reset(self.redo)
        self.record.update(fields)
        os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
        self.save()

    def note(self, **fields: Any) -> None:
        """Add ``fields`` (a summary) to the record and write it."""
        bad = set(fields) & set(_RESERVED)
        if bad:
            raise ValueError(f"{', '.join(sorted(bad))}: reserved in a record")
        self.record.update(fields)
        self.save()

    def run(self, name: str, fn: Callable[[], Mapping[str, Any] | None], *, start: str | None = None,
            skip: str | None = None) -> dict:
        """Run stage ``name`` unless it is done; returns its entry.

        ``fn()`` returns what to record (JSON-able; None: nothing), to which "done" and its wall
        time "seconds" are added.  ``start`` / ``skip``: the line logged when it runs / is
        skipped.  An exception (an interruption included) records nothing.
        """
        if self.done(name):
            if skip:
                self.log(skip)
            return self.entry(name)
        if start:
            self.log(start)
        tic = time.perf_counter()
        with interrupt.handled():
            result = dict(fn() or {})
        entry = {"seconds": time.perf_counter() - tic, **result, "done": True}
        self._reset(self._stale(set(), start=(name,)))  # what used an earlier result of this stage
        self.record["timings"][name] = entry
        self.save()
        return dict(entry)
