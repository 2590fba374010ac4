"""Bad input across every command of both apps: exit code 2 (130 / 1 where specified), one
``error:`` line, no traceback, and no file created or modified.

The cases run in-process (CliRunner) in a fresh working folder each, so default outputs
(``pre.pt``, ``report/``, ``datasets/``) would show up in the snapshot. Bad input must be refused
before any work: a guard makes the first NLP build (``casadi.nlpsol``) and the first optimiser
(``torch.optim.Optimizer``) raise, so a case that is not refused early fails at once instead of
training or solving. Special output files are a symbolic link to /dev/null (replacing the
link, never the device, if a command got it wrong) and a directory.
"""
from __future__ import annotations

import hashlib
import os
import stat

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from cli import factory_app, learn_app

APPS = {"ocfactory": factory_app, "oclearn": learn_app}


class _WorkStarted(RuntimeError):
    """Raised by the guard: a command started solving or training on bad input."""


def _refuse_work(*a, **kw):
    raise _WorkStarted("work started on bad input")


@pytest.fixture(scope="module")
def fx(tmp_path_factory):
    """Valid inputs: an LQ dataset, a policy of the LQ toy, state and cost files, a text file."""
    from factory.run.generate import generate
    from factory.problems import LinearQuadratic
    from learner import Policy

    d = tmp_path_factory.mktemp("fixtures")
    p = LinearQuadratic()
    generate(p, out=str(d / "data.h5"), n=3, seed=0, quiet=True)
    Policy.for_problem(p, x_lb=p.x0_lb, x_ub=p.x0_ub, width=4, depth=1).save(d / "pol.pt")
    x0 = p.sample_x0(2, 0)
    np.save(d / "x0.npy", x0)
    np.save(d / "x0_wrong.npy", np.zeros((2, 3)))
    np.save(d / "J.npy", np.array([p.optimal_cost(x) for x in x0]))
    (d / "text.h5").write_text("not an HDF5 file\n")
    return d


@pytest.fixture
def work(tmp_path, monkeypatch):
    """A fresh working folder with a directory and a /dev/null link in it; the guard installed."""
    import casadi
    import torch

    monkeypatch.chdir(tmp_path)
    (tmp_path / "adir").mkdir()
    (tmp_path / "null").symlink_to(os.devnull)
    monkeypatch.setattr(casadi, "nlpsol", _refuse_work)
    monkeypatch.setattr(torch.optim.Optimizer, "__init__", _refuse_work)
    return tmp_path


def _snapshot(*roots) -> dict:
    snap = {}
    for root in roots:
        for dirpath, dirnames, filenames in os.walk(root):
            for name in dirnames + filenames:
                p = os.path.join(dirpath, name)
                st = os.lstat(p)
                digest = ""
                if stat.S_ISREG(st.st_mode):
                    with open(p, "rb") as fh:
                        digest = hashlib.sha1(fh.read()).hexdigest()
                elif stat.S_ISLNK(st.st_mode):
                    digest = os.readlink(p)
                snap[p] = (stat.S_IFMT(st.st_mode), digest)
    return snap



