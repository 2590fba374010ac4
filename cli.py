"""Command-line entry points: ``ocfactory`` (open-loop solutions, datasets) and ``oclearn``.

Global options go before the command name (``ocfactory -q generate ...``): ``--version``,
``-q/--quiet`` (errors only) and ``-v/--verbose`` (tracebacks of internal errors too); they set
:func:`factory.common.progress.set_verbosity`, which every command's progress reporter obeys.

Every command is wrapped by :func:`cli_errors`: bad input (ValueError, OSError, KeyError, a
refused output path, a full disk) is one line ``error: ...`` on stderr and exit code 2, Ctrl-C
says how to resume and exits 130, anything else is one line ``error: internal error: ...`` and
exit code 1 (the traceback only with ``-v``); never a traceback otherwise. Usage errors of the
command line itself (an unknown option, ``--n abc``) are one ``error:`` line and exit code 2 too.
"""
from __future__ import annotations

import functools
import math
import os
import sys
import traceback
from typing import Any, List, NoReturn, Optional, Sequence

import typer
from typer.core import TyperGroup

from factory import __version__
from factory.common.files import DiskFull, OutputError
from factory.common.progress import set_verbosity, verbosity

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


factory_app = typer.Typer(add_completion=False, no_args_is_help=True, cls=_OneLineErrors,
                          help="ocfactory: solve open-loop optimal control problems and build HDF5 datasets.")
learn_app = typer.Typer(add_completion=False, no_args_is_help=True, cls=_OneLineErrors,
                        help="oclearn: train, fine-tune and evaluate neural feedback controllers.")


def _version_option(prog: str):
    def show(value: bool) -> None:
        if value:
            typer.echo(f"{prog} {__version__}")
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


def make_problem(problem: str, domain: Optional[str], T: Optional[float]):
    """The problem named on the command line (an alias, ``module:Class`` or an entry point);
    ``--T`` must be finite and > 0."""
    from factory.problems import get_problem

    if T is not None and not (math.isfinite(T) and T > 0):
        raise ValueError(f"T must be > 0 and finite, got {T}")
    return get_problem(problem, domain=domain, T=T)


# --------------------------------------------------------------------------- ocfactory demo
from factory.solver.options import GenerateOptions as _GenOpts, SolverOptions as _SolverOpts  # noqa: E402

_SO, _GO = _SolverOpts(), _GenOpts()  # the defaults of the factory's commands
# the solver options of `solve` and `generate` (defaults from SolverOptions)
_SOLVER_OPTS = dict(
    N=typer.Option(_SO.N, "--N", help="collocation intervals (default: T / the problem's step)"),
    degree=typer.Option(_SO.degree, help="collocation degree"),
    scheme=typer.Option(_SO.scheme, help="legendre|radau"),
    tol=typer.Option(_SO.tol, help="IPOPT tolerance"),
    max_iter=typer.Option(_SO.max_iter, "--max-iter", help="IPOPT iterations per NLP"),
    marching=typer.Option(_SO.marching, help="auto|none|space|time"),
    restarts=typer.Option(_SO.restarts, help="extra solves from perturbed guesses (best kept)"),
    defect_tol=typer.Option(_SO.defect_tol, "--defect-tol", help="largest accepted (local) verification defect"),
    refine=typer.Option(_SO.refine, help="re-solves with doubled N after a failed verification"),
)


def _interrupted(e: KeyboardInterrupt, resume: str) -> NoReturn:
    """Ctrl-C / SIGTERM: the interruption with how to resume (``cli_errors`` prints it, exit 130)."""
    raise KeyboardInterrupt(f"{str(e).strip() or 'interrupted'}; {resume}") from None


@factory_app.command()
@cli_errors
def demo(count: int = typer.Option(3, help="states per setting"), seed: int = typer.Option(0)):
    """The main job on a small embedded default (see README)."""
    from factory.run.demo import run_demo

    if count <= 0:
        raise ValueError(f"count must be > 0, got {count}")
    try:
        run_demo(count, seed, echo=typer.echo)
    except KeyboardInterrupt as e:
        _interrupted(e, "rerun the command to start again")


