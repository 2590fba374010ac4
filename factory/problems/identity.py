"""The identity of a problem: its canonical name and the key that caches, files and checkpoints compare."""
from __future__ import annotations

import json

import numpy as np

CANONICAL_NAMES = {"sat": "satellite", "quad": "quadrotor"}  # the one alias table (short -> registry name)


def canonical_name(name: str) -> str:
    """The registry name of a built-in problem alias (``"sat"`` -> ``"satellite"``); others unchanged."""
    return CANONICAL_NAMES.get(name, name)


def normalised(v):
    """``v`` as plain JSON values, floats rounded to 12 significant digits, dict keys sorted."""
    if isinstance(v, (float, np.floating)):
        return float(f"{float(v):.12g}")
    if isinstance(v, (list, tuple, np.ndarray)):
        return [normalised(i) for i in (v.tolist() if isinstance(v, np.ndarray) else v)]
    if isinstance(v, dict):
        return {str(k): normalised(i) for k, i in sorted(v.items())}
    if isinstance(v, (np.integer,)):
        return int(v)
    return v


def problem_key(desc: dict, u_lb=None, u_ub=None, x_lb=None, x_ub=None) -> str:
    """Canonical identity string of a problem description ``{"problem": ..., "params": ...}``
    (as stored in files and checkpoints), aliases resolved, floats rounded to 12 digits; the
    control and state bounds where set."""
    body = {"problem": canonical_name(str(desc.get("problem"))), "params": normalised(desc.get("params", {}))}
    if u_lb is not None or u_ub is not None:
        body["bounds"] = [normalised(u_lb), normalised(u_ub)]
    if x_lb is not None or x_ub is not None:
        body["state_bounds"] = [normalised(x_lb), normalised(x_ub)]
    return json.dumps(body, sort_keys=True, separators=(",", ":"))
