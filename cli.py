"""Command-line entry points: ``ocfactory`` (open-loop solutions, datasets) and ``oclearn``.

Global options go before the command name (``ocfactory -q generate ...``): ``--version``,
``-q/--quiet`` (errors only) and ``-v/--verbose`` (tracebacks of internal errors too); they set
:func:`factory.common.progress.set_verbosity`, which every command's progress reporter obeys.

Every command is wrapped by :func:`cli_errors`: bad input (ValueError, OSError, KeyError, a
refused output path, a full disk) is one line ``error: ...`` on stderr and exit code 2, Ctrl-C
says how to resume and exits 130, anything else is one line ``error: internal error: ...`` and
exit code 1 (the traceback only with ``-v``); never a traceback otherwise. Usage errors of the
command line itself (an unknown option, ``--n abc``) are one ``error:`` line and exit code 2 too.

Every option is generated from a settings declaration (:func:`factory.common.settings.setting`)
by :func:`takes`: its name, type, help, unit and default come from the one field of a library
dataclass (``SolverOptions``, ``SLConfig``, ...) or of a command's own dataclass here
(``ProblemArgs``, ``GenerateArgs``, ...).  Every option is None (not given) unless typed: the
dataclass's default applies, or the problem's own (``Problem.defaults``); the help shows the
dataclass's.  One concept, one spelling: ``--out/-o``, ``--jobs/-j``, ``--problem/-p``,
``--seed``, ``--start-time``, ``--n``, ``--val-every`` on every command that has it; old
spellings (``--t0``, ``--count``, ``--eval-every``) still work, with a warning on stderr.
docs/cli.md lists every command and option (``python docs/generate.py``).
"""
from __future__ import annotations

import functools
import importlib
import inspect
import os
import sys
import traceback
import types
import typing
from dataclasses import dataclass
from typing import Any, Callable, List, NoReturn, Optional, Sequence

import typer
from typer.core import TyperGroup

import factory
from factory.common.files import DiskFull, OutputError
from factory.common.progress import set_verbosity, verbosity
from factory.common.settings import REQUIRED, Declared, check, declared, default_text, setting
from factory.solver.options import GenerateOptions, SolverOptions

INTERRUPTED = "interrupted; rerun the same command to resume"
# click's base of usage errors, as typer raises them (recent typer versions vendor click)
_ClickException = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")


class _OneLineErrors(TyperGroup):
    """Usage errors of the command line as one ``error: ...`` line on stderr (exit code 2)."""

    def main(self, args: Optional[Sequence[str]] = None, prog_name: Optional[str] = None,
             complete_var: Optional[str] = None, standalone_mode: bool = True, **extra: Any) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            code = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except _ClickException as e:
            ctx = getattr(e, "ctx", None)
            if type(e).__name__ == "NoArgsIsHelpError":  # the bare command: its help (rich prints it itself)
                if e.format_message().strip():
                    typer.echo(e.format_message())
                sys.exit(0)
            hint = f" (see {ctx.command_path} --help)" if ctx is not None else ""
            typer.echo(f"error: {e.format_message().strip()}{hint}", err=True)
            sys.exit(e.exit_code)
        except typer.Abort:
            typer.echo(f"error: {INTERRUPTED}", err=True)
            sys.exit(130)
        sys.exit(code if isinstance(code, int) else 0)


# rich markup off: it would swallow the units of the help texts ("[s]")
factory_app = typer.Typer(add_completion=False, no_args_is_help=True, cls=_OneLineErrors, rich_markup_mode=None,
                          help="ocfactory: solve open-loop optimal control problems and build HDF5 datasets.\n\n"
                               "\b\nExample:\n  ocfactory generate -p sat --n 100 --jobs 2 --out sat.h5\n\n"
                               "Every option: docs/cli.md.")
learn_app = typer.Typer(add_completion=False, no_args_is_help=True, cls=_OneLineErrors, rich_markup_mode=None,
                        help="oclearn: train, fine-tune and evaluate neural feedback controllers.\n\n"
                             "\b\nExample:\n  oclearn pretrain --data sat.h5 --out pre.pt\n\n"
                             "Every option: docs/cli.md.")


def _version_option(prog: str):
    def show(value: bool) -> None:
        if value:
            typer.echo(f"{prog} {factory.__version__}")
            raise typer.Exit()

    return typer.Option(False, "--version", callback=show, is_eager=True, help="print the version and exit")


_QUIET = typer.Option(False, "--quiet", "-q", help="errors only: no progress or summaries (before the command)")
_VERBOSE = typer.Option(False, "--verbose", "-v", help="more output, tracebacks of internal errors (before the command)")


def _set_verbosity(quiet: bool, verbose: bool) -> None:
    if quiet and verbose:
        raise typer.BadParameter("--quiet and --verbose exclude each other")
    set_verbosity(0 if quiet else 2 if verbose else 1)


@factory_app.callback()
def _factory_main(version: bool = _version_option("ocfactory"), quiet: bool = _QUIET, verbose: bool = _VERBOSE):
    """ocfactory: solve open-loop optimal control problems and build HDF5 datasets."""
    _set_verbosity(quiet, verbose)


@learn_app.callback()
def _learn_main(version: bool = _version_option("oclearn"), quiet: bool = _QUIET, verbose: bool = _VERBOSE):
    """oclearn: train, fine-tune and evaluate neural feedback controllers."""
    _set_verbosity(quiet, verbose)


