"""Commits: shards under a virtual-dataset master, write failures, crashes at any step, the lock."""
import errno
import os
import subprocess

import h5py
import numpy as np
import pytest

from factory.storage import commit as cm
from factory.storage import dataset as ds
from factory.common.files import DiskFull
from factory.problems import get_problem

K, N, M = 101, 12, 4  # quadrotor-shaped rows, as generate writes them


def _attrs():
    return ds.make_attrs(get_problem("quad", domain="small", T=16), {"N": 32}, K, 0)


def _rows(idx, rng=None):
    idx = np.asarray(idx, dtype=np.int64)
    B = len(idx)
    t = np.linspace(0, 16, K)
    x = np.sin(t[None, :, None] * (1 + idx[:, None, None] % 7) + np.arange(N)) * (1 + idx[:, None, None])
    return {"index": idx, "x0": x[:, 0], "t0": np.zeros(B), "J": idx + 0.5, "status": np.zeros(B, np.int8),
            "t": np.tile(t, (B, 1)), "x": x, "u": x[:, :, :M], "lam": 2 * x, "V": x[:, :, 0],
            "solve_time": np.full(B, 0.1), "iterations": np.full(B, 7)}


def _new(path, R):
    w = ds.TrajectoryWriter(path, attrs=_attrs(), K=K, n=N, m=M)
    w.add_request(np.arange(R * N, dtype=float).reshape(R, N), np.zeros(R), {"seed": 0, "round": 0})
    w.flush()
    return w


def _listing(folder):
    return sorted(os.listdir(folder))


def test_commits_are_shards_under_a_plain_h5py_master(tmp_path):
    p = tmp_path / "a.h5"
    R = 40
    w = _new(p, R)
    order = np.random.default_rng(0).permutation(R)
    for k in range(0, R, 2):  # 20 commits of 2 rows in completion (not index) order
        w.add_rows(_rows(order[k:k + 2]))
        w.flush()
        with h5py.File(p, "r") as f:  # plain h5py reads the file after every commit
            assert f["index"].shape == (k + 2,) and f["x"].is_virtual
            assert f["index"][()].tolist() == order[:k + 2].tolist()
            assert np.array_equal(f["x"][k:k + 2], _rows(order[k:k + 2])["x"])
    assert w.in_progress and len(w._parts) <= cm.FANOUT  # tiered merging bounds the master
    assert any(part.level == 1 for part in w._parts)
    w.close()
    assert _listing(tmp_path) == ["a.h5"]  # one self-contained file, no side files
    with h5py.File(p, "r") as f:
        assert "parts" not in f.attrs and not f["x"].is_virtual and f.attrs["format_version"] == 2
        assert f["index"][()].tolist() == list(range(R))  # index order on disk
        assert np.array_equal(f["x"][()], _rows(np.arange(R))["x"])
        assert f["x"].fletcher32
    assert ds.check_file(p).rows == R


def test_append_to_finished_file_links_it_and_keeps_readers(tmp_path):
    p = tmp_path / "a.h5"
    w = _new(p, 6)
    w.add_rows(_rows([3, 1]))
    w.close()
    ino = os.stat(p).st_ino
    with h5py.File(p, "r") as reader:
        w = ds.TrajectoryWriter(p)
        w.add_rows(_rows([0]))
        w.flush()
        base = os.path.join(str(p) + ".parts", sorted(os.listdir(str(p) + ".parts"))[0])
        assert os.stat(base).st_ino == ino  # the finished file became the first shard: no copy
        assert reader["index"][()].tolist() == [1, 3]  # an open reader keeps its snapshot
        with h5py.File(p, "r") as f:
            assert f["index"][()].tolist() == [1, 3, 0]
        w.close()
    assert ds.read_dataset(p)["index"].tolist() == [0, 1, 3]


