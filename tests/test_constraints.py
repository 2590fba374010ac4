"""Path constraints g(x, u) <= 0 and state bounds: written once (CasADi, numpy, torch agree),
enforced by the solver, checked between the collocation points and in re-simulation, stored per
row, and states with no feasible trajectory reported as infeasible."""
from __future__ import annotations

import casadi as ca
import h5py
import numpy as np
import pytest
import torch

from examples.obstacle import Obstacle
from factory.problems import Problem
from factory.run.generate import generate
from factory.solver.collocation import constraint_violation, solve


def test_g_agrees_between_backends_and_names_its_entries():
    p = Obstacle().check()
    assert p.n_g == 3 and p.constraint_labels() == ["outside the disc", "vx <= 2", "vx >= -2"]
    rng = np.random.default_rng(0)
    x, u = rng.normal(size=(16, 4)) * 2, rng.normal(size=(16, 2))
    xs, us = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
    g_ca = np.array(ca.Function("g", [xs, us], [p.g(xs, us)]).map(16)(x.T, u.T)).T
    g_t = p.g(torch.tensor(x), torch.tensor(u)).numpy()
    np.testing.assert_allclose(p.g(x, u), g_t, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(g_ca, g_t, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(g_t[:, 1], x[:, 2] - 2.0)  # the state bound as an entry


def test_an_active_constraint_is_kept_between_the_points_and_the_cost_is_converged():
    p = Obstacle()
    x0 = np.array([-2.0, 0.3, 0.0, 0.0])
    s = solve(p, x0)
    assert s.success and s.violation <= 1e-6
    assert np.max(constraint_violation(p, s)) <= 1e-6
    dist = np.hypot(s.x[:, 0] + 1.0, s.x[:, 1])
    assert dist.min() == pytest.approx(0.5, abs=1e-6)  # active: the path touches the disc
    res = s.resample(401)
    assert np.max(p.g(res["x"], res["u"])) <= 1e-6  # on an output grid too
    fine = solve(p, x0, N=4 * s.intervals, refine=0, converge="off")
    assert fine.converged and abs(s.J - fine.J) <= 1e-4 * abs(fine.J)


def test_a_state_bound_is_enforced():
    p = Obstacle(v_max=0.8)  # the bound alone: no finer meshes for J (the test above checks those)
    s = solve(p, np.array([-2.5, 0.4, 0.0, 0.0]), converge="off")
    assert s.success and np.abs(s.x[:, 2]).max() == pytest.approx(0.8, abs=1e-6)
    free = solve(Obstacle(v_max=10.0), np.array([-2.5, 0.4, 0.0, 0.0]), converge="off")
    assert free.success and np.abs(free.x[:, 2]).max() > 0.9 and free.J < s.J


def test_a_state_inside_the_obstacle_is_infeasible_not_a_solver_failure():
    p = Obstacle()
    s = solve(p, np.array([-1.0, 0.1, 0.0, 0.0]))
    assert s.status == "failed:infeasible" and s.iterations == 0


def test_generate_stores_the_largest_constraint_value_and_counts_the_infeasible(tmp_path):
    p = Obstacle()
    x0s = np.array([[-2.0, 0.3, 0.0, 0.0], [-1.9, -0.2, 0.0, 0.0], [-1.0, 0.1, 0.0, 0.0]])
    out = tmp_path / "o.h5"
    r = generate(p, x0s, out, points=21, quiet=True, allow_failures=0.5)
    assert r["ok"] == 2 and r["failed"] == 1
    with h5py.File(out) as f:
        codes = {int(k): v for k, v in __import__("json").loads(f.attrs["status_codes"]).items()}
        idx = np.argsort(f["index"][()])
        status = [codes[c] for c in f["status"][()][idx]]
        g_max = f["g_max"][()][idx]
    assert status == ["ok", "ok", "infeasible"]
    assert np.all(g_max[:2] <= 1e-6) and np.all(g_max[:2] > -1.0) and np.isnan(g_max[2])
    with pytest.raises(ValueError, match="--gains: .* has path constraints"):
        generate(p, x0s, tmp_path / "g.h5", quiet=True, gains=True)
    assert not (tmp_path / "g.h5").exists()


class _Bad(Problem):
    n, m, T = 2, 1, 1.0
    x0_lb, x0_ub = -np.ones(2), np.ones(2)
    constraint_names = ("a", "b")

    def _f(self, x, u, ops): return [x[1], u[0]]
    def _L(self, x, u, ops): return x[0] * x[0] + u[0] * u[0]
    def _M(self, x, ops): return x[0] * x[0]
    def _g(self, x, u, ops): return [x[0] - 2.0]


def test_bad_constraint_definitions_are_one_line_errors():
    with pytest.raises(ValueError, match="constraint_names has 2 entries, _g returns 1"):
        _Bad().check()
    p = Obstacle()
    p.x_ub = np.ones(3)
    with pytest.raises(ValueError, match="x_ub must be 4 numbers"):
        p.check()


def test_evaluate_reports_the_closed_loops_violations(tmp_path):
    """The baselines get the violation columns: the LQR loop cuts through the disc (cheaper than
    the constrained optimum, yet not a 'reference not optimal'); the zero control stays put."""
    import json

    from typer.testing import CliRunner

    from cli import factory_app, learn_app

    data = tmp_path / "o.h5"
    r = CliRunner().invoke(factory_app, ["generate", "-p", "examples.obstacle:Obstacle", "--n", "2", "--seed", "1",
                                         "--points", "21", "--out", str(data), "-q"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(learn_app, ["evaluate", "--data", str(data), "--out", str(tmp_path / "rep")])
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    st = {x["controller"]: x["stats"] for x in rep["results"]}
    assert st["zero"]["n_violating"] == 0 and st["zero"]["max_violation"] == 0.0
    assert st["lqr"]["n_violating"] == 2 and st["lqr"]["max_violation"] > 0.1
    assert st["lqr"]["n_ref_not_optimal"] == 0 and st["lqr"]["min"] < 1.0
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "| max violation | violating |" in md
    assert "violation" in (tmp_path / "rep" / "costs.csv").read_text().splitlines()[0]
    # behind the safety filter the LQR keeps the disc (a rate at which it can brake in time)
    r = CliRunner().invoke(learn_app, ["evaluate", "--data", str(data), "--baselines", "lqr", "--safety-filter",
                                       "--safety-rate", "5", "--rtol", "1e-8", "--out", str(tmp_path / "cbf")])
    assert r.exit_code == 0, r.output
    st = {x["controller"]: x["stats"] for x in json.loads((tmp_path / "cbf" / "report.json").read_text())["results"]}
    assert set(st) == {"lqr", "lqr + CBF"} and st["lqr + CBF"]["n_violating"] == 0 and st["lqr"]["n_violating"] == 2
    assert st["lqr + CBF"]["filter_infeasible_calls"] >= 0 and "filter_infeasible_calls" not in st["lqr"]
    r = CliRunner().invoke(learn_app, ["evaluate", "--data", str(data), "--safety-rate", "5", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "--safety-rate needs --safety-filter" in r.output


def test_fine_tuning_penalises_the_constraints_or_refuses_without_a_weight(tmp_path):
    """The rollouts' running cost gets w sum_j max(g_j, 0)^2 (the same on torch and numpy); with
    weight 0 fine-tuning on the cost alone would trade the constraint for cost: refused (one line,
    no file) unless --ignore-constraints."""
    from learner.training.config import DOConfig
    from learner.training.penalty import Penalised, penalised
    from learner.training.train import direct

    p = Obstacle()
    pen = penalised(p, 100.0)
    assert isinstance(pen, Penalised) and pen.key() != p.key() and pen.n == p.n and pen.T == p.T
    assert penalised(get_lq(), 100.0).__class__ is not Penalised  # no constraints: the problem itself
    rng = np.random.default_rng(1)
    x, u = rng.normal(size=(8, 4)) * 1.5 - np.array([1.0, 0, 0, 0]), rng.normal(size=(8, 2))
    excess = np.maximum(p.g(x, u), 0.0)
    np.testing.assert_allclose(pen.L(x, u), p.L(x, u) + 100.0 * np.sum(excess ** 2, axis=1), rtol=1e-12)
    np.testing.assert_allclose(pen.L(torch.tensor(x), torch.tensor(u)).numpy(), pen.L(x, u), rtol=1e-12)
    assert np.any(excess > 0)
    with pytest.raises(ValueError, match="has path constraints .*--constraint-weight is 0"):
        direct(p, tmp_path / "d.pt", DOConfig(iters=1, batch=4, constraint_weight=0.0))
    assert not (tmp_path / "d.pt").exists()
    for cfg in (DOConfig(iters=1, batch=4, n_val=4), DOConfig(iters=1, batch=4, n_val=4, constraint_weight=0.0,
                                                              ignore_constraints=True)):
        out = tmp_path / f"d{cfg.constraint_weight:g}.pt"
        assert direct(p, out, cfg, progress=False, log=None) is not None and out.exists()


def get_lq():
    from factory.problems import get_problem

    return get_problem("lq")


def test_fit_on_a_constrained_problem_reports_the_policy_behind_the_safety_filter(tmp_path):
    """`oclearn fit` on the obstacle, tiny: the evaluation has the violation columns for the policy
    and the baselines, plain and behind the safety filter."""
    import json

    from typer.testing import CliRunner

    from cli import learn_app

    out = tmp_path / "fit"
    r = CliRunner().invoke(learn_app, ["fit", "-p", "examples.obstacle:Obstacle", "--out", str(out), "--n", "4",
                                       "--jobs", "1", "--epochs", "5", "--later-epochs", "2", "--polish-epochs", "2",
                                       "--finetune-iters", "2", "--finetune-batch", "16", "--n-test", "2",
                                       "--test-restarts", "0", "--n-sweep", "0", "--recipe", "adaptive"])
    assert r.exit_code == 0, r.output
    res = json.loads((out / "fit.json").read_text())["results"]
    assert set(res) == {"fit", "zero", "lqr", "fit + CBF", "zero + CBF", "lqr + CBF"}
    assert all("n_violating" in st and "max_violation" in st for st in res.values())
    assert all("filter_infeasible_calls" in res[k] for k in res if k.endswith("+ CBF"))
    assert "fit + CBF" in r.output
