"""Command-line entry points: ``ocfactory`` (open-loop solutions, datasets) and ``oclearn``.

Every command turns bad input (ValueError, missing files) into one line on stderr and exit
code 2, never a traceback.
"""
from __future__ import annotations

import functools
import os
import sys
from typing import Optional

import typer

factory_app = typer.Typer(add_completion=False, no_args_is_help=True,
                          help="ocfactory: solve open-loop optimal control problems and build HDF5 datasets.")
learn_app = typer.Typer(add_completion=False, no_args_is_help=True,
                        help="oclearn: train, fine-tune and evaluate neural feedback controllers.")


@factory_app.callback()
def _factory_main():
    """ocfactory: solve open-loop optimal control problems and build HDF5 datasets."""


@learn_app.callback()
def _learn_main():
    """oclearn: train, fine-tune and evaluate neural feedback controllers."""


def fail(msg: str, code: int = 2):
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code)


def cli_errors(fn):
    """Decorator: ValueError / OSError / KeyError -> one-line error, exit code 2."""

    @functools.wraps(fn)
    def wrapper(*a, **kw):
        try:
            return fn(*a, **kw)
        except (typer.Exit, typer.Abort, SystemExit):
            raise
        except (ValueError, OSError, KeyError) as e:
            msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            fail(msg)

    return wrapper


