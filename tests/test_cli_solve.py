"""CLI runs on tiny sizes: `ocfactory solve` and `ocfactory demo`, and their bad-input paths."""
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from cli import factory_app

runner = CliRunner()


def test_solve_prints_cost(tmp_path):
    png = tmp_path / "s.png"
    r = runner.invoke(factory_app, ["solve", "--problem", "sat", "--x0", "0.5,-0.3,0.2,0.1,0,-0.1",
                                    "--plot", str(png)])
    assert r.exit_code == 0, r.output
    assert "status ok" in r.output and "J " in r.output
    assert png.stat().st_size > 1000


@pytest.mark.parametrize("args, msg", [
    (["--problem", "nope", "--x0", "1"], "unknown problem"),
    (["--problem", "quad", "--x0", "1,2,3"], "n=12"),
    (["--problem", "sat", "--x0", "1,2,nan,0,0,0"], "NaN"),
    (["--problem", "sat", "--x0", "1,2,a,0,0,0"], "comma-separated"),
    (["--problem", "sat", "--x0", "0,0,0,0,0,0", "--T", "-1"], "T must be > 0"),
])
def test_solve_bad_input(args, msg):
    r = subprocess.run([sys.executable, "-c", "from cli import factory_app; factory_app()", "solve", *args],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert msg in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_demo_runs():
    r = runner.invoke(factory_app, ["demo", "--count", "1"])
    assert r.exit_code == 0, r.output
    assert r.output.count(" ok ") == 3


@pytest.mark.parametrize("args, msg", [
    (["--tol", "-1"], "tol"), (["--tol", "nan"], "tol"), (["--max-iter", "0"], "max_iter"),
    (["--defect-tol", "nan"], "defect_tol"), (["--T", "inf"], "T must be > 0"), (["--t0", "-5"], "start time"),
    (["--degree", "0"], "degree"), (["--scheme", "gauss"], "scheme"), (["--N", "0"], "N must be"),
])
def test_solve_bad_options(args, msg):
    r = runner.invoke(factory_app, ["solve", "--problem", "sat", "--x0", "0.1,0,0,0,0,0", *args])
    assert r.exit_code == 2, r.output
    assert msg in r.output and "Traceback" not in r.output


def test_solve_plot_path_checked_before_solving(tmp_path, monkeypatch):
    import factory

    monkeypatch.setattr(factory, "solve", lambda *a, **k: pytest.fail("solved before checking --plot"))
    for bad in (tmp_path / "no" / "s.png", tmp_path, "/dev/null"):
        r = runner.invoke(factory_app, ["solve", "--problem", "sat", "--x0", "0.1,0,0,0,0,0", "--plot", str(bad)])
        assert r.exit_code == 2 and "error:" in r.output, (bad, r.output)


def test_solve_ctrl_c_mid_ipopt_exits_130():
    import os
    import signal

    from hooks import at_stop_checks

    def hook():
        os.kill(os.getpid(), signal.SIGINT)

    with at_stop_checks(hook):
        r = runner.invoke(factory_app, ["solve", "--problem", "quad", "--x0", "1,2,3,0,0,0,0.1,0.1,0.1,0,0,0"])
    assert r.exit_code == 130, r.output
    assert "interrupted" in r.output
