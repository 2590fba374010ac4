"""Commits of a trajectory file: shards under a virtual-dataset master, one file at the end.

While a run is in progress the file is a small HDF5 **master** and a folder of **shards**::

    FILE                  root attributes (+ ``parts``: the shard list) and every dataset as an
                          HDF5 virtual dataset (VDS) concatenating the shards, in order
    FILE.parts/000007.h5  shards: self-contained HDF5 files with the same datasets (the rows and
                          requested states of one commit, or of a merge of F shards); a shard is
                          never modified once written

A commit writes the batch as a new shard, merges the last ``FANOUT`` shards of one level into
one shard of the next level (tiered merging: a row is rewritten about log_F(commits) times and a
master maps at most about F log_F(commits) shards), then writes a new master.  Every file is
written by :func:`factory.common.files.atomic_write` (a temporary sibling, fsync, rename) and read back
before the rename: a shard bit for bit, a master through its virtual datasets.  So ``FILE`` is
at every moment a complete HDF5 file that plain h5py reads, a SIGKILL leaves the last committed
state, and a write error (a full disk included) leaves the previous state untouched and raises
one :class:`OSError` with a one-line message.  A pre-existing self-contained file joins a run as
its first shard by a hard link (no copy).  When the run finishes, :func:`write_file` writes one
self-contained file with the rows in ``index`` order over the master and the folder is removed.

h5py reports some write errors only while objects close ("Exception ignored in
ObjectID.__dealloc__"), that is through ``sys.unraisablehook``; :func:`surfaced_errors` turns
those into exceptions, and the read-back catches what is still lost.
"""
from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
import sys
from dataclasses import asdict, dataclass
from typing import Iterable, Iterator

import numpy as np

from factory.common.files import DiskFull, atomic_write, is_disk_full
from factory.storage.layout import COMPRESSION, REQUEST_FIELDS, Dims, create_layout

#: Shards of one level merged into one of the next level.
FANOUT = 16
#: Level of a pre-existing self-contained file linked in as the first shard (never merged).
BASE_LEVEL = 1 << 30
#: Rows read at a time when checking a file (bounded memory).
BLOCK_BYTES = 64 << 20
#: Files with up to this much data are built in memory and written by one plain write (HDF5 can
#: crash when a write fails inside it); larger ones (merged shards, the finished file) are
#: written by HDF5 after a check of the free space.
IN_MEMORY_BYTES = 256 << 20


class CommitError(OSError):
    """A write failed (not for lack of space); the previous state of the file is intact."""

    def __init__(self, message: str):
        super().__init__(message)

    def __str__(self) -> str:
        return self.args[0]


def commit_failure(e: BaseException, path: str, safe_rows: int) -> BaseException:
    """The one-line error for a failed commit of ``path`` (KeyboardInterrupt and the like unchanged)."""
    if not isinstance(e, Exception):
        return e
    detail = f"{safe_rows} rows are safe, rerun to resume"
    if is_disk_full(e) or (e.__cause__ is not None and is_disk_full(e.__cause__)):
        return DiskFull(path, detail)
    reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    return CommitError(f"write error while writing {path} ({reason}); {detail}")


@contextlib.contextmanager
def surfaced_errors() -> Iterator[None]:
    """Raise the first exception that h5py reports through ``sys.unraisablehook`` in the block."""
    caught: list[BaseException] = []
    previous = sys.unraisablehook

    def hook(u):
        caught.append(u.exc_value if u.exc_value is not None else RuntimeError(str(u.err_msg)))

    sys.unraisablehook = hook
    try:
        yield
    finally:
        sys.unraisablehook = previous
    if caught:
        raise caught[0]


@dataclass(frozen=True)
class Part:
    """One shard of a master: ``file`` relative to the master's folder, its row and request counts."""

    file: str
    rows: int
    requested: int
    level: int

    def count(self, name: str) -> int:
        return self.requested if name in REQUEST_FIELDS else self.rows


def parts_to_json(parts: list[Part]) -> str:
    return json.dumps([asdict(p) for p in parts], separators=(",", ":"))