# (app, arguments, expected exit code); {fx} is the fixtures folder
CASES = [
    # ------------------------------------------------------------------ ocfactory demo / solve
    ("ocfactory", "demo --count 0", 2),
    ("ocfactory", "demo --count -1", 2),
    ("ocfactory", "solve -p nosuch --x0 1,2", 2),
    ("ocfactory", "solve -p lq --x0 1", 2),
    ("ocfactory", "solve -p lq --x0 1,2,3", 2),
    ("ocfactory", "solve -p lq --x0 nan,0", 2),
    ("ocfactory", "solve -p lq --x0 inf,0", 2),
    ("ocfactory", "solve -p lq --x0 a,b", 2),
    ("ocfactory", "solve -p sat --x0 0,0,0,0,0,0 --T 0", 2),
    ("ocfactory", "solve -p sat --x0 0,0,0,0,0,0 --T -1", 2),
    ("ocfactory", "solve -p sat --x0 0,0,0,0,0,0 --T nan", 2),
    ("ocfactory", "solve -p sat --x0 0,0,0,0,0,0 --T inf", 2),
    ("ocfactory", "solve -p sat --x0 0,0,0,0,0,0 --t0 30", 2),
    ("ocfactory", "solve -p sat --x0 0,0,0,0,0,0 --degree 0", 2),
    ("ocfactory", "solve -p sat --x0 0,0,0,0,0,0 --scheme foo", 2),
    ("ocfactory", "solve -p sat --x0 0,0,0,0,0,0 --marching foo", 2),
    ("ocfactory", "solve -p sat --x0 0,0,0,0,0,0 --restarts -1", 2),
    ("ocfactory", "solve -p sat --x0 0,0,0,0,0,0 --N 0", 2),
    ("ocfactory", "solve -p sat --x0 0,0,0,0,0,0 --plot adir", 2),
    ("ocfactory", "solve -p sat --x0 0,0,0,0,0,0 --plot null", 2),
    ("ocfactory", "solve -p sat --x0 0,0,0,0,0,0 --plot missing/x.png", 2),
    # ------------------------------------------------------------------ ocfactory generate
    ("ocfactory", "generate -p nosuch --n 1", 2),
    ("ocfactory", "generate -p sat --n 0", 2),
    ("ocfactory", "generate -p sat --n -1", 2),
    ("ocfactory", "generate -p sat", 2),
    ("ocfactory", "generate -p sat --n 1 --jobs 0", 2),
    ("ocfactory", "generate -p sat --n 1 --tol -1 --out g.h5", 2),
    ("ocfactory", "generate -p sat --n 1 --tol nan --out g.h5", 2),
    ("ocfactory", "generate -p sat --n 1 --max-iter 0 --out g.h5", 2),
    ("ocfactory", "generate -p sat --n 1 --defect-tol nan --out g.h5", 2),
    ("ocfactory", "generate -p sat --n 1 --start-time -5 --out g.h5", 2),
    ("ocfactory", "generate -p sat --n 1 --T inf --out g.h5", 2),
    ("ocfactory", "generate -p sat --n 1 --T nan --out g.h5", 2),
    ("ocfactory", "generate -p sat --n 1 --points 0 --out g.h5", 2),
    ("ocfactory", "generate -p sat --n 1 --backend foo --out g.h5", 2),
    ("ocfactory", "generate -p sat --n 1 --warm foo --out g.h5", 2),
    ("ocfactory", "generate -p sat --n 1 --scheme foo --out g.h5", 2),
    ("ocfactory", "generate -p sat --n 1 --chunk-size 0 --out g.h5", 2),
    ("ocfactory", "generate -p sat --n 1 --out adir", 2),
    ("ocfactory", "generate -p sat --n 1 --out null", 2),
    ("ocfactory", "generate -p sat --n 1 --out missing/g.h5", 2),
    ("ocfactory", "generate -p sat --initial-states missing.npy --out g.h5", 2),
    ("ocfactory", "generate -p sat --initial-states {fx}/x0.npy --out g.h5", 2),  # 2 components, n = 6
    ("ocfactory", "generate -p sat --n 1 --out {fx}/data.h5", 2),  # a file of another problem: refused
    ("ocfactory", "generate -p sat --n 1 --out g.h5 --guess-policy missing.pt", 2),
    ("ocfactory", "generate -p sat --n 1 --out g.h5 --guess-policy {fx}/pol.pt", 2),  # the LQ toy's policy
    ("ocfactory", "generate -p sat --n 1 --out g.h5 --guess-policy {fx}/text.h5", 2),  # not a checkpoint
    ("ocfactory", "generate -p lq --n 1 --out g.h5 --guess-policy {fx}/pol.pt --guess-guard -1", 2),
    ("ocfactory", "generate -p lq --n 1 --guess-guard 0.05", 2),  # without --guess-policy (default --out)
    # ------------------------------------------------------------------ ocfactory info / merge
    ("ocfactory", "info missing.h5", 2),
    ("ocfactory", "info adir", 2),
    ("ocfactory", "info {fx}/text.h5", 2),
    ("ocfactory", "merge missing.h5 --out m.h5", 2),
    ("ocfactory", "merge {fx}/text.h5 --out m.h5", 2),
    ("ocfactory", "merge {fx}/data.h5 --out null", 2),
    ("ocfactory", "merge {fx}/data.h5 --out adir", 2),
    ("ocfactory", "merge {fx}/data.h5 --out missing/m.h5", 2),
    # ------------------------------------------------------------------ oclearn pretrain
    ("oclearn", "pretrain --data missing.h5", 2),
    ("oclearn", "pretrain --data {fx}/text.h5", 2),
    ("oclearn", "pretrain --data {fx}/data.h5 --epochs 0", 2),
    ("oclearn", "pretrain --data {fx}/data.h5 --epochs -1", 2),
    ("oclearn", "pretrain --data {fx}/data.h5 --batch 0", 2),
    ("oclearn", "pretrain --data {fx}/data.h5 --lr nan", 2),
    ("oclearn", "pretrain --data {fx}/data.h5 --lr -1", 2),
    ("oclearn", "pretrain --data {fx}/data.h5 --lr inf", 2),
    ("oclearn", "pretrain --data {fx}/data.h5 --width 0", 2),
    ("oclearn", "pretrain --data {fx}/data.h5 --activation foo", 2),
    ("oclearn", "pretrain --data {fx}/data.h5 --dtype foo", 2),
    ("oclearn", "pretrain --data {fx}/data.h5 --device foo", 2),
    ("oclearn", "pretrain --data {fx}/data.h5 --out null", 2),
    ("oclearn", "pretrain --data {fx}/data.h5 --out adir", 2),
    ("oclearn", "pretrain --data {fx}/data.h5 --out missing/p.pt", 2),
    ("oclearn", "pretrain --data {fx}/data.h5 --val-data missing.h5", 2),
    # ------------------------------------------------------------------ oclearn direct
    ("oclearn", "direct -p nosuch", 2),
    ("oclearn", "direct -p lq --iters 0", 2),
    ("oclearn", "direct -p lq --batch 0", 2),
    ("oclearn", "direct -p lq --rtol 0", 2),
    ("oclearn", "direct -p lq --n-val 0", 2),
    ("oclearn", "direct -p lq --noise -1", 2),
    ("oclearn", "direct -p lq --noise nan", 2),
    ("oclearn", "direct -p lq --lr nan", 2),
    ("oclearn", "direct -p lq --method foo", 2),
    ("oclearn", "direct -p lq --method rk4 --step-size 0", 2),
    ("oclearn", "direct -p lq --loss foo", 2),
    ("oclearn", "direct -p lq --T inf", 2),
    ("oclearn", "direct -p lq --device foo", 2),
    ("oclearn", "direct -p lq --out null", 2),
    ("oclearn", "direct -p lq --out adir", 2),
    # ------------------------------------------------------------------ oclearn finetune / export
    ("oclearn", "finetune --policy missing.pt", 2),
    ("oclearn", "finetune --policy {fx}/text.h5", 2),
    ("oclearn", "finetune --policy {fx}/pol.pt --iters 0", 2),
    ("oclearn", "finetune --policy {fx}/pol.pt --lr -1", 2),
    ("oclearn", "finetune --policy {fx}/pol.pt --noise nan", 2),
    ("oclearn", "finetune --policy {fx}/pol.pt --out null", 2),
    ("oclearn", "finetune --policy {fx}/pol.pt --out adir", 2),
    ("oclearn", "export --policy missing.pt", 2),
    ("oclearn", "export --policy {fx}/pol.pt --format foo --out e.onnx", 2),
    ("oclearn", "export --policy {fx}/pol.pt --out missing/e.onnx", 2),
    ("oclearn", "export --policy {fx}/pol.pt --out null", 2),
    ("oclearn", "export --policy {fx}/pol.pt --out adir", 2),
    # ------------------------------------------------------------------ oclearn evaluate
    ("oclearn", "evaluate --data {fx}/data.h5 --noise nan", 2),
    ("oclearn", "evaluate --data {fx}/data.h5 --noise inf", 2),
    ("oclearn", "evaluate --data {fx}/data.h5 --noise -1", 2),
    ("oclearn", "evaluate --data {fx}/data.h5 --noise x", 2),
    ("oclearn", "evaluate --data {fx}/data.h5 --noise 0.1 --noise-rate 0", 2),
    ("oclearn", "evaluate --data {fx}/data.h5 --noise-rate -5", 2),
    ("oclearn", "evaluate --data {fx}/data.h5 --rtol 0", 2),
    ("oclearn", "evaluate --data {fx}/data.h5 --rtol nan", 2),
    ("oclearn", "evaluate --data {fx}/data.h5 --rtol -1", 2),
    ("oclearn", "evaluate --data {fx}/data.h5 --seed -1", 2),
    ("oclearn", "evaluate --data {fx}/data.h5 --baselines pid", 2),
    ("oclearn", "evaluate --data {fx}/data.h5 --baselines ''", 2),  # nothing to evaluate
    ("oclearn", "evaluate --data {fx}/data.h5 --out null", 2),
    ("oclearn", "evaluate --data {fx}/data.h5 --out {fx}/text.h5", 2),
    ("oclearn", "evaluate --data {fx}/data.h5 --out missing/rep", 2),
    ("oclearn", "evaluate --data missing.h5", 2),
    ("oclearn", "evaluate --data {fx}/text.h5", 2),
    ("oclearn", "evaluate", 2),
    ("oclearn", "evaluate --data {fx}/data.h5 --policy missing.pt", 2),
    ("oclearn", "evaluate --data {fx}/data.h5 --policy {fx}/pol.pt --label a --label b", 2),
    ("oclearn", "evaluate --data {fx}/data.h5 --problem nosuch", 2),
    ("oclearn", "evaluate --data {fx}/data.h5 --problem sat", 2),  # a policy / data of another problem
    ("oclearn", "evaluate --initial-states {fx}/x0.npy --problem lq", 2),
    ("oclearn", "evaluate --initial-states {fx}/x0_wrong.npy --reference-costs {fx}/J.npy --problem lq", 2),
    ("oclearn", "evaluate --initial-states {fx}/x0.npy --reference-costs {fx}/x0.npy --problem lq", 2),
    # ------------------------------------------------------------------ oclearn adaptive / demo
    ("oclearn", "adaptive -p nosuch --out ada", 2),
    ("oclearn", "adaptive -p lq --n 0 --grid 0,1,3 --jobs 1 --out ada", 2),
    ("oclearn", "adaptive -p lq --n 2 --grid 0,nan,3 --jobs 1 --out ada", 2),
    ("oclearn", "adaptive -p lq --n 2 --grid 0,2,1,3 --jobs 1 --out ada", 2),
    ("oclearn", "adaptive -p lq --n 2 --grid 0,1,3 --jobs 0 --out ada", 2),
    ("oclearn", "adaptive -p lq --n 2 --grid 0,1,3 --jobs 1 --epochs 0 --out ada", 2),
    ("oclearn", "adaptive -p lq --n 2 --grid 0,1,3 --jobs 1 --points 0 --out ada", 2),
    ("oclearn", "adaptive -p lq --n 2 --grid 0,1,3 --jobs 1 --polish-epochs -1 --out ada", 2),
    ("oclearn", "adaptive -p lq --n 2 --grid 0,1,3 --jobs 1 --finetune-iters 1 --finetune-loss foo --out ada", 2),
    ("oclearn", "adaptive -p lq --n 2 --grid 0,1,3 --jobs 1 --out {fx}/text.h5", 2),
    ("oclearn", "fit -p lq --out fitrun --n 0", 2),
    ("oclearn", "fit -p lq --out fitrun --finetune-iters -1", 2),
    ("oclearn", "fit -p lq --out fitrun --head bogus", 2),
    ("oclearn", "fit -p lq --out fitrun --gain-weight -1", 2),
    ("oclearn", "fit -p lq --out fitrun --gain-weight nan", 2),
    ("oclearn", "fit -p lq --out fitrun --finetune-lr 0", 2),
    ("oclearn", "fit -p lq --out fitrun --restarts -1", 2),
    ("oclearn", "adaptive -p lq --grid 0,1,2,3 --out adarun --reach-box -1", 2),
    ("oclearn", "fit -p lq --out fitrun --grid 0,nan,3", 2),
    ("oclearn", "fit -p lq --out fitrun --n-test 0", 2),
    ("oclearn", "fit -p nosuch --out fitrun", 2),
    ("oclearn", "fit -p lq --out {fx}/text.h5", 2),
    ("oclearn", "ppo -p lq --timesteps 0 --out m.zip", 2),
    ("oclearn", "ppo -p lq --envs 0 --out m.zip", 2),
    ("oclearn", "ppo -p lq --dt nan --out m.zip", 2),
    ("oclearn", "ppo -p lq --lr -1 --out m.zip", 2),
    ("oclearn", "ppo -p lq --eval-every -1 --out m.zip", 2),
    ("oclearn", "direct -p lq --chunk 0 --out d.pt", 2),
    ("oclearn", "ppo -p nosuch --out m.zip", 2),
    ("oclearn", "ppo -p lq --out adir", 2),
    ("oclearn", "demo --n-train 0", 2),
    ("oclearn", "demo --jobs 0", 2),
    ("oclearn", "demo --epochs -1", 2),
    ("oclearn", "demo --finetune-iters -1", 2),
    ("oclearn", "demo --out {fx}/text.h5", 2),
    # ------------------------------------------------------------------ the command line itself
    ("ocfactory", "nosuch", 2),
    ("ocfactory", "generate -p sat --n abc", 2),
    ("ocfactory", "solve --x0 1", 2),
    ("oclearn", "pretrain --data {fx}/data.h5 --no-such-option", 2),
    ("oclearn", "-q -v evaluate", 2),
]