# --------------------------------------------------------------------------- ocfactory solve
@factory_app.command()
@cli_errors
def solve(
    problem: str = typer.Option(..., "--problem", "-p", help="sat|satellite|quad|quadrotor|lq|module:Class"),
    x0: str = typer.Option(..., "--x0", help="initial state, comma-separated (n numbers)"),
    domain: Optional[str] = typer.Option(None, help="problem domain (quadrotor: large|small)"),
    T: Optional[float] = typer.Option(None, "--T", help="final time [s] (default: the problem's)"),
    t0: float = typer.Option(0.0, "--t0", help="start time [s]"),
    N: Optional[int] = _SOLVER_OPTS["N"], degree: int = _SOLVER_OPTS["degree"],
    scheme: str = _SOLVER_OPTS["scheme"], tol: float = _SOLVER_OPTS["tol"],
    max_iter: int = _SOLVER_OPTS["max_iter"], marching: str = _SOLVER_OPTS["marching"],
    restarts: int = _SOLVER_OPTS["restarts"], defect_tol: float = _SOLVER_OPTS["defect_tol"],
    refine: int = _SOLVER_OPTS["refine"],
    open_loop: bool = typer.Option(_SO.verify_open_loop, "--open-loop/--no-open-loop",
                                   help="also report the open-loop re-simulation figure (never a gate)"),
    plot: Optional[str] = typer.Option(None, "--plot", help="write a PNG of states and controls"),
):
    """Solve one open-loop problem and print its cost, status and time."""
    from factory import solve as _solve
    from factory.common.files import check_output

    opts = _SolverOpts(N=N, degree=degree, scheme=scheme, tol=tol, max_iter=max_iter, marching=marching,
                       restarts=restarts, defect_tol=defect_tol, refine=refine,
                       verify_open_loop=open_loop).validate()
    if plot:
        check_output(plot, "plot")
    prob = make_problem(problem, domain, T)
    try:
        sol = _solve(prob, parse_floats(x0, "x0"), t0=t0, options=opts)
    except KeyboardInterrupt as e:
        _interrupted(e, "nothing was written")
    typer.echo(f"problem {prob.name} {prob.params_json()}")
    typer.echo(f"status {sol.status}  J {sol.J:.10g}  ipopt {sol.ipopt_status}  iterations {sol.iterations}  "
               f"method {sol.method}  intervals {sol.intervals}  defect {sol.defect:.2e}  "
               + (f"open-loop defect {sol.open_loop_defect:.2e}  " if open_loop else "")
               + f"time {sol.solve_time:.3f} s")
    if plot:
        from factory.solver.plotting import plot_solution

        plot_solution(sol, plot)
        typer.echo(f"plot written to {plot}")
    if not sol.success:
        raise typer.Exit(1)


# --------------------------------------------------------------------------- ocfactory generate/info/merge
@factory_app.command()
@cli_errors
def generate(
    problem: str = typer.Option(..., "--problem", "-p", help="sat|satellite|quad|quadrotor|lq|module:Class"),
    out: Optional[str] = typer.Option(None, "--out", "-o", help="HDF5 file to write (resumed if it exists); "
                                      "default datasets/<problem>[_<domain>]_T<T>.h5"),
    n: Optional[int] = typer.Option(None, "--n", help="trajectories (sampled uniformly from the domain; "
                                                     "with --initial-states: use the first n)"),
    jobs: int = typer.Option(_GO.jobs, "--jobs", "-j", help="worker processes (loky) or parallel tasks (dask)"),
    seed: Optional[int] = typer.Option(None, help="seed of the sampled initial states [0]"),
    domain: Optional[str] = typer.Option(None, help="problem domain (quadrotor: large|small)"),
    T: Optional[float] = typer.Option(None, "--T", help="final time [s] (default: the problem's)"),
    initial_states: Optional[str] = typer.Option(None, "--initial-states",
                                                 help="solve these states: .npy, .csv or an HDF5 file's x0"),
    start_time: float = typer.Option(0.0, "--start-time", help="start time t0: solve on [t0, T]"),
    points: int = typer.Option(_GO.points, "--points", help="samples per trajectory (K equally spaced times t0..T)"),
    backend: str = typer.Option(_GO.backend, help="loky (local processes) | dask (a dask.distributed cluster)"),
    scheduler: Optional[str] = typer.Option(_GO.scheduler, help="dask scheduler address, e.g. tcp://HOST:8786"),
    dask_timeout: float = typer.Option(_GO.dask_timeout, "--dask-timeout",
                                       help="seconds without any dask worker before the run fails"),
    N: Optional[int] = _SOLVER_OPTS["N"], degree: int = _SOLVER_OPTS["degree"],
    scheme: str = _SOLVER_OPTS["scheme"], tol: float = _SOLVER_OPTS["tol"],
    max_iter: int = _SOLVER_OPTS["max_iter"], marching: str = _SOLVER_OPTS["marching"],
    restarts: int = _SOLVER_OPTS["restarts"], defect_tol: float = _SOLVER_OPTS["defect_tol"],
    refine: int = _SOLVER_OPTS["refine"],
    warm: str = typer.Option(_GO.warm, "--warm", help="warm start from the nearest solved neighbour: "
                                                      "fallback (after a failed cold solve) | first | best | guarded | off"),
    chunk_size: Optional[int] = typer.Option(_GO.chunk_size, "--chunk-size",
                                             help="states per worker task (default: guided)"),
    overwrite: bool = typer.Option(_GO.overwrite, "--overwrite", help="replace an existing file made otherwise"),
    append: bool = typer.Option(_GO.append, "--append", help="add other initial states to an existing file"),
    quiet: bool = typer.Option(_GO.quiet, "--quiet", "-q", help="no progress bar or summary"),
    check_convergence: bool = typer.Option(_GO.check_convergence, "--check-convergence/--no-check-convergence",
                                           help="for a problem that declares no step: warn if J is not "
                                                "converged in N on the first 3 states"),
    gains: bool = typer.Option(_GO.gains, "--gains", help="also store the feedback gains K = du*/dx at every "
                                                          "sample (dataset gain (rows, points, m, n))"),
    guess_policy: Optional[str] = typer.Option(None, "--guess-policy",
                                               help="solve each state from this policy's closed loop (an oclearn "
                                                    "checkpoint for the same problem; needs torch)"),
    guess_guard: float = typer.Option(_GO.guess_guard, "--guess-guard",
                                      help="with --guess-policy: also solve cold where the loop's cost and the "
                                           "solution's differ by more than this fraction"),
):
    """Solve many open-loop problems in parallel into a resumable HDF5 file (see datasets/README.md)."""
    from factory.run.generate import ClusterLost, generate as _generate
    from factory.storage.statefiles import read_states

    # every option is validated before any file is read or written
    opts = _SolverOpts(N=N, degree=degree, scheme=scheme, tol=tol, max_iter=max_iter, marching=marching,
                       restarts=restarts, defect_tol=defect_tol, refine=refine).validate()
    gen = _GenOpts(points=points, jobs=jobs, backend=backend, scheduler=scheduler, dask_timeout=dask_timeout, warm=warm,
                   chunk_size=chunk_size, overwrite=overwrite, append=append, quiet=quiet,
                   check_convergence=check_convergence, gains=gains, guess_guard=guess_guard).validate()
    if guess_guard != _GO.guess_guard and not guess_policy:
        raise ValueError("--guess-guard needs --guess-policy")
    if n is not None and n <= 0:
        raise ValueError(f"--n must be >= 1, got {n}")
    if initial_states is None and n is None:
        raise ValueError("give --n (sampled states) or --initial-states FILE")
    prob = make_problem(problem, domain, T)
    guesses = _policy_guesses(guess_policy, prob) if guess_policy else None
    if out is None:  # datasets live in datasets/ by default
        dom = getattr(prob, "domain", None)
        out = os.path.join("datasets", f"{prob.name}{'_' + dom if dom else ''}_T{prob.T:g}.h5")
        os.makedirs("datasets", exist_ok=True)
    x0s = read_states(initial_states, prob.n) if initial_states else None
    try:
        res = _generate(prob, x0s, out=out, n=n, seed=seed if initial_states is None else None, t0=start_time,
                        options=opts, settings=gen, guesses=guesses)
    except KeyboardInterrupt as e:
        _interrupted(e, f"the rows solved so far are kept in {out}; rerun the same command to resume")
    except ClusterLost as e:
        fail(str(e), 1)
    from factory.run.generate import shutdown_workers  # so that the workers' CPU counts in this process's rusage

    shutdown_workers()
    if res["file_rows"] and res["file_ok"] == 0:
        raise typer.Exit(1)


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
def info(
    file: str = typer.Argument(..., help="an ocfactory HDF5 trajectory file"),
    as_json: bool = typer.Option(False, "--json", help="machine-readable summary"),
    check: bool = typer.Option(False, "--check", help="read every dataset fully: 'ok', or exit 2 naming "
                                                      "the corrupt dataset"),
):
    """Summary of a dataset file: problem, counts ok/failed, cost statistics, solve times."""
    import json as _json

    from factory.storage.dataset import check_file, format_summary, summarize

    if check:
        c = check_file(file)
        state = f", in progress: {c.shards} shards" if c.shards else ""
        typer.echo(f"{file}: ok ({c.datasets} datasets read, {c.rows} rows, {c.requested} requested{state})")
        return
    s = summarize(file)
    typer.echo(_json.dumps(s, indent=2, sort_keys=True) if as_json else format_summary(s))