def parts_from_json(text: str) -> list[Part]:
    return [Part(str(p["file"]), int(p["rows"]), int(p["requested"]), int(p["level"])) for p in json.loads(text)]


def _h5():
    import h5py

    return h5py


def _digest(a: np.ndarray) -> str:
    return hashlib.blake2b(np.ascontiguousarray(a).tobytes(), digest_size=16).hexdigest()


def read_blocks(ds, rows_per_block: int | None = None) -> Iterator[np.ndarray]:
    """An h5py dataset read in blocks of rows (about ``BLOCK_BYTES`` each)."""
    n = int(ds.shape[0]) if ds.shape else 0
    if not ds.shape:
        yield ds[()]
        return
    row_bytes = max(1, int(np.prod(ds.shape[1:], dtype=np.int64)) * ds.dtype.itemsize)
    step = rows_per_block or max(1, BLOCK_BYTES // row_bytes)
    for s in range(0, n, step):
        yield ds[s:s + step]


def row_bytes(dims: Dims) -> int:
    """Uncompressed bytes of one row of every row dataset."""
    return sum(int(np.prod(dims.tail(k), dtype=np.int64)) * dims.dtype(k).itemsize for k in dims.row_fields)


def write_file(path: str, attrs: dict, dims: Dims, fields: Iterable[tuple[str, np.ndarray]],
               data_bytes: int, disk_bytes: int | None = None, compression: tuple | None = COMPRESSION) -> None:
    """Write a self-contained trajectory file atomically and check that it reads back bit for bit.

    fields: (dataset name, array with every row) pairs, produced one at a time (memory: one
    dataset).  Datasets not given are written empty.  data_bytes: the arrays' total size;
    disk_bytes: the expected file size (default data_bytes) checked against the free space
    first, when the file is too large to build in memory.  compression: see
    :func:`factory.storage.layout.create_layout`.  Raises on any write error; the
    previous ``path`` is then untouched and no temporary file is left."""
    expected: dict[str, tuple[tuple, str]] = {}

    def build(f):
        create_layout(f, attrs, dims, compression)
        for name, arr in fields:
            ds = f[name]
            arr = np.asarray(arr, dtype=ds.dtype)
            if arr.shape[1:] != ds.shape[1:]:
                raise ValueError(f"dataset {name}: rows of shape {arr.shape[1:]}, file has {ds.shape[1:]}")
            ds.resize(arr.shape[0], axis=0)
            if arr.shape[0]:
                ds[...] = arr
            expected[name] = (arr.shape, _digest(arr))

    with atomic_write(path, "trajectory file") as tmp:
        if data_bytes <= IN_MEMORY_BYTES:
            _write_image(tmp, build)
        else:
            _ensure_space(tmp, disk_bytes if disk_bytes is not None else data_bytes)
            with surfaced_errors():
                with _h5().File(tmp, "w") as f:
                    build(f)
                    f.flush()
        _verify_file(tmp, expected)


def _write_image(tmp: str, build) -> None:
    """Build an HDF5 file in memory and write its bytes with one plain write: a full disk is
    then an ordinary OSError, never a failed write inside HDF5 (which can crash the process)."""
    with surfaced_errors():
        with _h5().File(tmp, "w", driver="core", backing_store=False) as f:
            build(f)
            f.flush()
            image = f.id.get_file_image()
    with open(tmp, "wb") as fh:
        fh.write(image)
        fh.flush()


def _ensure_space(path: str, need: int) -> None:
    st = os.statvfs(os.path.dirname(os.path.abspath(path)))
    free = st.f_bavail * st.f_frsize
    if free < 1.1 * need + (1 << 20):
        raise OSError(errno.ENOSPC, f"No space left on device ({need} bytes needed, {free} free)")


def _verify_file(path: str, expected: dict) -> None:
    h5py = _h5()
    with surfaced_errors():
        with h5py.File(path, "r") as f:
            for name, (shape, digest) in expected.items():
                a = f[name][()]
                if a.shape != shape or _digest(a) != digest:
                    raise CommitError(f"{path}: dataset {name!r} does not read back as written")


def link_or_copy(src: str, dst: str) -> None:
    """Make ``dst`` a hard link to ``src`` (the same bytes, no copy), or an atomic copy."""
    with contextlib.suppress(FileNotFoundError):
        os.unlink(dst)
    try:
        os.link(src, dst)
    except OSError:
        with atomic_write(dst, "shard") as tmp:
            shutil.copyfile(src, tmp)


def read_parts(folder: str, parts: list[Part], name: str, dims: Dims) -> np.ndarray:
    """Dataset ``name`` of the shards ``parts`` (paths relative to ``folder``), concatenated:
    shape (rows, *dims.tail(name))."""
    h5py = _h5()
    chunks = []
    for p in parts:
        if p.count(name) == 0:
            continue
        with h5py.File(os.path.join(folder, p.file), "r") as f:
            a = f[name][()]
        if a.shape[0] != p.count(name):
            raise ValueError(f"{p.file}: dataset {name!r} has {a.shape[0]} rows, the master says {p.count(name)}")
        chunks.append(a)
    if not chunks:
        return np.zeros((0,) + dims.tail(name), dtype=dims.dtype(name))
    return np.concatenate(chunks, axis=0)


def write_master(path: str, attrs: dict, dims: Dims, parts: list[Part]) -> None:
    """Write the master of ``parts`` atomically: ``attrs`` plus ``parts`` and one virtual dataset
    per dataset; checked by reading the last shard's rows back through it."""
    def build(f):
        for k, v in attrs.items():
            f.attrs[k] = v
        f.attrs["parts"] = parts_to_json(parts)
        for name in dims.fields:
            _virtual_dataset(f, name, dims, parts)

    with atomic_write(path, "trajectory file") as tmp:
        _write_image(tmp, build)
        _verify_master(tmp, dims, parts)


def _virtual_dataset(f, name: str, dims: Dims, parts: list[Part]) -> None:
    """Dataset ``name`` as the concatenation of the shards' (with HDF5's low-level API, which
    maps each source faster than h5py's VirtualLayout)."""
    h5py = _h5()
    tail, dtype = dims.tail(name), dims.dtype(name)
    total = sum(p.count(name) for p in parts)
    if total == 0:
        f.create_dataset(name, shape=(0,) + tail, maxshape=(None,) + tail, dtype=dtype, chunks=(1,) + (tail or ()))
        return
    shape = (total,) + tail
    dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
    dcpl.set_fill_value(np.array(dims.fill(name), dtype=dtype))
    vspace = h5py.h5s.create_simple(shape, shape)
    start = 0
    for p in parts:
        c = p.count(name)
        if c == 0:
            continue
        vspace.select_hyperslab((start,) + (0,) * len(tail), (c,) + tail)
        src = h5py.h5s.create_simple((c,) + tail, (c,) + tail)
        dcpl.set_virtual(vspace, p.file.encode(), name.encode(), src)
        start += c
    h5py.h5d.create(f.id, name.encode(), h5py.h5t.py_create(dtype), h5py.h5s.create_simple(shape, shape), dcpl=dcpl)


def _verify_master(path: str, dims: Dims, parts: list[Part]) -> None:
    h5py = _h5()
    folder = os.path.dirname(os.path.abspath(path))
    with surfaced_errors():
        with h5py.File(path, "r") as f:
            for name in dims.fields:
                total = sum(p.count(name) for p in parts)
                if f[name].shape != (total,) + dims.tail(name):
                    raise CommitError(f"{path}: dataset {name!r} has shape {f[name].shape} after writing")
            if parts:  # the newest rows, through the virtual datasets, against the shard
                p = parts[-1]
                with h5py.File(os.path.join(folder, p.file), "r") as s:
                    for name in ("index", "requested_t0"):
                        c, end = p.count(name), sum(q.count(name) for q in parts)
                        if c and not np.array_equal(f[name][end - c:end], s[name][()]):
                            raise CommitError(f"{path}: dataset {name!r} does not read back through the master")
