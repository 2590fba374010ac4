"""Feedback gains K = du*/dx (factory/solver/gains.py): against the exact LQ Riccati gain, against finite
differences of re-solved tail problems, on saturated controls, and through the HDF5 files."""
from __future__ import annotations

import h5py
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from typer.testing import CliRunner

from cli import factory_app
from factory.storage import dataset as ds
from factory import solve
from factory.solver.gains import feedback_gains, free_mask
from factory.problems import get_problem


def _lq_riccati_gain(p, ts):
    """-R^-1 B^T P_lq(t) from the matrix Riccati ODE (V = x^T P_lq x), integrated backward by scipy."""
    A, B, Q, R, Qf = p.A, p.B, p.Q, p.R, p.Qf
    Rinv = np.linalg.inv(R)
    n = p.n

    def rhs(t, y):
        P = y.reshape(n, n)
        return -(Q + A.T @ P + P @ A - P @ B @ Rinv @ B.T @ P).ravel()

    r = solve_ivp(rhs, (p.T, 0.0), Qf.ravel(), method="DOP853", rtol=1e-13, atol=1e-13, dense_output=True)
    assert r.success
    return np.array([-Rinv @ B.T @ r.sol(t).reshape(n, n) for t in ts])


def test_lq_gain_is_the_riccati_gain():
    p = get_problem("lq")
    sol = solve(p, [0.7, -0.4])
    assert sol.success
    # the stored costate convention: lambda = dV/dx = 2 P_lq x (the P of the gains module is V_xx)
    P2 = np.array([2 * p.riccati(t) for t in sol.t])
    assert np.max(np.abs(np.einsum("kij,kj->ki", P2, sol.x) - sol.lam)) < 1e-7
    res = sol.resample(41)
    ref = _lq_riccati_gain(p, res["t"])
    K_samples = feedback_gains(p, res["t"], res["x"], res["u"], res["lam"], p.T)  # from the file's samples
    K_nodes = feedback_gains(p, sol.t, sol.x, sol.u, sol.lam, p.T, at=res["t"])  # as generate does
    assert K_samples.shape == (41, 1, 2)
    assert np.max(np.abs(K_samples - ref)) < 1e-8
    assert np.max(np.abs(K_nodes - ref)) < 1e-8
    assert np.max(np.abs(ref + np.array([p.gain(t) for t in res["t"]]))) < 1e-8  # the closed form agrees


def test_bad_input_is_refused():
    from factory.solver.options import GenerateOptions

    with pytest.raises(ValueError, match="gains"):
        GenerateOptions(gains="yes").validate()
    p = get_problem("lq")
    t = np.linspace(0, p.T, 5)
    x, u = np.zeros((5, 2)), np.zeros((5, 1))
    with pytest.raises(ValueError, match="final time"):
        feedback_gains(p, t, x, u, x, p.T + 1)
    with pytest.raises(ValueError, match="shapes"):
        feedback_gains(p, t, x[:, :1], u, x, p.T)
    with pytest.raises(ValueError, match="increasing"):
        feedback_gains(p, t[::-1], x, u, x, p.T)
    with pytest.raises(ValueError, match="output times"):
        feedback_gains(p, t, x, u, x, p.T, at=[p.T + 1])


def _tail_fd(p, x, tk, opts, cols):
    """Central differences of u*(tk) of the tail problems from x + d e_j on [tk, T]: (m, len(cols))."""
    base = solve(p, x, t0=tk, **opts)
    assert base.success
    out = []
    for j in cols:
        d = 1e-4 * max(1.0, abs(x[j]))
        e = np.zeros(p.n)
        e[j] = d
        up, um = (solve(p, x + s * e, t0=tk, warm_start=base, **opts) for s in (1, -1))
        assert up.success and um.success
        out.append((up.control(tk)[0] - um.control(tk)[0]) / (2 * d))
    return np.array(out).T


