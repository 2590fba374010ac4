"""Solves from given trajectories (a policy's closed loops): the guard, generate, the CLI."""
import json
import os

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from cli import factory_app
from factory import SolverOptions, solve
from factory.solver.collocation import node_times, solve_guessed
from factory.run.generate import generate
from factory.problems import LinearQuadratic, get_problem


def _samples(prob, sol, opts, t0=0.0):
    """(t, x, u, J) of a solution at the grid's node times (the form a guess source returns)."""
    t = node_times(prob, opts, t0)
    tr = sol.transcription
    return t, tr.state_at(sol.w, t0, t), tr.control_at(sol.w, t0, t), sol.J


@pytest.mark.parametrize("scheme,t0", [("radau", 0.3), ("legendre", 0.0)])
def test_guess_from_the_optimum_on_both_schemes(scheme, t0):
    p = LinearQuadratic()
    opts = SolverOptions(scheme=scheme, degree=3, converge="off")  # the guess alone, no finer meshes
    x0 = p.sample_x0(1, 3)[0]
    cold = solve(p, x0, t0=t0, options=opts)
    got = solve_guessed(p, x0, _samples(p, cold, opts, t0), t0=t0, options=opts)
    assert got.success and got.method == "guess" and got.iterations <= 2
    assert abs(got.J - cold.J) <= 1e-9 * abs(cold.J)


def test_guess_from_the_optimum_is_accepted_in_few_iterations():
    p = get_problem("sat")
    opts = SolverOptions()
    x0 = p.sample_x0(2, 5)
    cold = solve(p, x0[0], options=opts)
    got = solve_guessed(p, x0[0], _samples(p, cold, opts), options=opts, max_iter=60)
    assert got.success and got.method == "guess"
    assert abs(got.J - cold.J) <= 1e-8 * abs(cold.J)
    assert got.iterations < cold.iterations
    # the optimum of a neighbouring state is a guess for it too (shifted onto the new x0 by the NLP)
    near = solve_guessed(p, x0[1], _samples(p, cold, opts), options=opts, max_iter=60)
    assert near.success and abs(near.J - solve(p, x0[1], options=opts).J) <= 1e-7 * near.J


def test_guard_adds_a_cold_solve_when_the_guess_costs_much_more():
    p = get_problem("sat")
    opts = SolverOptions()
    x0 = p.sample_x0(1, 6)[0]
    cold = solve(p, x0, options=opts)
    t, x, u, J = _samples(p, cold, opts)
    # a guess whose own cost is 10 % above the solution from it: the guard solves cold as well
    got = solve_guessed(p, x0, (t, x, u, 1.1 * J), options=opts, guard=0.02)
    assert got.success and got.method == "guess+cold"
    assert np.isfinite(got.rival_J) and abs(got.J - cold.J) <= 1e-8 * cold.J
    assert len(got.attempts) >= 2 and got.attempts[0].method == "guess"
    # a guess claiming 10 % less than its solution (IPOPT went elsewhere) and an unknown cost (NaN)
    # are not trusted either; a guard of 20 % accepts the 10 % guess
    assert solve_guessed(p, x0, (t, x, u, 0.9 * J), options=opts).method == "guess+cold"
    assert solve_guessed(p, x0, (t, x, u, np.nan), options=opts).method == "guess+cold"
    assert solve_guessed(p, x0, (t, x, u, 1.1 * J), options=opts, guard=0.2).method == "guess"
    with pytest.raises(ValueError, match="guard"):
        solve_guessed(p, x0, (t, x, u, J), options=opts, guard=-1.0)


#: the LQ toy declares no step: without this its rows are re-solved on finer meshes (method "converged")
OFF = SolverOptions(converge="off")


class _FromColdSolves:
    """A guess source that solves each state cold itself and counts the states it was asked for."""

    label = "cold solves"

    def __init__(self, perturb=0.0):
        self.asked, self.perturb = [], perturb

    def __call__(self, problem, options, x0s, t0s):
        out = []
        for x0, t0 in zip(x0s, t0s):
            self.asked.append(np.array(x0))
            s = solve(problem, x0, t0=float(t0), options=options)
            t, x, u, J = _samples(problem, s, options, float(t0))
            out.append((t, x + self.perturb, u, J))
        out[-1] = None  # no guess for the last state: solved as without guesses
        return out


def test_generate_with_a_guess_source_and_resume(tmp_path):
    p = LinearQuadratic()
    x0 = p.sample_x0(5, 1)
    plain, guessed = tmp_path / "plain.h5", tmp_path / "guessed.h5"
    generate(p, x0, str(plain), quiet=True, options=OFF)
    generate(p, x0[:2], str(guessed), quiet=True, options=OFF)  # a partial run without guesses, then all 5 with them:
    src = _FromColdSolves()
    generate(p, x0, str(guessed), quiet=True, options=OFF, guesses=src)
    assert len(src.asked) == 3  # the source is asked for the pending states only
    np.testing.assert_allclose(np.array(src.asked), x0[2:])
    with h5py.File(plain) as a, h5py.File(guessed) as b:
        ia, ib = np.argsort(a["index"][()]), np.argsort(b["index"][()])
        np.testing.assert_allclose(b["J"][()][ib], a["J"][()][ia], rtol=1e-9)
        assert (b["status"][()] == 0).all()
        codes = json.loads(b.attrs["method_codes"])
        names = [codes[str(c)] for c in b["method"][()][ib]]
        assert names == ["direct", "direct", "guess", "guess", "direct"]
    # a rerun has nothing pending: the source is not asked again
    generate(p, x0, str(guessed), quiet=True, options=OFF, guesses=src)
    assert len(src.asked) == 3


