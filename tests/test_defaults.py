"""Derived defaults (factory/solver/defaults.py): h from the linearisation, the convergence check in N."""
import math

import numpy as np
import pytest

from examples import VanDerPol
from factory import SolverOptions
from factory.solver import convergence as conv
from factory.solver import defaults as dflt
from factory.storage.dataset import read_dataset
from factory.run.generate import generate
from factory.problems import Problem, get_problem


class Oscillator(Problem):
    """x1' = x2, x2' = -w^2 x1 + u: A = [[0, 1], [-w^2, 0]], eigenvalues +-i w (rate w)."""

    name = "oscillator"
    n, m = 2, 1
    state_names, control_names = ("x1", "x2"), ("u",)

    def __init__(self, T: float = 2.0, w: float = 8.0):
        self.T, self.w = float(T), float(w)
        self.x0_lb, self.x0_ub = -np.ones(2), np.ones(2)
        self.u_d = np.zeros(1)

    def params(self) -> dict:
        return {"T": self.T, "w": self.w}

    def _f(self, x, u, ops):
        return [x[1], -self.w ** 2 * x[0] + u[0]]

    def _L(self, x, u, ops):
        return x[0] * x[0] + x[1] * x[1] + u[0] * u[0]

    def _M(self, x, ops):
        return x[0] * x[0] + x[1] * x[1]


def test_rate_and_step_of_a_known_linearisation():
    p = Oscillator(T=2.0, w=8.0)
    assert dflt.linear_rate(p) == pytest.approx(8.0, rel=1e-12)
    assert dflt.derived_step(p) == pytest.approx(dflt.STEP_FACTOR / 8.0)
    assert SolverOptions().intervals(p) == math.ceil(2.0 * 8.0 / dflt.STEP_FACTOR - 1e-9) == 64
    # the LQ toy: A = [[0, 1], [-1, -0.2]], |eigenvalues| = 1
    lq = get_problem("lq")
    assert dflt.linear_rate(lq) == pytest.approx(1.0, rel=1e-12)
    assert SolverOptions().intervals(lq) == dflt.MIN_INTERVALS == 20  # 3 / 0.25 = 12, floored


def test_step_is_clipped_and_has_a_floor_for_no_time_scale():
    slow, fast, still = Oscillator(T=2.0, w=0.5), Oscillator(T=2.0, w=1e3), Oscillator(T=2.0, w=0.0)
    assert SolverOptions().intervals(slow) == dflt.MIN_INTERVALS  # h = T / 20
    assert SolverOptions().intervals(fast) == dflt.MAX_INTERVALS  # h = T / 200
    assert dflt.linear_rate(still) == pytest.approx(0.0, abs=1e-12)  # a double integrator
    assert SolverOptions().intervals(still) == dflt.MIN_INTERVALS


def test_declared_steps_and_explicit_N_are_unchanged():
    assert SolverOptions().intervals(get_problem("sat")) == 40
    assert SolverOptions().intervals(get_problem("quad")) == 32
    assert SolverOptions(N=17).intervals(Oscillator()) == 17
    assert conv.declares_step(get_problem("sat"), SolverOptions())
    assert conv.declares_step(Oscillator(), SolverOptions(N=17))
    assert not conv.declares_step(Oscillator(), SolverOptions())


def test_convergence_check_measures_the_change_in_J():
    p = VanDerPol()  # the control bound switches: J converges slowly in N (kinks)
    x0s = p.sample_x0(2, 0)
    coarse = conv.convergence_check(p, SolverOptions(N=10), x0s)
    assert coarse.N == 10 and coarse.states == 2 and not coarse.converged and coarse.suggested_N == 40
    assert coarse.change > conv.CONVERGENCE_RTOL
    smooth = conv.convergence_check(get_problem("lq"), SolverOptions(), get_problem("lq").sample_x0(2, 0))
    assert smooth.converged and smooth.change < 1e-10 and smooth.suggested_N == smooth.N == 20