def parse_floats(text: str, what: str) -> list[float]:
    try:
        return [float(v) for v in text.replace(";", ",").split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{what} must be comma-separated numbers, got {text!r}") from None


def make_problem(problem: str, domain: Optional[str], T: Optional[float]):
    from factory.problems import get_problem

    return get_problem(problem, domain=domain, T=T)


# --------------------------------------------------------------------------- ocfactory demo
@factory_app.command()
@cli_errors
def demo(count: int = typer.Option(3, help="states per setting"), seed: int = typer.Option(0)):
    """The main job on a small embedded default (see README)."""
    from factory.demo import run_demo

    if count <= 0:
        raise ValueError(f"count must be > 0, got {count}")
    run_demo(count, seed, echo=typer.echo)


# --------------------------------------------------------------------------- ocfactory solve
@factory_app.command()
@cli_errors
def solve(
    problem: str = typer.Option(..., "--problem", "-p", help="sat|satellite|quad|quadrotor|lq|module:Class"),
    x0: str = typer.Option(..., "--x0", help="initial state, comma-separated (n numbers)"),
    domain: Optional[str] = typer.Option(None, help="problem domain (quadrotor: large|small)"),
    T: Optional[float] = typer.Option(None, "--T", help="final time [s] (default: the problem's)"),
    t0: float = typer.Option(0.0, "--t0", help="start time [s]"),
    N: Optional[int] = typer.Option(None, "--N", help="collocation intervals"),
    degree: int = typer.Option(4, help="collocation degree"),
    scheme: str = typer.Option("legendre", help="legendre|radau"),
    marching: str = typer.Option("auto", help="auto|none|space|time"),
    restarts: int = typer.Option(0, help="extra solves from perturbed guesses (best kept)"),
    plot: Optional[str] = typer.Option(None, "--plot", help="write a PNG of states and controls"),
):
    """Solve one open-loop problem and print its cost, status and time."""
    from factory import solve as _solve

    prob = make_problem(problem, domain, T)
    sol = _solve(prob, parse_floats(x0, "x0"), t0=t0, N=N, degree=degree, scheme=scheme, marching=marching,
                 restarts=restarts)
    typer.echo(f"problem {prob.name} {prob.params_json()}")
    typer.echo(f"status {sol.status}  J {sol.J:.10g}  ipopt {sol.ipopt_status}  iterations {sol.iterations}  "
               f"method {sol.method}  defect {sol.defect:.2e}  time {sol.solve_time:.3f} s")
    if plot:
        from factory.plotting import plot_solution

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
    jobs: int = typer.Option(1, "--jobs", "-j", help="worker processes (loky) or parallel tasks (dask)"),
    seed: int = typer.Option(0, help="seed of the sampled initial states"),
    domain: Optional[str] = typer.Option(None, help="problem domain (quadrotor: large|small)"),
    T: Optional[float] = typer.Option(None, "--T", help="final time [s] (default: the problem's)"),
    initial_states: Optional[str] = typer.Option(None, "--initial-states",
                                                 help="solve these states: .npy, .csv or an HDF5 file's x0"),
    start_time: float = typer.Option(0.0, "--start-time", help="start time t0: solve on [t0, T]"),
    points: int = typer.Option(101, "--points", help="samples per trajectory (K equally spaced times t0..T)"),
    backend: str = typer.Option("loky", help="loky (local processes) | dask (a dask.distributed cluster)"),
    scheduler: Optional[str] = typer.Option(None, help="dask scheduler address, e.g. tcp://HOST:8786"),
    N: Optional[int] = typer.Option(None, "--N", help="collocation intervals"),
    degree: Optional[int] = typer.Option(None, help="collocation degree [4]"),
    scheme: Optional[str] = typer.Option(None, help="legendre|radau [legendre]"),
    tol: Optional[float] = typer.Option(None, help="IPOPT tolerance [1e-9]"),
    max_iter: Optional[int] = typer.Option(None, "--max-iter", help="IPOPT iterations per NLP [500]"),
    marching: Optional[str] = typer.Option(None, help="auto|none|space|time [auto]"),
    restarts: Optional[int] = typer.Option(None, help="extra solves from perturbed guesses, best kept [0]"),
    defect_tol: Optional[float] = typer.Option(None, "--defect-tol", help="largest accepted verification defect"),
    warm: str = typer.Option("fallback", "--warm", help="warm start from the nearest solved neighbour: "
                                                          "fallback (after a failed cold solve) | first | best | off"),
    refine: Optional[int] = typer.Option(None, help="re-solves with doubled N after a failed verification [1]"),
    chunk_size: Optional[int] = typer.Option(None, "--chunk-size", help="states per worker task"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing file made otherwise"),
    append: bool = typer.Option(False, "--append", help="add other initial states to an existing file"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar or summary"),
):
    """Solve many open-loop problems in parallel into a resumable HDF5 file (see datasets/README.md)."""
    from factory.collocation import SolverOptions
    from factory.generate import generate as _generate, load_initial_states

    if n is not None and n <= 0:
        raise ValueError(f"--n must be >= 1, got {n}")
    if jobs <= 0:
        raise ValueError(f"--jobs must be >= 1, got {jobs}")
    if initial_states is None and n is None:
        raise ValueError("give --n (sampled states) or --initial-states FILE")
    prob = make_problem(problem, domain, T)
    if out is None:  # datasets live in datasets/ by default
        dom = getattr(prob, "domain", None)
        out = os.path.join("datasets", f"{prob.name}{'_' + dom if dom else ''}_T{prob.T:g}.h5")
        os.makedirs("datasets", exist_ok=True)
    x0s = load_initial_states(initial_states, prob.n) if initial_states else None
    given = {"N": N, "degree": degree, "scheme": scheme, "tol": tol, "max_iter": max_iter, "marching": marching,
             "restarts": restarts, "defect_tol": defect_tol, "refine": refine}
    # unset options keep SolverOptions' defaults, so the CLI and the Python API make the same files
    opts = SolverOptions(**{k: v for k, v in given.items() if v is not None}).validate()
    res = _generate(prob, x0s, out=out, n=n, seed=seed if initial_states is None else None, t0=start_time,
                    points=points, jobs=jobs, options=opts, backend=backend, scheduler=scheduler, quiet=quiet,
                    overwrite=overwrite, append=append, warm=warm,
                    chunk_size=chunk_size)
    if res["file_rows"] and res["file_ok"] == 0:
        raise typer.Exit(1)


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

    from factory.dataset import check_file, format_summary, summarize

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
    from factory.dataset import merge as _merge

    s = _merge(files, out, overwrite=overwrite)
    typer.echo(f"{out}: {s['rows']} rows (ok {s['ok']}, failed {s['failed']}) from {len(files)} files")


# --------------------------------------------------------------------------- oclearn (learner)
def _progress_default() -> bool:
    return sys.stderr.isatty()


def _net_over(width, depth, activation) -> dict:
    return {k: v for k, v in {"width": width, "depth": depth, "activation": activation}.items() if v is not None}


@learn_app.command()
@cli_errors
def pretrain(
    data: str = typer.Option(..., "--data", help="training trajectories (HDF5 from ocfactory)"),
    out: str = typer.Option("pre.pt", "--out", help="best policy; also OUT.last.pt (resumable) and OUT.csv"),
    val_data: Optional[str] = typer.Option(None, "--val-data", help="validation trajectories (HDF5)"),
    epochs: Optional[int] = typer.Option(None, help="epochs (default: the paper's for the problem)"),
    lr: Optional[float] = typer.Option(None, help="Adam learning rate"),
    batch: Optional[int] = typer.Option(None, help="samples per step"),
    lr_step: Optional[int] = typer.Option(None, "--lr-step", help="StepLR period [epochs]"),
    lr_gamma: Optional[float] = typer.Option(None, "--lr-gamma", help="StepLR factor"),
    val_every: Optional[int] = typer.Option(None, "--val-every", help="epochs between validations"),
    seed: Optional[int] = typer.Option(None, help="random seed"),
    width: Optional[int] = typer.Option(None, help="hidden units per layer (64)"),
    depth: Optional[int] = typer.Option(None, help="hidden layers (3)"),
    activation: Optional[str] = typer.Option(None, help="tanh|relu|elu|silu|gelu|softplus"),
    dtype: Optional[str] = typer.Option(None, help="float32|float64"),
    device: Optional[str] = typer.Option(None, help="cpu|cuda"),
    resume: bool = typer.Option(False, "--resume", help="continue from OUT.last.pt"),
    progress: Optional[bool] = typer.Option(None, "--progress/--no-progress", help="progress bar"),
):
    """Supervised pre-training: MSE on scaled u over the (t, x, u) samples of ok trajectories."""
    from learner.config import SLConfig
    from learner.data import read_problem_description
    from learner.train import pretrain as _pretrain

    from factory.problems import from_description

    desc = read_problem_description(data)
    cfg = SLConfig.for_problem(from_description(desc), epochs=epochs, lr=lr, batch=batch, lr_step=lr_step,
                               lr_gamma=lr_gamma, val_every=val_every, seed=seed, dtype=dtype, device=device,
                               **_net_over(width, depth, activation))
    _pretrain(data, out, cfg, val_data=val_data, resume=resume,
              progress=_progress_default() if progress is None else progress, log=typer.echo)


_DO_OPTS = dict(
    iters=typer.Option(None, help="iterations"),
    batch=typer.Option(None, help="initial states per iteration"),
    lr=typer.Option(None, help="Adam learning rate"),
    lr_final=typer.Option(None, "--lr-final", help="cosine decay of lr down to this value"),
    method=typer.Option(None, help="rk23|rk45 (adaptive) or rk4|midpoint|euler with --step-size"),
    rtol=typer.Option(None, help="rollout rtol (1e-5)"),
    atol=typer.Option(None, help="rollout atol (1e-5)"),
    step_size=typer.Option(None, "--step-size", help="fixed step (s) instead of adaptive"),
    val_every=typer.Option(None, "--val-every", help="iterations between validations"),
    n_val=typer.Option(None, "--n-val", help="validation initial states"),
    clip_grad=typer.Option(None, "--clip-grad", help="max gradient norm"),
    noise=typer.Option(None, help="measurement noise sigma (controller sees x + U(-sigma, sigma))"),
    seed=typer.Option(None, help="random seed"),
    dtype=typer.Option(None, help="float32|float64"),
    device=typer.Option(None, help="cpu|cuda"),
    compile=typer.Option(None, "--compile/--no-compile", help="torch.compile the rollout steps (~1 min once, then faster)"),
    loss=typer.Option(None, "--loss", help="mean (batch mean of J) | log (batch mean of log J)"),
    margin=typer.Option(None, "--margin", help="draw training x0 from the box widened by this fraction per side"),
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
    margin: Optional[float] = _DO_OPTS["margin"],
    width: Optional[int] = typer.Option(None, help="hidden units per layer (64)"),
    depth: Optional[int] = typer.Option(None, help="hidden layers (3)"),
    activation: Optional[str] = typer.Option(None, help="tanh|relu|elu|silu|gelu|softplus"),
    resume: bool = typer.Option(False, "--resume", help="continue from OUT.last.pt"),
    progress: Optional[bool] = typer.Option(None, "--progress/--no-progress", help="progress bar"),
):
    """Direct policy optimisation from a random policy: loss = mean closed-loop J of fresh x0 batches."""
    from learner.config import DOConfig
    from learner.train import direct as _direct

    prob = make_problem(problem, domain, T)
    cfg = DOConfig.for_problem(prob, iters=iters, batch=batch, lr=lr,
                               lr_final=lr_final, method=method, rtol=rtol, atol=atol, step_size=step_size,
                               val_every=val_every, n_val=n_val, clip_grad=clip_grad, noise=noise, seed=seed,
                               dtype=dtype, device=device, compile=compile, loss=loss, margin=margin,
                               **_net_over(width, depth, activation))
    _direct(prob, out, cfg, resume=resume, progress=_progress_default() if progress is None else progress,
            log=typer.echo)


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
    margin: Optional[float] = _DO_OPTS["margin"],
    resume: bool = typer.Option(False, "--resume", help="continue from OUT.last.pt"),
    progress: Optional[bool] = typer.Option(None, "--progress/--no-progress", help="progress bar"),
):
    """Fine-tune a pre-trained policy with the direct objective (Pre-train and Fine-tune)."""
    from learner.config import FinetuneConfig
    from learner.policy import Policy
    from learner.train import finetune as _finetune

    pi = Policy.load(policy)
    prob = pi.make_problem()
    cfg = FinetuneConfig.for_problem(prob, iters=iters, batch=batch, lr=lr,
                                     lr_final=lr_final, method=method, rtol=rtol, atol=atol, step_size=step_size,
                                     val_every=val_every, n_val=n_val, clip_grad=clip_grad, noise=noise, seed=seed,
                                     dtype=dtype, device=device, compile=compile, loss=loss, margin=margin)
    _finetune(pi, out, cfg, problem=prob, resume=resume,
              progress=_progress_default() if progress is None else progress, log=typer.echo)


@learn_app.command()
@cli_errors
def export(
    policy: str = typer.Option(..., "--policy", help="policy checkpoint"),
    fmt: str = typer.Option("onnx", "--format", help="onnx|torchscript"),
    out: Optional[str] = typer.Option(None, "--out", help="output file (default: POLICY with .onnx / .ts)"),
):
    """Export a policy (t (B,), x (B, n) -> u (B, m), float32) to ONNX or TorchScript."""
    from learner.export import export_policy

    if fmt.lower() not in ("onnx", "torchscript"):
        raise ValueError(f"unknown export format {fmt!r} (onnx or torchscript)")
    if out is None:
        stem = policy[:-3] if policy.endswith(".pt") else policy
        out = stem + (".onnx" if fmt.lower() == "onnx" else ".ts")
    export_policy(policy, out, fmt)
    typer.echo(f"exported {policy} -> {out} ({fmt})")


# --------------------------------------------------------------------------- oclearn evaluate
@learn_app.command()
@cli_errors
def evaluate(
    policy: list[str] = typer.Option([], "--policy", help="policy checkpoint (repeat for several)"),
    data: Optional[str] = typer.Option(None, "--data", help="ocfactory HDF5 file of validation states with J*"),
    out: str = typer.Option("report", "--out", help="report directory"),
    noise: str = typer.Option("0", "--noise", help="noise levels sigma, comma-separated"),
    baselines: str = typer.Option("zero,lqr", "--baselines", help="zero,lqr or '' for none"),
    seed: int = typer.Option(0, "--seed"),
    initial_states: Optional[str] = typer.Option(None, "--initial-states", help=".npy/.csv initial states"),
    reference_costs: Optional[str] = typer.Option(None, "--reference-costs", help=".npy/.csv optimal costs"),
    problem: Optional[str] = typer.Option(None, "--problem", help="problem (default: from the data or policy)"),
    domain: Optional[str] = typer.Option(None, help="problem domain"),
    T: Optional[float] = typer.Option(None, "--T", help="final time"),
    rtol: float = typer.Option(1e-10, help="evaluation integrator tolerance (DOP853, rtol = atol)"),
    noise_rate: float = typer.Option(50.0, help="zero-order-hold rate of the noise [Hz]"),
):
    """Cost ratios J / J* of policies and baselines on validation states: tables, CDFs, CSV."""
    from learner.evaluation import EvalConfig, run_evaluation

    noises = parse_floats(noise, "--noise")
    if any(s < 0 for s in noises) or not noises:
        raise ValueError("--noise levels must be >= 0")
    prob = make_problem(problem, domain, T) if problem else None
    cfg = EvalConfig(rtol=rtol, atol=rtol, noise_rate=noise_rate, seed=seed)
    ev = run_evaluation(policy, data, out, noises, [b.strip() for b in baselines.split(",") if b.strip()],
                        seed, initial_states, reference_costs, prob, config=cfg, echo=typer.echo,
                        command="oclearn evaluate " + " ".join(sys.argv[2:]))
    from learner.report import markdown_table

    typer.echo(markdown_table(ev["results"]))
    typer.echo(f"report written to {out}/")


# --------------------------------------------------------------------------- oclearn adaptive
@learn_app.command()
@cli_errors
def adaptive(
    problem: str = typer.Option("quad", "--problem", "-p", help="problem name or module:Class"),
    domain: Optional[str] = typer.Option(None, help="problem domain (quadrotor: large|small)"),
    T: Optional[float] = typer.Option(None, "--T", help="final time [s]"),
    n: int = typer.Option(1000, "--n", help="initial states (as many as a uniform dataset's)"),
    grid: str = typer.Option("0,10,14,16", "--grid", help="time grid 0 < t_1 < ... < T"),
    jobs: int = typer.Option(2, "--jobs", help="factory worker processes"),
    out: str = typer.Option(..., "--out", help="directory of the run (resumable)"),
    seed: int = typer.Option(0, "--seed"),
    points: int = typer.Option(81, "--points", help="samples per trajectory"),
    epochs: Optional[int] = typer.Option(None, help="SL epochs of round 0 (default: the paper's)"),
    later_epochs: Optional[int] = typer.Option(None, "--later-epochs", help="SL epochs of later rounds"),
    lr: Optional[float] = typer.Option(None, help="SL learning rate"),
    batch: Optional[int] = typer.Option(None, help="SL batch"),
    width: Optional[int] = typer.Option(None, help="hidden units per layer (64)"),
    depth: Optional[int] = typer.Option(None, help="hidden layers (3)"),
    activation: Optional[str] = typer.Option(None, help="tanh|relu|elu|silu|gelu|softplus"),
    polish_epochs: int = typer.Option(0, "--polish-epochs",
                                      help="after the rounds, SL epochs on all the data at a decaying lr (0: none)"),
    polish_lr: float = typer.Option(1e-3, "--polish-lr", help="first lr of the polish (halved 3 times)"),
    finetune_iters: int = typer.Option(0, "--finetune-iters", help="fine-tune the final policy (0: no)"),
    finetune_batch: Optional[int] = typer.Option(None, "--finetune-batch"),
    finetune_lr: Optional[float] = typer.Option(None, "--finetune-lr"),
    finetune_lr_final: Optional[float] = typer.Option(None, "--finetune-lr-final", help="cosine decay down to this"),
    finetune_loss: Optional[str] = typer.Option(None, "--finetune-loss", help="mean | log"),
    finetune_margin: Optional[float] = typer.Option(None, "--finetune-margin", help="widen the sampling box"),
    N: Optional[int] = typer.Option(None, "--N", help="collocation intervals"),
    quiet: bool = typer.Option(False, "--quiet"),
):
    """IVP-enhanced adaptive sampling: solve, train, simulate to t_k, solve from there, retrain."""
    from factory.collocation import SolverOptions
    from learner.adaptive import AdaptiveConfig, adaptive as _adaptive
    from learner.config import FinetuneConfig, SLConfig

    prob = make_problem(problem, domain, T)
    g = parse_floats(grid, "--grid")
    sl = SLConfig.for_problem(prob, sampling="adaptive", epochs=epochs, lr=lr,
                              batch=batch, seed=seed, **_net_over(width, depth, activation))
    if polish_epochs < 0:
        raise ValueError("--polish-epochs must be >= 0")
    polish = sl.polish(polish_epochs, polish_lr) if polish_epochs else None
    ft = None
    if finetune_iters < 0:
        raise ValueError("--finetune-iters must be >= 0")
    if finetune_iters:
        ft = FinetuneConfig.for_problem(prob, iters=finetune_iters,
                                        batch=finetune_batch, lr=finetune_lr, lr_final=finetune_lr_final,
                                        loss=finetune_loss, margin=finetune_margin, seed=seed)
    cfg = AdaptiveConfig(n=n, grid=tuple(g), jobs=jobs, seed=seed, points=points, sl=sl, later_epochs=later_epochs,
                         polish=polish, finetune=ft)
    meta = _adaptive(prob, out, cfg, options=SolverOptions(N=N), quiet=quiet, log=typer.echo)
    typer.echo(f"final policy: {meta['final']}")


# --------------------------------------------------------------------------- oclearn demo
@learn_app.command("demo")
@cli_errors
def learn_demo(
    out: str = typer.Option("demo", "--out", help="directory for data, policies and the report"),
    n_train: int = typer.Option(100, "--n-train"),
    n_val: int = typer.Option(100, "--n-val"),
    jobs: int = typer.Option(2, "--jobs"),
    epochs: int = typer.Option(100, "--epochs"),
    finetune_iters: int = typer.Option(20, "--finetune-iters"),
    finetune_batch: int = typer.Option(256, "--finetune-batch"),
    seed: int = typer.Option(0, "--seed"),
):
    """The main job: satellite data -> pretrain -> fine-tune -> evaluate (a few minutes)."""
    from learner.pipeline import DemoConfig, run_demo

    if min(n_train, n_val, jobs, epochs, finetune_batch) <= 0 or finetune_iters < 0:
        raise ValueError("sizes must be positive")
    run_demo(DemoConfig(out, n_train, n_val, jobs, epochs, finetune_iters, finetune_batch, seed), echo=typer.echo)


def main_factory():  # pragma: no cover
    factory_app()


def main_learn():  # pragma: no cover
    learn_app()


if __name__ == "__main__":  # pragma: no cover
    factory_app()