def test_generate_refuses_a_malformed_guess_source(tmp_path):
    p = LinearQuadratic()
    x0 = p.sample_x0(2, 1)
    with pytest.raises(ValueError, match="callable"):
        generate(p, x0, str(tmp_path / "a.h5"), quiet=True, guesses=[None, None])
    with pytest.raises(ValueError, match="returned 1 guesses for 2"):
        generate(p, x0, str(tmp_path / "b.h5"), quiet=True, guesses=lambda *a: [None])
    bad = lambda prob, o, xs, ts: [(np.linspace(0, prob.T, 3), np.zeros((3, 5)), np.zeros((3, prob.m)), 1.0)] * 2
    with pytest.raises(ValueError, match="a guess must be"):
        generate(p, x0, str(tmp_path / "c.h5"), quiet=True, guesses=bad)
    short = lambda prob, o, xs, ts: [(np.linspace(0, prob.T / 2, 3), np.zeros((3, prob.n)),
                                      np.zeros((3, prob.m)), 1.0)] * 2
    with pytest.raises(ValueError, match="got times 0 .. "):  # does not reach T
        generate(p, x0, str(tmp_path / "e.h5"), quiet=True, guesses=short)
    with pytest.raises(ValueError, match="got float"):
        generate(p, x0, str(tmp_path / "f.h5"), quiet=True, guesses=lambda *a: [1.0, None])
    assert sorted(os.listdir(tmp_path)) == []  # the source is asked before any file is written
    with pytest.raises(ValueError, match="guess_guard"):
        generate(p, x0, str(tmp_path / "d.h5"), quiet=True, guess_guard=-0.1)


def test_policy_guesses_give_closed_loops_on_the_node_grid():
    from learner import Policy
    from learner.evaluation.closed_loop import EvalConfig, policy_controller, simulate
    from learner.workflows.guesses import PolicyGuesses

    p = LinearQuadratic()
    pi = Policy.for_problem(p, x_lb=p.x0_lb, x_ub=p.x0_ub, width=4, depth=1, seed=0)
    opts = SolverOptions()
    x0 = p.sample_x0(3, 2)
    t0s = np.array([0.0, 0.0, 0.3])
    got = PolicyGuesses(pi, rtol=1e-8)(p, opts, x0, t0s)
    for i, (t, x, u, J) in enumerate(got):
        np.testing.assert_allclose(t, node_times(p, opts, t0s[i]))
        assert x.shape == (len(t), p.n) and u.shape == (len(t), p.m)
        np.testing.assert_allclose(x[0], x0[i])
        cl = simulate(p, policy_controller(pi), x0[i:i + 1], t0s[i], config=EvalConfig(rtol=1e-10, atol=1e-10))
        assert abs(J - cl.J[0]) <= 1e-5 * abs(cl.J[0])
    # the untrained policy's loops are far from optimal: the guard adds cold solves, same optima
    rows = [solve_guessed(p, x0[i], got[i], t0=t0s[i], options=opts) for i in range(3)]
    for i, s in enumerate(rows):
        assert s.method == "guess+cold" and got[i][3] > 1.02 * s.J
        assert s.success and abs(s.J - solve(p, x0[i], t0=t0s[i], options=opts).J) <= 1e-8 * s.J


def test_cli_generate_guess_policy(tmp_path):
    from learner import Policy

    p = LinearQuadratic()
    pol = tmp_path / "pol.pt"
    Policy.for_problem(p, x_lb=p.x0_lb, x_ub=p.x0_ub, width=4, depth=1).save(pol)
    out = tmp_path / "g.h5"
    r = CliRunner().invoke(factory_app, ["generate", "-p", "lq", "--n", "3", "--points", "5", "--out", str(out),
                                         "--guess-policy", str(pol), "--guess-guard", "0.05"])
    assert r.exit_code == 0, r.output
    assert "guesses from policy pol.pt: 3 of 3 states" in r.output
    with h5py.File(out) as f:
        assert (f["status"][()] == 0).all()
        codes = json.loads(f.attrs["method_codes"])
        assert {codes[str(c)] for c in f["method"][()]} <= {"guess", "guess+cold"}
        assert json.loads(f.attrs["requests"])[0]["guesses"] == {"source": "policy pol.pt", "guard": 0.05}


def test_a_file_of_an_earlier_version_gets_the_new_method_codes(tmp_path):
    from factory.storage.dataset import merge

    p = LinearQuadratic()
    x0 = p.sample_x0(3, 4)
    old = tmp_path / "old.h5"
    generate(p, x0[:1], str(old), quiet=True, options=OFF)
    with h5py.File(old, "a") as f:  # the table before the guess codes existed
        codes = json.loads(f.attrs["method_codes"])
        f.attrs["method_codes"] = json.dumps({k: v for k, v in codes.items() if v not in ("guess", "guess+cold")})
    generate(p, x0, str(old), quiet=True, options=OFF, guesses=_FromColdSolves())  # resumed: 2 more states, one guessed
    with h5py.File(old) as f:
        codes = json.loads(f.attrs["method_codes"])
        assert codes["7"] == "guess" and codes["8"] == "guess+cold"
        assert sorted(codes[str(c)] for c in f["method"][()]) == ["direct", "direct", "guess"]
    older = tmp_path / "older.h5"  # another file of the earlier version, first in the merge
    generate(p, x0[:1], str(older), quiet=True, options=OFF)
    with h5py.File(older, "a") as f:
        f.attrs["method_codes"] = json.dumps({k: v for k, v in codes.items() if v not in ("guess", "guess+cold")})
    merge([str(older), str(old)], str(tmp_path / "m.h5"))
    with h5py.File(tmp_path / "m.h5") as f:
        codes = json.loads(f.attrs["method_codes"])
        assert codes["7"] == "guess" and "guess" in [codes[str(c)] for c in f["method"][()]]