@factory_app.command()
@cli_errors
def merge(
    files: list[str] = typer.Argument(..., help="input files (same problem and settings)"),
    out: str = typer.Option(..., "--out", "-o", help="merged file (a new path or a regular file)"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace OUT if it exists"),
):
    """Concatenate dataset files of the same problem and settings (refuses others)."""
    from factory.storage.dataset import merge as _merge

    s = _merge(files, out, overwrite=overwrite)
    typer.echo(f"{out}: {s['rows']} rows (ok {s['ok']}, failed {s['failed']}) from {len(files)} files")


# --------------------------------------------------------------------------- oclearn (learner)
# Defaults of the learner commands come from the configuration dataclasses (learner.training.config,
# learner.workflows.adaptive.AdaptiveConfig, learner.workflows.pipeline.DemoConfig) and the problem's own settings
# (Problem.defaults): every option below is None unless given, and the dataclass decides.
def _net_over(width, depth, activation, head=None) -> dict:
    return {k: v for k, v in {"width": width, "depth": depth, "activation": activation, "head": head}.items()
            if v is not None}


_HEAD = typer.Option(None, "--head", help="plain | lqr-residual (u = u_d - K_lqr(t)(x - x*) + a residual flat at x*)")


def _given(**kw) -> dict:
    return {k: v for k, v in kw.items() if v is not None}


_PROGRESS = typer.Option(True, "--progress/--no-progress", help="report progress (a bar on a terminal, "
                                                                  "periodic lines otherwise)")


@learn_app.command()
@cli_errors
def pretrain(
    data: str = typer.Option(..., "--data", help="training trajectories (HDF5 from ocfactory)"),
    out: str = typer.Option("pre.pt", "--out", help="best policy; also OUT.last.pt (resumable) and OUT.csv"),
    val_data: Optional[str] = typer.Option(None, "--val-data", help="validation trajectories (HDF5)"),
    epochs: Optional[int] = typer.Option(None, help="epochs [the problem's]"),
    lr: Optional[float] = typer.Option(None, help="Adam learning rate [the problem's]"),
    batch: Optional[int] = typer.Option(None, help="samples per step [the problem's]"),
    lr_step: Optional[int] = typer.Option(None, "--lr-step", help="StepLR period [epochs]"),
    lr_gamma: Optional[float] = typer.Option(None, "--lr-gamma", help="StepLR factor"),
    val_every: Optional[int] = typer.Option(None, "--val-every", help="epochs between validations"),
    seed: Optional[int] = typer.Option(None, help="random seed"),
    width: Optional[int] = typer.Option(None, help="hidden units per layer"),
    depth: Optional[int] = typer.Option(None, help="hidden layers"),
    activation: Optional[str] = typer.Option(None, help="tanh|relu|elu|silu|gelu|softplus"),
    head: Optional[str] = _HEAD,
    gain_weight: Optional[float] = typer.Option(None, "--gain-weight",
                                                help="weight of the gain (du/dx) loss; needs data from "
                                                     "ocfactory generate --gains [0]"),
    dtype: Optional[str] = typer.Option(None, help="float32|float64"),
    device: Optional[str] = typer.Option(None, help="cpu|cuda|cuda:N|mps"),
    resume: bool = typer.Option(False, "--resume", help="continue from OUT.last.pt"),
    progress: bool = _PROGRESS,
):
    """Supervised pre-training: MSE on scaled u over the (t, x, u) samples of ok trajectories."""
    from factory.storage.dataset import read_problem
    from learner.training.config import SLConfig
    from learner.training.train import pretrain as _pretrain

    cfg = SLConfig.for_problem(read_problem(data), epochs=epochs, lr=lr, batch=batch, lr_step=lr_step,
                               lr_gamma=lr_gamma, val_every=val_every, seed=seed, dtype=dtype, device=device,
                               gain_weight=gain_weight, **_net_over(width, depth, activation, head))
    _pretrain(data, out, cfg, val_data=val_data, resume=resume, progress=progress, log=typer.echo)


_DO_OPTS = dict(
    iters=typer.Option(None, help="iterations"),
    batch=typer.Option(None, help="initial states per iteration"),
    lr=typer.Option(None, help="Adam learning rate"),
    lr_final=typer.Option(None, "--lr-final", help="cosine decay of lr down to this value"),
    method=typer.Option(None, help="rk23|rk45 (adaptive) or rk4|midpoint|euler with --step-size"),
    rtol=typer.Option(None, help="rollout rtol"),
    atol=typer.Option(None, help="rollout atol"),
    step_size=typer.Option(None, "--step-size", help="fixed step (s) instead of adaptive"),
    val_every=typer.Option(None, "--val-every", help="iterations between validations"),
    n_val=typer.Option(None, "--n-val", help="validation initial states"),
    clip_grad=typer.Option(None, "--clip-grad", help="max gradient norm"),
    noise=typer.Option(None, help="measurement noise sigma (controller sees x + U(-sigma, sigma))"),
    seed=typer.Option(None, help="random seed"),
    dtype=typer.Option(None, help="float32|float64"),
    device=typer.Option(None, help="cpu|cuda|cuda:N|mps"),
    compile=typer.Option(None, "--compile/--no-compile", help="torch.compile the rollout steps (~1 min once, then faster)"),
    loss=typer.Option(None, "--loss", help="mean (batch mean of J) | log (batch mean of log J)"),
    margin=typer.Option(None, "--margin", help="draw training x0 from the box widened by this fraction per side"),
    chunk=typer.Option(None, "--chunk", help="roll the batch out this many states at a time (gradients accumulate; "
                       "bounds memory, which grows with batch x steps)"),
)


@learn_app.command()
@cli_errors
def direct(
    problem: str = typer.Option(..., "--problem", "-p", help="sat|satellite|quad|quadrotor|lq|module:Class"),
    domain: Optional[str] = typer.Option(None, help="problem domain (quadrotor: large|small)"),
    T: Optional[float] = typer.Option(None, "--T", help="final time (s)"),
    out: str = typer.Option("do.pt", "--out", help="best policy; also OUT.last.pt (resumable) and OUT.csv"),
    iters: Optional[int] = _DO_OPTS["iters"], batch: Optional[int] = _DO_OPTS["batch"],
    lr: Optional[float] = _DO_OPTS["lr"], lr_final: Optional[float] = _DO_OPTS["lr_final"],
    method: Optional[str] = _DO_OPTS["method"],
    rtol: Optional[float] = _DO_OPTS["rtol"], atol: Optional[float] = _DO_OPTS["atol"],
    step_size: Optional[float] = _DO_OPTS["step_size"], val_every: Optional[int] = _DO_OPTS["val_every"],
    n_val: Optional[int] = _DO_OPTS["n_val"], clip_grad: Optional[float] = _DO_OPTS["clip_grad"],
    noise: Optional[float] = _DO_OPTS["noise"], seed: Optional[int] = _DO_OPTS["seed"],
    dtype: Optional[str] = _DO_OPTS["dtype"], device: Optional[str] = _DO_OPTS["device"],
    compile: Optional[bool] = _DO_OPTS["compile"], loss: Optional[str] = _DO_OPTS["loss"],
    margin: Optional[float] = _DO_OPTS["margin"], chunk: Optional[int] = _DO_OPTS["chunk"],
    width: Optional[int] = typer.Option(None, help="hidden units per layer"),
    depth: Optional[int] = typer.Option(None, help="hidden layers"),
    activation: Optional[str] = typer.Option(None, help="tanh|relu|elu|silu|gelu|softplus"),
    head: Optional[str] = _HEAD,
    resume: bool = typer.Option(False, "--resume", help="continue from OUT.last.pt"),
    progress: bool = _PROGRESS,
):
    """Direct policy optimisation from a random policy: loss = mean closed-loop J of fresh x0 batches."""
    from learner.training.config import DOConfig
    from learner.training.train import direct as _direct

    prob = make_problem(problem, domain, T)
    cfg = DOConfig.for_problem(prob, iters=iters, batch=batch, lr=lr,
                               lr_final=lr_final, method=method, rtol=rtol, atol=atol, step_size=step_size,
                               val_every=val_every, n_val=n_val, clip_grad=clip_grad, noise=noise, seed=seed,
                               dtype=dtype, device=device, compile=compile, loss=loss, margin=margin,
                               chunk=chunk, **_net_over(width, depth, activation, head))
    _direct(prob, out, cfg, resume=resume, progress=progress, log=typer.echo)


@learn_app.command()
@cli_errors
def finetune(
    policy: str = typer.Option(..., "--policy", help="pre-trained policy checkpoint"),
    out: str = typer.Option("ft.pt", "--out", help="best policy; also OUT.last.pt (resumable) and OUT.csv"),
    iters: Optional[int] = _DO_OPTS["iters"], batch: Optional[int] = _DO_OPTS["batch"],
    lr: Optional[float] = _DO_OPTS["lr"], lr_final: Optional[float] = _DO_OPTS["lr_final"],
    method: Optional[str] = _DO_OPTS["method"],
    rtol: Optional[float] = _DO_OPTS["rtol"], atol: Optional[float] = _DO_OPTS["atol"],
    step_size: Optional[float] = _DO_OPTS["step_size"], val_every: Optional[int] = _DO_OPTS["val_every"],
    n_val: Optional[int] = _DO_OPTS["n_val"], clip_grad: Optional[float] = _DO_OPTS["clip_grad"],
    noise: Optional[float] = _DO_OPTS["noise"], seed: Optional[int] = _DO_OPTS["seed"],
    dtype: Optional[str] = _DO_OPTS["dtype"], device: Optional[str] = _DO_OPTS["device"],
    compile: Optional[bool] = _DO_OPTS["compile"], loss: Optional[str] = _DO_OPTS["loss"],
    margin: Optional[float] = _DO_OPTS["margin"], chunk: Optional[int] = _DO_OPTS["chunk"],
    anchors: Optional[List[str]] = typer.Option(None, "--anchors", help="trajectory file whose t0 = 0 rows' optima "
                                                "anchor a regret term (e.g. the pre-training data); "
                                                "repeat for several files"),
    anchor_batch: Optional[int] = typer.Option(None, "--anchor-batch", help="anchor states per iteration [128]"),
    anchor_weight: Optional[float] = typer.Option(None, "--anchor-weight", help="weight of the anchors' term [2]"),
    anchor_tail: Optional[float] = typer.Option(None, "--anchor-tail",
                                                help="worst fraction of the anchors' log regrets averaged [0.1]"),
    resume: bool = typer.Option(False, "--resume", help="continue from OUT.last.pt"),
    progress: bool = _PROGRESS,
):
    """Fine-tune a pre-trained policy with the direct objective (Pre-train and Fine-tune)."""
    from learner.training.config import FinetuneConfig
    from learner.model.policy import Policy
    from learner.training.train import finetune as _finetune

    pi = Policy.load(policy)
    prob = pi.make_problem()
    cfg = FinetuneConfig.for_problem(prob, iters=iters, batch=batch, lr=lr,
                                     lr_final=lr_final, method=method, rtol=rtol, atol=atol, step_size=step_size,
                                     val_every=val_every, n_val=n_val, clip_grad=clip_grad, noise=noise, seed=seed,
                                     dtype=dtype, device=device, compile=compile, loss=loss, margin=margin,
                                     anchors=(anchors[0] if len(anchors) == 1 else list(anchors)) if anchors else None,
                                     anchor_batch=anchor_batch, anchor_weight=anchor_weight,
                                     anchor_tail=anchor_tail, chunk=chunk)
    _finetune(pi, out, cfg, problem=prob, resume=resume, progress=progress, log=typer.echo)


@learn_app.command()
@cli_errors
def export(
    policy: str = typer.Option(..., "--policy", help="policy checkpoint"),
    fmt: Optional[str] = typer.Option(None, "--format", help="onnx|torchscript [onnx]"),
    out: Optional[str] = typer.Option(None, "--out", help="output file (default: POLICY with .onnx / .ts)"),
):
    """Export a policy (t (B,), x (B, n) -> u (B, m), float32) to ONNX or TorchScript."""
    from learner.model.export import DEFAULT_FORMAT, FORMATS, export_policy

    fmt = (fmt or DEFAULT_FORMAT).lower()
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r} (choose {', '.join(FORMATS)})")
    if out is None:
        out = (policy[:-3] if policy.endswith(".pt") else policy) + FORMATS[fmt]
    export_policy(policy, out, fmt)
    typer.echo(f"exported {policy} -> {out} ({fmt})")