def _command_name(app: str, args: str) -> str:
    words = [w for w in args.split() if not w.startswith("-")]
    name = words[0] if words else ""
    return "learn-demo" if (app, name) == ("oclearn", "demo") else name


def _params():
    for app, args, code in CASES:
        yield pytest.param(app, args, code, id=f"{app} {args}")


def _split(args: str, fx) -> list[str]:
    import shlex

    return shlex.split(args.replace("{fx}", str(fx)))


@pytest.mark.parametrize("app,args,code", list(_params()))
def test_bad_input_is_one_error_line_and_touches_nothing(app, args, code, fx, work):
    before = _snapshot(work, fx)
    r = CliRunner().invoke(APPS[app], _split(args, fx))
    out = r.output
    errors = [line for line in out.splitlines() if line.startswith("error:")]
    assert r.exit_code == code, out
    assert len(errors) == 1, out
    assert "Traceback" not in out, out
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert _snapshot(work, fx) == before, "files were created or modified"
    assert os.readlink(work / "null") == os.devnull


# ------------------------------------------------------------------------------ the wrapper itself
def _commands():
    for app_name, app in APPS.items():
        for name, cmd in typer.main.get_command(app).commands.items():
            yield app_name, name, cmd


def test_every_command_is_wrapped_and_in_the_sweep():
    swept = {(app, _command_name(app, args)) for app, args, _ in CASES}
    for app, name, cmd in _commands():
        assert getattr(cmd.callback, "cli_errors", False), f"{app} {name} is not wrapped by cli_errors"
        assert (app, "learn-demo" if (app, name) == ("oclearn", "demo") else name) in swept, f"{app} {name}"


