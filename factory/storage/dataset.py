"""The HDF5 trajectory file: layout, a crash-safe writer, readers, checks, summary and merge.

The layout is a public contract, documented in ``datasets/README.md``; a plain ``h5py`` user
can read a file without this package.  In short, at the root:

attributes
    ``format = "ocfactory-trajectories"``, ``format_version``, ``problem``, ``problem_params``
    (JSON), ``n``, ``m``, ``points`` (K), ``solver`` (JSON of every setting), ``status_codes``
    (JSON ``{"0": "ok", "1": "not_converged", ...}``), ``software_version``, ``created``,
    ``seed``, ``requests`` (JSON list of the requested initial-state lists, for resuming).
row datasets (N rows, one per solved initial state, ok or failed; in ``index`` order once finished)
    ``x0 (N, n)``, ``t0 (N,)``, ``J (N,)``, ``status (N,)`` int8, ``t (N, K)``, ``x (N, K, n)``,
    ``u (N, K, m)``, ``lam (N, K, n)``, ``V (N, K)``, ``solve_time (N,)``, ``iterations (N,)``,
    ``defect (N,)``, ``round (N,)``, ``origin (N,)``, ``index (N,)``, ``intervals (N,)``,
    ``method (N,)``; optional: ``gain (N, K, m, n)`` (files made with ``generate --gains``), ``mesh (N, W)`` (each
    row's mesh boundaries; files of this version).
request datasets (R rows, every initial state ever requested, in order)
    ``requested_x0 (R, n)``, ``requested_t0 (R,)``; row ``i`` solved ``requested_x0[index[i]]``.

Crash safety: :class:`TrajectoryWriter` commits each batch as a small shard under a
virtual-dataset master and writes one self-contained file when the run finishes
(:mod:`factory.storage.commit`); at any moment, even under SIGKILL, ``FILE`` is a complete file that
plain h5py reads, and a failed write leaves the previous state.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from factory.storage import commit as _commit
from factory.common.files import check_output
from factory.storage.layout import (ALL_FIELDS, FORMAT, FORMAT_VERSION, OPTIONAL_FIELDS, REQUEST_FIELDS, ROW_FIELDS, SHARD_COMPRESSION,
                     Dims, is_row_field)
from factory.solver.mesh import budget
from factory.solver.options import GenerateOptions, SolverOptions
from factory.problems import from_description
from factory.version import __version__

#: Fixed status codes (int8 in the file); unknown reasons get the next free code.
STATUS_CODES = {0: "ok", 1: "not_converged", 2: "verification", 3: "error"}
#: How a row was produced (dataset ``method``, int8; attr ``method_codes``).
METHOD_CODES = {0: "direct", 1: "warm", 2: "space-march", 3: "time-march", 4: "restart", 5: "refined",
                6: "warm-neighbour", 7: "guess", 8: "guess+cold", 9: "converged", -1: "none"}

#: Root attributes that must agree for two files (or a file and a run) to be combined.
#: (Not the format version: a run of this version resumes or extends a file of an earlier one.)
SETTINGS_KEYS = ("format", "problem", "problem_params", "n", "m", "points", "solver")
_JSON_ATTRS = ("problem_params", "solver", "status_codes", "method_codes", "requests", "merged_from", "parts")


def _str(v) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _py(v):
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


def canonical_json(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


def states_hash(x0s: np.ndarray, t0s: np.ndarray) -> str:
    """SHA-256 of a requested list of (x0, t0) (float64, C order): the resume key of a request."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(np.asarray(x0s, dtype="<f8")).tobytes())
    h.update(np.ascontiguousarray(np.asarray(t0s, dtype="<f8")).tobytes())
    return h.hexdigest()


def status_reason(status: str) -> str:
    """Solution.status ("ok" / "failed:<reason>") -> reason ("ok", "<reason>")."""
    s = str(status)
    return s.split(":", 1)[1] if s.startswith("failed:") else s


def _created() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


def software_version() -> str:
    """The versions of this software and of the libraries that shape a file's content."""
    import casadi
    import h5py

    return f"ocfactory {__version__}; casadi {casadi.__version__}; h5py {h5py.__version__}; numpy {np.__version__}"


def make_attrs(problem, solver: dict, points: int, seed: int | None) -> dict:
    """Root attributes of a new file for a Problem, a solver-settings dict and K points."""
    desc = problem.describe()
    return {
        "format": FORMAT, "format_version": FORMAT_VERSION, "problem": desc["problem"],
        "problem_params": canonical_json(desc["params"]), "n": int(problem.n), "m": int(problem.m),
        "points": int(points), "solver": canonical_json(solver),
        "status_codes": canonical_json({str(k): v for k, v in STATUS_CODES.items()}),
        "method_codes": canonical_json({str(k): v for k, v in METHOD_CODES.items()}),
        "software_version": software_version(), "created": _created(),
        "seed": -1 if seed is None else int(seed), "requests": "[]",
        **problem_attrs(problem),
    }


def _vec_json(v) -> str:
    return canonical_json(None if v is None else [float(x) for x in np.asarray(v, dtype=float).reshape(-1)])