def _tail_fd_directions(p, x, tk, opts, dirs):
    """Central differences of u*(tk) along the rows of dirs (D, n) (step 1e-4 scaled): (m, D)."""
    base = solve(p, x, t0=tk, **opts)
    d = 1e-4 * max(1.0, float(np.max(np.abs(x))))
    out = []
    for v in dirs:
        up, um = (solve(p, x + s * d * v, t0=tk, warm_start=base, **opts) for s in (1, -1))
        assert up.success and um.success
        out.append((up.control(tk)[0] - um.control(tk)[0]) / (2 * d))
    return np.array(out).T


def test_quadrotor_gain_matches_finite_differences_of_tail_solves():
    p = get_problem("quad", domain="small")
    opts = {"tol": 1e-12}
    sol = solve(p, p.sample_x0(1, 3)[0], **opts)
    assert sol.success
    tk = np.linspace(0.0, p.T, 101)[[20, 60]]  # two of the stored sample times (3.2 s, 9.6 s)
    K = feedback_gains(p, sol.t, sol.x, sol.u, sol.lam, p.T, at=tk)
    xk = sol.transcription.state_at(sol.w, sol.t0, tk)
    # every column at the first time; three random directions (directional derivatives) at the second
    fd = _tail_fd(p, xk[0], float(tk[0]), opts, range(p.n))
    assert np.max(np.abs(K[0] - fd)) / np.max(np.abs(fd)) < 1e-4
    dirs = np.random.default_rng(0).standard_normal((3, p.n))
    fd = _tail_fd_directions(p, xk[1], float(tk[1]), opts, dirs)  # (m, 3)
    assert np.max(np.abs(K[1] @ dirs.T - fd)) / np.max(np.abs(fd)) < 1e-4


def test_saturated_controls_have_zero_gain_rows():
    from examples.vanderpol import VanDerPol

    p = VanDerPol()
    sol = solve(p, [2.0, 2.0])
    assert sol.success
    res = sol.resample(61)
    K = feedback_gains(p, sol.t, sol.x, sol.u, sol.lam, p.T, at=res["t"])
    free = free_mask(p, res["u"])[:, 0] > 0
    assert (~free).sum() >= 5 and free.sum() >= 5  # the bound is active on a part of the path
    assert np.all(K[~free] == 0.0)  # exactly
    assert np.all(np.abs(K[free]).max(axis=(1, 2)) > 1e-3)
    # where the control is saturated, nearby tail problems stay saturated: du*/dx = 0 indeed
    k = int(np.flatnonzero(~free)[0])
    tk = float(res["t"][k])
    fd = _tail_fd(p, res["x"][k], tk, {"tol": 1e-10}, range(p.n))
    assert np.max(np.abs(fd)) < 1e-6
    # on the free arc after the last saturated one, the gain is the derivative again
    k = 50
    assert free[k] and not free[: k - 5].all()
    fd = _tail_fd(p, res["x"][k], float(res["t"][k]), {"tol": 1e-10}, range(p.n))
    assert np.max(np.abs(K[k] - fd)) / np.max(np.abs(fd)) < 1e-4


def _solved_rows(p, count, K):
    rows = []
    for i, x0 in enumerate(p.sample_x0(count, 0)):
        sol = solve(p, x0)
        r = sol.resample(K)
        rows.append(dict(index=i, x0=x0, t0=0.0, J=sol.J, status=0, **r,
                         gain=feedback_gains(p, sol.t, sol.x, sol.u, sol.lam, p.T, at=r["t"])))
    return rows