def fail(msg: str, code: int = 2) -> NoReturn:
    """Print ``error: msg`` on stderr and exit with ``code``."""
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code)


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def cli_errors(fn):
    """Decorator of every command: exceptions -> one line on stderr and an exit code.

    ValueError (a refused output path included), OSError (a full disk included) and KeyError:
    exit code 2. KeyboardInterrupt: how to resume (the exception's own message if it carries
    one), exit code 130. Anything else: ``error: internal error: <Type>: <msg>``, exit code 1,
    with the traceback above it only at verbosity 2 (``-v``).
    """

    @functools.wraps(fn)
    def wrapper(*a, **kw):
        try:
            return fn(*a, **kw)
        except (typer.Exit, typer.Abort, _ClickException, SystemExit):
            raise
        except KeyboardInterrupt as e:
            fail(str(e).strip() or INTERRUPTED, 130)
        except (DiskFull, OutputError, ValueError, OSError, KeyError) as e:
            fail(_first_line(e))
        except Exception as e:  # noqa: BLE001 - the last line of defence: no traceback for users
            if verbosity() >= 2:
                traceback.print_exc()
            fail(f"internal error: {type(e).__name__}: {_first_line(e)} (rerun with -v for the traceback)", 1)

    wrapper.cli_errors = True  # marks a wrapped command (tests check that every command is)
    return wrapper


