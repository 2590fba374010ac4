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

    desc = read_problem_description(data)
    domain = desc.get("params", {}).get("domain")
    cfg = SLConfig.for_problem(desc["problem"], domain, epochs=epochs, lr=lr, batch=batch, lr_step=lr_step,
                               lr_gamma=lr_gamma, val_every=val_every, seed=seed, dtype=dtype, device=device,
                               **_net_over(width, depth, activation))
    _pretrain(data, out, cfg, val_data=val_data, resume=resume,
              progress=_progress_default() if progress is None else progress, log=typer.echo)


def _do_config(cls, name, domain, **kw):
    return cls.for_problem(name, domain, **kw)


_DO_OPTS = dict(
    iters=typer.Option(None, help="iterations"),
    batch=typer.Option(None, help="initial states per iteration"),
    lr=typer.Option(None, help="Adam learning rate"),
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
)


@learn_app.command()
@cli_errors
def direct(
    problem: str = typer.Option(..., "--problem", "-p", help="sat|satellite|quad|quadrotor|lq|module:Class"),
    domain: Optional[str] = typer.Option(None, help="problem domain (quadrotor: large|small)"),
    T: Optional[float] = typer.Option(None, "--T", help="final time (s)"),
    out: str = typer.Option("do.pt", "--out", help="best policy; also OUT.last.pt (resumable) and OUT.csv"),
    iters: Optional[int] = _DO_OPTS["iters"], batch: Optional[int] = _DO_OPTS["batch"],
    lr: Optional[float] = _DO_OPTS["lr"], method: Optional[str] = _DO_OPTS["method"],
    rtol: Optional[float] = _DO_OPTS["rtol"], atol: Optional[float] = _DO_OPTS["atol"],
    step_size: Optional[float] = _DO_OPTS["step_size"], val_every: Optional[int] = _DO_OPTS["val_every"],
    n_val: Optional[int] = _DO_OPTS["n_val"], clip_grad: Optional[float] = _DO_OPTS["clip_grad"],
    noise: Optional[float] = _DO_OPTS["noise"], seed: Optional[int] = _DO_OPTS["seed"],
    dtype: Optional[str] = _DO_OPTS["dtype"], device: Optional[str] = _DO_OPTS["device"],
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
    cfg = DOConfig.for_problem(prob.name, getattr(prob, "domain", None), iters=iters, batch=batch, lr=lr,
                               method=method, rtol=rtol, atol=atol, step_size=step_size, val_every=val_every,
                               n_val=n_val, clip_grad=clip_grad, noise=noise, seed=seed, dtype=dtype,
                               device=device, **_net_over(width, depth, activation))
    _direct(prob, out, cfg, resume=resume, progress=_progress_default() if progress is None else progress,
            log=typer.echo)


@learn_app.command()
@cli_errors
def finetune(
    policy: str = typer.Option(..., "--policy", help="pre-trained policy checkpoint"),
    out: str = typer.Option("ft.pt", "--out", help="best policy; also OUT.last.pt (resumable) and OUT.csv"),
    iters: Optional[int] = _DO_OPTS["iters"], batch: Optional[int] = _DO_OPTS["batch"],
    lr: Optional[float] = _DO_OPTS["lr"], method: Optional[str] = _DO_OPTS["method"],
    rtol: Optional[float] = _DO_OPTS["rtol"], atol: Optional[float] = _DO_OPTS["atol"],
    step_size: Optional[float] = _DO_OPTS["step_size"], val_every: Optional[int] = _DO_OPTS["val_every"],
    n_val: Optional[int] = _DO_OPTS["n_val"], clip_grad: Optional[float] = _DO_OPTS["clip_grad"],
    noise: Optional[float] = _DO_OPTS["noise"], seed: Optional[int] = _DO_OPTS["seed"],
    dtype: Optional[str] = _DO_OPTS["dtype"], device: Optional[str] = _DO_OPTS["device"],
    resume: bool = typer.Option(False, "--resume", help="continue from OUT.last.pt"),
    progress: Optional[bool] = typer.Option(None, "--progress/--no-progress", help="progress bar"),
):
    """Fine-tune a pre-trained policy with the direct objective (Pre-train and Fine-tune)."""
    from learner.config import FinetuneConfig
    from learner.policy import Policy
    from learner.train import finetune as _finetune

    pi = Policy.load(policy)
    prob = pi.make_problem()
    cfg = FinetuneConfig.for_problem(prob.name, getattr(prob, "domain", None), iters=iters, batch=batch, lr=lr,
                                     method=method, rtol=rtol, atol=atol, step_size=step_size,
                                     val_every=val_every, n_val=n_val, clip_grad=clip_grad, noise=noise, seed=seed,
                                     dtype=dtype, device=device)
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


def main_factory():  # pragma: no cover
    factory_app()


def main_learn():  # pragma: no cover
    learn_app()


if __name__ == "__main__":  # pragma: no cover
    factory_app()
