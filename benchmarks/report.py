"""What the benchmarks share: the repository root, the machine's load, and writing a report."""
from __future__ import annotations

import os
import subprocess

#: The repository root: benchmarks run from it (``python -m benchmarks.NAME``) and name their
#: files relative to it.
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load() -> str:
    """``uptime``'s line (the load average), or "?" where it is not available."""
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "?"


def machine(load_line: str) -> str:
    """How loaded the 2-core machine was, from an ``uptime`` line: "the 2-core machine, otherwise
    idle (load average 0.98)" below a 1-minute load average of 1.5, else "the shared 2-core
    machine, under load from other processes (load average 8.7)"."""
    try:
        avg = float(load_line.split("load average:")[1].split(",")[0])
    except (IndexError, ValueError):
        return "the 2-core machine (load not known)"
    if avg < 1.5:
        return f"the 2-core machine, otherwise idle (load average {avg:.2f})"
    return f"the shared 2-core machine, under load from other processes (load average {avg:.2f})"


def emit(text: str, out: str | None) -> None:
    """Print a report and, if ``out`` is given, write it there (creating its folder)."""
    print(text)
    if out:
        os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
        with open(out, "w") as f:
            f.write(text)
