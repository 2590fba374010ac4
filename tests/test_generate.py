"""ocfactory generate / info / merge: tiny real runs (satellite, a few trajectories, 2 jobs)."""
import hashlib
import json
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from cli import factory_app
from factory import SolverOptions
from factory.run.generate import chain_order, generate
from factory.storage.statefiles import read_states
from hooks import AFTER_COMMIT_CLI

runner = CliRunner()
BIN = os.path.join(os.path.dirname(sys.executable), "ocfactory")
SAT = ["-p", "sat", "--points", "11"]


def run(*args):
    r = runner.invoke(factory_app, [str(a) for a in args])
    return r.exit_code, r.output + (r.stderr if r.stderr_bytes is not None else "")


def digest(path):
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def test_generate_layout_plain_h5py(tmp_path):
    out = tmp_path / "sat.h5"
    code, text = run("generate", *SAT, "--n", 4, "--jobs", 2, "--out", out, "--seed", 3, "-q")
    assert code == 0, text
    with h5py.File(out, "r") as f:
        a = f.attrs
        assert a["format"] == "ocfactory-trajectories" and a["problem"] == "satellite"
        assert a["n"] == 6 and a["m"] == 3 and a["points"] == 11 and a["seed"] == 3
        solver = json.loads(a["solver"])
        assert solver["tol"] == 1e-9 and solver["intervals"] == 40
        assert json.loads(a["problem_params"])["T"] == 20.0
        for k in ("format_version", "software_version", "created", "status_codes"):
            assert k in a
        N = 4
        shapes = {"x0": (N, 6), "t0": (N,), "J": (N,), "status": (N,), "t": (N, 11), "x": (N, 11, 6),
                  "u": (N, 11, 3), "lam": (N, 11, 6), "V": (N, 11), "solve_time": (N,), "iterations": (N,),
                  "defect": (N,), "round": (N,), "origin": (N,), "index": (N,)}
        for k, shp in shapes.items():
            assert f[k].shape == shp, k
            assert f[k].maxshape[0] is None and f[k].chunks and f[k].compression == "gzip"
        for k in ("x0", "t0", "J", "t", "x", "u", "lam", "V", "solve_time", "defect"):
            assert f[k].dtype == np.float64
        assert f["status"].dtype == np.int8 and (f["status"][()] == 0).all()
        assert sorted(f["index"][()]) == [0, 1, 2, 3]
        x, x0, t = f["x"][()], f["x0"][()], f["t"][()]
        assert np.allclose(x[:, 0], x0) and np.allclose(t[:, 0], 0) and np.allclose(t[:, -1], 20)
        assert np.allclose(f["V"][:, 0], f["J"][()], rtol=1e-6)
        assert np.allclose(f["requested_x0"][()][f["index"][()]], x0)
        J = f["J"][()]
    assert 1.0 < J.mean() < 15.0
    code, text = run("info", out)
    assert code == 0 and "satellite" in text and "ok         4" in text


def test_resume_extend_refuse_append(tmp_path):
    out = tmp_path / "sat.h5"
    assert run("generate", *SAT, "--n", 3, "--out", out, "-q")[0] == 0
    first = digest(out)
    # the same command again: nothing to do, file content unchanged
    code, text = run("generate", *SAT, "--n", 3, "--out", out)
    assert code == 0 and "3 already done" in text
    # the Python API with its defaults makes the same settings: it resumes the CLI's file too
    assert generate("sat", n=3, out=out, points=11, quiet=True)["already_done"] == 3
    assert digest(out) == first
    # more trajectories with the same seed extend the request
    assert run("generate", *SAT, "--n", 5, "--out", out, "-q")[0] == 0
    with h5py.File(out) as f:
        assert sorted(f["index"][()]) == [0, 1, 2, 3, 4] and f["requested_x0"].shape == (5, 6)
    # other settings / other problem / other states: refused, file untouched
    before = digest(out)
    for args in (["--N", 30], ["--points", 12], ["--tol", 1e-8], ["--T", 10]):
        code, text = run("generate", *SAT, "--n", 5, "--out", out, *args)
        assert code == 2 and "other settings" in text, text
    code, text = run("generate", "-p", "quad", "--domain", "small", "--points", 11, "--n", 2, "--out", out)
    assert code == 2 and "other settings" in text
    code, text = run("generate", *SAT, "--n", 2, "--seed", 9, "--out", out)
    assert code == 2 and "other initial states" in text
    assert digest(out) == before and before != first
    # --append adds other states as a new request; --overwrite replaces the file
    assert run("generate", *SAT, "--n", 2, "--seed", 9, "--out", out, "--append", "-q")[0] == 0
    with h5py.File(out) as f:
        assert sorted(f["index"][()]) == list(range(7)) and len(json.loads(f.attrs["requests"])) == 2
    assert run("generate", *SAT, "--n", 2, "--out", out, "--N", 30, "--overwrite", "-q")[0] == 0
    with h5py.File(out) as f:
        assert f["index"].shape == (2,) and json.loads(f.attrs["solver"])["N"] == 30


