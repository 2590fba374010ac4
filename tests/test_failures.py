"""Nothing is dropped silently: generate's failures by reason and region with a non-zero exit above
--allow-failures, adaptive rounds that refuse to train on too few solved states, evaluate's
count of unscored states, and the problem's unit of time in files and plots."""
import json

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from cli import factory_app, learn_app
from factory.problems import Problem, get_problem
from factory.run.failures import failure_region, reasons_text, too_many_failures
from factory.storage.dataset import read_dataset

runner = CliRunner()


def test_failure_region_names_the_half_of_the_states_that_fails():
    rng = np.random.default_rng(0)
    x0 = rng.uniform(-1, 1, size=(400, 3))
    failed = x0[:, 2] > 0.3  # every failure in the upper part of component 2
    line = failure_region(x0, failed, ("p", "v", "theta"))
    assert line.startswith("failures concentrate where theta >") and "of the others" in line
    spread = failure_region(x0, rng.uniform(size=400) < 0.2, ())
    assert spread.startswith("failures spread over the states")
    assert failure_region(x0, np.zeros(400, bool)) == "none failed"
    assert failure_region(x0, np.ones(400, bool)) == "every state failed"


def test_too_many_failures_is_one_line_with_the_reasons():
    by = {"not_converged": 3, "not_verified": 7}
    assert reasons_text(by) == "7 not_verified, 3 not_converged"
    assert too_many_failures("f.h5", 200, 10, by, 0.05) is None  # exactly the allowed fraction
    msg = too_many_failures("f.h5", 200, 11, by, 0.05, "failures concentrate where x0 > 0")
    assert msg == ("f.h5: 11 of 200 states failed (7 not_verified, 3 not_converged), more than --allow-failures "
                   "0.05 allows; failures concentrate where x0 > 0")


def test_generate_exits_1_above_the_allowed_failures_and_keeps_the_rows(tmp_path):
    out = tmp_path / "f.h5"
    args = ["generate", "-p", "sat", "--n", "4", "--max-iter", "1", "--out", str(out)]  # IPOPT cannot finish in 1
    r = runner.invoke(factory_app, args)
    assert r.exit_code == 1, r.output
    errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "4 of 4 states failed" in errors[0] and "--allow-failures 0.05" in errors[0]
    assert "failed 4: 4 not_converged" in r.output
    assert len(read_dataset(str(out), fields=["status"])["status"]) == 4  # kept
    assert "accept them" not in errors[0]  # no row is ok: nothing to accept
    r = runner.invoke(factory_app, args + ["--allow-failures", "1"])  # resumes: nothing to solve
    assert r.exit_code == 1 and "none of its 4 rows is ok" in r.output, r.output  # nothing to accept
    assert "accept them" not in r.output


def test_an_adaptive_round_with_too_many_failures_is_not_trained_on(tmp_path):
    from factory.solver.options import SolverOptions
    from learner.training.config import SLConfig
    from learner.workflows.adaptive import AdaptiveConfig, adaptive

    out = tmp_path / "ada"
    cfg = AdaptiveConfig(n=4, grid=(0.0, 10.0, 20.0), jobs=1, sl=SLConfig(epochs=2))
    with pytest.raises(ValueError, match=r"^round 0: 4 of 4 states failed \(4 not_converged\), more than "
                                         r"--allow-failures 0.05 allows; every state failed; not trained on"):
        adaptive("sat", str(out), cfg, options=SolverOptions(max_iter=1), quiet=True, log=None)
    assert (out / "data_round0.h5").is_file() and not (out / "policy_round0.pt").exists()
    assert "--allow-failures" in runner.invoke(learn_app, ["adaptive", "--help"]).output
    assert "--allow-failures" in runner.invoke(learn_app, ["fit", "--help"]).output


class Reactor(Problem):
    """A problem whose time is in minutes."""
    name, n, m, T, time_unit = "reactor", 1, 1, 2.0, "min"
    x0_lb, x0_ub = -np.ones(1), np.ones(1)
    def _f(self, x, u, ops): return [-x[0] + u[0]]
    def _L(self, x, u, ops): return x[0] * x[0] + u[0] * u[0]
    def _M(self, x, ops): return x[0] * x[0]


def test_the_unit_of_time_reaches_files_and_plots(tmp_path):
    from factory import solve
    from factory.run.generate import generate
    from factory.solver.plotting import solution_figure

    p = get_problem(Reactor())
    out = tmp_path / "r.h5"
    generate(p, p.sample_x0(2, 0), out=str(out), quiet=True)
    with h5py.File(out) as f:
        assert f.attrs["time_unit"] == "min"
    fig = solution_figure(solve(p, [0.5]))
    assert fig.axes[-1].get_xlabel() == "t [min]"
    assert get_problem("lq").time_unit == "s"


def test_evaluate_counts_the_states_it_cannot_score(tmp_path):
    from tests.test_heads import lq_file

    p = get_problem("lq", T=2.0)
    data = lq_file(tmp_path / "d.h5", p, 6)
    with h5py.File(data, "a") as f:  # two references that did not converge
        st = f["status"][()]
        st[[1, 4]] = 2
        f["status"][...] = st
        f.attrs["status_codes"] = json.dumps({"0": "ok", "2": "not_converged"})
    from learner.model.lqr import LQRController  # noqa: F401 - the LQR baseline needs scipy

    r = runner.invoke(learn_app, ["evaluate", "--data", str(data), "--baselines", "lqr", "--out", str(tmp_path / "rep")])
    assert r.exit_code == 0, r.output
    assert "2 of 6 states unscored: no converged reference (2 not_converged)" in r.output
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert rep["meta"]["unscored"] == {"count": 2, "of": 6, "by_reason": {"not_converged": 2}}
    assert "2 of 6 states unscored" in (tmp_path / "rep" / "report.md").read_text()


def test_solver_noise_is_counted_not_printed(capsys):
    import casadi as ca

    from factory.solver import messages

    x = ca.SX.sym("x")
    S = ca.nlpsol("S", "ipopt", {"x": x, "f": ca.log(x) + (x - 2) ** 2},
                  {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"})
    messages.take()
    with messages.captured():
        S(x0=-1.0)  # log of a negative number: CasADi warns "NaN detected"
    out = capsys.readouterr()
    assert "NaN detected" not in out.out + out.err
    counts = messages.take()
    assert counts.get("NaN in an evaluation", 0) >= 1 and messages.take() == {}
    assert messages.summary(counts).startswith("solver messages (not printed): ")


def test_captures_of_threads_nest_and_restore_the_streams():
    import sys
    import threading

    from factory.solver import messages

    before = (sys.stdout, sys.stderr)
    messages.take()
    started, release = threading.Barrier(2), threading.Event()

    def talk(text):
        with messages.captured():
            started.wait()
            print(text)
            release.wait(5)

    threads = [threading.Thread(target=talk, args=(t,)) for t in ("something odd", "another")]
    for t in threads:
        t.start()
    release.set()
    for t in threads:
        t.join()
    assert (sys.stdout, sys.stderr) == before
    counts = messages.take()
    assert counts == {"other (first: something odd)": 2} or counts == {"other (first: another)": 2}
