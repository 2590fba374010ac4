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


def main_factory():  # pragma: no cover
    factory_app()


def main_learn():  # pragma: no cover
    learn_app()


if __name__ == "__main__":  # pragma: no cover
    factory_app()