def problem_attrs(problem) -> dict:
    """Root attributes that describe the problem without this package: names and units of the
    states and controls, the initial-state box, u_d, the control bounds (JSON; null where
    unbounded), T and its unit (``time_unit``), the class as ``module:Class`` and a sha256 of its module's source (so a file
    made with a user's problem says which code made it)."""
    cls = type(problem)
    source = problem.definition_source()
    return {
        "state_names": canonical_json(list(getattr(problem, "state_names", ()))),
        "control_names": canonical_json(list(getattr(problem, "control_names", ()))),
        "state_units": canonical_json(list(getattr(problem, "state_units", ()))),
        "control_units": canonical_json(list(getattr(problem, "control_units", ()))),
        "x0_lb": _vec_json(problem.x0_lb), "x0_ub": _vec_json(problem.x0_ub), "u_d": _vec_json(problem.u_d),
        "u_lb": _vec_json(problem.u_lb), "u_ub": _vec_json(problem.u_ub), "T": float(problem.T),
        "time_unit": str(getattr(problem, "time_unit", "s")),
        "problem_class": f"{cls.__module__}:{cls.__qualname__}",
        "problem_source_sha256": hashlib.sha256(source.encode()).hexdigest() if source else "",
    }


#: Solver settings that only add a reported figure (not part of the solution), with the value
#: meaning "off": a file written before the setting existed (format 1) lacks the key, and compares
#: as if it had this value, so ``generate`` resumes it.
REPORT_ONLY = {"verify_open_loop": SolverOptions.verify_open_loop, "gains": GenerateOptions.gains}
#: Solver settings added with the adaptive mesh, with the values that files written before them
#: were made with (a uniform mesh doubled on a failed verification, no per-row convergence check,
#: no rescue restarts): such a file compares as if it recorded these, so a run resumes it only
#: with ``--mesh doubling --converge off --rescue 0`` (and its ``--refine``).
BEFORE_MESH = {"mesh": "doubling", "converge": "off", "cost_tol": SolverOptions.cost_tol, "rescue": 0,
               "constraint_tol": SolverOptions.constraint_tol}


def _norm_setting(key, value):
    value = _py(value)
    if key in ("problem_params", "solver"):
        try:
            decoded = json.loads(value)
        except (TypeError, ValueError):
            return value
        if key == "solver" and isinstance(decoded, dict):
            decoded = {**REPORT_ONLY, **BEFORE_MESH, **decoded}
        return canonical_json(decoded)
    return value


def settings_of(attrs) -> dict:
    return {k: _norm_setting(k, attrs.get(k)) for k in SETTINGS_KEYS}


#: Solver settings that steer the search for the optimum, not the problem, its discretisation or
#: the tolerances: files that differ only in these merge (:func:`merge`; each input's solver
#: settings are kept in the output's ``merged_from``).
SEARCH_SETTINGS = ("restarts", "seed", "rescue")


def settings_mismatch(a, b, ignore_solver: tuple = ()) -> list[str]:
    """Names (with both values) of the settings that differ between two attribute mappings
    (``ignore_solver``: solver settings left out of the comparison)."""
    sa, sb = settings_of(a), settings_of(b)
    if ignore_solver:
        for sx in (sa, sb):
            try:
                d = json.loads(sx["solver"])
                sx["solver"] = canonical_json({k: v for k, v in d.items() if k not in ignore_solver})
            except (TypeError, ValueError, AttributeError):
                pass
    out = []
    for k in SETTINGS_KEYS:
        if sa[k] != sb[k]:
            if k in ("problem_params", "solver") and isinstance(sa[k], str) and isinstance(sb[k], str):
                try:
                    da, db = json.loads(sa[k]), json.loads(sb[k])
                    diff = sorted(x for x in set(da) | set(db) if da.get(x) != db.get(x))
                    out.append(f"{k} ({', '.join(f'{x}: {da.get(x)!r} vs {db.get(x)!r}' for x in diff)})")
                    continue
                except (ValueError, AttributeError):
                    pass
            out.append(f"{k} ({sa[k]!r} vs {sb[k]!r})")
    return out


def read_attrs(f) -> dict:
    """Root attributes with the JSON ones decoded."""
    out = {}
    for k, v in f.attrs.items():
        v = _py(v)
        if k in _JSON_ATTRS and isinstance(v, str):
            try:
                v = json.loads(v)
            except ValueError:
                pass
        out[k] = v
    return out


def check_format(f, path) -> None:
    fmt = _str(f.attrs.get("format", ""))
    if fmt != FORMAT:
        raise ValueError(f"{path}: not an ocfactory trajectory file (format {fmt!r})")
    ver = int(f.attrs.get("format_version", 0))
    if ver > FORMAT_VERSION:
        raise ValueError(f"{path}: format_version {ver} is newer than this software ({FORMAT_VERSION})")


def _h5():
    import h5py

    return h5py


def open_dataset(path):
    """Open a trajectory file read-only (an ``h5py.File``; use it as a context manager).

    For a run in progress, checks that its shards are where the master says (HDF5 would read
    the rows of a missing one as fill values)."""
    h5py = _h5()
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no such file: {path}")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise ValueError(f"{path}: cannot read as HDF5 ({e})") from None
    try:
        check_format(f, path)
        _check_shards(f, path)
    except Exception:
        f.close()
        raise
    return f


def _shards(f) -> list:
    return _commit.parts_from_json(_py(f.attrs["parts"])) if "parts" in f.attrs else []


def _check_shards(f, path: str) -> None:
    folder = os.path.dirname(os.path.abspath(path))
    for p in _shards(f):
        if not os.path.isfile(os.path.join(folder, p.file)):
            raise ValueError(f"{path}: shard {p.file} is missing (a run in progress must stay beside its "
                             f"{os.path.basename(path)}.parts folder; rerun the command where it started)")


