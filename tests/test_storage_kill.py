"""SIGKILL of a real run in the middle of its commits (an in-progress file), then the resume."""
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np

from hooks import AFTER_COMMIT_CLI

BIN = [sys.executable, "-c", "from cli import factory_app; factory_app()"]


def test_sigkill_at_a_commit_then_resume(tmp_path):
    out, flag = tmp_path / "k.h5", tmp_path / "paused"
    args = ["generate", "-p", "sat", "--points", "11", "--n", "6", "--jobs", "1", "--chunk-size", "1",
            "--out", str(out), "-q"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join([os.getcwd(), env.get("PYTHONPATH", "")])
    proc = subprocess.Popen([*AFTER_COMMIT_CLI, str(flag), *args], env=env, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 300  # a safety net only: the test waits for the writer's signal
        while not flag.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert flag.exists(), proc.communicate()
        committed = int(flag.read_text())
        os.killpg(proc.pid, signal.SIGKILL)  # paused right after a commit: a master over shards
        proc.wait(30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert 1 <= committed < 6
    with h5py.File(out, "r") as f:  # plain h5py reads the killed run's file
        assert "parts" in f.attrs and f["x"].is_virtual
        partial = f["index"][()].tolist()
    assert len(partial) == committed == len(set(partial))
    flag.unlink()
    r = subprocess.run(BIN + args, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    with h5py.File(out, "r") as f:
        idx = f["index"][()]
        assert idx.tolist() == list(range(6))  # each state once, in index order
        assert np.allclose(f["requested_x0"][()][idx], f["x0"][()]) and (f["status"][()] == 0).all()
        assert "parts" not in f.attrs
    assert sorted(os.listdir(tmp_path)) == ["k.config.toml", "k.h5"]  # the file and the options the run used
