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


def cli_cpu(app: str, args: str) -> float:
    """CPU seconds of one ``ocfactory`` (``app`` "factory") or ``oclearn`` ("learn") command line
    run from the repository root; exits with its output's tail when it fails."""
    import resource
    import shlex
    import sys

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    p = subprocess.run([sys.executable, "-c", f"from cli import {app}_app; {app}_app()", *shlex.split(args)],
                       cwd=ROOT, capture_output=True, text=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        sys.exit(f"{args} failed ({p.returncode}):\n{p.stdout[-2000:]}{p.stderr[-2000:]}")
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


class Recorded:
    """A benchmark's command steps kept in ``folder``: each step's CPU seconds in
    ``folder/cpu.json``; a rerun into the same folder reuses a step whose output exists (its CPU
    as recorded when it ran), and refuses a folder made with other ``settings``."""

    def __init__(self, folder: str, settings: dict):
        import json
        import sys

        self.folder, self.path = folder, os.path.join(folder, "cpu.json")
        self.done = json.load(open(self.path)) if os.path.exists(self.path) else {}
        if self.done.setdefault("settings", settings) != settings:
            sys.exit(f"{folder} was made with {self.done['settings']}, not {settings}: give another folder")

    def run(self, app: str, args: str, output: str, cpu_of=None) -> str:
        """Run (or reuse) one step; returns its report row ``| `command` | CPU |`` (the folder
        written DIR).  ``cpu_of(output)``: the step's CPU seconds by its own account instead."""
        import json

        key = args.replace(self.folder, "DIR")
        if key not in self.done or not os.path.exists(output):
            cpu = cli_cpu(app, args)
            self.done[key] = cpu_of(output) if cpu_of else cpu
            with open(self.path, "w") as fh:
                json.dump(self.done, fh, indent=1)
        return f"| `{'ocfactory' if app == 'factory' else 'oclearn'} {key}` | {self.done[key]:.0f} |"
