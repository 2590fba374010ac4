"""Plots of open-loop solutions (matplotlib): a Figure to show or save, and a PNG writer.

:func:`solution_figure` draws into given axes or a new pyplot figure and returns the Figure;
:func:`plot_solution` writes it to a PNG file through a Figure of its own (no pyplot, no GUI
backend, so it works headless).  Neither selects a matplotlib backend.
"""
from __future__ import annotations

from typing import Any, Sequence

from factory.common.files import atomic_write


def _matplotlib() -> None:
    """ValueError (one line) unless matplotlib is installed."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise ValueError("plots need matplotlib (pip install matplotlib)") from None


def _label(names, units, i: int, symbol: str) -> str:
    """``"name [unit]"`` of component i; ``x3`` / ``u0`` where the problem names none, no
    brackets where it gives no unit."""
    name = names[i] if i < len(names) and names[i] else f"{symbol}{i}"
    return f"{name} [{units[i]}]" if i < len(units) and units[i] else name


def solution_figure(sol, axes: Sequence[Any] | None = None):
    """The states (top) and controls (bottom) of a Solution against t [time_unit]; returns the Figure.

    axes: two matplotlib Axes to draw into (states, controls); default: a new pyplot figure of
    two rows, laid out tight)."""
    _matplotlib()
    own = axes is None
    if own:
        import matplotlib.pyplot as plt

        _, axes = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    ax_x, ax_u = axes
    p = sol.problem
    for i in range(p.n):
        ax_x.plot(sol.t, sol.x[:, i], label=_label(p.state_names, p.state_units, i, "x"))
    for j in range(p.m):
        ax_u.plot(sol.t, sol.u[:, j], label=_label(p.control_names, p.control_units, j, "u"))
    ax_x.set_ylabel("state")
    ax_u.set_ylabel("control")
    ax_u.set_xlabel(f"t [{getattr(p, 'time_unit', 's')}]")
    ax_x.set_title(f"{p.name}: J = {sol.J:.6g} ({sol.status})")
    for ax in (ax_x, ax_u):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=4)
    if own:
        ax_x.figure.tight_layout()
    return ax_x.figure


def _save_png(fig, path: str, dpi: int) -> None:
    """Write the Figure ``fig`` to ``path`` as a PNG, atomically (:func:`factory.common.files.atomic_write`)."""
    with atomic_write(path, "plot") as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")


def plot_solution(sol, path: str) -> None:
    """Write a PNG with the states (top) and controls (bottom) of a Solution (atomically)."""
    _matplotlib()
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 7))
    solution_figure(sol, fig.subplots(2, 1, sharex=True))
    fig.tight_layout()
    _save_png(fig, path, 110)
