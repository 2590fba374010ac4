"""The training loop and its callbacks, on a toy run (no policy, no rollouts)."""
import csv
import math
import os
import signal

import pytest

from learner.training.callbacks import BestModel, CSVLog, Interruption, LastCheckpoint, TrainingInterrupted
from learner.training.checkpoint import side_paths
from learner.training.trainer import Callback, StepRecord, Trainer


class Toy:
    """Steps whose loss is 1 / (done + 1); validation before every second step and after the
    last; the steps listed in ``reject`` are rejected once."""

    def __init__(self, reject=()):
        self.reject = set(reject)

    def validate(self, done):
        return 10.0 - done if done % 2 == 0 else None

    def step(self, done):
        if done in self.reject:
            self.reject.discard(done)
            return StepRecord(done, [done, None, "nan-loss"], accepted=False, event="nan-loss(toy)")
        loss = 1.0 / (done + 1)
        return StepRecord(done + 1, [done, loss, ""], {"loss": loss})

    def final(self, done):
        return StepRecord(done, [done, None, "final"], validation=0.5)


class FakeCheckpointer:
    def __init__(self, tmp_path):
        self.paths = side_paths(tmp_path / "toy.pt")
        self.saves = []

    def save(self, which, done):
        self.saves.append((which, done))


class Hooks(Callback):
    def __init__(self):
        self.calls = []

    def on_start(self):
        self.calls.append(("start", self.trainer.done))

    def on_validation(self, done, value):
        self.calls.append(("validation", done, value))

    def on_step_end(self, rec):
        self.calls.append(("step", rec.done, rec.accepted))

    def on_train_end(self, final):
        self.calls.append(("train_end", None if final is None else final.row[-1]))

    def on_end(self):
        self.calls.append(("end",))


def test_hooks_are_called_in_order_and_a_rejected_step_is_retried():
    h = Hooks()
    assert Trainer(Toy(reject={1}), 3, [h]).run() == 3
    assert h.calls == [("start", 0), ("validation", 0, 10.0), ("step", 1, True), ("step", 1, False),
                       ("step", 2, True), ("validation", 2, 8.0), ("step", 3, True), ("validation", 3, 0.5),
                       ("train_end", "final"), ("end",)]


def test_false_from_on_step_end_stops_the_run_and_on_step_is_the_old_hook():
    class StopAt2(Callback):
        seen = []

        def on_step(self, rec):  # the hook of callbacks written for the earlier loop
            StopAt2.seen.append(rec.done)
            return False if rec.done == 2 else None

    h = Hooks()
    assert Trainer(Toy(), 5, [StopAt2(), h]).run() == 2
    assert StopAt2.seen == [1, 2] and ("train_end", "final") not in h.calls and h.calls[-1] == ("end",)


def test_best_and_last_checkpoints(tmp_path):
    ck = FakeCheckpointer(tmp_path)
    best, last = BestModel(ck, first=0), LastCheckpoint(ck, 2)
    Trainer(Toy(), 4, [best, last]).run()
    # best: each improving validation (10 and 8 before steps 0 and 2, 0.5 after the last); last:
    # every 2 accepted steps before the last (after step 1, before the validation of step 2),
    # then once after the final validation
    assert ck.saves == [("best", 0), ("last", 2), ("best", 2), ("best", 4), ("last", 4)]
    assert best.value == 0.5 and last.saved == 4
    ck.saves.clear()  # a resumed run with nothing left to do and no final record writes nothing

    class Done(Toy):
        def final(self, done):
            return None

    last = LastCheckpoint(ck, 2)
    assert Trainer(Done(), 4, [last], start=4).run() == 4 and ck.saves == [] and last.saved == 4


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_interruption_says_how_to_resume(tmp_path, sig):
    ck = FakeCheckpointer(tmp_path)
    last = LastCheckpoint(ck, 2)

    class KillAt(Callback):
        def __init__(self, at):
            self.at = at

        def on_step_end(self, rec):
            if rec.done == self.at:
                os.kill(os.getpid(), getattr(signal, sig))

    old = signal.getsignal(signal.SIGTERM)
    with pytest.raises(TrainingInterrupted, match=r"^interrupted after 3 of 5; rerun with --resume .* at epoch 2 "):
        Trainer(Toy(), 5, [Interruption(last, "epoch"), last, KillAt(3)]).run()
    assert signal.getsignal(signal.SIGTERM) == old
    last = LastCheckpoint(ck, 2)
    with pytest.raises(TrainingInterrupted, match="after 1 of 5; no checkpoint saved yet: rerun to start over"):
        Trainer(Toy(), 5, [Interruption(last, "epoch"), last, KillAt(1)]).run()


def test_without_interruption_callback_the_interrupt_passes_through():
    class Stop(Callback):
        def on_step_end(self, rec):
            raise KeyboardInterrupt

    h = Hooks()
    with pytest.raises(KeyboardInterrupt) as e:
        Trainer(Toy(), 5, [Stop(), h]).run()
    assert not isinstance(e.value, TrainingInterrupted) and h.calls[-1] == ("end",)


def test_csv_log_keeps_the_rows_before_the_resumed_step(tmp_path):
    path = str(tmp_path / "c.csv")
    Trainer(Toy(), 4, [CSVLog(path, ["iter", "loss", "event"])]).run()
    rows = list(csv.reader(open(path)))
    assert rows[0] == ["iter", "loss", "event"] and [r[0] for r in rows[1:]] == ["0", "1", "2", "3", "4"]
    assert rows[-1] == ["4", "", "final"] and float(rows[2][1]) == pytest.approx(0.5)
    Trainer(Toy(), 5, [CSVLog(path, ["iter", "loss", "event"], resume_at=2)], start=2).run()
    assert [r[0] for r in csv.reader(open(path))][1:] == ["0", "1", "2", "3", "4", "5"]
    assert math.isclose(float(list(csv.reader(open(path)))[3][1]), 1 / 3, rel_tol=1e-7)


def test_a_fresh_run_writes_its_first_validation_even_without_improvement(tmp_path):
    ck = FakeCheckpointer(tmp_path)
    best = BestModel(ck, best=1.0, first=0)  # 10 before step 0 does not improve on 1.0
    Trainer(Toy(), 2, [best]).run()
    assert ck.saves == [("best", 0), ("best", 2)] and best.value == 0.5
    ck.saves.clear()
    Trainer(Toy(), 2, [BestModel(ck, best=1.0)]).run()  # resumed (no first): only the improvement
    assert ck.saves == [("best", 2)]


def test_tensorboard_log_mirrors_the_curve(tmp_path):
    """The TensorBoard callback writes the progress fields, the CSV columns and the validations,
    read back with TensorBoard's own event reader."""
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from learner.training.callbacks import TensorBoardLog

    Trainer(Toy(), 4, [TensorBoardLog(str(tmp_path / "tb"), header=["step", "loss", "event"])], 0).run()
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"train/loss", "curve/step", "curve/loss", "validation"} <= tags and "curve/event" not in tags
    loss = acc.Scalars("train/loss")
    assert [e.step for e in loss] == [1, 2, 3, 4]
    assert [e.value for e in loss] == pytest.approx([1.0, 0.5, 1 / 3, 0.25], rel=1e-6)  # float32 in the file
    assert [(e.step, e.value) for e in acc.Scalars("validation")][0] == (0, pytest.approx(10.0))
