"""Closed-loop evaluation: exact LQR ratio 1, baselines, blow-ups, reports, CLI."""
import json

import h5py
import numpy as np
from typer.testing import CliRunner

from factory import solve
from factory.problems import LinearQuadratic, get_problem
from learner.evaluation import EvalConfig, closed_loop_costs, evaluate_policies, ratio_stats, simulate
from learner.lqr import LQRController, ZeroController, linearise


def _reference_file(path, problem, x0s, **kw):
    sols = [solve(problem, x0, **kw) for x0 in x0s]
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "ocfactory-trajectories"
        d = problem.describe()
        f.attrs["problem"] = d["problem"]
        f.attrs["problem_params"] = json.dumps(d["params"])
        f["x0"] = np.array(x0s)
        f["t0"] = np.zeros(len(x0s))
        f["J"] = np.array([s.J for s in sols])
        f["status"] = np.array([0 if s.success else 1 for s in sols], dtype=np.int8)
    return sols


def test_lqr_is_optimal_on_lq_toy():
    p = LinearQuadratic()
    x0 = p.sample_x0(8, 0)
    c = LQRController(p)
    np.testing.assert_allclose(c.P(0.0), p.riccati(0.0), rtol=1e-7, atol=1e-9)
    J = closed_loop_costs(p, c, x0)
    J_star = np.array([p.optimal_cost(x) for x in x0])
    np.testing.assert_allclose(J / J_star, 1.0, atol=1e-6)


def test_linearisation_of_satellite():
    p = get_problem("sat")
    A, B, Q, R, S, Qf = linearise(p)
    np.testing.assert_allclose(np.diag(Q), [0.5] * 3 + [5.0] * 3)
    np.testing.assert_allclose(R, 0.25 * np.eye(3))
    np.testing.assert_allclose(Qf, 0.5 * np.eye(6))
    np.testing.assert_allclose(A[:3, 3:], np.eye(3), atol=1e-12)


def test_zero_control_of_satellite_is_far_from_optimal():
    p = get_problem("sat")
    x0 = p.sample_x0(3, 1)
    J_star = np.array([solve(p, x).J for x in x0])
    J0 = closed_loop_costs(p, ZeroController(p), x0)
    Jl = closed_loop_costs(p, LQRController(p), x0)
    assert np.all(J0 / J_star > 5)
    assert np.all(Jl / J_star >= 1 - 1e-6) and np.all(Jl / J_star < 1.5)


def test_exploding_controller_is_counted_not_crashing():
    p = get_problem("quad", domain="small", T=4.0)
    x0 = p.sample_x0(3, 2)

    def bad(t, x):  # positive feedback on the altitude: blows up
        u = np.tile(p.u_d, (len(x), 1))
        u[:, 0] += 1e3 * x[:, 2] * (np.arange(len(x)) == 0)
        return u

    J, _ = simulate(p, bad, x0, config=EvalConfig(blowup=1e4))
    assert np.isinf(J[0]) and np.all(np.isfinite(J[1:]))
    st = ratio_stats(J / 1.0)
    assert st["n_inf"] == 1 and st["mean"] == np.inf and st["max"] == np.inf


def test_noise_is_seeded_and_hurts():
    p = get_problem("sat", T=5.0)
    x0 = p.sample_x0(2, 3)
    c = LQRController(p)
    a = closed_loop_costs(p, c, x0, sigma=0.05, config=EvalConfig(seed=1, noise_rate=10))
    b = closed_loop_costs(p, c, x0, sigma=0.05, config=EvalConfig(seed=1, noise_rate=10))
    c0 = closed_loop_costs(p, c, x0, config=EvalConfig(rtol=1e-7, atol=1e-7))
    np.testing.assert_allclose(a, b)
    assert np.all(a > c0)


def test_report_files_and_cli(tmp_path):
    p = get_problem("sat", T=5.0)
    x0s = p.sample_x0(3, 4)
    data = tmp_path / "val.h5"
    _reference_file(data, p, x0s)
    from learner import Policy

    pi = Policy.for_problem(p, x_lb=p.x0_lb, x_ub=p.x0_ub, width=8, depth=1)
    pol = tmp_path / "untrained.pt"
    pi.save(pol)
    from cli import learn_app

    out = tmp_path / "rep"
    r = CliRunner().invoke(learn_app, ["evaluate", "--policy", str(pol), "--data", str(data), "--out", str(out),
                                       "--noise", "0,0.01", "--rtol", "1e-7", "--noise-rate", "10"])
    assert r.exit_code == 0, r.output
    rep = json.loads((out / "report.json").read_text())
    names = {(x["controller"], x["sigma"]) for x in rep["results"]}
    assert names == {(c, s) for c in ("untrained", "zero", "lqr") for s in (0.0, 0.01)}
    lqr = next(x for x in rep["results"] if x["controller"] == "lqr" and x["sigma"] == 0)
    assert 1 <= lqr["stats"]["mean"] < 1.5
    assert (out / "cdf_sigma0.png").exists() and (out / "cdf_sigma0.01.png").exists()
    assert (out / "trajectories.png").exists()
    lines = (out / "costs.csv").read_text().splitlines()
    assert len(lines) == 1 + 3 * 6
    assert "| lqr |" in (out / "report.md").read_text()


def test_cli_bad_input(tmp_path):
    from cli import learn_app

    r = CliRunner().invoke(learn_app, ["evaluate", "--data", str(tmp_path / "missing.h5")])
    assert r.exit_code == 2
    r = CliRunner().invoke(learn_app, ["evaluate", "--data", "x.h5", "--initial-states", "y.npy"])
    assert r.exit_code == 2 and "either" in r.output
    np.save(tmp_path / "x0.npy", np.zeros((2, 6)))
    np.save(tmp_path / "J.npy", np.ones(3))
    r = CliRunner().invoke(learn_app, ["evaluate", "--initial-states", str(tmp_path / "x0.npy"),
                                       "--reference-costs", str(tmp_path / "J.npy"), "--problem", "sat"])
    assert r.exit_code == 2 and "reference costs" in r.output


def test_reference_states_files(tmp_path):
    p = get_problem("sat")
    x0 = p.sample_x0(2, 5)
    J = np.array([solve(p, x).J for x in x0])
    np.save(tmp_path / "x0.npy", x0)
    np.savetxt(tmp_path / "J.csv", J, delimiter=",")
    ev = evaluate_policies([], None, str(tmp_path / "r"), EvalConfig(rtol=1e-7, atol=1e-7, baselines=("lqr",)),
                           initial_states=str(tmp_path / "x0.npy"), reference_costs=str(tmp_path / "J.csv"),
                           problem="sat", echo=None)
    assert ev["results"][0]["stats"]["n"] == 2


def test_batched_evaluation_matches_single_states():
    p = get_problem("quad", domain="small")
    c = LQRController(p)
    x0 = p.sample_x0(6, 7)
    Jb, _ = simulate(p, c, x0, config=EvalConfig(rtol=1e-10, atol=1e-10))
    Js = [simulate(p, c, x[None], config=EvalConfig(rtol=1e-12, atol=1e-12))[0][0] for x in x0]
    np.testing.assert_allclose(Jb, Js, rtol=1e-8)
