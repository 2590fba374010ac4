"""The command line's conventions and its reference pages: docs/cli.md and docs/options.md are
what docs/generate.py writes from the declarations today; every option comes from a declaration
(no literal default in the CLI), has help with its unit and default, one spelling per concept
(old spellings accepted with a warning); every command's help has an example."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest
import typer
from typer.testing import CliRunner

from cli import command_of, factory_app, learn_app

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
APPS = {"ocfactory": factory_app, "oclearn": learn_app}


def _commands():
    for prog, app in APPS.items():
        for name, cmd in typer.main.get_command(app).commands.items():
            yield prog, name, cmd


def test_reference_pages_are_up_to_date(tmp_path):
    r = subprocess.run([sys.executable, os.path.join(ROOT, "docs", "generate.py"), "--out", str(tmp_path)],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    for name in ("cli.md", "options.md"):
        with open(os.path.join(ROOT, "docs", name), encoding="utf-8") as fh:
            committed = fh.read()
        assert (tmp_path / name).read_text(encoding="utf-8") == committed, \
            f"docs/{name} is out of date: run python docs/generate.py"


@pytest.mark.parametrize("prog,name,cmd", list(_commands()), ids=lambda v: v if isinstance(v, str) else "")
def test_every_option_comes_from_a_declaration(prog, name, cmd):
    command = command_of(cmd.callback)
    assert command is not None, f"{prog} {name}: options not generated (cli.takes)"
    generated = {o.param for o in command.options}
    for p in cmd.params:
        if p.name in ("help", "config"):  # --config FILE.toml: every command's, the file of option values
            continue
        assert p.name in generated or "__old" in p.name, f"{prog} {name}: {p.name} is not declared"
        assert p.required or p.default is None, f"{prog} {name}: {p.name} holds a literal default {p.default!r}"
    for o in command.options:
        s = o.field.setting
        assert s.help and o.help().startswith(s.help), o.name
        assert (f" [{s.unit}]" in o.help()) == bool(s.unit), o.name
    assert "Example:" in (cmd.help or "") and f"  {prog} " in cmd.help, f"{prog} {name}: no example in its help"


def test_one_spelling_per_concept():
    """The output, the workers and the problem have the same names and short flags everywhere."""
    for prog, name, cmd in _commands():
        opts = {o: p for p in cmd.params for o in p.opts}
        for long, short in (("--out", "-o"), ("--jobs", "-j"), ("--problem", "-p")):
            if long in opts:
                assert short in opts and opts[short] is opts[long], f"{prog} {name}: {long} without {short}"
        for old in ("--t0", "--count", "--eval-every", "--output", "--workers"):
            assert old not in opts or getattr(opts[old], "hidden", False), f"{prog} {name}: {old} shown"


def test_help_shows_units():
    r = CliRunner().invoke(factory_app, ["solve", "--help"])
    assert r.exit_code == 0 and "final time [s]" in r.output and "start time t0: solve on [t0, T] [s]" in r.output
    r = CliRunner().invoke(learn_app, ["evaluate", "--help"])
    assert "[Hz] (default: 50)" in " ".join(r.output.split())


@pytest.mark.parametrize("app,args,old,new", [
    ("ocfactory", ["demo", "--count", "0"], "--count", "--n"),
    ("ocfactory", ["solve", "-p", "sat", "--x0", "0,0,0,0,0,0", "--t0", "30"], "--t0", "--start-time"),
    ("oclearn", ["ppo", "-p", "lq", "--eval-every", "-1", "--out", "m.zip"], "--eval-every", "--val-every"),
])
def test_old_spellings_still_work_with_a_warning(app, args, old, new, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(APPS[app], args)
    lines = r.output.splitlines()
    assert r.exit_code == 2, r.output
    assert lines[0] == f"warning: {old} is deprecated, use {new}", r.output
    assert [line for line in lines if line.startswith("error:")] == lines[1:] and len(lines) == 2, r.output
    assert list(tmp_path.iterdir()) == []


def test_new_spelling_wins_over_the_old_one(monkeypatch):
    import factory.run.demo as demo

    seen = {}
    monkeypatch.setattr(demo, "run_demo", lambda n, seed, echo: seen.update(n=n, seed=seed))
    r = CliRunner().invoke(factory_app, ["demo", "--count", "5", "--n", "2", "--seed", "1"])
    assert r.exit_code == 0 and seen == {"n": 2, "seed": 1}, r.output