def test_bad_input_exit_2_nothing_written(tmp_path):
    out = tmp_path / "bad.h5"
    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros((3, 5)))
    junk = tmp_path / "junk.csv"
    junk.write_text("a,b\nc,d\n")
    cases = [["--n", 0], ["--n", -3], ["--n", 2, "--jobs", 0], ["--initial-states", tmp_path / "none.npy"],
             ["--initial-states", bad], ["--initial-states", junk],
             ["--n", 2, "--backend", "dask", "--scheduler", "tcp://127.0.0.1:9"], ["--n", 2, "--backend", "dask"],
             ["--n", 2, "--start-time", 25], ["--n", 2, "--points", 1], []]
    for args in cases:
        code, text = run("generate", *SAT, "--out", out, *args)
        assert code == 2, (args, text)
        assert text.count("\n") <= 2 and "error:" in text and "Traceback" not in text, (args, text)
        assert not out.exists() and not os.path.exists(str(out) + ".lock"), args


def test_initial_states_files_and_start_time(tmp_path):
    x0s = np.array([[0.3, -0.2, 0.1, 0.05, 0.0, -0.1], [-0.4, 0.3, 0.2, 0.0, 0.1, 0.1]])
    np.save(tmp_path / "s.npy", x0s)
    np.savetxt(tmp_path / "s.csv", x0s, delimiter=",", header="phi,theta,psi,w1,w2,w3", comments="")
    assert np.array_equal(read_states(tmp_path / "s.csv"), x0s)
    out = tmp_path / "a.h5"
    code, text = run("generate", *SAT, "--initial-states", tmp_path / "s.npy", "--start-time", 12, "--out", out,
                     "-q")
    assert code == 0, text
    with h5py.File(out) as f:
        assert np.allclose(f["t0"][()], 12) and np.allclose(f["t"][:, 0], 12)
        assert np.allclose(f["requested_x0"][()], x0s) and f.attrs["seed"] == -1
        assert np.allclose(f["x0"][()], x0s[f["index"][()]])
    # states equal up to rounding (e.g. recomputed by a rerun) resume the same request
    res = generate("sat", x0s * (1 + 1e-14), out=out, t0=12.0, points=11, quiet=True)
    assert res["already_done"] == 2 and res["solved"] == 0
    # the x0 of an HDF5 file, the .csv: same request -> nothing new to solve
    for src in (out, tmp_path / "s.csv"):
        code, text = run("generate", *SAT, "--initial-states", src, "--start-time", 12, "--out", out)
        assert code == 0 and "2 already done" in text, text


def test_failed_solves_are_kept(tmp_path):
    out = tmp_path / "f.h5"
    prob_opts = SolverOptions(max_iter=1, marching="none", refine=0)
    res = generate("sat", n=3, out=out, options=prob_opts, warm="off", quiet=True, points=11)
    assert res["failed"] == 3
    with h5py.File(out) as f:
        codes = json.loads(f.attrs["status_codes"])
        assert [codes[str(c)] for c in f["status"][()]] == ["not_converged"] * 3
        assert np.isnan(f["x"][()]).all() and np.isnan(f["J"][()]).all()
        assert np.isfinite(f["x0"][()]).all() and sorted(f["index"][()]) == [0, 1, 2]


