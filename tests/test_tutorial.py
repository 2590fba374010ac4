"""docs/tutorial.py runs top to bottom, as a user would run it, and its policies are near-optimal."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

TUTORIAL = Path(__file__).resolve().parents[1] / "docs" / "tutorial.py"


def test_the_tutorial_runs_and_its_policies_are_near_optimal(tmp_path):
    run = subprocess.run([sys.executable, str(TUTORIAL)], cwd=tmp_path, capture_output=True, text=True, timeout=1500)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "60 of 60 training rows ok" in run.stdout
    means = {m[0].strip(): float(m[1]) for m in re.findall(r"^\s*(.+?) \(sigma 0\.0\): mean ([0-9.]+)", run.stdout, re.M)}
    assert set(means) == {"SL", "SL + FT", "zero", "lqr"}, run.stdout
    # tiny trainings (60 trajectories): near-optimal, far better than no control
    assert means["SL"] < 1.01 and means["SL + FT"] < 1.01 and means["zero"] > 100
    assert (tmp_path / "tutorial_run" / "report").is_dir() and (tmp_path / "tutorial_run" / "ft.pt").is_file()