@pytest.fixture
def probe(monkeypatch):
    """A throw-away command of the oclearn app that raises what the test asks for."""
    from cli import cli_errors

    state = {}

    @cli_errors
    def _probe():
        raise state["exc"]

    monkeypatch.setattr(learn_app, "registered_commands", list(learn_app.registered_commands))
    learn_app.command("probe")(_probe)
    return state


@pytest.mark.parametrize("exc,code,text", [
    (ValueError("bad value\nsecond line"), 2, "error: bad value"),
    (KeyError("x"), 2, "error: 'x'"),
    (OSError(28, "No space left on device"), 2, "error: [Errno 28] No space left on device"),
    (KeyboardInterrupt(), 130, "error: interrupted; rerun the same command to resume"),
    (KeyboardInterrupt("stopped after 3 epochs; rerun with --resume"), 130,
     "error: stopped after 3 epochs; rerun with --resume"),
    (ZeroDivisionError("division by zero"), 1,
     "error: internal error: ZeroDivisionError: division by zero (rerun with -v for the traceback)"),
])
def test_exceptions_map_to_one_line_and_exit_codes(probe, exc, code, text):
    from factory.common.progress import set_verbosity

    probe["exc"] = exc
    r = CliRunner().invoke(learn_app, ["probe"])
    set_verbosity(1)
    assert r.exit_code == code and r.output.strip() == text, r.output