def test_api_round_origin_and_warm_chain(tmp_path):
    from factory.problems import get_problem

    prob = get_problem("sat")
    base = prob.sample_x0(1, 5)
    x0s = base + 0.03 * np.random.default_rng(0).standard_normal((5, 6))
    out = tmp_path / "w.h5"
    res = generate(prob, x0s, out=out, t0=2.0, points=11, jobs=1, quiet=True, round=1,
                   origin=np.arange(5) + 10, chunk_size=5, warm="first")
    assert res["ok"] == 5
    with h5py.File(out) as f:
        assert (f["round"][()] == 1).all()
        assert np.array_equal(f["origin"][()], f["index"][()] + 10)
        methods = json.loads(f.attrs["method_codes"])
        used = [methods[str(c)] for c in f["method"][()]]
        J = f["J"][()][np.argsort(f["index"][()])]
    assert used.count("warm-neighbour") >= 3, used  # close neighbours: warm starts taken
    # the same optima as cold solves
    generate(prob, x0s, out=tmp_path / "c.h5", t0=2.0, points=11, warm="off", quiet=True)
    with h5py.File(tmp_path / "c.h5") as f:
        Jc = f["J"][()][np.argsort(f["index"][()])]
        assert set(f["method"][()].tolist()) <= {0, 2, 3, 5}
    assert np.allclose(J, Jc, rtol=1e-7)
    generate(prob, x0s, out=tmp_path / "b.h5", t0=2.0, points=11, warm="best", quiet=True, chunk_size=5)
    with h5py.File(tmp_path / "b.h5") as f:
        assert np.allclose(f["J"][()][np.argsort(f["index"][()])], Jc, rtol=1e-7)


def test_chain_order_is_a_permutation():
    z = np.random.default_rng(0).random((200, 3))
    p = chain_order(z)
    assert sorted(p) == list(range(200))
    steps = np.linalg.norm(np.diff(z[p], axis=0), axis=1).mean()
    assert steps < np.linalg.norm(np.diff(z, axis=0), axis=1).mean() / 2
    p2 = chain_order(z, block=64)
    assert sorted(p2) == list(range(200))


def test_merge_cli(tmp_path):
    a, b, c = tmp_path / "a.h5", tmp_path / "b.h5", tmp_path / "c.h5"
    assert run("generate", *SAT, "--n", 2, "--seed", 1, "--out", a, "-q")[0] == 0
    assert run("generate", *SAT, "--n", 3, "--seed", 2, "--out", b, "-q")[0] == 0
    code, text = run("merge", a, b, "--out", c)
    assert code == 0 and "5 rows" in text, text
    with h5py.File(c) as f:
        assert sorted(f["index"][()]) == list(range(5)) and f["requested_x0"].shape == (5, 6)
    d = tmp_path / "d.h5"
    assert run("generate", *SAT, "--n", 2, "--seed", 1, "--T", 10, "--out", d, "-q")[0] == 0
    code, text = run("merge", a, d, "--out", tmp_path / "e.h5")
    assert code == 2 and "cannot merge" in text and not (tmp_path / "e.h5").exists()
    code, text = run("merge", a, b, "--out", c)
    assert code == 2 and "exists" in text


def _rows(path):
    with h5py.File(path, "r") as f:
        return int(f["index"].shape[0])


def _wait_for(path, proc, limit=120):
    """Wait until the run's test hook has created ``path`` (an event, not a guess at timing)."""
    t_end = time.time() + limit
    while not os.path.exists(path) and proc.poll() is None and time.time() < t_end:
        time.sleep(0.02)
    assert os.path.exists(path), proc.communicate()