# --------------------------------------------------------------------------- oclearn evaluate
# unset options take EvalConfig's defaults (the numbers in the help are checked against it by the tests)
@learn_app.command()
@cli_errors
def evaluate(
    policy: list[str] = typer.Option([], "--policy", help="policy checkpoint, or a PPO model .zip (repeat for several)"),
    label: list[str] = typer.Option([], "--label", help="name of each --policy in the report, in order "
                                                        "(default: the file names)"),
    data: Optional[str] = typer.Option(None, "--data", help="ocfactory HDF5 file of validation states with J*"),
    out: str = typer.Option("report", "--out", help="report folder"),
    noise: Optional[str] = typer.Option(None, "--noise", help="noise levels sigma, comma-separated (default: 0)"),
    baselines: Optional[str] = typer.Option(None, "--baselines", help="baselines, comma-separated, '' for none (default: zero,lqr)"),
    seed: Optional[int] = typer.Option(None, "--seed", help="seed of the noise (default: 0)"),
    initial_states: Optional[str] = typer.Option(None, "--initial-states", help=".npy/.csv initial states"),
    reference_costs: Optional[str] = typer.Option(None, "--reference-costs", help=".npy/.csv optimal costs"),
    problem: Optional[str] = typer.Option(None, "--problem", help="problem (default: from the data or policy)"),
    domain: Optional[str] = typer.Option(None, help="problem domain"),
    T: Optional[float] = typer.Option(None, "--T", help="final time"),
    rtol: Optional[float] = typer.Option(None, help="evaluation integrator tolerance, DOP853, rtol = atol (default: 1e-10)"),
    noise_rate: Optional[float] = typer.Option(None, help="zero-order-hold rate of the noise [Hz] (default: 50)"),
):
    """Cost ratios J / J* of policies and baselines on validation states: tables, CDFs, CSV."""
    from learner.evaluation.closed_loop import EvalConfig, evaluate_policies
    from learner.evaluation.report import markdown_table

    given = {"rtol": rtol, "atol": rtol, "noise_rate": noise_rate, "seed": seed,
             "noises": None if noise is None else tuple(parse_floats(noise, "--noise")),
             "baselines": None if baselines is None else tuple(b for b in baselines.split(",") if b.strip())}
    cfg = EvalConfig(**{k: v for k, v in given.items() if v is not None}).validate()
    prob = make_problem(problem, domain, T) if problem else None
    talk = verbosity() > 0
    ev = evaluate_policies(policy, data, out, cfg, labels=label, initial_states=initial_states,
                           reference_costs=reference_costs, problem=prob, echo=typer.echo if talk else None,
                           command=_command_line("oclearn", "evaluate"))
    if talk:
        typer.echo(markdown_table(ev["results"]))
        typer.echo(f"report written to {out}/")


