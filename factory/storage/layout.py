"""The datasets of an ocfactory trajectory file: names, dtypes, shapes, fill values, chunking.

Shared by the writer (:mod:`factory.storage.dataset`), the commit machinery (:mod:`factory.storage.commit`)
and the readers; the public contract is ``datasets/README.md``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

FORMAT = "ocfactory-trajectories"
#: 1: rows in completion order, one file rewritten per commit.  2: a finished file has its rows
#: in ``index`` order and per-chunk Fletcher-32 checksums; a run in progress is a small
#: virtual-dataset master (attribute ``parts``) over shard files in ``FILE.parts/``.
FORMAT_VERSION = 2

# row datasets: name -> (dtype, trailing shape as a function of (K, n, m), fill value)
ROW_FIELDS: dict[str, tuple[str, Callable[[int, int, int], tuple], Any]] = {
    "x0": ("f8", lambda K, n, m: (n,), np.nan),
    "t0": ("f8", lambda K, n, m: (), np.nan),
    "J": ("f8", lambda K, n, m: (), np.nan),
    "status": ("i1", lambda K, n, m: (), 3),
    "t": ("f8", lambda K, n, m: (K,), np.nan),
    "x": ("f8", lambda K, n, m: (K, n), np.nan),
    "u": ("f8", lambda K, n, m: (K, m), np.nan),
    "lam": ("f8", lambda K, n, m: (K, n), np.nan),
    "V": ("f8", lambda K, n, m: (K,), np.nan),
    "solve_time": ("f8", lambda K, n, m: (), np.nan),
    "iterations": ("i4", lambda K, n, m: (), 0),
    "defect": ("f8", lambda K, n, m: (), np.nan),
    "round": ("i4", lambda K, n, m: (), 0),
    "origin": ("i8", lambda K, n, m: (), -1),
    "index": ("i8", lambda K, n, m: (), -1),
    "intervals": ("i4", lambda K, n, m: (), 0),
    "method": ("i1", lambda K, n, m: (), -1),
}
#: request datasets: name -> (dtype, trailing shape, fill value); R rows, every requested state.
REQUEST_FIELDS: dict[str, tuple[str, Callable[[int, int, int], tuple], Any]] = {
    "requested_x0": ("f8", lambda K, n, m: (n,), np.nan),
    "requested_t0": ("f8", lambda K, n, m: (), np.nan),
}
ALL_FIELDS = {**ROW_FIELDS, **REQUEST_FIELDS}
#: optional row datasets: in a file made with them only (``generate --gains``), then for every row
#: (fill value on failed rows); files without them stay valid.
OPTIONAL_FIELDS: dict[str, tuple[str, Callable[[int, int, int], tuple], Any]] = {
    "gain": ("f8", lambda K, n, m: (K, m, n), np.nan),
    # the times of each row's mesh boundaries, NaN after its last (width: Dims.mesh_width)
    "mesh": ("f8", lambda K, n, m: (), np.nan),
    # files of problems with path constraints: the largest constraint value along each row
    "g_max": ("f8", lambda K, n, m: (), np.nan),
}
_SPECS = {**ALL_FIELDS, **OPTIONAL_FIELDS}


def is_row_field(name: str) -> bool:
    """True for a row dataset (N rows), required or optional; False for a request dataset."""
    return name in ROW_FIELDS or name in OPTIONAL_FIELDS


@dataclass(frozen=True)
class Dims:
    """K samples per trajectory, n states, m controls; ``optional``: the OPTIONAL_FIELDS the file
    has; ``mesh_width``: the columns of its ``mesh`` dataset (the most boundaries a row's mesh may
    have)."""

    K: int
    n: int
    m: int
    optional: tuple = ()
    mesh_width: int = 0

    @property
    def row_fields(self) -> list[str]:
        """The row datasets of the file: the required ones, then its optional ones."""
        return list(ROW_FIELDS) + [k for k in OPTIONAL_FIELDS if k in self.optional]

    @property
    def fields(self) -> list[str]:
        """Every dataset of the file (row datasets, then request datasets)."""
        return self.row_fields + list(REQUEST_FIELDS)

    def tail(self, name: str) -> tuple:
        """Trailing shape of one row of dataset ``name``."""
        if name == "mesh":
            return (self.mesh_width,)
        return tuple(_SPECS[name][1](self.K, self.n, self.m))

    def dtype(self, name: str) -> np.dtype:
        return np.dtype(_SPECS[name][0])

    def fill(self, name: str):
        return _SPECS[name][2]


#: Compression of a finished file; shards (rewritten when the run finishes) use a faster level.
COMPRESSION = ("gzip", 4)
SHARD_COMPRESSION = ("gzip", 1)


def create_layout(f, attrs: dict, dims: Dims, compression: tuple | None = COMPRESSION) -> None:
    """Write ``attrs`` and every (empty, resizable, chunked, compressed) dataset into h5py file ``f``.

    compression: (filter, level), or None for none."""
    for k, v in attrs.items():
        f.attrs[k] = v
    for name in dims.fields:
        tail = dims.tail(name)
        if is_row_field(name):
            rows = max(1, min(1024, (1 << 17) // (8 * max(1, int(np.prod(tail))))))  # ~128 KiB chunks
        else:
            rows = 1024
        f.create_dataset(name, shape=(0,) + tail, maxshape=(None,) + tail, dtype=dims.dtype(name),
                         chunks=(rows,) + tail, compression=compression[0] if compression else None,
                         compression_opts=compression[1] if compression else None, shuffle=bool(compression),
                         fletcher32=True, fillvalue=dims.fill(name))
