"""Commit cost against file size: the shard + virtual-dataset scheme against the old whole-file copy.

Synthetic quadrotor-shaped rows (K = 101 points, n = 12, m = 4, smooth trajectories that
compress like solved ones; no solving).  Two measurements:

* **marginal commit**: a finished file of N rows, then ``--commits`` commits of ``--batch`` rows
  appended to it; bytes written (``wchar`` of /proc/self/io: every byte this process passed to
  write()) and wall time per commit, per row.  The new scheme for every N, the old scheme (the
  writer of format version 1, taken from git: ``git show REV:factory/dataset.py``) up to
  ``--old-max``.
* **whole run**: N rows committed ``--batch`` at a time from an empty file, then finished (merges
  and the final sorted file included): bytes written per row, against the file size per row.

    python -m benchmarks.commit_scaling --sizes 1000 3000 10000 30000 100000 --old-max 10000

Files go to a temporary folder (``--dir``) and are deleted after each size.
"""
from __future__ import annotations

import argparse
import datetime as dt
import importlib.util
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time

import h5py
import numpy as np

from benchmarks.report import ROOT
from factory.problems import get_problem
from factory.storage import dataset as ds
from factory.storage.layout import Dims, create_layout

K, N_STATE, M = 101, 12, 4
DIMS = Dims(K, N_STATE, M)
OLD_REV = "43fc1db"  # the last commit with the copy-per-commit writer (format version 1)


def rows(idx: np.ndarray) -> dict:
    """Smooth synthetic rows (B,) indices -> the row datasets generate writes."""
    idx = np.asarray(idx, dtype=np.int64)
    B = len(idx)
    t = np.linspace(0, 16, K)
    ph = (idx[:, None, None] * 0.37) % 6.28
    x = np.sin(0.3 * t[None, :, None] * (1 + np.arange(N_STATE)) + ph) * np.exp(-0.2 * t)[None, :, None]
    return {"index": idx, "x0": x[:, 0], "t0": np.zeros(B), "J": 1.0 + 0.01 * idx, "status": np.zeros(B, np.int8),
            "t": np.tile(t, (B, 1)), "x": x, "u": 0.5 * x[:, :, :M], "lam": 2.0 * x, "V": x[:, :, 0] ** 2,
            "solve_time": np.full(B, 0.2), "iterations": np.full(B, 14, np.int32), "defect": np.full(B, 1e-7),
            "intervals": np.full(B, 32, np.int32), "method": np.zeros(B, np.int8)}


def attrs() -> dict:
    return ds.make_attrs(get_problem("quad", domain="large", T=16), {"N": 32}, K, 0)


def wchar() -> int:
    with open("/proc/self/io") as fh:
        for line in fh:
            if line.startswith("wchar:"):
                return int(line.split()[1])
    raise RuntimeError("no wchar in /proc/self/io")


def build_finished(path: str, n_rows: int, n_requested: int, version: int, block: int = 2000) -> None:
    """A finished file of n_rows rows of format ``version``, written directly (not timed) and
    uncompressed (fast to build; the old scheme's commit copies it, so its cost follows the size)."""
    with h5py.File(path, "w") as f:
        create_layout(f, {**attrs(), "requests": "[]", "format_version": version}, DIMS, compression=None)
        for s in range(0, n_rows, block):
            r = rows(np.arange(s, min(n_rows, s + block)))
            for k, v in r.items():
                d = f[k]
                d.resize(d.shape[0] + len(v), axis=0)
                d[-len(v):] = v
            for k in ("round", "origin"):
                d = f[k]
                d.resize(d.shape[0] + len(r["index"]), axis=0)
                d[-len(r["index"]):] = 0 if k == "round" else -1
        for k, v in (("requested_x0", np.zeros((n_requested, N_STATE))), ("requested_t0", np.zeros(n_requested))):
            f[k].resize(n_requested, axis=0)
            f[k][...] = v