def parse_floats(text: str, what: str) -> list[float]:
    """Comma- (or semicolon-) separated numbers; ValueError naming ``what`` otherwise."""
    try:
        return [float(v) for v in text.replace(";", ",").split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{what} must be comma-separated numbers, got {text!r}") from None


def _command_line(prog: str, command: str) -> str:
    """The command as typed (global options before it kept), for reports."""
    argv = sys.argv[1:]
    return " ".join([prog, *argv]) if command in argv else f"{prog} {command}"


def make_problem(target: "ProblemArgs"):
    """The problem named on the command line (an alias, ``module:Class`` or an entry point)."""
    from factory.problems import get_problem

    return get_problem(target.problem, domain=target.domain, T=target.T)


# --------------------------------------------------------------------------- options from declarations
# Every option of a command is generated from a settings declaration
# (factory.common.settings.setting): its name, type, help, unit and default.  An option is None
# (not given) unless typed, so that the dataclass's default, or the problem's own
# (Problem.defaults), applies; the help shows the dataclass's default.
@dataclass(frozen=True)
class Group:
    """The options a command takes from one settings dataclass.

    cls: the dataclass, or ``"module:Name"`` (imported when the command is first built, so that
    ``ocfactory`` never imports the learner).  only: the fields offered (None: every field that
    has a command-line form).  prefix: option names ``--PREFIX-NAME`` (no short flags).  build:
    hand the command an instance (the given values over the declared defaults, checked) instead
    of the dict of the given values.  extra: the optional dependency that ``cls`` needs; without
    it the command has none of these options and refuses to run, naming the extra.
    """

    cls: Any
    only: tuple[str, ...] | None = None
    prefix: str = ""
    build: bool = False
    extra: str | None = None

    def resolve(self) -> type | None:
        """The dataclass (None: its optional dependency is missing)."""
        if not isinstance(self.cls, str):
            return self.cls
        module, name = self.cls.split(":")
        try:
            return getattr(importlib.import_module(module), name)
        except ImportError:
            if self.extra is None:
                raise
            return None


def given(cls: Any, *only: str, prefix: str = "", extra: str | None = None) -> Group:
    """The options of ``only`` (all: none named) fields of ``cls``, handed over as a dict of the given ones."""
    return Group(cls, only or None, prefix, build=False, extra=extra)


def built(cls: Any) -> Group:
    """The options of every field of ``cls``, handed over as a checked instance."""
    return Group(cls, None, build=True)


@dataclass(frozen=True)
class Option:
    """One generated command-line option (or argument): where its value goes and how it is spelled."""

    group: str  # the command's keyword that receives the value
    field: Declared
    param: str  # the Python parameter name
    decls: tuple[str, ...]  # the long name first, then the short flag
    old: tuple[str, ...]  # deprecated spellings
    annotation: Any
    parse: Callable[[Any], Any] | None = None

    @property
    def name(self) -> str:
        """The option as typed (``--max-iter``), or the argument's name in capitals."""
        return self.param.upper() if self.field.setting.argument else self.decls[0].split("/")[0]

    def help(self) -> str:
        """The help line: the declaration's help, its unit and its default."""
        s = self.field.setting
        text = s.help + (f" [{s.unit}]" if s.unit else "")
        if self.field.default is REQUIRED:
            return text if s.argument else f"{text} (required)"
        return f"{text} (default: {default_text(self.field)})"

    def parameter(self) -> inspect.Parameter:
        """The signature's parameter (a typer Option or Argument with its help)."""
        # a required option may come from --config: the command checks it (Command.__call__)
        required = self.field.default is REQUIRED and self.field.setting.argument
        kind = typer.Argument if self.field.setting.argument else typer.Option
        decls = () if self.field.setting.argument else self.decls
        info = kind(... if required else None, *decls, help=self.help(), show_default=False, metavar=_metavar(self))
        return inspect.Parameter(self.param, inspect.Parameter.KEYWORD_ONLY, default=info,
                                 annotation=self.annotation if required else Optional[self.annotation])

    def deprecated(self) -> list[inspect.Parameter]:
        """Hidden parameters of the old spellings."""
        return [inspect.Parameter(f"{self.param}__old{i}", inspect.Parameter.KEYWORD_ONLY,
                                  default=typer.Option(None, o, hidden=True), annotation=Optional[self.annotation])
                for i, o in enumerate(self.old)]


def _metavar(o: Option) -> str | None:
    d = o.field
    if d.setting.choices is not None:
        return "|".join(map(str, d.setting.choices))
    if o.parse is not None:
        return "X,Y,..." if o.parse is _parse_floats else "A,B,..."
    if o.field.setting.argument:
        return o.param.upper()
    return {bool: None, int: "INT", float: "FLOAT"}.get(d.base, "TEXT")


def _parse_floats(text: str, name: str) -> tuple[float, ...]:
    return tuple(parse_floats(text, name))


def _parse_words(text: str, name: str) -> tuple[str, ...]:
    return tuple(w.strip() for w in text.split(",") if w.strip())


def _cli_form(d: Declared) -> tuple[Any, Callable | None]:
    """The annotation typer reads for ``d`` and the parser of its text (None: typer converts)."""
    if d.kind is not None:
        return d.base, None
    if d.base is Any:
        return str, None
    members = typing.get_args(d.base) if typing.get_origin(d.base) in (typing.Union, types.UnionType) else (d.base,)
    for tp in members:
        args = typing.get_args(tp)
        if typing.get_origin(tp) is list and args == (str,):
            return List[str], None
        if typing.get_origin(tp) is tuple and args in ((float, ...), (str, ...)):
            return str, _parse_floats if args[0] is float else _parse_words
    raise TypeError(f"setting {d.name} ({d.type}) has no command-line form")


def _options(key: str, group: Group, cls: type) -> list[Option]:
    """The options of one group, in declaration order."""
    names = {d.name: d for d in declared(cls)}
    wanted = group.only if group.only is not None else [n for n, d in names.items() if _has_cli_form(d)]
    out = []
    for name in wanted:
        d = names[name]
        base = (d.setting.cli or "--" + d.name.replace("_", "-"))[2:]
        long = f"--{group.prefix}-{base}" if group.prefix else "--" + base
        old = tuple(f"--{group.prefix}-{o[2:]}" if group.prefix else o for o in d.setting.old)
        short = () if group.prefix or not d.setting.short else (d.setting.short,)
        annotation, parse = _cli_form(d)
        flag = f"{long}/--no-{long[2:]}" if annotation is bool else long
        out.append(Option(key, d, long[2:].replace("-", "_"), (flag, *short), old, annotation, parse))
    return out


def _has_cli_form(d: Declared) -> bool:
    try:
        _cli_form(d)
    except TypeError:
        return False
    return True


class Command:
    """A command function whose options come from settings declarations (see :func:`takes`).

    Typer reads ``__signature__``; it is built when the app is first run (so that each app
    imports only the dataclasses of its own commands).  Calling it with the parsed values calls
    the function with one argument per group: an instance or a dict of the given values.
    """

    def __init__(self, fn: Callable, groups: dict[str, Group]):
        functools.update_wrapper(self, fn)
        self.__annotations__ = {}  # typer takes the types from the signature
        self.groups = groups
        self._options: list[Option] | None = None
        self.missing: dict[str, str] = {}  # group -> its missing extra

    @property
    def options(self) -> list[Option]:
        """Every generated option of the command (resolved once)."""
        if self._options is None:
            opts = []
            for key, group in self.groups.items():
                cls = group.resolve()
                if cls is None:
                    self.missing[key] = group.extra
                    continue
                opts += _options(key, group, cls)
            dup = {o.param for o in opts if [p.param for p in opts].count(o.param) > 1}
            if dup:
                raise TypeError(f"{self.__name__}: options declared twice: {', '.join(sorted(dup))}")
            self._options = opts
        return self._options

    @property
    def __signature__(self) -> inspect.Signature:
        params = [o.parameter() for o in self.options]
        config = inspect.Parameter("config", inspect.Parameter.KEYWORD_ONLY, annotation=Optional[str],
                                   default=typer.Option(None, "--config", metavar="FILE.toml", help=CONFIG_HELP))
        return inspect.Signature(params + [config] + [p for o in self.options for p in o.deprecated()])

    def __call__(self, **values: Any) -> Any:
        if self.missing:
            extra = next(iter(self.missing.values()))
            raise ValueError(f"{self.__name__} needs the {extra} extra: pip install -e .[{extra}]")
        config = values.pop("config", None)
        values = _with_config(self, self.options, _take_deprecated(self.options, values), config)
        args = {}
        for key, group in self.groups.items():
            got = {o.field.name: _value(o, values[o.param]) for o in self.options
                   if o.group == key and values[o.param] not in (None, [], ())}
            cls = group.resolve()
            args[key] = check(cls(**got), f"{group.prefix} " if group.prefix else "") if group.build else got
        result = self.__wrapped__(**args)
        _record_options(self, self.options, values, args)
        return result


CONFIG_HELP = ("TOML file of option values: keys are option names, a [COMMAND] table applies to this command "
               "only; the command line overrides it")


def _command_names(command: Callable) -> tuple[str, str]:
    """(app, command) of a running command, as typed (typer names a command after its function)."""
    return os.path.basename(sys.argv[0]) or "ocfactory/oclearn", command.__name__.replace("_", "-")


def _with_config(command: Callable, options: list[Option], values: dict[str, Any], path: str | None) -> dict[str, Any]:
    """The values with the options not typed on the command line taken from the --config file;
    ValueError for a required option given nowhere."""
    values = dict(values)
    if path is not None:
        from factory.common.configfile import read_config

        given = read_config(path, _command_names(command)[1], [o.param for o in options])
        for o in options:
            if values[o.param] in (None, [], ()) and o.param in given:
                values[o.param] = _from_file(o, given[o.param])
    missing = [o.name for o in options if o.field.default is REQUIRED and values[o.param] in (None, [], ())]
    if missing:
        raise ValueError(f"missing option {missing[0]} (give it on the command line or in a --config file)")
    return values


def _from_file(o: Option, v: Any) -> Any:
    """A TOML value in the form the command line gives it."""
    if o.parse is not None and isinstance(v, list):
        return ",".join(map(str, v))
    if typing.get_origin(o.annotation) is list and not isinstance(v, list):
        return [v]
    return v


def _record_options(command: Callable, options: list[Option], values: dict[str, Any], args: dict[str, Any]) -> None:
    """The options a run used, beside its output (``OUT`` stem + .config.toml, or OUT/config.toml)."""
    out = next((getattr(a, "out", None) if not isinstance(a, dict) else a.get("out") for a in args.values()
                if (getattr(a, "out", None) if not isinstance(a, dict) else a.get("out"))), None)
    if out is None or not os.path.exists(out):
        return
    from factory.common.configfile import write_config

    used = {o.param: _value(o, values[o.param]) for o in options if values[o.param] not in (None, [], ())}
    write_config(out, *_command_names(command), used)


def _value(o: Option, raw: Any) -> Any:
    return o.parse(raw, o.name) if o.parse is not None else raw


def _take_deprecated(options: list[Option], values: dict[str, Any]) -> dict[str, Any]:
    """The values with those given under an old spelling moved to the new one (a warning on stderr)."""
    values = dict(values)
    for o in options:
        for i, old in enumerate(o.old):
            v = values.pop(f"{o.param}__old{i}", None)
            if v is None:
                continue
            typer.echo(f"warning: {old} is deprecated, use {o.name}", err=True)
            if values[o.param] is None:
                values[o.param] = v
    return values


def takes(**groups: "Group | type") -> Callable[[Callable], Command]:
    """Decorator of a command: its options from settings dataclasses, one keyword per group.

    ``@takes(run=SolveArgs, solver=given(SolverOptions, "N", "tol"))`` gives the command
    ``def solve(run: SolveArgs, solver: dict)``: a bare dataclass is built (:func:`built`), a
    :func:`given` group arrives as the dict of the options typed.
    """
    groups = {k: built(g) if isinstance(g, type) else g for k, g in groups.items()}
    return lambda fn: Command(fn, groups)


def command_of(callback: Callable) -> Command | None:
    """The :class:`Command` behind a registered command's callback (None: a plain function)."""
    while not isinstance(callback, Command):
        callback = getattr(callback, "__wrapped__", None)
        if callback is None:
            return None
    return callback


# --------------------------------------------------------------------------- the commands' own settings
# Settings of the commands that belong to no library dataclass (the problem, the files), declared
# as the library's are; shared ones once, in a base class.
PROBLEM_HELP = "sat|satellite|quad|quadrotor|lq, module:Class or an entry point"


@dataclass(kw_only=True)
class ProblemArgs:
    """The problem of a command."""

    problem: str = setting(short="-p", help=f"the problem: {PROBLEM_HELP}")
    domain: str | None = setting(None, none="the problem's", help="problem domain (quadrotor: large|small)")
    T: float | None = setting(None, bounds="(0, inf)", unit="s", none="the problem's", help="final time")


@dataclass(kw_only=True)
class StartTime:
    """The start time of the open-loop problems."""

    start_time: float = setting(0.0, unit="s", old=("--t0",), help="start time t0: solve on [t0, T]")


@dataclass(kw_only=True)
class FactoryDemoArgs:
    """``ocfactory demo``."""

    n: int = setting(3, bounds="[1, inf)", old=("--count",), help="states per setting")
    seed: int = setting(0, bounds="[0, inf)", help="seed of the sampled states")


@dataclass(kw_only=True)
class SolveArgs(StartTime):
    """``ocfactory solve``."""

    x0: tuple[float, ...] = setting(help="initial state, comma-separated (n numbers)")
    plot: str | None = setting(None, none="no plot", help="write a PNG of states and controls to this file")


@dataclass(kw_only=True)
class GenerateArgs(StartTime):
    """``ocfactory generate``."""

    out: str | None = setting(None, short="-o", none="datasets/<problem>[_<domain>]_T<T>.h5",
                              help="HDF5 file to write (resumed if it exists)")
    n: int | None = setting(None, bounds="[1, inf)", none="all the --initial-states",
                            help="trajectories, sampled uniformly from the domain (with --initial-states: "
                                 "the first n)")
    seed: int = setting(0, bounds="[0, inf)", help="seed of the sampled initial states")
    initial_states: str | None = setting(None, none="sampled", help="solve these states: .npy, .csv or an HDF5 "
                                                                    "file's x0")
    guess_policy: str | None = setting(None, none="cold solves",
                                       help="solve each state from this policy's closed loop (an oclearn "
                                            "checkpoint for the same problem; needs torch)")


@dataclass(kw_only=True)
class InfoArgs:
    """``ocfactory info``."""

    file: str = setting(argument=True, help="an ocfactory HDF5 trajectory file")
    as_json: bool = setting(False, cli="--json", help="machine-readable summary")
    check: bool = setting(False, help="read every dataset fully: 'ok', or exit 2 naming the corrupt dataset")


@dataclass(kw_only=True)
class MergeArgs:
    """``ocfactory merge``."""

    files: list[str] = setting(argument=True, help="input files (same problem and settings)")
    out: str = setting(short="-o", help="merged file (a new path or a regular file)")
    overwrite: bool = setting(False, help="replace OUT if it exists")


# --------------------------------------------------------------------------- ocfactory demo / solve
#: The solver's options offered by ``solve`` and ``generate``.
SOLVER_FIELDS = ("N", "degree", "scheme", "tol", "max_iter", "marching", "restarts", "defect_tol", "refine", "mesh",
                 "converge", "cost_tol", "rescue",
                 "constraint_tol")


def _interrupted(e: KeyboardInterrupt, resume: str) -> NoReturn:
    """Ctrl-C / SIGTERM: the interruption with how to resume (``cli_errors`` prints it, exit 130)."""
    raise KeyboardInterrupt(f"{str(e).strip() or 'interrupted'}; {resume}") from None


@factory_app.command()
@cli_errors
@takes(run=FactoryDemoArgs)
def demo(run: FactoryDemoArgs):
    """The main job on a small embedded default: solve a few states of each paper setting.

    \b
    Example:
      ocfactory demo --n 3
    """
    from factory.run.demo import run_demo

    try:
        run_demo(run.n, run.seed, echo=typer.echo)
    except KeyboardInterrupt as e:
        _interrupted(e, "rerun the command to start again")


@factory_app.command()
@cli_errors
@takes(target=ProblemArgs, run=SolveArgs, solver=given(SolverOptions, *SOLVER_FIELDS, "verify_open_loop"))
def solve(target: ProblemArgs, run: SolveArgs, solver: dict):
    """Solve one open-loop problem and print its cost, status and time.

    \b
    Example:
      ocfactory solve -p sat --x0 0.5,-0.3,0.2,0.1,0,-0.1 --plot sat.png
    """
    from factory import solve as _solve
    from factory.common.files import check_output
    from factory.solver import messages

    opts = SolverOptions(**solver).validate()
    if run.plot:
        check_output(run.plot, "plot")
    prob = make_problem(target)
    try:
        sol = _solve(prob, list(run.x0), t0=run.start_time, options=opts)
    except KeyboardInterrupt as e:
        _interrupted(e, "nothing was written")
    typer.echo(f"problem {prob.name} {prob.params_json()}")
    typer.echo(f"status {sol.status}  J {sol.J:.10g}  ipopt {sol.ipopt_status}  iterations {sol.iterations}  "
               f"method {sol.method}  intervals {sol.intervals}  defect {sol.defect:.2e}  "
               + (f"open-loop defect {sol.open_loop_defect:.2e}  " if opts.verify_open_loop else "")
               + (f"constraint max {sol.violation:.2e}  " if prob.n_g else "")
               + f"time {sol.solve_time:.3f} s")
    noise = messages.summary(messages.take())
    if noise:
        typer.echo(noise, err=True)
    if run.plot:
        from factory.solver.plotting import plot_solution

        plot_solution(sol, run.plot)
        typer.echo(f"plot written to {run.plot}")
    if not sol.success:
        raise typer.Exit(1)


# --------------------------------------------------------------------------- ocfactory generate/info/merge
@factory_app.command()
@cli_errors
@takes(target=ProblemArgs, run=GenerateArgs, solver=given(SolverOptions, *SOLVER_FIELDS), gen=given(GenerateOptions))
def generate(target: ProblemArgs, run: GenerateArgs, solver: dict, gen: dict):
    """Solve many open-loop problems in parallel into a resumable HDF5 file (see datasets/README.md).

    \b
    Example:
      ocfactory generate -p quad --domain small --n 1000 --jobs 4 --out quad_small.h5
    """
    from factory.run.generate import ClusterLost, generate as _generate
    from factory.storage.statefiles import read_states

    # every option is validated before any file is read or written
    opts = SolverOptions(**solver).validate()
    settings = GenerateOptions(**gen).validate()
    if "guess_guard" in gen and not run.guess_policy:
        raise ValueError("--guess-guard needs --guess-policy")
    if run.initial_states is None and run.n is None:
        raise ValueError("give --n (sampled states) or --initial-states FILE")
    prob = make_problem(target)
    guesses = _policy_guesses(run.guess_policy, prob) if run.guess_policy else None
    out = run.out or _default_dataset(prob)
    x0s = read_states(run.initial_states, prob.n) if run.initial_states else None
    try:
        res = _generate(prob, x0s, out=out, n=run.n, seed=run.seed if run.initial_states is None else None,
                        t0=run.start_time, options=opts, settings=settings, guesses=guesses)
    except KeyboardInterrupt as e:
        _interrupted(e, f"the rows solved so far are kept in {out}; rerun the same command to resume")
    except ClusterLost as e:
        fail(str(e), 1)
    from factory.run.generate import shutdown_workers  # so that the workers' CPU counts in this process's rusage

    shutdown_workers()
    problems = [m for m in (res["failures"], res["unconverged"] and f"{out}: {res['unconverged'].split(': ', 1)[1]}")
                if m]
    if res["failures"]:
        accept = "" if res["file_ok"] == 0 else "accept them with --allow-failures, or "
        problems[0] += (f": the rows are kept (ocfactory info {out}); {accept}solve again into another --out (or "
                        f"with --overwrite) with --restarts or a larger --N")
    if problems:
        fail("; and ".join(problems), 1)


def _default_dataset(prob) -> str:
    """``datasets/<problem>[_<domain>]_T<T>.h5`` (the folder made if missing)."""
    dom = getattr(prob, "domain", None)
    os.makedirs("datasets", exist_ok=True)
    return os.path.join("datasets", f"{prob.name}{'_' + dom if dom else ''}_T{prob.T:g}.h5")


def _policy_guesses(path: str, prob):
    """``--guess-policy``: the checkpoint's closed loops as a guess source (ValueError, one line,
    for a missing file, a file that is no policy or one trained for another problem)."""
    if not os.path.isfile(path):
        raise ValueError(f"--guess-policy: no such file {path}")
    try:
        from learner.workflows.guesses import PolicyGuesses
        from learner.model.policy import Policy
    except ImportError as e:
        raise ValueError(f"--guess-policy needs the learner (torch): {e}") from None
    return PolicyGuesses(Policy.load(path, problem=prob), label=f"policy {os.path.basename(path)}")


@factory_app.command()
@cli_errors
@takes(run=InfoArgs)
def info(run: InfoArgs):
    """Summary of a dataset file: problem, counts ok/failed, cost statistics, solve times.

    \b
    Example:
      ocfactory info datasets/satellite_T20.h5 --check
    """
    import json as _json

    from factory.storage.dataset import check_file, format_summary, summarize

    if run.check:
        c = check_file(run.file)
        state = f", in progress: {c.shards} shards" if c.shards else ""
        typer.echo(f"{run.file}: ok ({c.datasets} datasets read, {c.rows} rows, {c.requested} requested{state})")
        return
    s = summarize(run.file)
    typer.echo(_json.dumps(s, indent=2, sort_keys=True) if run.as_json else format_summary(s))


@factory_app.command()
@cli_errors
@takes(run=MergeArgs)
def merge(run: MergeArgs):
    """Concatenate dataset files of the same problem and settings (refuses others).

    \b
    Example:
      ocfactory merge part1.h5 part2.h5 --out all.h5
    """
    from factory.storage.dataset import merge as _merge

    s = _merge(run.files, run.out, overwrite=run.overwrite)
    typer.echo(f"{run.out}: {s['rows']} rows (ok {s['ok']}, failed {s['failed']}) from {len(run.files)} files")


# --------------------------------------------------------------------------- oclearn (learner)
# The learner's dataclasses, imported when oclearn first builds its commands (torch).  Their
# options are None unless given: the dataclass's default applies, or the problem's own
# (Problem.defaults, through ``for_problem``).
SL, DO, FT, NET = (f"learner.training.config:{c}" for c in ("SLConfig", "DOConfig", "FinetuneConfig", "NetConfig"))
EVAL = "learner.evaluation.closed_loop:EvalConfig"


@dataclass(kw_only=True)
class TrainingRun:
    """How a training command runs."""

    resume: bool = setting(False, help="continue from OUT.last.pt")
    progress: bool = setting(True, help="report progress (a bar on a terminal, periodic lines otherwise)")
    tensorboard: str | None = setting(None, none="none", help="also write the learning curve in TensorBoard "
                                      "format into this folder (needs the tensorboard extra)")

    def callbacks(self, columns: list[str]) -> list:
        """The training callbacks these options ask for."""
        if self.tensorboard is None:
            return []
        from learner.training.callbacks import TensorBoardLog

        return [TensorBoardLog(self.tensorboard, header=columns)]


@dataclass(kw_only=True)
class PretrainArgs:
    """``oclearn pretrain``."""

    data: str = setting(help="training trajectories (HDF5 from ocfactory)")
    out: str = setting("pre.pt", short="-o", help="best policy; also OUT.last.pt (resumable) and OUT.csv")
    val_data: str | None = setting(None, none="none", help="validation trajectories (HDF5)")
    recipe: str = setting("best", choices=("best", "paper"),
                          help="best: the measured best head, loss and epochs for the problem and the data "
                               "(said at the start); paper: the paper's plain SL; options given win")


@dataclass(kw_only=True)
class DirectArgs:
    """``oclearn direct``."""

    out: str = setting("do.pt", short="-o", help="best policy; also OUT.last.pt (resumable) and OUT.csv")


@dataclass(kw_only=True)
class FinetuneArgs:
    """``oclearn finetune``."""

    policy: str = setting(help="pre-trained policy checkpoint")
    out: str = setting("ft.pt", short="-o", help="best policy; also OUT.last.pt (resumable) and OUT.csv")
    recipe: str = setting("best", choices=("best", "paper"),
                          help="best: mean log J loss (said at the start); paper: the paper's mean J; --loss wins")


@dataclass(kw_only=True)
class ExportArgs:
    """``oclearn export``."""

    policy: str = setting(help="policy checkpoint")
    fmt: str | None = setting(None, cli="--format", none="onnx", help="onnx or torchscript")
    out: str | None = setting(None, short="-o", none="POLICY with .onnx / .ts", help="output file")


@dataclass(kw_only=True)
class EvaluateArgs:
    """``oclearn evaluate``."""

    policy: list[str] = setting(factory=list, none="none (baselines only)",
                                help="policy checkpoint, or a PPO model .zip (repeat for several)")
    label: list[str] = setting(factory=list, none="the file names", help="name of each --policy in the report, in order")
    data: str | None = setting(None, none="none", help="ocfactory HDF5 file of validation states with J*")
    out: str = setting("report", short="-o", help="report folder")
    initial_states: str | None = setting(None, none="the data's", help=".npy/.csv initial states")
    reference_costs: str | None = setting(None, none="the data's", help=".npy/.csv optimal costs")


@dataclass(kw_only=True)
class EvaluateProblemArgs(ProblemArgs):
    """The problem of ``oclearn evaluate``: optional."""

    problem: str | None = setting(None, short="-p", none="from the data or the policy",
                                  help=f"the problem: {PROBLEM_HELP}")


@dataclass(kw_only=True)
class AdaptiveProblemArgs(ProblemArgs):
    """The problem of ``oclearn adaptive``: the paper's quadrotor by default (whose grid and sizes
    are AdaptiveConfig's defaults)."""

    problem: str = setting("quad", short="-p", help=f"the problem: {PROBLEM_HELP}")


@dataclass(kw_only=True)
class RunFolder:
    """The folder of a resumable multi-stage run."""

    out: str = setting(short="-o", help="directory of the run (resumable)")


@dataclass(kw_only=True)
class AdaptiveArgs(RunFolder):
    """``oclearn adaptive``."""

    finetune_iters: int | None = setting(None, bounds="[0, inf)", none="no fine-tuning",
                                         help="fine-tune the final policy this many iterations (0: none)")
    quiet: bool = setting(False, help="no progress of the factory's runs")


@dataclass(kw_only=True)
class Polish:
    """The polish stage of ``oclearn adaptive`` (options ``--polish-*``)."""

    epochs: int | None = setting(None, bounds="[0, inf)", none="no polish",
                                 help="after the rounds, SL epochs on all the data at a decaying lr (0: none)")
    lr: float | None = setting(None, bounds="(0, inf)", none="SLConfig.polish's", help="first lr of the polish "
                                                                                        "(halved 3 times)")


@dataclass(kw_only=True)
class PPOArgs:
    """``oclearn ppo``."""

    out: str = setting("ppo.zip", short="-o", help="the SB3 model (.zip); also OUT.last.zip (resumable)")
    resume: bool = setting(False, help="continue from OUT.last.zip")
    device: str = setting("cpu", help="torch device of the policy and value networks: cpu, cuda, cuda:N or mps "
                          "(the environments step on the CPU)")


def _anchors(over: dict) -> dict:
    """``--anchors`` given once: the path itself (as the library records it), else the list."""
    if len(over.get("anchors") or ()) == 1:
        over = {**over, "anchors": over["anchors"][0]}
    return over


@learn_app.command()
@cli_errors
@takes(run=PretrainArgs, sl=given(SL), net=given(NET), train=TrainingRun)
def pretrain(run: PretrainArgs, sl: dict, net: dict, train: TrainingRun):
    """Supervised pre-training: MSE on scaled u over the (t, x, u) samples of ok trajectories.

    Defaults: the best recipe for the problem and the data, said in one line at the start (the
    LQR-residual head without control bounds; the gain loss and 300 epochs on data with gains;
    --recipe paper: the paper's plain SL), over the problem's own settings; options given win.

    \b
    Example:
      oclearn pretrain --data datasets/satellite_T20.h5 --epochs 100 --out pre.pt
    """
    from learner.training.recipe import pretrain_config
    from learner.training.train import SL_COLUMNS, pretrain as _pretrain

    cfg, line = pretrain_config(run.data, run.recipe, **sl, **net)
    if verbosity() > 0:
        typer.echo(line)
    _pretrain(run.data, run.out, cfg, val_data=run.val_data, resume=train.resume, progress=train.progress,
              log=typer.echo, callbacks=train.callbacks(SL_COLUMNS))


@learn_app.command()
@cli_errors
@takes(target=ProblemArgs, run=DirectArgs, do=given(DO), net=given(NET), train=TrainingRun)
def direct(target: ProblemArgs, run: DirectArgs, do: dict, net: dict, train: TrainingRun):
    """Direct policy optimisation from a random policy: loss = mean closed-loop J of fresh x0 batches.

    Defaults: the dataclass's, unless the problem declares its own (Problem.defaults).

    \b
    Example:
      oclearn direct -p sat --iters 2000 --batch 1024 --out do.pt
    """
    from learner.training.config import DOConfig
    from learner.training.train import DO_COLUMNS, direct as _direct

    prob = make_problem(target)
    cfg = DOConfig.for_problem(prob, **_anchors(do), **net)
    _direct(prob, run.out, cfg, resume=train.resume, progress=train.progress, log=typer.echo,
            callbacks=train.callbacks(DO_COLUMNS))


@learn_app.command()
@cli_errors
@takes(run=FinetuneArgs, ft=given(FT), train=TrainingRun)
def finetune(run: FinetuneArgs, ft: dict, train: TrainingRun):
    """Fine-tune a pre-trained policy with the direct objective (Pre-train and Fine-tune).

    Defaults: the best recipe (loss: mean log J; --recipe paper: the paper's mean J), over the
    problem's own settings (Problem.defaults); options given win.

    \b
    Example:
      oclearn finetune --policy pre.pt --iters 100 --anchors datasets/satellite_T20.h5 --out ft.pt
    """
    from learner.model.policy import Policy
    from learner.training.recipe import finetune_config
    from learner.training.train import DO_COLUMNS, finetune as _finetune

    pi = Policy.load(run.policy)
    prob = pi.make_problem()
    cfg, line = finetune_config(prob, run.recipe, **_anchors(ft))
    if verbosity() > 0:
        typer.echo(line)
    _finetune(pi, run.out, cfg, problem=prob, resume=train.resume, progress=train.progress, log=typer.echo,
              callbacks=train.callbacks(DO_COLUMNS))


@learn_app.command()
@cli_errors
@takes(run=ExportArgs)
def export(run: ExportArgs):
    """Export a policy (t (B,), x (B, n) -> u (B, m), float32) to ONNX or TorchScript.

    \b
    Example:
      oclearn export --policy ft.pt --format onnx --out ft.onnx
    """
    from learner.model.export import DEFAULT_FORMAT, FORMATS, export_policy

    fmt = (run.fmt or DEFAULT_FORMAT).lower()
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r} (choose {', '.join(FORMATS)})")
    out = run.out or (run.policy[:-3] if run.policy.endswith(".pt") else run.policy) + FORMATS[fmt]
    export_policy(run.policy, out, fmt)
    typer.echo(f"exported {run.policy} -> {out} ({fmt})")


