"""The shared output helpers: atomic writes, refused output paths, the progress reporter."""
import errno
import io
import os

import pytest

from factory.common.files import DiskFull, OutputError, atomic_write, check_output, check_output_dir, write_text
from factory.common.progress import Progress


def test_atomic_write_replaces_or_keeps(tmp_path):
    p = tmp_path / "a.txt"
    write_text(p, "old")
    with pytest.raises(RuntimeError):
        with atomic_write(p) as tmp:
            open(tmp, "w").write("half")
            raise RuntimeError("boom")
    assert p.read_text() == "old"
    assert os.listdir(tmp_path) == ["a.txt"]  # no temporary left behind
    write_text(p, "new")
    assert p.read_text() == "new"


def test_disk_full_is_one_line_and_keeps_old(tmp_path):
    p = tmp_path / "a.txt"
    write_text(p, "old")
    with pytest.raises(DiskFull, match="disk full while writing"):
        with atomic_write(p) as tmp:
            open(tmp, "w").write("x")
            raise OSError(errno.ENOSPC, "No space left on device")
    assert p.read_text() == "old" and os.listdir(tmp_path) == ["a.txt"]


def test_check_output_refuses_special_files(tmp_path):
    with pytest.raises(OutputError, match="not a regular file"):
        check_output("/dev/null")
    with pytest.raises(OutputError, match="directory"):
        check_output(tmp_path)
    with pytest.raises(OutputError, match="does not exist"):
        check_output(tmp_path / "missing" / "x.pt")
    (tmp_path / "f").write_text("")
    with pytest.raises(OutputError, match="exists"):
        check_output(tmp_path / "f", allow_existing=False)
    with pytest.raises(OutputError, match="not a directory"):
        check_output_dir(tmp_path / "f")
    assert check_output(tmp_path / "new.h5").endswith("new.h5")


def test_progress_plain_lines_when_not_a_terminal():
    s = io.StringIO()
    with Progress("train", total=4, verbosity=1, interval=0, stream=s, tty=False) as p:
        for i in range(4):
            p.update(1, loss=0.5 / (i + 1))
    lines = s.getvalue().splitlines()
    assert lines[0].startswith("train: 1/4 (25%)") and "loss 0.5" in lines[0]
    assert lines[-1].startswith("train: 4/4 (100%)") and "ETA" in lines[-1]


def test_progress_quiet_prints_nothing():
    s = io.StringIO()
    with Progress("x", total=3, verbosity=0, interval=0, stream=s, tty=False) as p:
        p.update(3)
        p.message("hello")
    assert s.getvalue() == ""