# --------------------------------------------------------------------------- oclearn adaptive
@learn_app.command()
@cli_errors
def adaptive(
    problem: str = typer.Option("quad", "--problem", "-p", help="problem name or module:Class"),
    domain: Optional[str] = typer.Option(None, help="problem domain (quadrotor: large|small)"),
    T: Optional[float] = typer.Option(None, "--T", help="final time [s]"),
    n: Optional[int] = typer.Option(None, "--n", help="initial states (as many as a uniform dataset's)"),
    grid: Optional[str] = typer.Option(None, "--grid", help="time grid 0 < t_1 < ... < T [the paper's 0,10,14,16]"),
    jobs: Optional[int] = typer.Option(None, "--jobs", help="factory worker processes"),
    out: str = typer.Option(..., "--out", help="directory of the run (resumable)"),
    seed: Optional[int] = typer.Option(None, "--seed"),
    points: Optional[int] = typer.Option(None, "--points", help="samples per trajectory"),
    epochs: Optional[int] = typer.Option(None, help="SL epochs of round 0 [the problem's]"),
    later_epochs: Optional[int] = typer.Option(None, "--later-epochs", help="SL epochs of later rounds"),
    reach_box: Optional[float] = typer.Option(None, "--reach-box", help="drop reached states outside the x0 box "
                                              "widened by this many half-widths per side [10]"),
    lr: Optional[float] = typer.Option(None, help="SL learning rate"),
    batch: Optional[int] = typer.Option(None, help="SL batch"),
    width: Optional[int] = typer.Option(None, help="hidden units per layer"),
    depth: Optional[int] = typer.Option(None, help="hidden layers"),
    activation: Optional[str] = typer.Option(None, help="tanh|relu|elu|silu|gelu|softplus"),
    head: Optional[str] = _HEAD,
    polish_epochs: Optional[int] = typer.Option(None, "--polish-epochs",
                                                help="after the rounds, SL epochs on all the data at a decaying lr "
                                                     "(none by default; 0: none)"),
    polish_lr: Optional[float] = typer.Option(None, "--polish-lr", help="first lr of the polish (halved 3 times)"),
    finetune_iters: Optional[int] = typer.Option(None, "--finetune-iters",
                                                 help="fine-tune the final policy (none by default; 0: none)"),
    finetune_batch: Optional[int] = typer.Option(None, "--finetune-batch"),
    finetune_lr: Optional[float] = typer.Option(None, "--finetune-lr"),
    finetune_lr_final: Optional[float] = typer.Option(None, "--finetune-lr-final", help="cosine decay down to this"),
    finetune_loss: Optional[str] = typer.Option(None, "--finetune-loss", help="mean | log"),
    finetune_margin: Optional[float] = typer.Option(None, "--finetune-margin", help="widen the sampling box"),
    N: Optional[int] = typer.Option(None, "--N", help="collocation intervals"),
    policy_guesses: bool = typer.Option(False, "--policy-guesses/--no-policy-guesses",
                                        help="rounds k > 0: solve from the current policy's closed loops, with "
                                             "the guard of ocfactory generate --guess-policy [off: cold]"),
    quiet: bool = typer.Option(False, "--quiet"),
):
    """IVP-enhanced adaptive sampling: solve, train, simulate to t_k, solve from there, retrain."""
    from factory.solver.collocation import SolverOptions
    from learner.workflows.adaptive import AdaptiveConfig, adaptive as _adaptive
    from learner.training.config import FinetuneConfig, SLConfig

    prob = make_problem(problem, domain, T)
    sl = SLConfig.for_problem(prob, sampling="adaptive", epochs=epochs, lr=lr,
                              batch=batch, seed=seed, **_net_over(width, depth, activation, head))
    if polish_lr is not None and not polish_epochs:
        raise ValueError("--polish-lr needs --polish-epochs")
    polish = sl.polish(polish_epochs, **_given(lr=polish_lr)) if polish_epochs else None
    ft_opts = _given(batch=finetune_batch, lr=finetune_lr, lr_final=finetune_lr_final, loss=finetune_loss,
                     margin=finetune_margin)
    if ft_opts and not finetune_iters:
        raise ValueError(f"--finetune-{next(iter(ft_opts)).replace('_', '-')} needs --finetune-iters")
    ft = FinetuneConfig.for_problem(prob, iters=finetune_iters, seed=seed, **ft_opts) if finetune_iters else None
    cfg = AdaptiveConfig(**_given(n=n, grid=tuple(parse_floats(grid, "--grid")) if grid is not None else None,
                                  jobs=jobs, seed=seed, points=points, later_epochs=later_epochs,
                                  reach_box=reach_box),
                         sl=sl, polish=polish, finetune=ft, guess_from_policy=policy_guesses)
    meta = _adaptive(prob, out, cfg, options=SolverOptions(N=N), quiet=quiet, log=typer.echo)
    from factory.run.generate import shutdown_workers  # the workers' CPU then counts in this process's rusage

    shutdown_workers()
    typer.echo(f"final policy: {meta['final']}")