# --------------------------------------------------------------------------- oclearn evaluate
def _policy_loaders(paths) -> dict:
    """Loaders of the policy files that are not oclearn checkpoints: PPO models (.zip), when the
    rl extra is installed (without it, the evaluation names the missing extra)."""
    if not any(str(p).endswith(".zip") for p in paths or ()):
        return {}
    try:
        from learner.rl.ppo import PPOController
    except ImportError:
        return {}
    return {".zip": PPOController}


@learn_app.command()
@cli_errors
@takes(run=EvaluateArgs, target=EvaluateProblemArgs,
       ev=given(EVAL, "rtol", "noises", "baselines", "seed", "noise_rate", "noise_substeps", "blowup", "n_plot",
                "constraint_tol", "safety_filter", "safety_rate"))
def evaluate(run: EvaluateArgs, target: EvaluateProblemArgs, ev: dict):
    """Cost ratios J / J* of policies and baselines on validation states: tables, CDFs, CSV.

    \b
    Example:
      oclearn evaluate --policy pre.pt --policy ft.pt --label SL --label SL+FT --data val.h5 --noise 0,0.05
    """
    from learner.evaluation.closed_loop import EvalConfig, evaluate_policies
    from learner.evaluation.report import markdown_table

    if "safety_rate" in ev and not ev.get("safety_filter"):
        raise ValueError("--safety-rate needs --safety-filter")
    cfg = EvalConfig(**ev, **({"atol": ev["rtol"]} if "rtol" in ev else {})).validate()
    prob = make_problem(target) if target.problem else None
    talk = verbosity() > 0
    res = evaluate_policies(run.policy, run.data, run.out, cfg, labels=run.label, initial_states=run.initial_states,
                            reference_costs=run.reference_costs, problem=prob, echo=typer.echo if talk else None,
                            command=_command_line("oclearn", "evaluate"), loaders=_policy_loaders(run.policy))
    if talk:
        typer.echo(markdown_table(res["results"]))
        typer.echo(f"report written to {run.out}/ ({res['unscored']})")


