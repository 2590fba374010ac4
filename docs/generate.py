"""Write the reference pages docs/cli.md and docs/options.md from the settings declarations.

Run from the repository root as ``python docs/generate.py`` (``--out DIR`` writes the two files
into DIR instead of docs/).  Every command of ``ocfactory`` and ``oclearn`` with every option
(name, type, default, unit, help) comes from the declarations the command line is built from
(:func:`factory.common.settings.setting`, ``cli.takes``), and every settings dataclass of the
library as a table; tests/test_cli_reference.py checks that the committed pages are up to date.
"""
from __future__ import annotations

import argparse
import os
import sys
import typing

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import typer  # noqa: E402

import cli  # noqa: E402
from factory.common.settings import REQUIRED, declared, default_text, type_text  # noqa: E402

#: The settings dataclasses of the library, as ``module:Name``, in the order of the page.
DATACLASSES = (
    "factory.solver.options:SolverOptions", "factory.solver.options:GenerateOptions",
    "learner.training.config:NetConfig", "learner.training.config:SLConfig", "learner.training.config:DOConfig",
    "learner.training.config:FinetuneConfig", "learner.evaluation.closed_loop:EvalConfig",
    "learner.workflows.adaptive:AdaptiveConfig", "learner.workflows.fit:FitConfig",
    "learner.workflows.mining:MineConfig", "learner.workflows.pipeline:DemoConfig",
    "learner.rl.ppo:PPOConfig", "learner.rl.env:EnvConfig",
)
APPS = (("ocfactory", cli.factory_app), ("oclearn", cli.learn_app))
HEADER = "<!-- written by docs/generate.py from the settings declarations: do not edit -->\n"


def cell(text: str) -> str:
    """Text for a markdown table cell (pipes escaped)."""
    return str(text).replace("|", "\\|")


def cli_type(o: cli.Option) -> str:
    """The option's value as typed: flag, int, float, text, a choice, a list."""
    d = o.field
    if o.annotation is bool:
        return "flag"
    if d.setting.choices is not None:
        return "|".join(map(str, d.setting.choices))
    if o.parse is not None:
        return "comma-separated " + ("numbers" if o.parse is cli._parse_floats else "words")
    if o.annotation == typing.List[str]:
        return "text, repeatable" if not d.setting.argument else "text ..."
    return {int: "int", float: "float"}.get(o.annotation, "text")


def option_row(o: cli.Option) -> str:
    """One option of a command as a table row."""
    names = ", ".join(f"`{n}`" for n in o.decls[0].split("/") + list(o.decls[1:])) if not o.field.setting.argument \
        else f"`{o.name}` (argument)"
    if o.old:
        names += " (old: " + ", ".join(f"`{x}`" for x in o.old) + ")"
    default = "required" if o.field.default is REQUIRED else default_text(o.field)
    kind = cli_type(o) + (f" in {o.field.setting.bounds}" if o.field.setting.bounds else "")
    return f"| {names} | {cell(kind)} | {cell(default)} | {cell(o.field.setting.unit or '')} | " \
           f"{cell(o.field.setting.help)} |"


def command_section(prog: str, name: str, cmd) -> list[str]:
    """A command's heading, description, example and option table."""
    doc = (cmd.help or "").replace("\b\n", "")
    text, _, example = doc.partition("Example:")
    lines = [f"### {prog} {name}", "", " ".join(text.split()), ""]
    if example.strip():
        lines += ["```", *(line.strip() for line in example.strip().splitlines()), "```", ""]
    lines += ["| option | type | default | unit | help |", "|---|---|---|---|---|"]
    command = cli.command_of(cmd.callback)
    options = command.options if command is not None else []
    if command is not None and command.missing:
        extras = ", ".join(sorted(set(command.missing.values())))
        raise SystemExit(f"{prog} {name}: install the {extras} extra to document its options")
    lines += [option_row(o) for o in options]
    return lines + [""]


def cli_page() -> str:
    """docs/cli.md."""
    lines = [HEADER, "# Command-line reference", "",
             "Every option of `ocfactory` and `oclearn`, generated from the settings declarations "
             "(see [options.md](options.md) for the dataclasses behind them). An option left out takes "
             "the default shown: the dataclass's, or for the learner's training settings the problem's "
             "own where it declares one (`Problem.defaults`). Old spellings are still accepted with a "
             "warning on stderr.", "",
             "Global options go before the command: `--version`, `-q/--quiet` (errors only), "
             "`-v/--verbose` (tracebacks of internal errors too). Bad input is one line `error: ...` "
             "on stderr and exit code 2; Ctrl-C exits 130; an internal error exits 1.", "",
             "Every command with options also takes `--config FILE.toml`: " + cli.CONFIG_HELP + ". A command "
             "that writes an output `OUT` records the options it ran with beside it, in `OUT`'s stem + "
             "`.config.toml` (a folder: `OUT/config.toml`), which `--config` reads back "
             "(`factory/common/configfile.py`).", ""]
    for prog, app in APPS:
        lines += [f"## {prog}", ""]
        for name, cmd in typer.main.get_command(app).commands.items():
            lines += command_section(prog, name, cmd)
    return "\n".join(lines).rstrip() + "\n"


def options_page() -> str:
    """docs/options.md."""
    import importlib

    lines = [HEADER, "# Settings dataclasses", "",
             "Every field of every settings dataclass, as declared (`factory.common.settings.setting`). "
             "Bounds are intervals (`(0, inf)`: > 0); `validate()` refuses a value outside them, a "
             "non-finite number, a non-integer where an integer is due and an unknown choice with one "
             "line naming the field.", ""]
    for ref in DATACLASSES:
        module, name = ref.split(":")
        cls = getattr(importlib.import_module(module), name)
        summary = (cls.__doc__ or "").strip().split("\n\n")[0]
        lines += [f"## {name}", "", f"`{module}.{name}`: " + " ".join(summary.split()), ""]
        section = getattr(cls, "problem_section", None)
        if section:
            lines += [f"A problem may declare its own defaults of these fields: `Problem.defaults(\"{section}\")`.", ""]
        lines += ["| field | type | default | bounds | unit | help |", "|---|---|---|---|---|---|"]
        for d in declared(cls):
            s = d.setting
            lines.append(f"| `{d.name}` | {cell(type_text(d))} | {cell(default_text(d))} | "
                         f"{cell(s.bounds or '')} | {cell(s.unit or '')} | {cell(s.help)} |")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.dirname(os.path.abspath(__file__)), help="folder of the pages [docs/]")
    args = ap.parse_args(argv)
    for fname, text in (("cli.md", cli_page()), ("options.md", options_page())):
        with open(os.path.join(args.out, fname), "w", encoding="utf-8") as fh:
            fh.write(text)


if __name__ == "__main__":
    main()