# --------------------------------------------------------------------------- oclearn fit
@learn_app.command()
@cli_errors
def fit(
    problem: str = typer.Option(..., "--problem", "-p", help="sat|satellite|quad|quadrotor|lq|module:Class"),
    domain: Optional[str] = typer.Option(None, help="problem domain (quadrotor: large|small)"),
    T: Optional[float] = typer.Option(None, "--T", help="final time [s] (default: the problem's)"),
    out: str = typer.Option(..., "--out", help="directory of the run (resumable)"),
    n: Optional[int] = typer.Option(None, "--n", help="initial states of the rounds [the recipe's: 1000 / 500]"),
    jobs: Optional[int] = typer.Option(None, "--jobs", help="factory worker processes"),
    seed: Optional[int] = typer.Option(None, "--seed"),
    grid: Optional[str] = typer.Option(None, "--grid", help="rounds' time grid [uniform: 0,T; adaptive: "
                                       "0,5T/8,7T/8,T]"),
    epochs: Optional[int] = typer.Option(None, help="SL epochs of round 0 [uniform: 300; adaptive: the problem's]"),
    later_epochs: Optional[int] = typer.Option(None, "--later-epochs", help="SL epochs of later rounds"),
    polish_epochs: Optional[int] = typer.Option(None, "--polish-epochs", help="SL epochs on all the data (0: none) "
                                                "[the recipe's: 0 / 200]"),
    finetune_iters: Optional[int] = typer.Option(None, "--finetune-iters", help="fine-tuning iterations (0: none) "
                                                 "[the recipe's: 80 / 120]"),
    finetune_batch: Optional[int] = typer.Option(None, "--finetune-batch"),
    finetune_lr: Optional[float] = typer.Option(None, "--finetune-lr", help="fine-tuning lr, cosine down to 1e-5 [3e-4]"),
    n_test: Optional[int] = typer.Option(None, "--n-test", help="fresh test states, solved with restarts"),
    test_seed: Optional[int] = typer.Option(None, "--test-seed"),
    test_restarts: Optional[int] = typer.Option(None, "--test-restarts", help="restarts of each test reference solve"),
    n_sweep: Optional[int] = typer.Option(None, "--n-sweep", help="fresh states of the reference-free sweep (0: none)"),
    head: Optional[str] = _HEAD,
    gain_weight: Optional[float] = typer.Option(None, "--gain-weight", help="SL gain-loss weight; the data then "
                                                "store feedback gains [1 without control bounds, 0 with]"),
    restarts: Optional[int] = typer.Option(None, "--restarts", help="extra solves of round 0's problems from "
                                           "perturbed guesses, the lowest cost kept [the recipe's: 1 / 0]"),
    anchors: Optional[bool] = typer.Option(None, "--anchors/--no-anchors", help="fine-tune with a regret term on "
                                           "the worst of round 0's initial states (their optima known) [the recipe's]"),
    recipe: Optional[str] = typer.Option(None, "--recipe", help="uniform (one round with gains, restarts, anchored "
                                         "fine-tuning) | adaptive (IVP rounds, polish) [uniform without control "
                                         "bounds, adaptive with]"),
    policy_guesses: bool = typer.Option(False, "--policy-guesses/--no-policy-guesses",
                                        help="rounds k > 0: solve from the current policy's closed loops, with "
                                             "the guard of ocfactory generate --guess-policy [off: cold]"),
    mine: Optional[int] = typer.Option(None, "--mine", help="regret mining after fine-tuning: fresh states solved "
                                       "from the policy's loops, the highest-regret ones as anchors of more "
                                       "fine-tuning (0: none) [0]"),
    mine_top: Optional[int] = typer.Option(None, "--mine-top", help="mined states kept as anchors [256]"),
    mine_iters: Optional[int] = typer.Option(None, "--mine-iters", help="fine-tuning iterations of the mining "
                                             "stage; its last iterate is the final policy [100]"),
    mine_seed: Optional[int] = typer.Option(None, "--mine-seed", help="sampling seed of the mined states [777]"),
):
    """The whole recipe: adaptive rounds, polish, fine-tuning, a fresh test set solved with
    restarts, evaluation with baselines; prints the cost-ratio table and the compute used."""
    from learner.workflows.fit import FitConfig, fit as _fit

    cfg = FitConfig(**_given(n=n, jobs=jobs, seed=seed, epochs=epochs, later_epochs=later_epochs,
                             polish_epochs=polish_epochs, finetune_iters=finetune_iters,
                             finetune_batch=finetune_batch, finetune_lr=finetune_lr, n_test=n_test, test_seed=test_seed,
                             test_restarts=test_restarts, n_sweep=n_sweep, head=head, gain_weight=gain_weight,
                             restarts=restarts, anchors=anchors, recipe=recipe, policy_guesses=policy_guesses, mine=mine,
                             mine_top=mine_top, mine_iters=mine_iters, mine_seed=mine_seed, grid=tuple(parse_floats(grid, "--grid")) if grid is not None else None)).validate()
    prob = make_problem(problem, domain, T)
    cfg.adaptive_config(prob)  # every stage's settings checked before any work
    _fit(prob, out, cfg, log=typer.echo)