def load_old_module(rev: str):
    """The dataset module as of ``rev`` (the old writer; then factory/dataset.py), imported from a
    temporary file."""
    src = subprocess.run(["git", "show", f"{rev}:factory/dataset.py"], capture_output=True, text=True, check=True,
                         cwd=ROOT).stdout
    path = os.path.join(tempfile.gettempdir(), f"ocfactory_dataset_{rev}.py")
    with open(path, "w") as fh:
        fh.write(src)
    spec = importlib.util.spec_from_file_location(f"old_dataset_{rev}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def marginal(module, path: str, n_rows: int, batch: int, commits: int) -> dict:
    """Append ``commits`` batches to a finished file of n_rows rows with ``module``'s writer."""
    build_finished(path, n_rows, n_rows + batch * commits, module.FORMAT_VERSION)
    size = os.path.getsize(path)
    w = module.TrajectoryWriter(path, min_interval=0.0)
    times, written = [], []
    for c in range(commits):
        w.add_rows(rows(np.arange(n_rows + c * batch, n_rows + (c + 1) * batch)))
        b0, t0 = wchar(), time.perf_counter()
        w.flush()
        times.append(time.perf_counter() - t0)
        written.append(wchar() - b0)
    w.abort()
    return {"file_mb": size / 1e6, "ms_per_commit": 1e3 * float(np.median(times)),
            "ms_per_row": 1e3 * float(np.median(times)) / batch, "kb_per_row": float(np.median(written)) / batch / 1e3}


def whole_run(path: str, n_rows: int, batch: int) -> dict:
    """n_rows rows from an empty file, ``batch`` per commit, then finished (new scheme)."""
    w = ds.TrajectoryWriter(path, attrs=attrs(), K=K, n=N_STATE, m=M, min_interval=0.0)
    w.add_request(np.zeros((n_rows, N_STATE)), np.zeros(n_rows), {"seed": 0, "round": 0})
    order = np.random.default_rng(0).permutation(n_rows)  # completion order, not index order
    b0, t0 = wchar(), time.perf_counter()
    for s in range(0, n_rows, batch):
        w.add_rows(rows(order[s:s + batch]))
        w.flush()
    t_commits = time.perf_counter() - t0
    shards = len(w._parts)
    w.close()
    total, wall = wchar() - b0, time.perf_counter() - t0
    size = os.path.getsize(path)
    return {"file_mb": size / 1e6, "written_mb": total / 1e6, "written_per_file": total / size,
            "kb_per_row": total / n_rows / 1e3, "ms_per_row_commits": 1e3 * t_commits / n_rows,
            "finish_s": wall - t_commits, "max_shards": shards}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 3000, 10000, 30000, 100000])
    ap.add_argument("--old-max", type=int, default=10000, help="largest N for the old scheme")
    ap.add_argument("--run-sizes", type=int, nargs="+", default=[1000, 10000], help="N of the whole-run measurement")
    ap.add_argument("--batch", type=int, default=16, help="rows per commit")
    ap.add_argument("--commits", type=int, default=10, help="commits per marginal measurement")
    ap.add_argument("--dir", default=None, help="scratch folder (default: a temporary one)")
    ap.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "commit_scaling.md"))
    a = ap.parse_args(argv)
    scratch = tempfile.mkdtemp(prefix="commit_scaling_", dir=a.dir)
    load_before = os.getloadavg()[0]
    old = load_old_module(OLD_REV)
    lines = []
    try:
        for n in a.sizes:
            for name, mod in (("new", ds), ("old", old)):
                if name == "old" and n > a.old_max:
                    continue
                p = os.path.join(scratch, f"{name}{n}.h5")
                r = marginal(mod, p, n, a.batch, a.commits)
                lines.append(("marginal", name, n, r))
                print(name, n, r, flush=True)
                shutil.rmtree(scratch)
                os.makedirs(scratch)
        for n in a.run_sizes:
            r = whole_run(os.path.join(scratch, f"run{n}.h5"), n, a.batch)
            lines.append(("run", "new", n, r))
            print("run", n, r, flush=True)
            shutil.rmtree(scratch)
            os.makedirs(scratch)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    write_report(a, lines, load_before)


def write_report(a, lines, load_before: float) -> None:
    cmd = "python -m benchmarks.commit_scaling " + " ".join(sys.argv[1:])
    out = [f"# Commit cost against file size\n",
           f"Command: `{cmd}`\n",
           f"Machine: {platform.machine()}, {os.cpu_count()} logical CPUs (shared), Python {platform.python_version()}, "
           f"h5py {h5py.__version__} (HDF5 {h5py.version.hdf5_version}); run {dt.datetime.utcnow():%Y-%m-%d %H:%M} UTC; "
           f"load average (1 min) {load_before:.2f} before the run, {os.getloadavg()[0]:.2f} after: other "
           "people's jobs share the 2 cores, so times are noisy; bytes are exact.\n",
           f"Rows: synthetic quadrotor-shaped (K={K}, n={N_STATE}, m={M}), {a.batch} rows per commit. "
           "Bytes written: `wchar` of /proc/self/io (all bytes passed to write()).\n",
           "## Marginal commit on a finished file of N rows\n",
           f"Median of {a.commits} commits. old = the copy-per-commit writer of format version 1 "
           f"(`git show {OLD_REV}:factory/dataset.py`), new = shard + virtual-dataset master. The files of N rows "
           "are built uncompressed (fast to build; 24.5 kB a row): the old commit copies the file, so its "
           "cost follows that size; the new one links it.\n",
           "| scheme | N rows | file [MB] | ms / commit | ms / row | kB written / row |",
           "| --- | --- | --- | --- | --- | --- |"]
    for kind, name, n, r in lines:
        if kind == "marginal":
            out.append(f"| {name} | {n} | {r['file_mb']:.1f} | {r['ms_per_commit']:.1f} | {r['ms_per_row']:.2f} | "
                       f"{r['kb_per_row']:.1f} |")
    out += ["", "## Whole run (new scheme): N rows committed from an empty file, then finished\n",
            "Rows arrive in a random (completion) order; the finish writes one file in index order. "
            "written / file: all bytes written by the run over the final file size.\n",
            "old scheme (analytic, not run): commit c copies the file of c batches, so a run writes "
            "about S b C(C+1)/2 bytes for C = N/b commits of b rows of S bytes each (S = this run's "
            "file size per row).\n",
            "| N rows | file [MB] | written [MB] | written / file | kB written / row | old scheme: written [MB] "
            "| old: written / file | ms / row (commits) | finish [s] | shards before the finish |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for kind, name, n, r in lines:
        if kind == "run":
            C = -(-n // a.batch)
            old_mb = r["file_mb"] / n * a.batch * C * (C + 1) / 2
            out.append(f"| {n} | {r['file_mb']:.1f} | {r['written_mb']:.1f} | {r['written_per_file']:.2f} | "
                       f"{r['kb_per_row']:.1f} | {old_mb:.0f} | {old_mb / r['file_mb']:.0f} | "
                       f"{r['ms_per_row_commits']:.2f} | {r['finish_s']:.2f} | {r['max_shards']} |")
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    with open(a.out, "w") as fh:
        fh.write("\n".join(out) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