def problem_description(attrs) -> dict:
    """The problem description ``{"problem": name, "params": {...}}`` (for
    :func:`factory.problems.from_description`) from a file's root attributes (raw or decoded):
    the one place that rebuilds it."""
    params = attrs.get("problem_params", {})
    params = _py(params)
    if isinstance(params, str):
        params = json.loads(params) if params else {}
    return {"problem": _str(attrs["problem"]), "params": params or {}}


def read_problem(path):
    """The :class:`factory.problems.Problem` a trajectory file was made for."""

    with open_dataset(path) as f:
        desc = problem_description(f.attrs)
    return from_description(desc)


def row_order(index: np.ndarray | None) -> np.ndarray | None:
    """Permutation putting rows in ``index`` order (stable: equal indices keep file order);
    None when the rows already are (or the file has no ``index``)."""
    if index is None or len(index) < 2 or bool(np.all(index[1:] >= index[:-1])):
        return None
    return np.argsort(index, kind="stable")


def read_dataset(path, ok_only: bool = False, fields: Iterable[str] | None = None,
                 optional: Iterable[str] = ()) -> dict:
    """Read a whole trajectory file into memory, in one open, rows in ``index`` order.

    Returns a dict with every required row dataset (or only ``fields``, KeyError if one is missing),
    plus those of ``optional`` the file has (e.g. ``optional=["gain"]``, the feedback gains of a
    file made with ``generate --gains``; large, so never read unless asked for) as numpy arrays, the request datasets, ``"attrs"`` (root
    attributes, JSON decoded), ``"status_names"`` ((N,) reason strings) and ``"problem"`` (the
    description dict, :func:`problem_description`).  Rows are sorted by ``index`` (stable), so
    the result does not depend on the order in which workers finished.
    ok_only: keep only rows with status 0."""
    with open_dataset(path) as f:
        attrs = read_attrs(f)
        names = [k for k in ROW_FIELDS if k in f] if fields is None else list(fields)
        for k in names:
            if k not in f:
                raise KeyError(f"{path}: no dataset {k!r}")
        optional = tuple(optional)
        names += [k for k in optional if k in f and k not in names]
        out = {k: f[k][()] for k in names}
        status = out["status"] if "status" in out else f["status"][()]
        order = row_order(f["index"][()] if "index" in f else None)
        for k in REQUEST_FIELDS:
            if k in f:
                out[k] = f[k][()]
        desc = problem_description(f.attrs)
    if order is not None:
        out = {k: (v[order] if is_row_field(k) else v) for k, v in out.items()}
        status = status[order]
    if ok_only:
        keep = status == 0
        out = {k: (v[keep] if is_row_field(k) else v) for k, v in out.items()}
        status = status[keep]
    codes = {int(k): v for k, v in attrs.get("status_codes", {}).items()}
    out["status_names"] = np.array([codes.get(int(s), f"code{int(s)}") for s in status], dtype=object)
    out["attrs"] = attrs
    out["problem"] = desc
    return out


@dataclass(frozen=True)
class FileCheck:
    """What :func:`check_file` read: ``datasets`` read fully, ``rows``, ``requested``, ``shards``
    (0 for a finished file)."""

    path: str
    datasets: int
    rows: int
    requested: int
    shards: int


def check_file(path) -> FileCheck:
    """Read every dataset of a trajectory file fully (and of its shards, for a run in progress)
    and check that the row datasets agree; ValueError with one line naming the first corrupt
    dataset."""
    h5py = _h5()
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    count = 0

    def read_all(f, where: str) -> None:
        nonlocal count
        names: list[str] = []
        f.visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None)
        for name in names:
            try:
                with _commit.surfaced_errors():
                    for _ in _commit.read_blocks(f[name]):
                        pass
            except Exception as e:  # h5py raises OSError / RuntimeError / ValueError on bad bytes
                reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                raise ValueError(f"{where}: dataset {name!r} is corrupt ({reason})") from None
            count += 1

    with open_dataset(path) as f:  # (checks that the shards exist)
        parts = _shards(f)
        for p in parts:
            shard = os.path.join(folder, p.file)
            try:
                s = h5py.File(shard, "r")
            except OSError as e:
                raise ValueError(f"{path}: shard {p.file} is not readable ({e})") from None
            with s:
                read_all(s, f"{path} (shard {p.file})")
        read_all(f, path)
        missing = [k for k in ALL_FIELDS if k not in f]
        if missing:
            raise ValueError(f"{path}: dataset {missing[0]!r} is missing")
        rows = {k: int(f[k].shape[0]) for k in [*ROW_FIELDS, *(k for k in OPTIONAL_FIELDS if k in f)]}
        if len(set(rows.values())) != 1:
            k = min(rows, key=lambda k: rows[k])
            raise ValueError(f"{path}: dataset {k!r} has {rows[k]} rows, others {max(rows.values())}")
        R = int(f["requested_x0"].shape[0])
        if int(f["requested_t0"].shape[0]) != R:
            raise ValueError(f"{path}: dataset 'requested_t0' has {f['requested_t0'].shape[0]} rows, "
                             f"requested_x0 {R}")
        idx = f["index"][()]
        if idx.size and (idx.min() < 0 or idx.max() >= R):
            raise ValueError(f"{path}: dataset 'index' points outside requested_x0 ({idx.min()}..{idx.max()}, R={R})")
    return FileCheck(path=path, datasets=count, rows=rows["index"], requested=R, shards=len(parts))