# --------------------------------------------------------------------------- oclearn ppo
@learn_app.command()
@cli_errors
def ppo(
    problem: str = typer.Option(..., "--problem", "-p", help="sat|satellite|quad|quadrotor|lq|module:Class"),
    domain: Optional[str] = typer.Option(None, help="problem domain (quadrotor: large|small)"),
    T: Optional[float] = typer.Option(None, "--T", help="final time [s] (default: the problem's)"),
    out: str = typer.Option("ppo.zip", "--out", help="the SB3 model (.zip); also OUT.last.zip (resumable)"),
    timesteps: Optional[int] = typer.Option(None, "--timesteps", help="environment steps in all"),
    envs: Optional[int] = typer.Option(None, "--envs", help="environments stepped at once (batched torch)"),
    dt: Optional[float] = typer.Option(None, "--dt", help="control hold [s]"),
    lr: Optional[float] = typer.Option(None, "--lr", help="Adam learning rate"),
    seed: Optional[int] = typer.Option(None, "--seed", help="networks, action noise and initial states"),
    eval_every: Optional[int] = typer.Option(None, "--eval-every", help="steps between validations of the "
                                             "deterministic policy; OUT is the best one (0: none, OUT is the last)"),
    resume: bool = typer.Option(False, "--resume", help="continue from OUT.last.zip"),
):
    """Reinforcement learning baseline: stable-baselines3 PPO on the problem's batched environment
    (the paper's appendix settings; needs the rl extra). Evaluate with `oclearn evaluate --policy OUT`."""
    from dataclasses import replace

    try:
        from learner.rl.ppo import PPOConfig, train_ppo
    except ImportError:
        raise ValueError("PPO needs the rl extra: pip install -e .[rl]") from None
    cfg = PPOConfig()
    over = {k: v for k, v in dict(total_timesteps=timesteps, n_envs=envs, learning_rate=lr, seed=seed,
                                  eval_every=eval_every).items()
            if v is not None}
    cfg = replace(cfg, **over, env=replace(cfg.env, dt=dt) if dt is not None else cfg.env).validate()
    prob = make_problem(problem, domain, T)
    path = train_ppo(prob, cfg, out, resume=resume)
    typer.echo(f"PPO model written to {path}")


