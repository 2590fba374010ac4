"""Training samples from the factory's HDF5 trajectory files (read by ``factory.storage.dataset``).

Root attributes: ``format="ocfactory-trajectories"``, ``problem``, ``problem_params`` (JSON),
``n``, ``m``; datasets ``x0 (N, n)``, ``t0 (N,)``, ``J (N,)``, ``status (N,)`` (int8, 0 = ok),
``t (N, K)``, ``x (N, K, n)``, ``u (N, K, m)``, ``lam``, ``V``, ``index (N,)``; failed rows are
NaN.  Rows are taken in ``index`` order (``datasets/README.md``).  Optional ``gain (N, K, m, n)``
(``ocfactory generate --gains``): K = du*/dx at each sample, read into :attr:`Samples.gain`.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from factory.storage.dataset import read_dataset


@dataclass
class Samples:
    """All (t, x, u) samples of the ok trajectories of one file.

    t: (S,) [s].  x: (S, n).  u: (S, m).  x0: (N_ok, n) initial states.  J: (N_ok,) optimal
    costs.  problem: description dict ``{"problem": name, "params": {...}}``.  path: the file.
    gain: (S, m, n) the optimal feedback gains du*/dx at the samples (zero rows on controls at a
    bound), or None when the file has none.
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    x0: np.ndarray
    J: np.ndarray
    problem: dict
    path: str
    gain: np.ndarray | None = None

    @property
    def n_trajectories(self) -> int:
        return int(self.x0.shape[0])

    def __len__(self) -> int:
        return int(self.t.shape[0])


def load_samples(path) -> Samples:
    """Read the ok rows of a trajectory file (one open, rows in ``index`` order, so the samples
    do not depend on the order the solves finished in) and flatten them into samples (ValueError
    if none)."""
    path = os.fspath(path)
    try:
        d = read_dataset(path, ok_only=True, fields=["t", "x", "u", "status"], optional=["x0", "J", "gain"])
    except KeyError as e:
        raise ValueError(f"missing dataset: {e}") from None
    t = np.asarray(d["t"], dtype=np.float64)
    x = np.asarray(d["x"], dtype=np.float64)
    u = np.asarray(d["u"], dtype=np.float64)
    x0 = np.asarray(d["x0"], dtype=np.float64) if "x0" in d else x[:, 0]
    J = np.asarray(d["J"], dtype=np.float64) if "J" in d else np.full(len(x0), np.nan)
    n, m = x.shape[-1], u.shape[-1]
    t, x, u = t.reshape(-1), x.reshape(-1, n), u.reshape(-1, m)
    fin = np.isfinite(t) & np.isfinite(x).all(1) & np.isfinite(u).all(1)
    t, x, u = t[fin], x[fin], u[fin]
    if t.size == 0:
        raise ValueError(f"{path}: no ok trajectories with finite samples")
    gain = None
    if "gain" in d:
        g = np.asarray(d["gain"], dtype=np.float64)
        if g.shape[:2] != d["u"].shape[:2] or g.shape[2:] != (m, n):
            raise ValueError(f"{path}: dataset 'gain' has shape {g.shape}, expected (rows, points, {m}, {n})")
        g = g.reshape(-1, m, n)[fin]
        gain = g if np.isfinite(g).any() else None  # an all-NaN dataset: written without gains
    return Samples(t=t, x=x, u=u, x0=x0, J=J, problem=d["problem"], path=path, gain=gain)
