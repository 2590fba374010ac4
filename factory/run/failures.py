"""What failed in a run, in one line: the counts by reason and where the failures concentrate.

Used by ``ocfactory generate`` (its summary and its exit status) and by the rounds of ``oclearn
adaptive`` / ``fit``, which refuse to train on data that misses more than an allowed fraction of
its states: those are exactly the hard states a policy most needs.
"""
from __future__ import annotations

import numpy as np

#: a half of the states counts as where failures concentrate when its failure rate is at least
#: this much (a difference of fractions) above the other half's
CONCENTRATION = 0.1
#: fewer failures than this are too few to say where they lie
MIN_FAILURES = 5


def reasons_text(failed_by_reason: dict[str, int]) -> str:
    """``{"not verified": 3, "ipopt failed": 2}`` -> ``"3 not verified, 2 ipopt failed"`` (most first)."""
    return ", ".join(f"{v} {k}" for k, v in sorted(failed_by_reason.items(), key=lambda kv: -kv[1]))


def failure_region(x0: np.ndarray, failed: np.ndarray, names=()) -> str:
    """Where the failed states (``failed`` (R,) bool) of the initial states ``x0`` (R, n) lie: the
    half of the states (one component above or below its median) whose failure rate most exceeds
    the other half's, or that they are spread over the states."""
    x0, failed = np.asarray(x0, float), np.asarray(failed, bool)
    if not failed.any():
        return "none failed"
    if failed.all():
        return "every state failed"
    if failed.sum() < MIN_FAILURES:
        return f"too few failures to say where they lie ({int(failed.sum())} of {len(failed)})"
    best = (0.0, "")
    for i in range(x0.shape[1]):
        med = float(np.median(x0[:, i]))
        upper = x0[:, i] > med
        for side, mask in ((">", upper), ("<=", ~upper)):
            if not mask.any() or mask.all():
                continue
            rate, rest = float(failed[mask].mean()), float(failed[~mask].mean())
            if rate - rest > best[0]:
                name = names[i] if i < len(names) and names[i] else f"x{i}"
                best = (rate - rest, f"failures concentrate where {name} {side} {med:.3g} ({rate:.0%} of those "
                                     f"states failed, {rest:.0%} of the others)")
    if best[0] < CONCENTRATION:
        return (f"failures spread over the states (no half of a component fails {CONCENTRATION:.0%} of its states "
                f"more than the other half)")
    return best[1]


def too_many_failures(what: str, rows: int, failed: int, failed_by_reason: dict[str, int], allowed: float,
                      region: str = "") -> str | None:
    """The one-line error when more than ``allowed`` of ``rows`` failed, else None."""
    if rows == 0 or failed <= allowed * rows:
        return None
    where = f"; {region}" if region else ""
    return (f"{what}: {failed} of {rows} states failed ({reasons_text(failed_by_reason)}), more than "
            f"--allow-failures {allowed:g} allows{where}")