# --------------------------------------------------------------------------- oclearn demo
@learn_app.command("demo")
@cli_errors
def learn_demo(
    out: Optional[str] = typer.Option(None, "--out", help="directory for data, policies and the report [demo]"),
    n_train: Optional[int] = typer.Option(None, "--n-train", help="training trajectories"),
    n_val: Optional[int] = typer.Option(None, "--n-val", help="held-out validation states"),
    jobs: Optional[int] = typer.Option(None, "--jobs", help="solver processes"),
    epochs: Optional[int] = typer.Option(None, "--epochs", help="supervised epochs"),
    finetune_iters: Optional[int] = typer.Option(None, "--finetune-iters", help="fine-tuning iterations"),
    finetune_batch: Optional[int] = typer.Option(None, "--finetune-batch", help="initial states per iteration"),
    seed: Optional[int] = typer.Option(None, "--seed"),
):
    """The main job: satellite data -> pretrain -> fine-tune -> evaluate (under a minute on 2 cores)."""
    from learner.workflows.pipeline import DemoConfig, run_pipeline_demo

    run_pipeline_demo(DemoConfig(**_given(out=out, n_train=n_train, n_val=n_val, jobs=jobs, epochs=epochs,
                                          finetune_iters=finetune_iters, finetune_batch=finetune_batch,
                                          seed=seed)), echo=typer.echo)


if __name__ == "__main__":  # pragma: no cover
    factory_app()