def test_kill_and_resume(tmp_path):
    """SIGKILL after the first commit (the run paused by the test hook): the file is readable
    and the same command resumes it."""
    out = tmp_path / "k.h5"
    n = 12
    args = ["generate", "-p", "quad", "--domain", "small", "--points", "11", "--n", str(n), "--jobs", "2",
            "--out", str(out), "--chunk-size", "1", "-q"]
    marker = tmp_path / "paused"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen([*AFTER_COMMIT_CLI, str(marker), *args], env=env, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        _wait_for(marker, proc)
        os.killpg(proc.pid, signal.SIGKILL)  # the whole run: main process and its workers
        proc.wait(30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    with h5py.File(out, "r") as f:  # readable after SIGKILL
        partial = f["index"][()]
    assert len(partial) == 1  # the first chunk, committed before the pause
    r = subprocess.run([BIN, *args], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    with h5py.File(out, "r") as f:
        idx = f["index"][()]
        assert len(idx) == n and sorted(idx.tolist()) == list(range(n))
        assert np.allclose(f["requested_x0"][()][idx], f["x0"][()])
        assert (f["status"][()] == 0).mean() > 0.9
    assert not [p for p in os.listdir(tmp_path) if ".tmp" in p]


@pytest.mark.parametrize("jobs, sig", [(1, "INT"), (2, "INT"), (1, "TERM")])
def test_interrupt_keeps_rows_and_exits_130(tmp_path, jobs, sig):
    out = tmp_path / "i.h5"
    args = ["generate", *SAT, "--n", "6", "--jobs", str(jobs), "--chunk-size", "2", "--out", str(out), "-q"]
    cli = [sys.executable, "-c", "from cli import factory_app; factory_app()"]
    env = dict(os.environ)
    r = subprocess.run([*AFTER_COMMIT_CLI, f"signal:{sig}", *args], env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 130, r.stderr
    assert "rerun the same command to resume" in r.stderr and "Traceback" not in r.stderr
    assert _rows(out) == 2  # the first chunk
    r = subprocess.run([*cli, *args], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert sorted(h5py.File(out, "r")["index"][()].tolist()) == list(range(6))


def test_sigint_mid_solve_at_jobs_1(tmp_path):
    """An interrupt inside IPOPT (the default --jobs 1 runs in this process) stops the run;
    the chunks committed before are kept."""
    from hooks import at_stop_checks

    out = tmp_path / "m.h5"
    calls = []

    def hook():
        calls.append(1)
        if len(calls) == 8:  # in the third solve (each takes ~15 iterations, a check every 5)
            os.kill(os.getpid(), signal.SIGINT)

    with at_stop_checks(hook), pytest.raises(KeyboardInterrupt):
        generate("sat", n=6, out=out, points=11, chunk_size=1, flush_interval=0.0, quiet=True)
    assert len(calls) == 8
    assert 1 <= _rows(out) < 6
    assert generate("sat", n=6, out=out, points=11, quiet=True)["file_ok"] == 6


def test_same_dataset_at_any_jobs(tmp_path):
    """Chunks and neighbours do not depend on the worker count: with cold solves capped at 4
    iterations (so the neighbour fallback does the work) --jobs 1 and --jobs 2 give the same rows."""
    from factory.problems import get_problem

    x0s = get_problem("sat").sample_x0(1, 5) + 0.01 * np.random.default_rng(1).standard_normal((16, 6))
    np.save(tmp_path / "x0.npy", x0s)
    got = []
    for jobs in (1, 2):
        out = tmp_path / f"j{jobs}.h5"
        code, text = run("generate", *SAT, "--initial-states", tmp_path / "x0.npy", "--max-iter", 4, "--jobs", jobs,
                         "--out", out, "-q")
        assert code == 0, text
        with h5py.File(out) as f:
            o = np.argsort(f["index"][()])
            got.append({k: f[k][()][o] for k in ("index", "x0", "J", "x", "u", "status", "method", "iterations")})
    methods = json.loads(h5py.File(tmp_path / "j1.h5").attrs["method_codes"])
    assert [methods[str(c)] for c in got[0]["method"]].count("warm-neighbour") >= 3
    for k in got[0]:
        np.testing.assert_array_equal(got[0][k], got[1][k], err_msg=k)


def test_bad_options_refused_before_any_file_is_touched(tmp_path):
    out = tmp_path / "o.h5"
    cases = [["--tol", -1], ["--tol", "nan"], ["--max-iter", 0], ["--defect-tol", "nan"], ["--start-time", -5],
             ["--T", "inf"], ["--n", 0], ["--jobs", 0], ["--chunk-size", 0], ["--warm", "sometimes"],
             ["--degree", 0], ["--scheme", "gauss"], ["--marching", "up"], ["--restarts", -1], ["--refine", -1],
             ["--points", 1], ["--backend", "mpi"], ["--backend", "dask", "--scheduler", "tcp://127.0.0.1:9",
                                                      "--dask-timeout", 0], ["--scheduler", "tcp://127.0.0.1:9"]]
    for args in cases:
        code, text = run("generate", *SAT, "--n", 2, "--out", out, *args)
        assert code == 2, (args, text)
        assert text.count("\n") <= 2 and "error:" in text and "Traceback" not in text, (args, text)
        assert not out.exists(), args
    # an existing file is not touched, and the corrected command then resumes it
    assert run("generate", *SAT, "--n", 2, "--out", out, "-q")[0] == 0
    before = digest(out)
    code, text = run("generate", *SAT, "--n", 2, "--out", out, "--tol", "nan")
    assert code == 2 and "tol" in text and digest(out) == before
    code, text = run("generate", *SAT, "--n", 2, "--out", out)
    assert code == 0 and "2 already done" in text
    for bad_out in ("/dev/null", str(tmp_path / "nodir" / "x.h5"), str(tmp_path)):
        code, text = run("generate", *SAT, "--n", 2, "--out", bad_out)
        assert code == 2 and "error:" in text, (bad_out, text)
    with pytest.raises(ValueError, match="unknown generate option"):
        generate("sat", n=2, out=tmp_path / "p.h5", refine=2)


def test_progress_reports_counts(tmp_path, capsys):
    generate("sat", n=2, out=tmp_path / "p.h5", points=11, quiet=False)
    err = capsys.readouterr().err
    assert "2/2" in err and "ok 2" in err and "failed 0" in err and "mean" in err


def test_dask_local_cluster(tmp_path):
    distributed = pytest.importorskip("distributed")
    out = tmp_path / "d.h5"
    with distributed.LocalCluster(n_workers=1, processes=True, host="127.0.0.1", threads_per_worker=1,
                                  dashboard_address=None) as cluster:
        code, text = run("generate", *SAT, "--n", 3, "--jobs", 2, "--backend", "dask", "--scheduler",
                         cluster.scheduler_address, "--out", out, "-q")
        assert code == 0, text
    with h5py.File(out) as f:
        assert sorted(f["index"][()]) == [0, 1, 2] and (f["status"][()] == 0).all()


def test_dask_without_workers_fails_with_a_clear_message(tmp_path):
    """A cluster with no worker (all lost) fails the run after dask_timeout; the file keeps its rows."""
    distributed = pytest.importorskip("distributed")
    from factory.run.generate import ClusterLost

    out = tmp_path / "d0.h5"
    with distributed.LocalCluster(n_workers=0, processes=True, host="127.0.0.1", dashboard_address=None) as cluster:
        with pytest.raises(ClusterLost, match="lost all its workers"):
            generate("sat", n=2, out=out, points=11, jobs=2, backend="dask", scheduler=cluster.scheduler_address,
                     dask_timeout=0.5, quiet=True)
    with h5py.File(out) as f:  # readable; the request is recorded, so the same command resumes
        assert f["index"].shape == (0,) and f["requested_x0"].shape == (2, 6)


def test_neighbour_rescues_failed_cold_solves(tmp_path):
    """warm "fallback": cold solves capped at 4 iterations fail; the nearest solved neighbour
    (shifted) converges within the cap, far cheaper than marching."""
    from factory.problems import get_problem

    prob = get_problem("sat")
    x0s = prob.sample_x0(1, 5) + 0.01 * np.random.default_rng(0).standard_normal((4, 6))
    out = tmp_path / "r.h5"
    generate(prob, x0s, out=out, options=SolverOptions(max_iter=4), chunk_size=4, quiet=True, points=11)
    with h5py.File(out) as f:
        methods = json.loads(f.attrs["method_codes"])
        used = [methods[str(c)] for c in f["method"][()]]
        assert (f["status"][()] == 0).all()
        assert used.count("warm-neighbour") == 3 and used.count("space-march") == 1, used


def test_guarded_rows_do_not_depend_on_jobs(tmp_path):
    """warm "guarded": chunks and neighbours come from the chain alone, so 1 and 2 workers give
    the same cost on every row; every row is ok and verified, and the guard settings are recorded."""
    from factory.run.generate import chunks

    order = np.arange(40)
    assert [len(c) for c in chunks(order)] == [5, 5, 4, 4, 3, 3, 2, 2, 2, 2] + [1] * 8  # remaining / 8
    J = {}
    for jobs in (1, 2):
        out = tmp_path / f"g{jobs}.h5"
        res = generate("sat", n=10, seed=4, out=out, points=11, jobs=jobs, warm="guarded", quiet=True)
        assert res["ok"] == 10
        with h5py.File(out) as f:
            idx = np.argsort(f["index"][()])
            J[jobs] = f["J"][()][idx]
            assert (f["status"][()] == 0).all() and (f["defect"][()] <= 1e-5).all()
            methods = json.loads(f.attrs["method_codes"])
            used = {methods[str(c)] for c in f["method"][()]}
            solver = json.loads(f.attrs["solver"])
        assert "warm" in used and solver["warm_start"] == "guarded" and solver["warm_checkpoint"] == 4
    assert np.array_equal(J[1], J[2])
    from factory.run.generate import GenerateOptions, solver_settings
    from factory.problems import get_problem

    off = solver_settings(get_problem("sat"), SolverOptions(), GenerateOptions(warm="off"))
    assert "warm_checkpoint" not in off and "warm_guard" not in off  # other modes keep their recorded settings
    for bad, name in (({"warm_guard": -0.1}, "warm_guard"), ({"warm_guard": float("nan")}, "warm_guard"),
                      ({"warm_checkpoint": 0}, "warm_checkpoint"), ({"warm": "guard"}, "warm")):
        with pytest.raises(ValueError, match=f"^{name} must"):
            GenerateOptions(**bad).validate()


def test_guarded_checkpoint_backfills_the_chain(tmp_path):
    """A checkpoint whose cold solve beats the warm one re-solves cold the states warm-accepted
    since the previous checkpoint (their rows then count both solves)."""
    from dataclasses import asdict

    from factory import solve
    from factory.run.generate import ChunkSpec, solve_chunk
    from factory.problems import get_problem
    from test_collocation import QUAD_NB, QUAD_X  # tests/ is on sys.path (no package)

    quad = get_problem("quad", domain="large", T=16.0)
    a = np.array(QUAD_NB) + 0.05 * np.r_[np.ones(9), np.zeros(3)]
    spec = ChunkSpec(json.dumps(quad.describe(), sort_keys=True), asdict(SolverOptions()), 11, "guarded", 10.0, 60,
                     gains=True, warm_guard=1e9, warm_checkpoint=2)  # guard off: only checkpoints solve cold
    rows = solve_chunk(spec, [(0, a, 0.0), (1, np.array(QUAD_NB), 0.0), (2, np.array(QUAD_X), 0.0)])
    assert [r["status"] for r in rows] == ["ok"] * 3
    sa = solve(quad, a)
    w1 = solve(quad, QUAD_NB, warm_start=sa, warm_max_iter=60)
    c1, c2 = solve(quad, QUAD_NB), solve(quad, QUAD_X)
    assert w1.method == "warm" and rows[0]["iterations"] == sa.iterations
    assert rows[1]["iterations"] == w1.iterations + c1.iterations  # back-filled
    assert rows[1]["J"] == pytest.approx(min(w1.J, c1.J), rel=1e-9)
    assert rows[2]["J"] == pytest.approx(c2.J, rel=1e-9) and rows[2]["method"] == 0  # the checkpoint's cold won
    assert all(r["gain"].shape == (11, quad.m, quad.n) for r in rows)  # a back-filled row keeps its gains