def test_disk_full_and_refused_outputs_are_exit_2(probe, tmp_path):
    from factory.common.files import DiskFull, check_output

    probe["exc"] = DiskFull("x.h5", "12 rows are safe, rerun to resume")
    r = CliRunner().invoke(learn_app, ["probe"])
    assert r.exit_code == 2 and r.output.strip() == "error: disk full while writing x.h5; 12 rows are safe, rerun to resume"
    try:
        check_output(tmp_path, "checkpoint")
    except ValueError as e:
        probe["exc"] = e
    r = CliRunner().invoke(learn_app, ["probe"])
    assert r.exit_code == 2 and "is a directory" in r.output


def test_verbose_shows_the_traceback_of_internal_errors(probe):
    from factory.common.progress import set_verbosity

    probe["exc"] = ZeroDivisionError("division by zero")
    r = CliRunner().invoke(learn_app, ["-v", "probe"])
    set_verbosity(1)
    assert r.exit_code == 1 and "Traceback" in r.output and "ZeroDivisionError" in r.output


def test_version_and_verbosity_options():
    from factory import __version__
    from factory.common.progress import set_verbosity, verbosity

    for app_name, app in APPS.items():
        r = CliRunner().invoke(app, ["--version"])
        assert r.exit_code == 0 and r.output.strip() == f"{app_name} {__version__}"
    try:
        seen = {}
        for flag, level in (("-q", 0), ("--quiet", 0), ("-v", 2), ("--verbose", 2)):
            r = CliRunner().invoke(factory_app, [flag, "demo", "--count", "0"])  # refused before work
            seen[flag] = verbosity()
            assert r.exit_code == 2 and seen[flag] == level
    finally:
        set_verbosity(1)


def test_quiet_silences_progress(monkeypatch, capsys):
    from factory.common.progress import Progress, set_verbosity

    try:
        CliRunner().invoke(learn_app, ["-q", "evaluate"])
        with Progress("x", total=2, tty=False, interval=0) as bar:
            bar.update(2)
        assert capsys.readouterr().err == ""
    finally:
        set_verbosity(1)