def test_generate_doubles_N_until_J_is_converged_and_says_so(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(conv, "_RESOLVED", {})  # resolved and said once per process: start afresh
    monkeypatch.setattr("factory.run.generate._SAID", set())
    p = VanDerPol()  # declares no h: derived N = 24, J moves ~1e-5 at 2N, 4e-7 from 96 to 192
    x0s = p.sample_x0(4, 0)
    off = SolverOptions(converge="off")  # the resolution alone: rows not checked one by one
    generate(p, x0s, tmp_path / "a.h5", points=11, quiet=True, options=off)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("note: J not converged in N for problem vanderpol at the default "
                                               "N=24 (1.4e-05 to N=48); solving at N=96 ("), err
    a = read_dataset(tmp_path / "a.h5")
    assert np.all(a["intervals"] == 96)
    # the same N for every file of the problem (the check's states are the box's, not the request's)
    generate(p, p.sample_x0(3, 5), tmp_path / "a2.h5", points=11, quiet=True, options=off)
    assert np.all(read_dataset(tmp_path / "a2.h5")["intervals"] == 96)
    # off, or an explicit N: the user's N, no check
    generate(p, x0s, tmp_path / "b.h5", points=11, quiet=True, check_convergence=False, options=off)
    generate(p, x0s, tmp_path / "c.h5", points=11, quiet=True, options=SolverOptions(N=24, converge="off"))
    assert capsys.readouterr().err == ""
    b, c = read_dataset(tmp_path / "b.h5"), read_dataset(tmp_path / "c.h5")
    assert np.all(b["intervals"] == 24) and np.all(c["intervals"] == 24)
    ok = (a["status"] == 0) & (b["status"] == 0)
    np.testing.assert_allclose(a["J"][ok], b["J"][ok], rtol=1e-4)  # the coarse mesh's error, below 1e-4
    # a file made at the resolved N resumes (the rerun resolves to the same N)
    r = generate(p, x0s, tmp_path / "a.h5", points=11, quiet=True, options=off)
    assert r["already_done"] == 4 and r["solved"] == 0


def test_a_file_keeps_the_N_it_was_made_with(tmp_path, monkeypatch):
    p = VanDerPol()
    x0s = p.sample_x0(4, 0)
    off = SolverOptions(converge="off")
    # as a file made before the resolution: N not recorded (the problem's own step, 24)
    generate(p, x0s[:2], tmp_path / "old.h5", points=11, quiet=True, check_convergence=False, options=off)
    r = generate(p, x0s[:3], tmp_path / "old.h5", points=11, quiet=True, options=off)  # extends the request
    assert r["solved"] == 1
    r = generate(p, x0s[3:], tmp_path / "old.h5", points=11, quiet=True, append=True, options=off)  # another
    assert r["solved"] == 1 and np.all(read_dataset(tmp_path / "old.h5")["intervals"] == 24)
    r = generate(p, x0s[:3], tmp_path / "old.h5", points=11, quiet=True, options=off)  # resumes the first
    assert r["already_done"] == 3


def test_a_check_where_nothing_solves_warns_and_keeps_N(monkeypatch):
    monkeypatch.setattr(conv, "_RESOLVED", {})
    res = conv.resolve_intervals(VanDerPol(), SolverOptions(max_iter=1))
    assert res.N is None and res.checks[0].states == 0
    assert res.note.startswith("warning: could not check whether J is converged in N for problem vanderpol")


def test_J_not_converged_even_at_the_largest_N_exits_1(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from cli import factory_app

    monkeypatch.setattr(conv, "MAX_DOUBLINGS", 0)  # VanDerPol's default N is not converged
    monkeypatch.setattr(conv, "_RESOLVED", {})
    out = tmp_path / "v.h5"
    r = CliRunner().invoke(factory_app, ["generate", "-p", "examples.vanderpol:VanDerPol", "--n", "2", "--points",
                                         "11", "--converge", "off", "--out", str(out)])
    assert r.exit_code == 1, r.output
    errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "J not converged in N for problem vanderpol even at N=24" in errors[0]
    assert out.is_file()  # the rows are kept
    # at the defaults every row is checked on finer meshes instead: no resolution, exit 0
    monkeypatch.setattr(conv, "_RESOLVED", {})
    monkeypatch.setattr("factory.run.generate._SAID", set())
    r = CliRunner().invoke(factory_app, ["generate", "-p", "examples.vanderpol:VanDerPol", "--n", "2", "--points",
                                         "11", "--out", str(tmp_path / "w.h5")])
    assert r.exit_code == 0, r.output
    assert "J not converged" not in r.output and conv._RESOLVED == {}
    assert np.all(read_dataset(tmp_path / "w.h5")["intervals"] > 24)


def test_generate_is_silent_when_J_is_converged(tmp_path, capsys, monkeypatch):
    calls = []
    real = conv._costs
    monkeypatch.setattr(conv, "_RESOLVED", {})  # resolved once per process: start afresh
    monkeypatch.setattr(conv, "_costs", lambda *a, **k: calls.append(a) or real(*a, **k))
    lq = get_problem("lq")
    generate(lq, lq.sample_x0(5, 1), tmp_path / "lq.h5", points=11, quiet=True, options=SolverOptions(converge="off"))
    assert capsys.readouterr().err == ""
    assert [(c[3], len(c[2])) for c in calls] == [(20, conv.CHECK_STATES), (40, conv.CHECK_STATES)]  # N, 2N once
    generate(lq, lq.sample_x0(2, 2), tmp_path / "lq2.h5", points=11, quiet=True, options=SolverOptions(converge="off"))
    assert len(calls) == 2  # resolved once per process
    generate(get_problem("sat"), get_problem("sat").sample_x0(1, 1), tmp_path / "sat.h5", points=11, quiet=True)
    assert len(calls) == 2  # a declared h: no check
    assert np.all(read_dataset(tmp_path / "lq.h5")["intervals"] == 20)