def _fail_writes(monkeypatch, how):
    real = h5py.Dataset.__setitem__

    class _Boom:  # what h5py does: the error is raised while an object is deallocated
        def __del__(self):
            raise OSError(errno.ENOSPC, "No space left on device")

    def setitem(self, key, value):
        if how == "raise":
            raise OSError(errno.ENOSPC, "Can't write data (file write failed: No space left on device)")
        if how == "swallowed":
            _Boom()
            return None
        return real(self, key, np.zeros_like(np.asarray(value)))  # "silently wrong": zeros land

    monkeypatch.setattr(h5py.Dataset, "__setitem__", setitem)


@pytest.mark.parametrize("how", ["raise", "swallowed", "silently-wrong"])
def test_write_error_keeps_the_committed_state(tmp_path, monkeypatch, how):
    p = tmp_path / "a.h5"
    w = _new(p, 10)
    w.add_rows(_rows([0, 1, 2]))
    w.flush()
    before = ds.read_dataset(p)
    w.add_rows(_rows([3, 4]))
    with monkeypatch.context() as mp:
        _fail_writes(mp, how)
        with pytest.raises(OSError) as e:
            w.flush()
        with pytest.raises(OSError):
            w.close()  # the finishing write fails too: the run stays resumable
    msg = str(e.value)
    assert "\n" not in msg and msg.endswith("3 rows are safe, rerun to resume")
    if how == "silently-wrong":
        assert isinstance(e.value, cm.CommitError) and "does not read back" in msg
    else:
        assert isinstance(e.value, DiskFull) and msg.startswith(f"disk full while writing {p};")
    after = ds.read_dataset(p)
    for k in ds.ROW_FIELDS:
        assert np.array_equal(after[k], before[k], equal_nan=True), k
    ds.check_file(p)
    assert not [n for n in os.listdir(tmp_path) + os.listdir(str(p) + ".parts") if ".tmp" in n]
    w2 = ds.TrajectoryWriter(p)  # the rerun resumes from the 3 safe rows
    assert w2.indices == {0, 1, 2}
    w2.add_rows(_rows([3, 4]))
    w2.close()
    assert ds.read_dataset(p)["index"].tolist() == [0, 1, 2, 3, 4]


class _Crash(BaseException):
    """A SIGKILL stand-in raised at a chosen write step."""


def test_crash_at_every_step_leaves_a_readable_resumable_file(tmp_path, monkeypatch):
    """Crash before each os.replace / os.link / unlink of a run (20 commits with merges, and the
    finish); each time the file reads with plain h5py and the rerun ends with every index once."""
    R, plan = 24, [np.array(c) for c in np.array_split(np.random.default_rng(1).permutation(24), 20)]

    def run(p, crash_at):
        calls = {"n": 0}

        def step(real):
            def wrapped(*a, **kw):
                calls["n"] += 1
                if calls["n"] == crash_at:
                    raise _Crash()
                return real(*a, **kw)
            return wrapped

        with monkeypatch.context() as mp:
            for name in ("replace", "link", "unlink"):
                mp.setattr(os, name, step(getattr(os, name)))
            w = ds.TrajectoryWriter(p, attrs=_attrs(), K=K, n=N, m=M)
            try:
                w.add_request(np.arange(R * N, dtype=float).reshape(R, N), np.zeros(R), {"seed": 0, "round": 0})
                w.flush()
                for c in plan:
                    w.add_rows(_rows(c))
                    w.flush()
                w.close()
            except _Crash:
                w._release()  # the OS drops a dead process's lock
                return True
        return False

    k = 1
    while True:
        d = tmp_path / f"c{k}"
        d.mkdir()
        p = d / "a.h5"
        crashed = run(p, k)
        if not crashed:
            break
        if p.exists():
            with h5py.File(p, "r") as f:  # readable at the crash
                have = f["index"][()].tolist()
            assert len(have) == len(set(have))
            w = ds.TrajectoryWriter(p)
            todo = [i for i in range(R) if i not in w.indices]
            if todo:
                w.add_rows(_rows(todo))
        else:
            w = _new(p, R)
            w.add_rows(_rows(np.arange(R)))
        w.close()
        d_ = ds.read_dataset(p)
        assert d_["index"].tolist() == list(range(R)), k
        assert np.array_equal(d_["x"], _rows(np.arange(R))["x"])
        assert _listing(d) == ["a.h5"], (k, _listing(d))
        k += 1
    assert k > 40  # the run has that many steps; each was crashed once