# --------------------------------------------------------------------------- oclearn adaptive / fit
@learn_app.command()
@cli_errors
@takes(target=AdaptiveProblemArgs, run=AdaptiveArgs, ada=given("learner.workflows.adaptive:AdaptiveConfig"),
       sl=given(SL, "epochs", "lr", "batch"), net=given(NET), polish=Group(Polish, prefix="polish", build=True),
       ft=given(FT, "batch", "lr", "lr_final", "loss", "margin", prefix="finetune"), solver=given(SolverOptions, "N"))
def adaptive(target: AdaptiveProblemArgs, run: AdaptiveArgs, ada: dict, sl: dict, net: dict, polish: Polish,
             ft: dict, solver: dict):
    """IVP-enhanced adaptive sampling: solve, train, simulate to t_k, solve from there, retrain.

    Defaults: the dataclass's, unless the problem declares its own (Problem.defaults).

    \b
    Example:
      oclearn adaptive -p quad --n 1000 --grid 0,10,14,16 --jobs 2 --polish-epochs 400 --out runs/ada
    """
    from learner.workflows.adaptive import AdaptiveConfig, adaptive as _adaptive
    from learner.training.config import FinetuneConfig, SLConfig

    prob = make_problem(target)
    slc = SLConfig.for_problem(prob, sampling="adaptive", seed=ada.get("seed"), **sl, **net)
    if polish.lr is not None and not polish.epochs:
        raise ValueError("--polish-lr needs --polish-epochs")
    pol = slc.polish(polish.epochs, **({"lr": polish.lr} if polish.lr is not None else {})) if polish.epochs else None
    if ft and not run.finetune_iters:
        raise ValueError(f"--finetune-{next(iter(ft)).replace('_', '-')} needs --finetune-iters")
    ftc = FinetuneConfig.for_problem(prob, iters=run.finetune_iters, seed=ada.get("seed"), **ft) \
        if run.finetune_iters else None
    cfg = AdaptiveConfig(**ada, sl=slc, polish=pol, finetune=ftc)
    meta = _adaptive(prob, run.out, cfg, options=SolverOptions(**solver), quiet=run.quiet, log=typer.echo)
    from factory.run.generate import shutdown_workers  # the workers' CPU then counts in this process's rusage

    shutdown_workers()
    typer.echo(f"final policy: {meta['final']}")


