"""The workflow stage layer (factory.common.stage): skip, resume, redo on other settings, atomic record."""
import json
import os

import pytest

from factory.common import stage as stage_mod
from factory.common.stage import OTHERS, SettingsChanged, Stage, Workflow, same_settings


class Calls:
    """Stage functions that count their calls and write their output file."""

    def __init__(self):
        self.n = {}

    def make(self, name, path, value="x", fail=False):
        def fn():
            self.n[name] = self.n.get(name, 0) + 1
            with open(path, "w") as fh:  # a partial output, then the failure
                fh.write(value)
            if fail:
                raise RuntimeError(f"{name} failed")
            return {"value": value}
        return fn


def _flow(tmp_path, settings, **kw):
    a, b, c = (str(tmp_path / f"{n}.txt") for n in "abc")
    stages = [Stage("a", outputs=(a,), keys=("x",)), Stage("b", outputs=(b,), resume_files=(b + ".part",), keys=("y",)),
              Stage("c", outputs=(c,), keys=(OTHERS,))]
    return Workflow(tmp_path / "record.json", settings, stages, **kw), (a, b, c)


def _run_all(wf, paths, calls, fail=None):
    for name, path in zip("abc", paths):
        wf.run(name, calls.make(name, path, fail=name == fail))


def test_done_stages_are_skipped_and_return_their_entry(tmp_path):
    calls, said = Calls(), []
    wf, paths = _flow(tmp_path, {"x": 1, "y": 2, "z": 3})
    wf.begin()
    _run_all(wf, paths, calls)
    assert calls.n == {"a": 1, "b": 1, "c": 1}
    rec = json.loads((tmp_path / "record.json").read_text())
    assert rec["settings"] == {"x": 1, "y": 2, "z": 3} and list(rec["timings"]) == ["a", "b", "c"]
    assert rec["timings"]["b"]["done"] is True and rec["timings"]["b"]["value"] == "x" and rec["timings"]["b"]["seconds"] >= 0
    mtime = (tmp_path / "record.json").stat().st_mtime_ns
    wf, paths = _flow(tmp_path, {"x": 1, "y": 2, "z": 3}, log=said.append)
    assert wf.redo == [] and wf.changed == []
    wf.begin()
    assert wf.run("a", calls.make("a", paths[0]), skip="a: kept")["value"] == "x"
    _run_all(wf, paths, calls)
    assert calls.n == {"a": 1, "b": 1, "c": 1} and said == ["a: kept"]
    assert (tmp_path / "record.json").stat().st_mtime_ns == mtime  # nothing changed: not rewritten


def test_a_stage_killed_midway_is_run_again(tmp_path):
    calls = Calls()
    wf, paths = _flow(tmp_path, {"x": 1, "y": 2})
    wf.begin()
    with pytest.raises(RuntimeError, match="b failed"):
        _run_all(wf, paths, calls, fail="b")
    rec = json.loads((tmp_path / "record.json").read_text())
    assert list(rec["timings"]) == ["a"]  # nothing recorded for b
    assert os.path.exists(paths[1])  # its partial output is kept: the next run resumes from it
    wf, paths = _flow(tmp_path, {"x": 1, "y": 2})
    assert wf.redo == [] and not wf.done("b")
    wf.begin()
    assert os.path.exists(paths[1])
    _run_all(wf, paths, calls)
    assert calls.n == {"a": 1, "b": 2, "c": 1}
    # an interruption (Ctrl-C) records nothing either
    wf, paths = _flow(tmp_path, {"x": 1, "y": 2, "w": 0})
    wf.begin()

    def stopped():
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        wf.run("c", stopped)
    assert "c" not in json.loads((tmp_path / "record.json").read_text())["timings"]


def test_other_settings_redo_the_stage_and_the_ones_after_it(tmp_path):
    calls, said = Calls(), []
    wf, paths = _flow(tmp_path, {"x": 1, "y": 2, "z": 3})
    wf.begin()
    _run_all(wf, paths, calls)
    open(paths[1] + ".part", "w").close()
    wf, paths = _flow(tmp_path, {"x": 1, "y": 5, "z": 3}, log=said.append)
    assert wf.changed == ["y"] and wf.redo == ["b", "c"]
    assert sorted(wf.stale_files) == sorted([paths[1], paths[1] + ".part", paths[2]])
    assert all(os.path.exists(p) for p in paths)  # nothing removed before begin()
    wf.begin()
    assert os.path.exists(paths[0]) and not any(os.path.exists(p) for p in (paths[1], paths[1] + ".part", paths[2]))
    _run_all(wf, paths, calls)
    assert calls.n == {"a": 1, "b": 2, "c": 2}
    # a setting no stage names belongs to the stage naming OTHERS
    wf, paths = _flow(tmp_path, {"x": 1, "y": 5, "z": 4})
    assert wf.redo == ["c"]
    # the first stage's setting: all of them
    wf, paths = _flow(tmp_path, {"x": 0, "y": 5, "z": 3})
    assert wf.redo == ["a", "b", "c"]


