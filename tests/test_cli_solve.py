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