@learn_app.command()
@cli_errors
@takes(target=ProblemArgs, run=RunFolder, cfg=given("learner.workflows.fit:FitConfig"))
def fit(target: ProblemArgs, run: RunFolder, cfg: dict):
    """The whole recipe: adaptive rounds, polish, fine-tuning, a fresh test set solved with
    restarts, evaluation with baselines; prints the cost-ratio table and the compute used.

    \b
    Example:
      oclearn fit -p lq --out runs/fit_lq
    """
    from learner.workflows.fit import FitConfig, fit as _fit

    fc = FitConfig(**cfg).validate()
    prob = make_problem(target)
    fc.adaptive_config(prob)  # every stage's settings checked before any work
    _fit(prob, run.out, fc, log=typer.echo)


# --------------------------------------------------------------------------- oclearn ppo / demo
@learn_app.command()
@cli_errors
@takes(target=ProblemArgs, run=PPOArgs, ppo=given("learner.rl.ppo:PPOConfig", extra="rl"),
       env=given("learner.rl.env:EnvConfig", "dt", "substeps", "lqr_margin", "blowup", "divergence_penalty",
                 extra="rl"))
def ppo(target: ProblemArgs, run: PPOArgs, ppo: dict, env: dict):
    """Reinforcement learning baseline: stable-baselines3 PPO on the problem's batched environment
    (the paper's appendix settings; needs the rl extra). Evaluate with `oclearn evaluate --policy OUT`.

    \b
    Example:
      oclearn ppo -p sat --timesteps 1000000 --envs 64 --out ppo.zip
    """
    from dataclasses import replace

    from learner.rl.ppo import PPOConfig, train_ppo

    cfg = PPOConfig(**ppo)
    cfg = replace(cfg, env=replace(cfg.env, **env)).validate()
    prob = make_problem(target)
    path = train_ppo(prob, cfg, run.out, resume=run.resume, device=run.device)
    typer.echo(f"PPO model written to {path}")


@learn_app.command("demo")
@cli_errors
@takes(demo=given("learner.workflows.pipeline:DemoConfig"))
def learn_demo(demo: dict):
    """The main job: satellite data -> pretrain -> fine-tune -> evaluate (about a minute on 2 cores).

    \b
    Example:
      oclearn demo --out demo
    """
    from learner.workflows.pipeline import DemoConfig, run_pipeline_demo

    run_pipeline_demo(DemoConfig(**demo), echo=typer.echo)


if __name__ == "__main__":  # pragma: no cover
    factory_app()