# ------------------------------------------------------------------------------------------
class FileLocked(ValueError):
    pass


class _Lock:
    """Advisory exclusive lock ``FILE.lock`` (released by the OS when the process dies).

    The holder unlinks the lock file when it releases it, so a finished run leaves no side
    file.  A process that opened the file just before that unlink would lock a file nobody
    else sees; so after locking, the acquirer checks that the path still names the inode it
    locked, and retries otherwise: two processes never both hold the lock."""

    def __init__(self, path: str):
        self.path = path + ".lock"
        self.fd = None

    def _open(self) -> int:
        return os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)

    def _is_current(self, fd: int) -> bool:
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return False
        fs = os.fstat(fd)
        return (st.st_dev, st.st_ino) == (fs.st_dev, fs.st_ino)

    def acquire(self, attempts: int = 10):
        import fcntl

        for _ in range(attempts):
            fd = self._open()
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                break
            if self._is_current(fd):
                self.fd = fd
                return self
            os.close(fd)  # unlinked by its releasing holder after we opened it: try the new one
        raise FileLocked(f"{self.path[:-5]} is being written by another process")

    def release(self):
        if self.fd is not None:
            with contextlib.suppress(OSError):
                os.unlink(self.path)  # while still holding it: see the class docstring
            os.close(self.fd)
            self.fd = None


def mesh_width(N: int) -> int:
    """Columns of the ``mesh`` dataset of a file solved at N initial intervals: the most
    boundaries a refined mesh may have (:func:`factory.solver.mesh.budget`, plus one)."""
    return budget(N) + 1


def mesh_width_of(f) -> int:
    """The columns of an open file's ``mesh`` dataset (0 without one)."""
    return int(f["mesh"].shape[1]) if "mesh" in f else 0