def test_lock_never_held_twice(tmp_path, monkeypatch):
    """B opens the lock file, A releases (unlinking it), C takes a new one, then B locks the
    unlinked inode: B must notice and be refused, not hold the lock beside C."""
    path = str(tmp_path / "a.h5")
    a = ds._Lock(path).acquire()
    b = ds._Lock(path)
    real_open, held = ds._Lock._open, []

    def racing_open(self):
        fd = real_open(self)
        if self is b and not held:
            a.release()
            held.append(ds._Lock(path).acquire())  # C
        return fd

    monkeypatch.setattr(ds._Lock, "_open", racing_open)
    with pytest.raises(ds.FileLocked):
        b.acquire()
    assert b.fd is None and held[0].fd is not None
    held[0].release()
    assert not os.path.exists(path + ".lock")
    ds._Lock(path).acquire().release()


def test_writer_and_merge_refuse_special_outputs(tmp_path):
    with pytest.raises(ValueError, match="not a regular file"):
        ds.TrajectoryWriter("/dev/null", attrs=_attrs(), K=K, n=N, m=M)
    with pytest.raises(ValueError, match="directory"):
        ds.TrajectoryWriter(tmp_path, attrs=_attrs(), K=K, n=N, m=M)
    with pytest.raises(ValueError, match="does not exist"):
        ds.TrajectoryWriter(tmp_path / "no" / "a.h5", attrs=_attrs(), K=K, n=N, m=M)
    src = tmp_path / "a.h5"
    _new(src, 2).close()
    with pytest.raises(ValueError, match="not a regular file"):
        ds.merge([src], "/dev/null", overwrite=True)
    assert os.path.exists("/dev/null") and not os.path.isfile("/dev/null")
    with pytest.raises(ValueError, match="does not exist"):
        ds.merge([src], tmp_path / "no" / "b.h5")


@pytest.fixture
def small_fs(tmp_path):
    """A 2 MiB tmpfs (we run as root in CI); skipped where mounting is not permitted."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {(r.stderr or r.stdout).strip() or 'mount failed'}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_full_disk_on_a_real_small_filesystem(small_fs, tmp_path):
    p = small_fs / "a.h5"
    R = 4000
    w = _new(p, R)
    rng = np.random.default_rng(0)
    safe, i = 0, 0
    with pytest.raises(DiskFull) as e:
        while i < R:
            rows = _rows(np.arange(i, i + 8))
            rows["x"] = rng.standard_normal(rows["x"].shape)  # incompressible: fills the disk fast
            w.add_rows(rows)
            w.flush()
            i += 8
            safe = i
    assert str(e.value) == f"disk full while writing {p}; {safe} rows are safe, rerun to resume"
    w.abort()
    check = ds.check_file(p)  # the committed state is intact and complete
    assert check.rows == safe > 0
    assert sorted(ds.read_dataset(p)["index"].tolist()) == list(range(safe))
    leftovers = [n for n in os.listdir(small_fs) + os.listdir(str(p) + ".parts") if ".tmp" in n]
    assert not leftovers
    # the CLI: one line, exit 2, nothing replaced
    from typer.testing import CliRunner

    from cli import factory_app

    big = tmp_path / "big.h5"
    wb = _new(big, 200)
    wb.add_rows({**_rows(np.arange(200)), "x": rng.standard_normal((200, K, N))})
    wb.close()
    r = CliRunner().invoke(factory_app, ["merge", str(big), "--out", str(small_fs / "m.h5")])
    assert r.exit_code == 2, r.output
    assert r.output.strip().splitlines()[-1].startswith(f"error: disk full while writing {small_fs / 'm.h5'}")
    assert "Traceback" not in r.output and not (small_fs / "m.h5").exists()
