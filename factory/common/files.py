"""Safe outputs: one atomic-write helper and one check of output paths for every command.

    check_output(path, "checkpoint")           # refuses devices, directories, missing parents
    with atomic_write(path) as tmp:            # write ``tmp``; it replaces ``path`` on success
        torch.save(obj, tmp)

``atomic_write`` writes to a temporary file beside the target, fsyncs it and renames it over
the target (``os.replace`` is atomic on POSIX), so a reader sees the old file or the new one,
never a part. On any error (a full disk included) the temporary file is removed and the
target is left as it was; ENOSPC / EDQUOT become :class:`DiskFull` with a one-line message.
"""
from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import stat
from typing import Iterator


class OutputError(ValueError):
    """An output path that must not be written (a device, a directory, a missing folder)."""


class DiskFull(OSError):
    """No space left (or quota exceeded) while writing; the previous file is intact."""

    def __init__(self, path: str, detail: str = ""):
        super().__init__(errno.ENOSPC, f"disk full while writing {path}" + (f"; {detail}" if detail else ""))
        self.path = path

    def __str__(self) -> str:  # one line, without the errno prefix
        return self.args[1]


_FULL = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC), errno.EFBIG}


def is_disk_full(e: BaseException) -> bool:
    """True for an OSError (or an h5py error wrapping one) that means the disk is full."""
    if isinstance(e, DiskFull):
        return True
    if isinstance(e, OSError) and e.errno in _FULL:
        return True
    text = str(e).lower()
    return "no space left" in text or "disk quota" in text or "file too large" in text


def check_output(path: str | os.PathLike, what: str = "output", *, allow_existing: bool = True) -> str:
    """Validate an output path before any work starts; returns it as a string.

    Refused: an existing path that is not a regular file (device, FIFO, socket, directory), an
    existing regular file when ``allow_existing`` is False, and a path whose folder does not
    exist. Symbolic links are followed (a link to a regular file is fine).
    """
    p = os.fspath(path)
    if not p:
        raise OutputError(f"{what} path is empty")
    if os.path.lexists(p):
        try:
            st = os.stat(p)
        except OSError as e:
            raise OutputError(f"{what} {p}: {e.strerror}") from None
        if stat.S_ISDIR(st.st_mode):
            raise OutputError(f"{what} {p} is a directory, not a file")
        if not stat.S_ISREG(st.st_mode):
            raise OutputError(f"{what} {p} exists and is not a regular file (device, pipe or socket); "
                              "refusing to replace it")
        if not allow_existing:
            raise OutputError(f"{what} {p} exists")
    parent = os.path.dirname(os.path.abspath(p))
    if not os.path.isdir(parent):
        raise OutputError(f"folder of {what} {p} does not exist: {parent}")
    return p


def check_output_dir(path: str | os.PathLike, what: str = "output folder") -> str:
    """An output folder: an existing directory, or a new path whose parent exists (created)."""
    p = os.fspath(path)
    if os.path.lexists(p) and not os.path.isdir(p):
        raise OutputError(f"{what} {p} exists and is not a directory")
    parent = os.path.dirname(os.path.abspath(p))
    if not os.path.isdir(parent):
        raise OutputError(f"parent folder of {what} {p} does not exist: {parent}")
    return p


def tmp_path(path: str) -> str:
    """The temporary sibling used while ``path`` is being written (pid-tagged)."""
    return f"{path}.tmp{os.getpid()}"


def fsync_file(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: str) -> None:
    try:
        fd = os.open(os.path.dirname(os.path.abspath(path)), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, what: str | None = None) -> Iterator[str]:
    """Yield a temporary path to write; on success it atomically replaces ``path``.

    The target is checked first (:func:`check_output`). On any exception the temporary file is
    removed and the target is untouched; a full disk raises :class:`DiskFull`.
    """
    p = check_output(path, what or "output")
    tmp = tmp_path(p)
    try:
        yield tmp
        fsync_file(tmp)
        os.replace(tmp, p)
        fsync_dir(p)
    except BaseException as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if not isinstance(e, DiskFull) and is_disk_full(e):
            raise DiskFull(p) from e
        raise


def write_text(path: str | os.PathLike, text: str, what: str | None = None) -> None:
    """Atomically write a text file."""
    with atomic_write(path, what) as tmp:
        with open(tmp, "w") as fh:
            fh.write(text)
            fh.flush()


def sha256_of(path: str | os.PathLike) -> str:
    """The hex sha256 of a file's bytes (read in 1 MiB blocks)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