class TrajectoryWriter:
    """The only writer of one trajectory file; every commit is atomic and checked.

    ``TrajectoryWriter(path, attrs=..., K=..., n=..., m=...)`` creates a new file (replacing any
    existing one atomically at the first commit); ``TrajectoryWriter(path)`` appends to an
    existing file (finished or in progress).  :meth:`add_rows` buffers rows, :meth:`maybe_flush`
    commits when the batch interval has passed, :meth:`flush` commits now (a shard under the
    master, :mod:`factory.storage.commit`), :meth:`close` commits and writes the one self-contained file
    with rows in ``index`` order.  A failed commit raises :class:`factory.common.files.DiskFull` or
    :class:`factory.storage.commit.CommitError` ("... N rows are safe, rerun to resume"), the file as
    it was; the rows stay pending.
    """

    def __init__(self, path, attrs: dict | None = None, K: int | None = None, n: int | None = None,
                 m: int | None = None, min_interval: float = 1.0, lock: bool = True, optional: tuple = (),
                 mesh_width: int = 0):
        self.path = check_output(path, "output")
        self.min_interval = float(min_interval)
        self._lock = _Lock(self.path).acquire() if lock else None
        self._pending: list[dict] = []
        self._new_requests: list[tuple[np.ndarray, np.ndarray]] = []
        self._last_commit = time.monotonic()
        self._commit_cost = 0.0
        self._folder = os.path.join(os.path.dirname(os.path.abspath(self.path)), self._parts_dir)
        self._next_part: int | None = None
        self._attrs_changed = False
        self.commits = 0
        try:
            self._remove_stale_tmp()
            if attrs is not None:
                self._on_disk = False  # nothing on disk for this file yet
                self.attrs = dict(attrs)
                bad = [k for k in optional if k not in OPTIONAL_FIELDS]
                if bad:
                    raise ValueError(f"unknown optional dataset {bad[0]!r} (known: {', '.join(OPTIONAL_FIELDS)})")
                if "mesh" in optional and mesh_width < 2:
                    raise ValueError("a file with the mesh dataset needs its width (mesh_width >= 2)")
                self.dims = Dims(int(K), int(n), int(m), tuple(k for k in OPTIONAL_FIELDS if k in optional),
                                 int(mesh_width) if "mesh" in optional else 0)
                self._rows, self._requested_committed = 0, 0
                self._indices: set[int] = set()
                self._parts: list[_commit.Part] = []
                self._self_contained = False
            else:
                self._on_disk = True
                with open_dataset(self.path) as f:
                    self.attrs = {k: _py(v) for k, v in f.attrs.items() if k != "parts"}
                    self.dims = Dims(int(f.attrs["points"]), int(f.attrs["n"]), int(f.attrs["m"]),
                                     tuple(k for k in OPTIONAL_FIELDS if k in f), mesh_width_of(f))
                    self._rows = int(f["index"].shape[0])
                    self._indices = set(int(i) for i in f["index"][()])
                    self._requested_committed = int(f["requested_x0"].shape[0])
                    self._self_contained = "parts" not in f.attrs
                    self._parts = _shards(f)
                self._remove_unreferenced_parts()
        except BaseException:
            self._release()
            raise
        self.K, self.n, self.m = self.dims.K, self.dims.n, self.dims.m
        self._requested = self._requested_committed

    @property
    def _parts_dir(self) -> str:
        return os.path.basename(self.path) + ".parts"

    def _remove_stale_tmp(self):
        """Temporary files of killed runs: ``FILE.tmp<pid>`` (the file itself, or a master)."""
        d = os.path.dirname(os.path.abspath(self.path))
        base = os.path.basename(self.path) + ".tmp"
        for name in os.listdir(d):
            if name.startswith(base) and name[len(base):].isdigit():
                with contextlib.suppress(OSError):
                    os.unlink(os.path.join(d, name))

    def _remove_unreferenced_parts(self):
        """Shards no master refers to (superseded by a merge, written by a killed commit, or of
        a replaced run) and their temporary files."""
        if not os.path.isdir(self._folder):
            return
        if not self._parts:  # a finished file: the folder is a leftover of an interrupted finish
            shutil.rmtree(self._folder, ignore_errors=True)
            return
        keep = {os.path.basename(p.file) for p in self._parts}
        for name in os.listdir(self._folder):
            if name not in keep:
                with contextlib.suppress(OSError):
                    os.unlink(os.path.join(self._folder, name))

    def _new_part_name(self) -> str:
        """A shard name not used in the folder (a master being replaced may still refer to any)."""
        if self._next_part is None:
            used = [int(n[:-3]) for n in (os.listdir(self._folder) if os.path.isdir(self._folder) else [])
                    if n.endswith(".h5") and n[:-3].isdigit()]
            self._next_part = max(used, default=0) + 1
        name = f"{self._parts_dir}/{self._next_part:06d}.h5"
        self._next_part += 1
        return name

    def _shard_path(self, part_file: str) -> str:
        return os.path.join(os.path.dirname(self._folder), part_file)

    # -- state --------------------------------------------------------------------------------
    @property
    def rows(self) -> int:
        """Rows committed plus rows pending."""
        return self._rows + sum(len(b["index"]) for b in self._pending)

    @property
    def committed_rows(self) -> int:
        """Rows committed (safe in the file even if the process is killed now)."""
        return self._rows

    @property
    def indices(self) -> set:
        return self._indices

    @property
    def requests(self) -> list:
        return json.loads(self.attrs.get("requests", "[]"))

    @property
    def requested(self) -> int:
        return self._requested

    @property
    def in_progress(self) -> bool:
        """True while the file is a master over shards (committed, not yet finished)."""
        return bool(self._parts)

    # -- changes ------------------------------------------------------------------------------
    def add_request(self, x0s: np.ndarray, t0s: np.ndarray, info: dict) -> int:
        """Record a requested list of initial states; returns its first index."""
        x0s = np.asarray(x0s, dtype=float).reshape(-1, self.n)
        t0s = np.broadcast_to(np.asarray(t0s, dtype=float), (len(x0s),)).copy()
        start = self._requested
        reqs = self.requests
        reqs.append({"start": start, "count": int(len(x0s)), "sha256": states_hash(x0s, t0s), **info})
        self.attrs["requests"] = canonical_json(reqs)
        self._new_requests.append((x0s, t0s))
        self._requested += len(x0s)
        return start

    def extend_request(self, seg_pos: int, x0s: np.ndarray, t0s: np.ndarray, full_hash: str):
        """Grow the last request (same seed, larger n) by x0s, t0s."""
        reqs = self.requests
        if seg_pos != len(reqs) - 1:
            raise ValueError("only the last request can be extended")
        reqs[seg_pos]["count"] += int(len(x0s))
        reqs[seg_pos]["sha256"] = full_hash
        self.attrs["requests"] = canonical_json(reqs)
        self._new_requests.append((np.asarray(x0s, float).reshape(-1, self.n), np.asarray(t0s, float).reshape(-1)))
        self._requested += len(x0s)

    def set_attr(self, key, value):
        self.attrs[key] = value
        self._attrs_changed = True

    def add_rows(self, rows: dict):
        """Buffer rows: a dict of arrays with a leading batch dimension (missing fields filled)."""
        idx = np.asarray(rows["index"], dtype=np.int64).reshape(-1)
        B = len(idx)
        batch = {}
        for name in self.dims.row_fields:
            tail, dt = self.dims.tail(name), self.dims.dtype(name)
            if name in rows:
                arr = np.asarray(rows[name], dtype=dt).reshape((B,) + tail)
            else:
                arr = np.full((B,) + tail, self.dims.fill(name), dtype=dt)
            batch[name] = arr
        self._pending.append(batch)
        self._indices.update(int(i) for i in idx)

    def _dirty(self) -> bool:
        return bool(self._pending or self._new_requests or self._attrs_changed or not self._on_disk)

    def _pending_field(self, name: str) -> np.ndarray:
        tail, dt = self.dims.tail(name), self.dims.dtype(name)
        if is_row_field(name):
            arrs = [b[name] for b in self._pending]
        else:
            arrs = [r[0] if name == "requested_x0" else r[1] for r in self._new_requests]
        return np.concatenate(arrs, axis=0).astype(dt) if arrs else np.zeros((0,) + tail, dtype=dt)

    def _file_attrs(self) -> dict:
        """The root attributes this writer commits (``parts`` is the commit's own, never copied)."""
        return {**{k: v for k, v in self.attrs.items() if k != "parts"}, "format_version": FORMAT_VERSION}

    def maybe_flush(self) -> bool:
        """Commit if ``min_interval`` seconds have passed since the last commit, and at least 20x
        the CPU time the last commit took (so commits take at most 1/20 of the writer's CPU time)."""
        now = time.monotonic()
        if self._dirty() and now - self._last_commit >= max(self.min_interval, 20 * self._commit_cost):
            self.flush()
            return True
        return False

    def flush(self):
        """Commit pending rows, requests and attribute changes: one new shard (merged with its
        level's others when there are FANOUT) and a new master, each written atomically and read
        back before it replaces the previous state."""
        if not self._dirty():
            return
        cpu_start = time.process_time()  # CPU, not wall: other processes' load must not stretch the interval
        parts = list(self._parts)
        B, Q = sum(len(b["index"]) for b in self._pending), sum(len(r[0]) for r in self._new_requests)
        try:
            os.makedirs(self._folder, exist_ok=True)
            if self._self_contained:  # the finished file joins the run as its first shard: a hard link
                base = self._new_part_name()
                _commit.link_or_copy(self.path, self._shard_path(base))
                parts.append(_commit.Part(base, self._rows, self._requested_committed, _commit.BASE_LEVEL))
            name = self._new_part_name()
            _commit.write_file(self._shard_path(name), {}, self.dims,
                               ((k, self._pending_field(k)) for k in self.dims.fields),
                               data_bytes=B * _commit.row_bytes(self.dims) + Q * 8 * (self.n + 1),
                               compression=SHARD_COMPRESSION)
            parts.append(_commit.Part(name, B, Q, 0))
            parts = self._merge_tail(parts)
            _commit.write_master(self.path, self._file_attrs(), self.dims, parts)
        except BaseException as e:
            err = _commit.commit_failure(e, self.path, self._rows)
            if err is e:
                raise
            raise err from e
        self._parts, self._self_contained, self._on_disk = parts, False, True
        self._rows += B
        self._requested_committed += Q
        self._pending, self._new_requests, self._attrs_changed = [], [], False
        self._remove_unreferenced_parts()
        self.commits += 1
        self._last_commit = time.monotonic()
        self._commit_cost = time.process_time() - cpu_start

    def _merge_tail(self, parts: list) -> list:
        """Tiered merging: while the last FANOUT shards have one level, write them as one shard
        of the next level (the shards merged are removed once the master no longer names them)."""
        root = os.path.dirname(self._folder)
        while len(parts) >= _commit.FANOUT:
            tail = parts[-_commit.FANOUT:]
            level = tail[0].level
            if level == _commit.BASE_LEVEL or any(p.level != level for p in tail):
                break
            name = self._new_part_name()
            _commit.write_file(self._shard_path(name), {}, self.dims,
                               ((k, _commit.read_parts(root, tail, k, self.dims)) for k in self.dims.fields),
                               data_bytes=sum(p.rows for p in tail) * _commit.row_bytes(self.dims),
                               disk_bytes=sum(os.path.getsize(os.path.join(root, p.file)) for p in tail),
                               compression=SHARD_COMPRESSION)
            parts = parts[:-_commit.FANOUT] + [_commit.Part(name, sum(p.rows for p in tail),
                                                            sum(p.requested for p in tail), level + 1)]
        return parts

    def _finish(self):
        """Write the one self-contained file, rows in ``index`` order, over the master (from the
        shards, or the finished file, and the pending rows).  If that fails, the pending rows are
        committed as a shard when possible, so the error counts them among the safe ones."""
        if self._on_disk and not self._parts and not self._dirty():
            return  # a finished file, nothing new
        root = os.path.dirname(self._folder)
        if self._self_contained:
            sources = [_commit.Part(os.path.basename(self.path), self._rows, self._requested_committed,
                                    _commit.BASE_LEVEL)]
        else:
            sources = self._parts
        try:
            index = np.concatenate([_commit.read_parts(root, sources, "index", self.dims),
                                    self._pending_field("index")])
            order = np.argsort(index, kind="stable")

            def fields():
                for k in self.dims.fields:
                    a = np.concatenate([_commit.read_parts(root, sources, k, self.dims), self._pending_field(k)])
                    yield k, (a[order] if is_row_field(k) else a)

            B = sum(len(b["index"]) for b in self._pending)
            _commit.write_file(self.path, self._file_attrs(), self.dims, fields(),
                               data_bytes=len(index) * _commit.row_bytes(self.dims),
                               disk_bytes=sum(os.path.getsize(os.path.join(root, p.file)) for p in sources)
                               + B * _commit.row_bytes(self.dims))
        except BaseException as e:
            if self._on_disk and (self._pending or self._new_requests):
                with contextlib.suppress(Exception):
                    self.flush()
            err = _commit.commit_failure(e, self.path, self._rows)
            if err is e:
                raise
            raise err from e
        self._rows += sum(len(b["index"]) for b in self._pending)
        self._requested_committed = self._requested
        self._parts, self._self_contained, self._on_disk = [], True, True
        self._pending, self._new_requests, self._attrs_changed = [], [], False
        shutil.rmtree(self._folder, ignore_errors=True)

    def _release(self):
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def close(self, finish: bool = True):
        """Commit, write the finished self-contained file (``finish``; else leave the run in
        progress, resumable, e.g. when interrupted) and unlock."""
        try:
            self._finish() if finish else self.flush()
        finally:
            self._release()

    def abort(self):
        """Drop what is pending (the file keeps its last committed state) and unlock."""
        self._pending, self._new_requests = [], []
        self._release()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        self.close(finish=exc_type is None)


