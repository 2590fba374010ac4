"""The one reader of user files of initial states and of per-state numbers (costs).

    x0 = read_states("states.csv", n=6)     # (N, n) float64
    J = read_values("costs.npy")            # (N,) float64

Formats: ``.npy``; ``.csv`` / ``.txt`` (comma separated, an optional header line); ``.h5`` /
``.hdf5`` / ``.hdf`` (the ``x0`` dataset of an ocfactory trajectory file, or ``J`` for
:func:`read_values`, read by :func:`factory.storage.dataset.read_dataset`: format checked, shards of a
run in progress checked, rows in ``index`` order).
Anything unreadable is a one-line ``ValueError`` naming the file.
"""
from __future__ import annotations

import os

import numpy as np
from factory.storage.dataset import read_dataset

_HDF5 = (".h5", ".hdf5", ".hdf")


def _read(path: str | os.PathLike, what: str, dataset: str) -> np.ndarray:
    p = os.fspath(path)
    if not os.path.isfile(p):
        raise ValueError(f"cannot read {what}: no such file {p}")
    ext = os.path.splitext(p)[1].lower()
    try:
        if ext == ".npy":
            arr = np.load(p, allow_pickle=False)
        elif ext in (".csv", ".txt"):
            try:
                arr = np.loadtxt(p, delimiter=",", ndmin=2)
            except ValueError:  # a header line
                arr = np.loadtxt(p, delimiter=",", ndmin=2, skiprows=1)
        elif ext in _HDF5:
            try:
                arr = read_dataset(p, fields=[dataset])[dataset]
            except KeyError:
                raise ValueError(f"no dataset {dataset!r}") from None
        else:
            raise ValueError("unknown extension (use .npy, .csv or .h5)")
        arr = np.asarray(arr, dtype=float)
    except (OSError, ValueError, TypeError) as e:
        raise ValueError(f"cannot read {what} from {p}: {str(e).splitlines()[0] if str(e) else e}") from None
    return arr


def read_states(path: str | os.PathLike, n: int | None = None) -> np.ndarray:
    """Initial states (N, n) float64 from a .npy, .csv or HDF5 (``x0``) file.

    A single state of n numbers (a 1-D array or one csv line) gives (1, n) when ``n`` is given;
    with ``n`` the number of components is checked. ValueError if unreadable or of another shape.
    """
    arr = _read(path, "initial states", "x0")
    if arr.ndim == 1 and n is not None and arr.size == n:
        arr = arr.reshape(1, n)
    if arr.ndim != 2:
        raise ValueError(f"initial states in {os.fspath(path)} must be a 2-D array (N, n), got shape {arr.shape}")
    if n is not None and arr.shape[1] != n:
        raise ValueError(f"initial states in {os.fspath(path)} have {arr.shape[1]} components, the problem has n={n}")
    return arr


def read_values(path: str | os.PathLike, what: str = "values") -> np.ndarray:
    """One number per state (N,) float64 (e.g. reference costs) from a .npy, .csv or HDF5 (``J``) file:
    a column, a row or a flat array. ValueError if unreadable or not one-dimensional."""
    arr = _read(path, what, "J")
    if arr.ndim == 2 and 1 in arr.shape:
        arr = arr.reshape(-1)
    if arr.ndim != 1:
        raise ValueError(f"{what} in {os.fspath(path)} must be one number per state, got shape {arr.shape}")
    return arr
