"""The HDF5 trajectory file: layout, a crash-safe writer, readers, summary and merge.

The layout is a public contract, documented in ``datasets/README.md``; a plain ``h5py`` user
can read a file without this package.  In short, at the root:

attributes
    ``format = "ocfactory-trajectories"``, ``format_version``, ``problem``, ``problem_params``
    (JSON), ``n``, ``m``, ``points`` (K), ``solver`` (JSON of every setting), ``status_codes``
    (JSON ``{"0": "ok", "1": "not_converged", ...}``), ``software_version``, ``created``,
    ``seed``, ``requests`` (JSON list of the requested initial-state lists, for resuming).
row datasets (N rows, one per solved initial state, ok or failed)
    ``x0 (N, n)``, ``t0 (N,)``, ``J (N,)``, ``status (N,)`` int8, ``t (N, K)``, ``x (N, K, n)``,
    ``u (N, K, m)``, ``lam (N, K, n)``, ``V (N, K)``, ``solve_time (N,)``, ``iterations (N,)``,
    ``defect (N,)``, ``round (N,)``, ``origin (N,)``, ``index (N,)``, ``intervals (N,)``,
    ``method (N,)``.
request datasets (R rows, every initial state ever requested, in order)
    ``requested_x0 (R, n)``, ``requested_t0 (R,)``; row ``i`` solved ``requested_x0[index[i]]``.

Crash safety: the file on disk is never modified in place.  :class:`TrajectoryWriter` applies
each batch to a copy (``FILE.tmp<pid>``) and renames it over the file (``os.replace`` is
atomic), so at any moment, even under SIGKILL, ``FILE`` is a complete, readable snapshot and a
reader that has it open keeps a consistent view.  The batch interval adapts so that copying
costs at most ~5 % of the wall time.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import os
import shutil
import time
from typing import Any, Iterable

import numpy as np

FORMAT = "ocfactory-trajectories"
FORMAT_VERSION = 1

#: Fixed status codes (int8 in the file); unknown reasons get the next free code.
STATUS_CODES = {0: "ok", 1: "not_converged", 2: "verification", 3: "error"}
#: How a row was produced (dataset ``method``, int8; attr ``method_codes``).
METHOD_CODES = {0: "direct", 1: "warm", 2: "space-march", 3: "time-march", 4: "restart", 5: "refined",
                6: "warm-neighbour", -1: "none"}

# row datasets: name -> (dtype, trailing shape as a function of (K, n, m), fill value)
ROW_FIELDS: dict[str, tuple[str, Any, Any]] = {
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
REQUEST_FIELDS = {"requested_x0": ("f8", lambda K, n, m: (n,)), "requested_t0": ("f8", lambda K, n, m: ())}

#: Root attributes that must agree for two files (or a file and a run) to be combined.
SETTINGS_KEYS = ("format", "format_version", "problem", "problem_params", "n", "m", "points", "solver")
_JSON_ATTRS = ("problem_params", "solver", "status_codes", "method_codes", "requests", "merged_from")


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
    try:
        from . import __version__
    except ImportError:  # pragma: no cover
        __version__ = "unknown"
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
        "state_names": canonical_json(list(getattr(problem, "state_names", ()))),
        "control_names": canonical_json(list(getattr(problem, "control_names", ()))),
    }


def _norm_setting(key, value):
    value = _py(value)
    if key in ("problem_params", "solver"):
        try:
            return canonical_json(json.loads(value))
        except (TypeError, ValueError):
            return value
    return value


def settings_of(attrs) -> dict:
    return {k: _norm_setting(k, attrs.get(k)) for k in SETTINGS_KEYS}


def settings_mismatch(a, b) -> list[str]:
    """Names (with both values) of the settings that differ between two attribute mappings."""
    sa, sb = settings_of(a), settings_of(b)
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
    """Open a trajectory file read-only (an ``h5py.File``; use it as a context manager)."""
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
    except Exception:
        f.close()
        raise
    return f


def read_dataset(path, ok_only: bool = False, fields: Iterable[str] | None = None) -> dict:
    """Read a whole trajectory file into memory.

    Returns a dict with every row dataset (or only ``fields``) as numpy arrays, the request
    datasets, ``"attrs"`` (root attributes, JSON decoded), ``"status_names"`` ((N,) reason
    strings) and ``"problem"`` (the description dict for :func:`factory.problems.from_description`).
    ok_only: keep only rows with status 0."""
    with open_dataset(path) as f:
        attrs = read_attrs(f)
        names = [k for k in ROW_FIELDS if k in f] if fields is None else list(fields)
        for k in names:
            if k not in f:
                raise KeyError(f"{path}: no dataset {k!r}")
        out = {k: f[k][()] for k in names}
        status = f["status"][()]
        for k in REQUEST_FIELDS:
            if k in f:
                out[k] = f[k][()]
    if ok_only:
        keep = status == 0
        out = {k: (v[keep] if k in ROW_FIELDS else v) for k, v in out.items()}
        status = status[keep]
    codes = {int(k): v for k, v in attrs.get("status_codes", {}).items()}
    out["status_names"] = np.array([codes.get(int(s), f"code{int(s)}") for s in status], dtype=object)
    out["attrs"] = attrs
    out["problem"] = {"problem": attrs["problem"], "params": attrs.get("problem_params", {})}
    return out


def load_problem(path):
    """The Problem a file was made for."""
    from .problems import from_description

    with open_dataset(path) as f:
        a = read_attrs(f)
    return from_description({"problem": a["problem"], "params": a.get("problem_params", {})})


# ------------------------------------------------------------------------------------------
class FileLocked(ValueError):
    pass


class _Lock:
    """Advisory exclusive lock ``FILE.lock`` (released by the OS when the process dies)."""

    def __init__(self, path: str):
        self.path = path + ".lock"
        self.fd = None

    def acquire(self):
        import fcntl

        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(self.fd)
            self.fd = None
            raise FileLocked(f"{self.path[:-5]} is being written by another process") from None
        return self

    def release(self):
        if self.fd is not None:
            with contextlib.suppress(OSError):
                os.unlink(self.path)
            os.close(self.fd)
            self.fd = None


def _create_layout(f, attrs: dict, K: int, n: int, m: int, compression=("gzip", 4)):
    for k, v in attrs.items():
        f.attrs[k] = v
    for name, (dt, shp, fill) in ROW_FIELDS.items():
        tail = tuple(shp(K, n, m))
        rows = max(1, min(1024, (1 << 17) // (8 * max(1, int(np.prod(tail))))))  # ~128 KiB chunks
        f.create_dataset(name, shape=(0,) + tail, maxshape=(None,) + tail, dtype=dt, chunks=(rows,) + tail,
                         compression=compression[0], compression_opts=compression[1], shuffle=True,
                         fillvalue=fill)
    for name, (dt, shp) in REQUEST_FIELDS.items():
        tail = tuple(shp(K, n, m))
        f.create_dataset(name, shape=(0,) + tail, maxshape=(None,) + tail, dtype=dt, chunks=(1024,) + tail,
                         compression=compression[0], compression_opts=compression[1], shuffle=True)


def _append(f, name, arr):
    ds = f[name]
    arr = np.asarray(arr, dtype=ds.dtype)
    if arr.shape[1:] != ds.shape[1:]:
        raise ValueError(f"dataset {name}: rows of shape {arr.shape[1:]}, file has {ds.shape[1:]}")
    n0 = ds.shape[0]
    ds.resize(n0 + arr.shape[0], axis=0)
    ds[n0:] = arr


class TrajectoryWriter:
    """The only writer of one trajectory file; every change is an atomic snapshot.

    ``TrajectoryWriter(path, attrs=..., K=..., n=..., m=...)`` creates a new file (replacing any
    existing one atomically at the first commit); ``TrajectoryWriter(path)`` appends to an
    existing file.  :meth:`add_rows` buffers rows, :meth:`maybe_flush` commits when the batch
    interval has passed, :meth:`flush` commits now, :meth:`close` flushes and unlocks.
    """

    def __init__(self, path, attrs: dict | None = None, K: int | None = None, n: int | None = None,
                 m: int | None = None, min_interval: float = 1.0, lock: bool = True):
        self.path = os.fspath(path)
        self.min_interval = float(min_interval)
        self._lock = _Lock(self.path).acquire() if lock else None
        self._pending: list[dict] = []
        self._ops: list = []
        self._last_commit = time.monotonic()
        self._commit_cost = 0.0
        self._tmp = f"{self.path}.tmp{os.getpid()}"
        self.commits = 0
        try:
            self._cleanup_stale()
            if attrs is not None:
                self._new = (dict(attrs), int(K), int(n), int(m))
                self.attrs = dict(attrs)
                self.K, self.n, self.m = int(K), int(n), int(m)
                self._rows = 0
                self._indices: set[int] = set()
                self._requested = 0
            else:
                self._new = None
                with open_dataset(self.path) as f:
                    self.attrs = {k: _py(v) for k, v in f.attrs.items()}
                    self.K, self.n, self.m = int(f.attrs["points"]), int(f.attrs["n"]), int(f.attrs["m"])
                    self._rows = int(f["index"].shape[0])
                    self._indices = set(int(i) for i in f["index"][()])
                    self._requested = int(f["requested_x0"].shape[0])
        except Exception:
            self._release()
            raise

    def _cleanup_stale(self):
        d = os.path.dirname(os.path.abspath(self.path))
        base = os.path.basename(self.path) + ".tmp"
        for name in os.listdir(d):
            if name.startswith(base) and name[len(base):].isdigit():
                with contextlib.suppress(OSError):
                    os.unlink(os.path.join(d, name))

    # -- state --------------------------------------------------------------------------------
    @property
    def rows(self) -> int:
        """Rows committed plus rows pending."""
        return self._rows + sum(len(b["index"]) for b in self._pending)

    @property
    def indices(self) -> set:
        return self._indices

    @property
    def requests(self) -> list:
        return json.loads(self.attrs.get("requests", "[]"))

    @property
    def requested(self) -> int:
        return self._requested

    # -- changes ------------------------------------------------------------------------------
    def add_request(self, x0s: np.ndarray, t0s: np.ndarray, info: dict) -> int:
        """Record a requested list of initial states; returns its first index."""
        x0s = np.asarray(x0s, dtype=float).reshape(-1, self.n)
        t0s = np.broadcast_to(np.asarray(t0s, dtype=float), (len(x0s),)).copy()
        start = self._requested
        reqs = self.requests
        reqs.append({"start": start, "count": int(len(x0s)), "sha256": states_hash(x0s, t0s), **info})
        self.attrs["requests"] = canonical_json(reqs)
        self._ops.append(("request", x0s, t0s))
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
        self._ops.append(("request", np.asarray(x0s, float).reshape(-1, self.n),
                          np.asarray(t0s, float).reshape(-1)))
        self._requested += len(x0s)

    def set_attr(self, key, value):
        self.attrs[key] = value

    def add_rows(self, rows: dict):
        """Buffer rows: a dict of arrays with a leading batch dimension (missing fields filled)."""
        idx = np.asarray(rows["index"], dtype=np.int64).reshape(-1)
        B = len(idx)
        batch = {}
        for name, (dt, shp, fill) in ROW_FIELDS.items():
            tail = tuple(shp(self.K, self.n, self.m))
            if name in rows:
                arr = np.asarray(rows[name], dtype=dt).reshape((B,) + tail)
            else:
                arr = np.full((B,) + tail, fill, dtype=dt)
            batch[name] = arr
        self._pending.append(batch)
        self._indices.update(int(i) for i in idx)

    def maybe_flush(self) -> bool:
        now = time.monotonic()
        if (self._pending or self._ops) and now - self._last_commit >= max(self.min_interval, 20 * self._commit_cost):
            self.flush()
            return True
        return False

    def flush(self):
        """Commit pending rows and attribute changes as one atomic snapshot."""
        if not (self._pending or self._ops or self._new):
            return
        h5py = _h5()
        t_start = time.monotonic()
        tmp = self._tmp
        try:
            if self._new is not None:
                with h5py.File(tmp, "w") as f:
                    attrs, K, n, m = self._new
                    _create_layout(f, attrs, K, n, m)
            else:
                shutil.copyfile(self.path, tmp)
            with h5py.File(tmp, "r+") as f:
                for op, x0s, t0s in self._ops:
                    _append(f, "requested_x0", x0s)
                    _append(f, "requested_t0", t0s)
                if self._pending:
                    for name in ROW_FIELDS:
                        _append(f, name, np.concatenate([b[name] for b in self._pending], axis=0))
                for k, v in self.attrs.items():
                    if _py(f.attrs.get(k)) != v:
                        f.attrs[k] = v
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, self.path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
        self._rows += sum(len(b["index"]) for b in self._pending)
        self._pending, self._ops, self._new = [], [], None
        self.commits += 1
        self._last_commit = time.monotonic()
        self._commit_cost = self._last_commit - t_start

    def _release(self):
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def close(self):
        try:
            self.flush()
        finally:
            self._release()

    def abort(self):
        """Drop what is pending (the file keeps its last snapshot) and unlock."""
        self._pending, self._ops = [], []
        self._release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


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
        "path": os.fspath(path), "problem": a.get("problem"), "problem_params": a.get("problem_params"),
        "n": a.get("n"), "m": a.get("m"), "points": a.get("points"), "rows": int(len(status)),
        "unique_indices": int(len(np.unique(idx))), "requested": R, "missing": int(R - len(np.unique(idx))),
        "ok": int(ok.sum()), "failed": int((~ok).sum()), "failed_by_reason": failed,
        "rounds": sorted(int(r) for r in np.unique(rnd)),
        "J": stats(J[ok]), "solve_time": stats(st), "solve_time_total": float(np.nansum(st)),
        "iterations": stats(it.astype(float)), "solver": a.get("solver"), "seed": a.get("seed"),
        "created": a.get("created"), "software_version": a.get("software_version"),
        "format_version": a.get("format_version"),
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
        f"rows       {s['rows']} (requested {s['requested']}, missing {s['missing']}, rounds {s['rounds']})",
        f"ok         {s['ok']}" + (f" ({100.0 * s['ok'] / s['rows']:.2f}%)" if s["rows"] else ""),
        f"failed     {s['failed']}" + (f" {s['failed_by_reason']}" if s["failed"] else ""),
        f"J (ok)     {st(s['J'])}",
        f"solve time {st(s['solve_time'], '{:.3g}')} s; total {s['solve_time_total']:.1f} s",
        f"iterations {st(s['iterations'], '{:.3g}')}",
        f"solver     {canonical_json(solver)}",
        f"created    {s['created']}  seed {s['seed']}  ({s['software_version']})",
    ]
    return "\n".join(lines)


def merge(inputs: list, out, overwrite: bool = False, quiet: bool = True) -> dict:
    """Concatenate trajectory files of the same problem and settings into ``out``.

    Refuses (ValueError) files whose problem or settings differ.  Requests (lists of initial
    states) that appear in several inputs are merged into one, so merging two partial runs of
    the same command keeps each index once; ``index`` and ``requests`` are renumbered.
    """
    _h5()  # a clear error if h5py is missing
    inputs = [os.fspath(p) for p in inputs]
    out = os.fspath(out)
    if len(inputs) < 1:
        raise ValueError("merge needs at least one input file")
    for p in inputs:
        if os.path.abspath(p) == os.path.abspath(out):
            raise ValueError(f"the output {out} is also an input")
    if os.path.exists(out) and not overwrite:
        raise ValueError(f"{out} exists (use --overwrite to replace it)")
    metas = []
    for p in inputs:
        with open_dataset(p) as f:
            metas.append({k: _py(v) for k, v in f.attrs.items()})
    for p, a in zip(inputs[1:], metas[1:]):
        bad = settings_mismatch(metas[0], a)
        if bad:
            raise ValueError(f"cannot merge {p} with {inputs[0]}: different {'; '.join(bad)}")
    K, n, m = int(metas[0]["points"]), int(metas[0]["n"]), int(metas[0]["m"])
    attrs = dict(metas[0])
    seeds = sorted({int(a.get("seed", -1)) for a in metas})
    attrs["seed"] = seeds[0] if len(seeds) == 1 else -1
    attrs["created"] = _created()
    attrs["software_version"] = software_version()
    attrs["merged_from"] = canonical_json([{"path": p, "created": a.get("created"), "seed": a.get("seed")}
                                           for p, a in zip(inputs, metas)])
    # status codes: union (same code table in practice; remap if not)
    codes: dict[str, int] = {}
    for a in metas:
        for c, r in json.loads(a.get("status_codes", "{}")).items():
            codes.setdefault(r, int(c))
    status_codes = {str(c): r for r, c in codes.items()}
    attrs["status_codes"] = canonical_json(status_codes)
    attrs["requests"] = "[]"
    w = TrajectoryWriter(out, attrs=attrs, K=K, n=n, m=m, min_interval=float("inf"))
    try:
        seen: dict[str, int] = {}  # request hash -> start in the output
        for p, a in zip(inputs, metas):
            with open_dataset(p) as f:
                reqs = json.loads(a.get("requests", "[]"))
                rx, rt = f["requested_x0"][()], f["requested_t0"][()]
                remap = np.full(len(rx), -1, dtype=np.int64)
                for seg in reqs:
                    s, c = int(seg["start"]), int(seg["count"])
                    if seg["sha256"] in seen:
                        start = seen[seg["sha256"]]
                    else:
                        info = {k: v for k, v in seg.items() if k not in ("start", "count", "sha256")}
                        start = w.add_request(rx[s:s + c], rt[s:s + c], info)
                        seen[seg["sha256"]] = start
                    remap[s:s + c] = start + np.arange(c)
                own = {int(c): r for c, r in json.loads(a.get("status_codes", "{}")).items()}
                idx = f["index"][()]
                valid = (idx >= 0) & (idx < len(remap))
                new_idx = np.full(len(idx), -1, dtype=np.int64)
                new_idx[valid] = remap[idx[valid]]
                keep = np.array([(i < 0) or (int(i) not in w.indices) for i in new_idx], dtype=bool)
                # drop duplicates inside this file too
                first = {}
                for r, i in enumerate(new_idx):
                    if i >= 0 and keep[r]:
                        if int(i) in first:
                            keep[r] = False
                        else:
                            first[int(i)] = r
                if keep.any():
                    rows = {k: f[k][()][keep] for k in ROW_FIELDS if k in f}
                    rows["index"] = new_idx[keep]
                    rows["status"] = np.array([codes[own.get(int(c), "error")] if own.get(int(c), "error") in codes
                                               else 3 for c in rows["status"]], dtype=np.int8)
                    w.add_rows(rows)
        w.close()
    except BaseException:
        w.abort()
        raise
    return summarize(out)