# ------------------------------------------------------------------------------------------
def summarize(path) -> dict:
    """Summary of a file: problem, counts ok/failed (by reason), cost and solve-time statistics."""
    with open_dataset(path) as f:
        a = read_attrs(f)
        status = f["status"][()]
        J = f["J"][()]
        st = f["solve_time"][()]
        it = f["iterations"][()]
        idx = f["index"][()]
        rnd = f["round"][()]
        R = int(f["requested_x0"].shape[0]) if "requested_x0" in f else len(status)
        shards = len(_shards(f))
    codes = {int(k): v for k, v in a.get("status_codes", {}).items()}
    ok = status == 0
    failed = {}
    for c in np.unique(status[~ok]):
        failed[codes.get(int(c), f"code{int(c)}")] = int(np.sum(status == c))

    def stats(v):
        v = v[np.isfinite(v)]
        if v.size == 0:
            return None
        return {"mean": float(v.mean()), "std": float(v.std()), "min": float(v.min()),
                "median": float(np.median(v)), "max": float(v.max())}

    return {
        "path": os.fspath(path), "attrs": a, "problem": a.get("problem"), "problem_params": a.get("problem_params"),
        "n": a.get("n"), "m": a.get("m"), "points": a.get("points"), "rows": int(len(status)),
        "unique_indices": int(len(np.unique(idx))), "requested": R, "missing": int(R - len(np.unique(idx))),
        "ok": int(ok.sum()), "failed": int((~ok).sum()), "failed_by_reason": failed,
        "rounds": sorted(int(r) for r in np.unique(rnd)),
        "J": stats(J[ok]), "solve_time": stats(st), "solve_time_total": float(np.nansum(st)),
        "iterations": stats(it.astype(float)), "solver": a.get("solver"), "seed": a.get("seed"),
        "created": a.get("created"), "software_version": a.get("software_version"),
        "format_version": a.get("format_version"), "shards": shards,
    }


