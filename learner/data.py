"""Reading the factory's HDF5 trajectory files (plain h5py, layout in the issue / SPEC).

Root attributes: ``format="ocfactory-trajectories"``, ``problem``, ``problem_params`` (JSON),
``n``, ``m``; datasets ``x0 (N, n)``, ``t0 (N,)``, ``J (N,)``, ``status (N,)`` (int8, 0 = ok),
``t (N, K)``, ``x (N, K, n)``, ``u (N, K, m)``, ``lam``, ``V``; failed rows are NaN.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np

FORMAT = "ocfactory-trajectories"


@dataclass
class Samples:
    """All (t, x, u) samples of the ok trajectories of one file.

    t: (S,) [s].  x: (S, n).  u: (S, m).  x0: (N_ok, n) initial states.  J: (N_ok,) optimal
    costs.  problem: description dict ``{"problem": name, "params": {...}}``.  path: the file.
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    x0: np.ndarray
    J: np.ndarray
    problem: dict
    path: str

    @property
    def n_trajectories(self) -> int:
        return int(self.x0.shape[0])

    def __len__(self) -> int:
        return int(self.t.shape[0])


def read_problem_description(path) -> dict:
    import h5py

    with h5py.File(path, "r") as f:
        return _desc(f, path)


def _desc(f, path) -> dict:
    fmt = f.attrs.get("format")
    if isinstance(fmt, bytes):
        fmt = fmt.decode()
    if fmt != FORMAT:
        raise ValueError(f"{path}: not an ocfactory trajectory file (format {fmt!r})")
    name = f.attrs["problem"]
    params = f.attrs.get("problem_params", "{}")
    name = name.decode() if isinstance(name, bytes) else str(name)
    params = params.decode() if isinstance(params, bytes) else str(params)
    return {"problem": name, "params": json.loads(params)}


def load_samples(path) -> Samples:
    """Read the ok rows of a trajectory file and flatten them into samples (ValueError if none)."""
    import h5py

    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no such data file: {path}")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise ValueError(f"{path}: cannot read as HDF5 ({e})") from None
    with f:
        desc = _desc(f, path)
        for key in ("t", "x", "u", "status"):
            if key not in f:
                raise ValueError(f"{path}: missing dataset {key!r}")
        status = np.asarray(f["status"][()]).reshape(-1)
        ok = status == 0
        t = np.asarray(f["t"][()], dtype=np.float64)[ok]
        x = np.asarray(f["x"][()], dtype=np.float64)[ok]
        u = np.asarray(f["u"][()], dtype=np.float64)[ok]
        x0 = np.asarray(f["x0"][()], dtype=np.float64)[ok] if "x0" in f else x[:, 0]
        J = np.asarray(f["J"][()], dtype=np.float64)[ok] if "J" in f else np.full(len(x0), np.nan)
    n, m = x.shape[-1], u.shape[-1]
    t, x, u = t.reshape(-1), x.reshape(-1, n), u.reshape(-1, m)
    fin = np.isfinite(t) & np.isfinite(x).all(1) & np.isfinite(u).all(1)
    t, x, u = t[fin], x[fin], u[fin]
    if t.size == 0:
        raise ValueError(f"{path}: no ok trajectories with finite samples")
    return Samples(t=t, x=x, u=u, x0=x0, J=J, problem=desc, path=path)
