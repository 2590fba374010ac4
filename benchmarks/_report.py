"""Small helpers the benchmark scripts share: the machine's load, and writing a report."""
from __future__ import annotations

import os
import subprocess


def load() -> str:
    """``uptime``'s line (the load average), or "?" where it is not available."""
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "?"


def emit(text: str, out: str | None) -> None:
    """Print a report and, if ``out`` is given, write it there (creating its folder)."""
    print(text)
    if out:
        os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
        with open(out, "w") as f:
            f.write(text)