def test_gain_dataset_through_shards_and_the_final_file(tmp_path):
    p = get_problem("lq")
    K = 9
    rows = _solved_rows(p, 3, K)
    out = str(tmp_path / "lq.h5")
    attrs = ds.make_attrs(p, {"gains": True}, K, 0)
    w = ds.TrajectoryWriter(out, attrs=attrs, K=K, n=p.n, m=p.m, optional=("gain",))
    w.add_request(np.array([r["x0"] for r in rows]), np.zeros(3), {"seed": 0})
    cols = lambda rs: {k: np.array([r[k] for r in rs]) for k in rs[0]}  # noqa: E731
    w.add_rows(cols([rows[2], rows[0]]))  # out of order
    w.flush()  # a run in progress: a shard under a virtual-dataset master
    with h5py.File(out, "r") as f:
        assert "parts" in f.attrs and f["gain"].shape == (2, K, p.m, p.n)
    d = ds.read_dataset(out, optional=["gain"])
    assert np.array_equal(d["gain"], np.array([rows[0]["gain"], rows[2]["gain"]]))  # sorted by index
    w.add_rows({k: v for k, v in cols([rows[1]]).items() if k != "gain"})  # a row without gains: NaN
    w.close()  # the finished file
    assert ds.check_file(out).rows == 3
    d = ds.read_dataset(out, optional=["gain"])
    assert d["gain"].shape == (3, K, p.m, p.n) and np.isnan(d["gain"][1]).all()
    assert np.array_equal(d["gain"][[0, 2]], np.array([rows[0]["gain"], rows[2]["gain"]]))
    assert "gain" not in ds.read_dataset(out)  # only when asked for
    merged = str(tmp_path / "merged.h5")
    ds.merge([out], merged)
    assert np.array_equal(ds.read_dataset(merged, optional=["gain"])["gain"], d["gain"], equal_nan=True)


def test_generate_gains_round_trip(tmp_path):
    runner = CliRunner()
    out = tmp_path / "lq.h5"
    args = ["generate", "-p", "lq", "--points", "11", "--out", str(out), "-q"]
    r = runner.invoke(factory_app, [*args, "--n", "2", "--gains"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(factory_app, [*args, "--n", "3", "--gains"])  # extends (resumes) the file
    assert r.exit_code == 0, r.output
    d = ds.read_dataset(out, optional=["gain"])
    p = get_problem("lq")
    assert d["gain"].shape == (3, 11, 1, 2) and (d["status"] == 0).all()
    ref = np.array([[-p.gain(t) for t in row] for row in d["t"]])
    assert np.max(np.abs(d["gain"] - ref)) < 1e-8
    # a file with gains is not resumed without them (and the other way round), nothing touched
    r = runner.invoke(factory_app, [*args, "--n", "4"])
    assert r.exit_code == 2 and "gains" in r.output
    plain = tmp_path / "plain.h5"
    r = runner.invoke(factory_app, ["generate", "-p", "lq", "--points", "11", "--out", str(plain), "-q", "--n", "2"])
    assert r.exit_code == 0, r.output
    d = ds.read_dataset(plain, optional=["gain"])  # a file without gains still reads
    assert "gain" not in d and d["x"].shape == (2, 11, 2)
    with h5py.File(plain, "r") as f:
        assert "gain" not in f
    r = runner.invoke(factory_app, ["generate", "-p", "lq", "--points", "11", "--out", str(plain), "-q", "--n", "3",
                                    "--gains"])
    assert r.exit_code == 2 and "gains" in r.output


def test_satellite_gains_are_converged_in_the_collocation_grid():
    """The gains from N and 2N intervals agree far below the finite-difference reference's own
    discretisation error (tail solves re-discretise [t_k, T]: ~1e-4 at the default N here); the
    largest difference is at t0 (4e-6), from t = 2 s on it is below 1e-6."""
    p = get_problem("sat")
    x0 = p.sample_x0(1, 5)[0]
    tk = np.linspace(0.0, p.T, 101)
    K = []
    for N in (40, 80):
        sol = solve(p, x0, N=N, tol=1e-12)
        assert sol.success
        K.append(feedback_gains(p, sol.t, sol.x, sol.u, sol.lam, p.T, at=tk))
    err = np.max(np.abs(K[0] - K[1]), axis=(1, 2)) / np.max(np.abs(K[1]))
    assert err.max() < 1e-5 and err[tk >= 2.0].max() < 1e-6
