"""Plots of open-loop solutions (matplotlib, headless)."""
from __future__ import annotations
from factory.common.files import atomic_write


def plot_solution(sol, path: str) -> None:
    """Write a PNG with the states (top) and controls (bottom) of a Solution (atomically)."""

    try:
        import matplotlib
    except ImportError:
        raise ValueError("plots need matplotlib (pip install matplotlib)") from None

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = sol.problem
    fig, axes = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for i in range(p.n):
        unit = p.state_units[i] if i < len(p.state_units) else ""
        axes[0].plot(sol.t, sol.x[:, i], label=f"{p.state_names[i]} [{unit}]")
    for j in range(p.m):
        unit = p.control_units[j] if j < len(p.control_units) else ""
        axes[1].plot(sol.t, sol.u[:, j], label=f"{p.control_names[j]} [{unit}]")
    axes[0].set_ylabel("state")
    axes[1].set_ylabel("control")
    axes[1].set_xlabel("t [s]")
    axes[0].set_title(f"{p.name}: J = {sol.J:.6g} ({sol.status})")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=4)
    fig.tight_layout()
    with atomic_write(path, "plot") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