def format_summary(s: dict) -> str:
    def st(d, fmt="{:.6g}"):
        if not d:
            return "-"
        return "  ".join(f"{k} {fmt.format(d[k])}" for k in ("mean", "std", "min", "median", "max"))

    solver = s.get("solver") or {}
    lines = [
        f"file       {s['path']}",
        f"problem    {s['problem']} {canonical_json(s['problem_params'])}",
        f"dims       n={s['n']} m={s['m']} points K={s['points']}",
        *_problem_lines(s.get("attrs", {})),
        f"rows       {s['rows']} (requested {s['requested']}, missing {s['missing']}, rounds {s['rounds']})",
        f"ok         {s['ok']}" + (f" ({100.0 * s['ok'] / s['rows']:.2f}%)" if s["rows"] else ""),
        f"failed     {s['failed']}" + (f" {s['failed_by_reason']}" if s["failed"] else ""),
        f"J (ok)     {st(s['J'])}",
        f"solve time {st(s['solve_time'], '{:.3g}')} s; total {s['solve_time_total']:.1f} s",
        f"iterations {st(s['iterations'], '{:.3g}')}",
        f"solver     {canonical_json(solver)}",
        f"created    {s['created']}  seed {s['seed']}  ({s['software_version']})",
    ]
    if s.get("shards"):
        lines.append(f"state      in progress: {s['shards']} shards in {os.path.basename(s['path'])}.parts/ "
                     "(rerun the command to finish it)")
    return "\n".join(lines)


def _problem_lines(a: dict) -> list[str]:
    """``info`` lines for the problem description attributes (files of format 2 on)."""
    if "x0_lb" not in a:
        return []

    def j(k):
        v = a.get(k)
        return json.loads(v) if isinstance(v, str) and v[:1] in "[{n" else v

    names, units = j("state_names") or [], j("state_units") or []
    lines = [f"class      {a.get('problem_class', '?')}  source sha256 {str(a.get('problem_source_sha256', ''))[:16]}"]
    lo, hi = j("x0_lb") or [], j("x0_ub") or []
    box = ", ".join(f"{names[i] if i < len(names) else i} [{lo[i]:.4g}, {hi[i]:.4g}]"
                    + (f" {units[i]}" if i < len(units) and units[i] else "") for i in range(len(lo)))
    lines.append(f"x0 box     {box}")
    cn = j("control_names") or []
    lines.append(f"controls   {', '.join(cn) or '-'}; u_d {j('u_d')}; bounds {j('u_lb')} .. {j('u_ub')}")
    return lines


def method_codes_json(*attrs) -> str:
    """The ``method_codes`` table of files' attributes and of this version (codes are only ever
    added, never reassigned, so the union is every file's table)."""
    codes: dict[str, str] = {}
    for a in attrs:
        v = a.get("method_codes", "{}")
        codes.update(json.loads(v) if isinstance(v, (str, bytes)) else v)
    codes.update({str(k): v for k, v in METHOD_CODES.items()})
    return canonical_json(codes)


def _union_of_codes(inputs: list, metas: list) -> dict:
    """The status code table of a merge: rows keep their codes, so the inputs' tables must agree
    where they overlap (one reason a code, one code a reason; a code only one input added for a
    new reason is kept).  ValueError naming the conflict otherwise."""
    union: dict[str, str] = {}
    owner: dict[str, str] = {}  # code -> the input that defined it first
    for p, a in zip(inputs, metas):
        for c, r in json.loads(a.get("status_codes", "{}")).items():
            if union.setdefault(c, r) != r:
                raise ValueError(f"cannot merge {p} with {owner[c]}: status code {c} means {r!r} in one "
                                 f"and {union[c]!r} in the other")
            owner.setdefault(c, p)
    code_of: dict[str, str] = {}  # reason -> code
    for c, r in union.items():
        if r in code_of:
            raise ValueError(f"cannot merge {owner[c]} with {owner[code_of[r]]}: status {r!r} has code {c} "
                             f"in one and {code_of[r]} in the other")
        code_of[r] = c
    return union