def test_needs_limit_what_is_redone(tmp_path):
    def flow(settings):
        return Workflow(tmp_path / "r.json", settings, [
            Stage("train", keys=("epochs",)), Stage("test", keys=("n_test",), needs=()),
            Stage("evaluate", needs=("train", "test")), Stage("extra")])

    wf = flow({"epochs": 1, "n_test": 3})
    wf.begin()
    for n in ("train", "test", "evaluate", "extra"):
        wf.run(n, lambda: None)
    assert flow({"epochs": 2, "n_test": 3}).redo == ["train", "evaluate", "extra"]  # the test set is kept
    assert flow({"epochs": 1, "n_test": 4}).redo == ["test", "evaluate", "extra"]
    # a stage that runs again redoes those that need it
    wf = flow({"epochs": 1, "n_test": 3})
    wf.record["timings"].pop("test")
    wf.run("test", lambda: None)
    assert wf.done("train") and not wf.done("evaluate") and not wf.done("extra")
    with pytest.raises(ValueError, match="not an earlier stage"):
        Workflow(tmp_path / "q.json", {}, [Stage("a", needs=("b",)), Stage("b")])


def test_refused_settings_touch_nothing(tmp_path):
    calls = Calls()
    stages = lambda: [Stage("round", outputs=(str(tmp_path / "p.txt"),), keys=(OTHERS,), refuse=True),  # noqa: E731
                      Stage("post", keys=("post",))]
    wf = Workflow(tmp_path / "r.json", {"n": 1, "post": None}, stages())
    wf.begin()
    wf.run("round", calls.make("round", str(tmp_path / "p.txt")))
    before = (tmp_path / "r.json").read_bytes()
    with pytest.raises(SettingsChanged, match=r"holds an adaptive run with other settings \(n\); use another --out"):
        Workflow(tmp_path / "r.json", {"n": 2, "post": None}, stages(), what="an adaptive run")
    assert (tmp_path / "r.json").read_bytes() == before and (tmp_path / "p.txt").exists()
    assert Workflow(tmp_path / "r.json", {"n": 1, "post": {"lr": 1}}, stages()).redo == ["post"]


def test_the_record_is_written_atomically(tmp_path, monkeypatch):
    calls = Calls()
    wf, paths = _flow(tmp_path, {"x": 1, "y": 2})
    wf.begin()
    wf.run("a", calls.make("a", paths[0]))
    before = (tmp_path / "record.json").read_bytes()

    def crash(src, dst):  # the rename that would replace the record fails
        raise OSError("simulated crash")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="simulated crash"):
        wf.run("b", calls.make("b", paths[1]))
    monkeypatch.undo()
    assert (tmp_path / "record.json").read_bytes() == before  # the old record, whole
    assert sorted(os.listdir(tmp_path)) == ["a.txt", "b.txt", "record.json"]  # no temporary file left
    wf, paths = _flow(tmp_path, {"x": 1, "y": 2})
    assert wf.done("a") and not wf.done("b")


def test_a_missing_output_is_not_done(tmp_path):
    calls = Calls()
    wf, paths = _flow(tmp_path, {"x": 1})
    wf.begin()
    _run_all(wf, paths, calls)
    os.remove(paths[2])
    wf, paths = _flow(tmp_path, {"x": 1})
    assert wf.done("a") and wf.done("b") and not wf.done("c")


def test_added_settings_and_older_records(tmp_path):
    assert same_settings({"a": 1}, {"a": 1, "chunk": None}, {"chunk": None})
    assert same_settings({"ft": {"a": 1}}, {"ft": {"a": 1, "chunk": None}}, {"chunk": None})
    assert not same_settings({"a": 1}, {"a": 1, "chunk": 512}, {"chunk": None})
    assert not same_settings({"a": 1}, {"a": 1, "other": None}, {"chunk": None})
    assert same_settings({"g": (1, 2)}, {"g": (1, 2)}) and not same_settings({"a": 1}, {"a": 2})
    # an older record format: the upgrade hook reads it; it is rewritten in this format once changed
    (tmp_path / "old.json").write_text(json.dumps({"policy_sha256": "abc", "settings": {"n": 1}}))

    def upgrade(rec):
        if "policy_sha256" in rec:
            rec["settings"]["policy_sha256"] = rec.pop("policy_sha256")
            rec["timings"] = {"a": {"done": True}}
        return rec

    def flow(settings):
        return Workflow(tmp_path / "old.json", settings, [Stage("a", keys=("policy_sha256",)), Stage("b", keys=("n",))],
                        upgrade=upgrade, added={"chunk": None})

    wf = flow({"n": 1, "policy_sha256": "abc", "chunk": None})
    assert wf.redo == [] and wf.done("a") and not wf.done("b")
    wf.begin()
    rec = json.loads((tmp_path / "old.json").read_text())
    assert rec == {"settings": {"n": 1, "policy_sha256": "abc", "chunk": None}, "timings": {"a": {"done": True}}}
    assert flow({"n": 1, "policy_sha256": "def", "chunk": None}).redo == ["a", "b"]


def test_extra_fields_and_reserved_names(tmp_path):
    wf = Workflow(tmp_path / "r.json", {"k": 1}, [Stage("a")])
    wf.begin(policy="p.pt")
    wf.note(summary={"mean": 1.0})
    rec = json.loads((tmp_path / "r.json").read_text())
    assert rec["policy"] == "p.pt" and rec["summary"] == {"mean": 1.0}
    with pytest.raises(ValueError, match="reserved"):
        wf.note(timings={})
    assert Workflow(tmp_path / "r.json", {"k": 1}, [Stage("a")]).record["policy"] == "p.pt"
    (tmp_path / "bad.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="not a record"):
        Workflow(tmp_path / "bad.json", {}, [Stage("a")])
    assert stage_mod.__all__