def merge(inputs: list, out, overwrite: bool = False) -> dict:
    """Concatenate trajectory files of the same problem and settings into ``out``.

    Refuses (ValueError) files whose problem or settings differ or whose status code tables
    conflict (rows keep their codes: :func:`_union_of_codes`), and an ``out`` that is not a
    regular file or a new path in an existing folder (before reading anything).  Requests
    (lists of initial states) that appear in several inputs are merged into one, so merging two
    partial runs of the same command keeps each index once; ``index`` and ``requests`` are
    renumbered.  The output is finished (self-contained, no ``parts``) even when an input is a
    run in progress.
    """
    _h5()  # a clear error if h5py is missing
    inputs = [os.fspath(p) for p in inputs]
    out = check_output(out, "merge output")
    _check_merge_paths(inputs, out, overwrite)
    metas = []
    for p in inputs:
        with open_dataset(p) as f:
            metas.append({k: _py(v) for k, v in f.attrs.items()})
    attrs = _merged_attrs(inputs, metas)
    with open_dataset(inputs[0]) as f:  # optional datasets: the settings agree, so all inputs have the same
        optional = tuple(k for k in OPTIONAL_FIELDS if k in f)
        width = mesh_width_of(f)
    w = TrajectoryWriter(out, attrs=attrs, K=int(attrs["points"]), n=int(attrs["n"]), m=int(attrs["m"]),
                         min_interval=float("inf"), optional=optional, mesh_width=width)
    try:
        seen: dict[str, int] = {}  # request hash -> start in the output
        for p, a in zip(inputs, metas):
            _append_input(w, p, a, seen)
        w.close()
    except BaseException:
        w.abort()
        raise
    return summarize(out)


def _check_merge_paths(inputs: list[str], out: str, overwrite: bool) -> None:
    if len(inputs) < 1:
        raise ValueError("merge needs at least one input file")
    for p in inputs:
        if os.path.abspath(p) == os.path.abspath(out):
            raise ValueError(f"the output {out} is also an input")
    if os.path.exists(out) and not overwrite:
        raise ValueError(f"{out} exists (use --overwrite to replace it)")


def _merged_attrs(inputs: list[str], metas: list[dict]) -> dict:
    """The root attributes of a merge of files with root attributes ``metas`` (ValueError when
    their settings differ beyond SEARCH_SETTINGS): the first input's, finished (no ``parts``),
    with the seed (-1 when they differ), ``merged_from``, the united code tables and no requests
    yet."""
    for p, a in zip(inputs[1:], metas[1:]):
        bad = settings_mismatch(metas[0], a, ignore_solver=SEARCH_SETTINGS)
        if bad:
            raise ValueError(f"cannot merge {p} with {inputs[0]}: different {'; '.join(bad)}")
    attrs = {k: v for k, v in metas[0].items() if k != "parts"}  # the output is finished, self-contained
    seeds = sorted({int(a.get("seed", -1)) for a in metas})
    attrs["seed"] = seeds[0] if len(seeds) == 1 else -1
    attrs["created"] = _created()
    attrs["software_version"] = software_version()
    attrs["merged_from"] = canonical_json([{"path": p, "created": a.get("created"), "seed": a.get("seed"),
                                            "solver": _norm_setting("solver", a.get("solver"))}
                                           for p, a in zip(inputs, metas)])
    attrs["status_codes"] = canonical_json(_union_of_codes(inputs, metas))
    attrs["method_codes"] = method_codes_json(*metas)
    attrs["requests"] = "[]"
    return attrs


def _append_input(w: TrajectoryWriter, path: str, meta: dict, seen: dict[str, int]) -> None:
    """Add one input's requests (those in ``seen``, request hash -> start in the output, once)
    and its rows, renumbered, to the merge writer ``w``; rows of an index already there (from an
    earlier input or earlier in this one) are left out."""
    with open_dataset(path) as f:
        reqs = json.loads(meta.get("requests", "[]"))
        rx, rt = f["requested_x0"][()], f["requested_t0"][()]
        remap = np.full(len(rx), -1, dtype=np.int64)  # input index -> output index
        for seg in reqs:
            s, c = int(seg["start"]), int(seg["count"])
            if seg["sha256"] not in seen:
                info = {k: v for k, v in seg.items() if k not in ("start", "count", "sha256")}
                seen[seg["sha256"]] = w.add_request(rx[s:s + c], rt[s:s + c], info)
            remap[s:s + c] = seen[seg["sha256"]] + np.arange(c)
        idx = f["index"][()]
        valid = (idx >= 0) & (idx < len(remap))
        new_idx = np.full(len(idx), -1, dtype=np.int64)
        new_idx[valid] = remap[idx[valid]]
        keep = np.array([(i < 0) or (int(i) not in w.indices) for i in new_idx], dtype=bool)
        first = {}  # drop duplicates inside this file too
        for r, i in enumerate(new_idx):
            if i >= 0 and keep[r]:
                if int(i) in first:
                    keep[r] = False
                else:
                    first[int(i)] = r
        if keep.any():
            rows = {k: f[k][()][keep] for k in w.dims.row_fields if k in f}
            rows["index"] = new_idx[keep]
            w.add_rows(rows)
