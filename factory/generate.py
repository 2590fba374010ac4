"""Solve many open-loop problems in parallel into one resumable HDF5 file.

``generate(problem, x0s, out=...)`` (and ``ocfactory generate``):

* the pending initial states are ordered along a greedy nearest-neighbour chain (in the domain
  box scaled to [0, 1]) and cut into chunks of consecutive states;
* each chunk goes to a worker process (joblib ``loky``, one BLAS thread each, or a
  dask.distributed cluster through joblib's ``dask`` backend); a worker builds the collocation
  NLP once (the transcription cache of :mod:`factory.collocation` lives as long as the worker)
  and solves its chunk in chain order.  Only the small problem description and the solver
  settings travel to workers, never solver objects;
* warm start (mode "fallback", the default): a state whose cold direct solve does not
  converge is solved from the nearest already solved state of its chunk (within
  ``warm_radius``), that trajectory shifted to start at the new state as a primal guess, with
  capped iterations; then space-marching from the target and time-marching (the fallbacks of
  :func:`factory.solve`).  Mode "first" tries the neighbour before the cold solve (16-34 %
  less CPU, but other local minima for a few % of quad-large states), "best" both;
* refinement: a solution that fails verification (discretisation error above
  ``defect_tol``) is re-solved by :func:`factory.solve` with twice the intervals from its own
  interpolant (``SolverOptions.refine``, ``--refine``);
* the main process is the only writer: rows are buffered and committed in atomic snapshots
  (see :mod:`factory.dataset`), so a run killed at any moment leaves a readable file and the
  same call resumes it, solving only the missing indices.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import threading
import time
from dataclasses import asdict, replace
from typing import Any

import numpy as np

from . import dataset as ds
from .collocation import SolverOptions, solve
from .problems import Problem, from_description, get_problem

#: Default number of samples per trajectory on the output grid (K equally spaced times t0..T).
DEFAULT_POINTS = 101
#: Default warm-start radius (Euclidean distance in the domain box scaled to [0, 1]^n).
DEFAULT_WARM_RADIUS = 1.0
DEFAULT_WARM_MAX_ITER = 60
#: Warm-start modes (the nearest solved neighbour of the chunk, its trajectory shifted):
#: "fallback" (default) after a failed cold solve; "first" before the cold solve (16-34 % less
#: CPU, but ~3-4 % of quad-large states then land in another local minimum, better or worse,
#: and results depend on the chunking); "best": both, the lower cost kept; "off".
WARM_MODES = ("fallback", "first", "best", "off")

_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "BLIS_NUM_THREADS",
                "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")


# ------------------------------------------------------------------------------------------ worker
def _limit_threads():
    for v in _THREAD_VARS:
        os.environ[v] = "1"
    try:  # pragma: no cover - optional
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:
        pass


_PROBLEMS: dict[str, Problem] = {}


def _problem_from(desc_json: str) -> Problem:
    if desc_json not in _PROBLEMS:
        _PROBLEMS[desc_json] = from_description(json.loads(desc_json))
    return _PROBLEMS[desc_json]


def _scale(problem: Problem) -> tuple[np.ndarray, np.ndarray]:
    lb, ub = np.asarray(problem.x0_lb, float), np.asarray(problem.x0_ub, float)
    width = ub - lb
    return lb, np.where(width > 1e-12, width, 1.0)


def _shifted_guess(sol, x0):
    """A primal-only warm start: the neighbour's trajectory shifted by (x0 - x0_nb), the shift
    fading linearly to zero at T (so it satisfies x(t0) = x0).  No duals: IPOPT starts its
    barrier afresh (duals from a distant neighbour made solves slower, see the benchmark)."""
    from .collocation import get_transcription

    tr = get_transcription(sol.problem, sol._key)
    w = sol._w.copy()
    dx = np.asarray(x0, float) - sol.x0
    fb = np.linspace(0.0, 1.0, tr.N + 1)
    fc = (np.arange(tr.N)[:, None] + tr.tau[None, 1:]) / tr.N
    w[tr.ix_bound] += (1.0 - fb)[:, None] * dx
    w[tr.ix_x] += (1.0 - fc)[:, :, None] * dx
    return dataclasses.replace(sol, x0=np.asarray(x0, float), _w=w, _lam_x=None, _lam_g=None)


def _method_code(method: str) -> int:
    if method.endswith("+refined"):  # factory.solve's own refinement (SolverOptions.refine)
        return 5
    if method.startswith("restart"):
        return 4
    for c, name in ds.METHOD_CODES.items():
        if name == method:
            return c
    return -1


def _converged(s) -> bool:
    """Converged NLP (ok, or only the verification failed: refinement can fix that)."""
    return s is not None and (s.success or s.status == "failed:verification")


def _warm_attempt(prob, x0, t0, opts: SolverOptions, spec: dict, neighbour):
    """Solve from the neighbour's shifted trajectory, iterations capped (None if it raised)."""
    from .collocation import _key

    wopts = replace(opts, max_iter=min(opts.max_iter, int(spec["warm_max_iter"])), marching="none", restarts=0)
    try:
        guess = dataclasses.replace(_shifted_guess(neighbour, x0), _key=_key(prob, wopts))
        return solve(prob, x0, t0=t0, warm_start=guess, options=wopts)
    except (RuntimeError, ValueError, AttributeError, KeyError, IndexError, TypeError):
        return None


def _solve_state(prob, x0, t0, opts: SolverOptions, spec: dict, neighbour):
    """Solve one state with warm start, fallbacks and refinement -> (Solution, method, intervals, iters).

    warm "fallback" (default): cold direct solve; if it does not converge, the nearest solved
    neighbour's shifted trajectory; then space-marching from the target and time-marching
    (``factory.solve``'s own fallbacks).  warm "first": the neighbour first, then the same chain.
    warm "best": the "fallback" chain and the neighbour, the lower verified cost kept.
    A user's ``marching`` other than "auto", or ``restarts``, runs ``factory.solve`` unchanged
    first, with the neighbour as the last resort."""
    iters, sol, method = 0, None, None
    mode = spec["warm"]
    tried = False  # the neighbour was tried

    def take(s, how=None):
        nonlocal iters, sol, method
        if s is None:
            return False
        iters += s.iterations
        if sol is None or _converged(s) or not _converged(sol):
            sol, method = s, (how or s.method)
        return _converged(s)

    if neighbour is not None and mode == "first":
        tried = True
        take(_warm_attempt(prob, x0, t0, opts, spec, neighbour), "warm-neighbour")
    if not _converged(sol):
        plain = opts.marching == "auto" and opts.restarts == 0
        if not take(solve(prob, x0, t0=t0, options=replace(opts, marching="none") if plain else opts)):
            if neighbour is not None and not tried:
                tried = True
                take(_warm_attempt(prob, x0, t0, opts, spec, neighbour), "warm-neighbour")
            if plain and not _converged(sol):
                if not take(solve(prob, x0, t0=t0, options=replace(opts, marching="space"))):
                    take(solve(prob, x0, t0=t0, options=replace(opts, marching="time")))
    if neighbour is not None and mode == "best" and not tried and sol is not None:
        s = _warm_attempt(prob, x0, t0, opts, spec, neighbour)
        if s is not None:
            iters += s.iterations
            rank = lambda q: (not q.success, not _converged(q), q.J if np.isfinite(q.J) else np.inf)  # noqa: E731
            if _converged(s) and rank(s) < rank(sol) and not (
                    s.success == sol.success and s.J >= sol.J - 1e-9 * abs(sol.J)):
                sol, method = s, "warm-neighbour"
    if method == "warm-neighbour" and sol.method != "warm":
        method = sol.method  # the capped attempt fell back to its own direct solve
    N_used = int(sol._key[1]) if sol._key else opts.intervals(prob)  # key[1]: intervals used
    return sol, method, N_used, iters


def solve_chunk(spec: dict, tasks: list) -> list[dict]:
    """Worker: solve ``tasks`` = [(index, x0, t0), ...] in order; return one row dict per task.

    ``spec`` holds only JSON-able settings (problem description, solver options, K, warm-start
    settings).  Failed solves give rows with NaN trajectories and their status."""
    _limit_threads()
    prob = _problem_from(spec["problem"])
    opts = SolverOptions(**spec["options"])
    K = int(spec["points"])
    lb, sc = _scale(prob)
    warm = spec["warm"] in ("first", "fallback", "best")
    radius = float(spec["warm_radius"])
    solved: list[tuple[np.ndarray, Any]] = []
    rows = []
    for idx, x0, t0 in tasks:
        tstart = time.perf_counter()
        x0 = np.asarray(x0, float)
        z = (x0 - lb) / sc
        nb = None
        if warm and solved:
            d = [float(np.linalg.norm(z - zz)) for zz, _ in solved]
            j = int(np.argmin(d))
            if d[j] <= radius:
                nb = solved[j][1]
        row = {"index": int(idx), "x0": x0, "t0": float(t0), "t": np.linspace(float(t0), prob.T, K)}
        try:
            sol, method, N, iters = _solve_state(prob, x0, float(t0), opts, spec, nb)
            reason = ds.status_reason(sol.status)
            row.update(status=reason, iterations=iters, defect=sol.defect, intervals=N,
                       method=_method_code(method))
            if sol.success:
                res = sol.resample(K)
                row.update(J=sol.J, t=res["t"], x=res["x"], u=res["u"], lam=res["lam"], V=res["V"])
                solved.append((z, sol))
                if len(solved) > 32:
                    solved.pop(0)
        except Exception as e:  # noqa: BLE001 - a row is never lost: record the failure
            row.update(status="error", error=f"{type(e).__name__}: {e}")
        row["solve_time"] = time.perf_counter() - tstart
        rows.append(row)
    return rows


# ------------------------------------------------------------------------------------------ ordering
def chain_order(z: np.ndarray, start: int | None = None, block: int = 3000) -> np.ndarray:
    """Greedy nearest-neighbour chain through the rows of z (N, d); a permutation of range(N).

    Above ``block`` points the states are first sorted along a Morton (Z-order) curve and the
    chain is built inside consecutive blocks (O(N * block) instead of O(N^2))."""
    z = np.asarray(z, float)
    N = len(z)
    if N == 0:
        return np.zeros(0, dtype=np.int64)
    if N > block:
        perm = _morton_order(z)
        out = [perm[s:s + block][chain_order(z[perm[s:s + block]], block=block)] for s in range(0, N, block)]
        return np.concatenate(out)
    cur = int(np.argmin(np.linalg.norm(z, axis=1))) if start is None else int(start)
    left = np.ones(N, dtype=bool)
    order = np.empty(N, dtype=np.int64)
    for k in range(N):
        order[k] = cur
        left[cur] = False
        if k == N - 1:
            break
        cand = np.flatnonzero(left)
        d = np.einsum("ij,ij->i", z[cand] - z[cur], z[cand] - z[cur])
        cur = int(cand[np.argmin(d)])
    return order


def _morton_order(z: np.ndarray, bits: int = 6) -> np.ndarray:
    lo, hi = z.min(0), z.max(0)
    q = ((z - lo) / np.where(hi > lo, hi - lo, 1.0) * (2 ** bits - 1)).astype(np.int64)
    keys = [0] * len(z)
    d = z.shape[1]
    for i in range(len(z)):
        c = 0
        for b in range(bits - 1, -1, -1):
            for j in range(d):
                c = (c << 1) | ((int(q[i, j]) >> b) & 1)
        keys[i] = c
    return np.array(sorted(range(len(z)), key=lambda i: keys[i]), dtype=np.int64)


# ------------------------------------------------------------------------------------------ inputs
def load_initial_states(path, n: int | None = None) -> np.ndarray:
    """Initial states from a .npy, .csv (comma separated, optional header line) or HDF5 file
    (its ``x0`` dataset, e.g. an ocfactory file).  Returns (N, n) float64; ValueError if unreadable."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"cannot read initial states: no such file {path}")
    ext = os.path.splitext(path)[1].lower()
    try:
        if ext == ".npy":
            arr = np.load(path, allow_pickle=False)
        elif ext in (".csv", ".txt"):
            try:
                arr = np.loadtxt(path, delimiter=",", ndmin=2)
            except ValueError:
                arr = np.loadtxt(path, delimiter=",", ndmin=2, skiprows=1)
        elif ext in (".h5", ".hdf5", ".hdf"):
            import h5py

            with h5py.File(path, "r") as f:
                if "x0" not in f:
                    raise ValueError("no dataset 'x0'")
                arr = f["x0"][()]
        else:
            raise ValueError("unknown extension (use .npy, .csv or .h5)")
        arr = np.asarray(arr, dtype=float)
    except (OSError, ValueError, TypeError) as e:
        raise ValueError(f"cannot read initial states from {path}: {str(e).splitlines()[0] if str(e) else e}") \
            from None
    if arr.ndim == 1 and n is not None and arr.size == n:
        arr = arr.reshape(1, n)
    if arr.ndim != 2:
        raise ValueError(f"initial states in {path} must be a 2-D array (N, n), got shape {arr.shape}")
    return arr


def _check_states(prob: Problem, x0s) -> np.ndarray:
    try:
        arr = np.asarray(x0s, dtype=float)
    except (TypeError, ValueError):
        raise ValueError("initial states must be an (N, n) array of numbers") from None
    if arr.ndim == 1 and arr.size == prob.n:
        arr = arr.reshape(1, -1)
    if arr.ndim != 2 or arr.shape[1] != prob.n:
        raise ValueError(f"initial states have shape {arr.shape}, but problem {prob.name} has n={prob.n} "
                         f"(expected (N, {prob.n}))")
    if arr.shape[0] == 0:
        raise ValueError("no initial states given")
    if not np.all(np.isfinite(arr)):
        raise ValueError("initial states contain NaN or inf")
    return np.ascontiguousarray(arr)


def solver_settings(prob: Problem, opts: SolverOptions, warm: str, warm_radius: float, warm_max_iter: int) -> dict:
    """Every setting that determines the solutions (the ``solver`` attribute)."""
    s = asdict(opts)
    s.update(intervals=opts.intervals(prob), warm_start=str(warm), warm_radius=float(warm_radius),
             warm_max_iter=int(warm_max_iter))
    return s


# ------------------------------------------------------------------------------------------ progress
class _Progress:
    def __init__(self, total: int, done: int, quiet: bool, label: str):
        self.quiet = quiet
        self.total, self.ok, self.failed, self.time = total, 0, 0, 0.0
        self.count = 0
        self._p = None
        if not quiet:
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                                       TimeRemainingColumn)
            from rich.console import Console

            self._p = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                               TextColumn("ok {task.fields[ok]} failed {task.fields[failed]} "
                                          "mean {task.fields[mean]} s"),
                               TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                               console=Console(stderr=True), transient=False)
            self._p.start()
            self._task = self._p.add_task(label, total=total, ok=0, failed=0, mean="-")

    def update(self, rows):
        for r in rows:
            self.count += 1
            self.time += float(r.get("solve_time", 0.0))
            if r["status"] == "ok":
                self.ok += 1
            else:
                self.failed += 1
        if self._p is not None:
            self._p.update(self._task, advance=len(rows), ok=self.ok, failed=self.failed,
                           mean=f"{self.time / max(self.count, 1):.3f}")

    def close(self):
        if self._p is not None:
            self._p.stop()


@contextlib.contextmanager
def _sigterm_as_interrupt():
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


# ------------------------------------------------------------------------------------------ main API
def _connect(scheduler):
    try:
        from distributed import Client
    except ImportError:
        raise ValueError("--backend dask needs dask[distributed] (pip install 'ocfactory[dask]')") from None
    if scheduler is None:
        raise ValueError("--backend dask needs --scheduler tcp://HOST:PORT (address of a running scheduler)")
    if not isinstance(scheduler, str):
        return scheduler, False  # a Client
    _probe(scheduler)
    try:
        return Client(scheduler, timeout="10s", set_as_default=False), True
    except (OSError, TimeoutError, ValueError) as e:
        raise ValueError(f"cannot connect to dask scheduler {scheduler}: {str(e).splitlines()[0] if str(e) else e}") \
            from None


def _probe(address: str, timeout: float = 5.0):
    """Fail fast (ValueError) if nothing listens at a tcp:// scheduler address."""
    import socket
    from urllib.parse import urlsplit

    if "://" not in address:
        address = "tcp://" + address
    u = urlsplit(address)
    if u.scheme not in ("tcp", "tls"):
        return  # other transports (ucx, inproc): let distributed decide
    try:
        host, port = u.hostname, u.port
    except ValueError:
        host, port = None, None
    if not host or not port:
        raise ValueError(f"bad dask scheduler address {address!r} (expected tcp://HOST:PORT)")
    try:
        socket.create_connection((host, port), timeout=timeout).close()
    except OSError as e:
        raise ValueError(f"cannot connect to dask scheduler {address}: {e.strerror or e}") from None


def _find_request(f, x0s: np.ndarray, t0s: np.ndarray):
    """Match a requested list against the file's requests -> ("same"|"extend", position, start,
    stored x0s, stored t0s) or None."""
    reqs = json.loads(ds._py(f.attrs.get("requests", "[]")))
    rx, rt = f["requested_x0"], f["requested_t0"]
    R = len(x0s)
    for pos, seg in enumerate(reqs):
        s, c = int(seg["start"]), int(seg["count"])
        common = min(c, R)
        if c == 0 or R == 0:
            continue
        # tolerant match: states recomputed by a rerun (e.g. closed-loop simulations of the
        # adaptive sampler) may differ in the last bits; the stored states are then used
        sx, st = rx[s:s + common], rt[s:s + common]
        if np.allclose(sx, x0s[:common], rtol=1e-10, atol=1e-12) and \
                np.allclose(st, t0s[:common], rtol=1e-10, atol=1e-12):
            if R <= c:
                return "same", pos, s, sx, st
            if pos == len(reqs) - 1:
                return "extend", pos, s, sx, st
    return None


def generate(problem, x0s=None, out=None, *, n: int | None = None, seed: int | None = None, t0=0.0,
             points: int = DEFAULT_POINTS, jobs: int = 1, options: SolverOptions | None = None,
             backend: str = "loky", scheduler=None, quiet: bool = False, overwrite: bool = False,
             append: bool = False, round: int = 0, origin=None, warm: "str | bool" = "fallback",
             warm_radius: float = DEFAULT_WARM_RADIUS, warm_max_iter: int = DEFAULT_WARM_MAX_ITER,
             refine: int | None = None, chunk_size: int | None = None, flush_interval: float = 1.0,
             domain: str | None = None, T: float | None = None) -> dict:
    """Solve the open-loop problems from many initial states into the HDF5 file ``out``.

    problem: a name or a Problem (``domain``/``T`` apply to a name).
    x0s: (N, n) initial states; None: sample ``n`` uniformly from the domain with ``seed``
    (default 0; recorded in the file, -1 for given states unless ``seed`` is passed).
    t0: start time, a number or (N,) array (solve on [t0, T]).  points: K samples per trajectory.
    jobs: worker processes (loky) or concurrent tasks (dask).  backend: "loky" or "dask"
    (then ``scheduler`` = "tcp://HOST:PORT" or a ``distributed.Client``).
    Resuming: if ``out`` exists with the same problem and settings and the same requested
    states, only the missing indices are solved; other settings are refused (ValueError, file
    untouched) unless ``overwrite``; other states are refused unless ``append`` (adds them as a
    new request).  round/origin: recorded per row (adaptive sampling).
    Returns a summary dict (counts of this run and of the file).
    """
    t_begin = time.perf_counter()
    if out is None:
        raise ValueError("an output file (out=...) is required")
    out = os.fspath(out)
    prob = get_problem(problem, domain=domain, T=T)
    opts = replace(options or SolverOptions()).validate()
    if int(jobs) <= 0:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    jobs = int(jobs)
    if int(points) < 2:
        raise ValueError(f"points must be >= 2, got {points}")
    if backend not in ("loky", "dask"):
        raise ValueError(f"backend must be loky or dask, got {backend!r}")
    warm = {True: "fallback", False: "off", None: "off"}.get(warm, warm) if not isinstance(warm, str) else warm
    if warm not in WARM_MODES:
        raise ValueError(f"warm must be one of {', '.join(WARM_MODES)}, got {warm!r}")
    if refine is not None:  # shorthand for options.refine
        if int(refine) < 0:
            raise ValueError(f"refine must be >= 0, got {refine}")
        opts = replace(opts, refine=int(refine))
    if chunk_size is not None and int(chunk_size) < 1:
        raise ValueError(f"chunk size must be >= 1, got {chunk_size}")
    if warm_max_iter < 1 or not warm_radius >= 0:
        raise ValueError("warm_max_iter must be >= 1 and warm_radius >= 0")
    if x0s is None:
        if n is None or int(n) <= 0:
            raise ValueError(f"n must be >= 1, got {n}")
        seed = 0 if seed is None else int(seed)
        x0s = prob.sample_x0(int(n), seed)
    else:
        x0s = _check_states(prob, x0s)
        if n is not None:
            if int(n) <= 0:
                raise ValueError(f"n must be >= 1, got {n}")
            x0s = x0s[: int(n)]
    R = len(x0s)
    try:
        t0s = np.broadcast_to(np.asarray(t0, dtype=float), (R,)).copy()
    except ValueError:
        raise ValueError(f"t0 must be a number or {R} numbers") from None
    if not np.all(np.isfinite(t0s)) or np.any(t0s >= prob.T):
        raise ValueError(f"start time t0 must be finite and < T={prob.T}")
    origins = np.full(R, -1, dtype=np.int64) if origin is None else np.asarray(origin, dtype=np.int64).reshape(-1)
    if len(origins) != R:
        raise ValueError(f"origin must have {R} entries")
    solver = solver_settings(prob, opts, warm, warm_radius, warm_max_iter)
    attrs = ds.make_attrs(prob, solver, int(points), seed)

    # ---- decide: new file, resume, extend or append (read-only checks; nothing written yet)
    mode, seg_pos, start = "new", None, 0
    if os.path.exists(out) and not overwrite:
        with ds.open_dataset(out) as f:
            bad = ds.settings_mismatch(f.attrs, attrs)
            if bad:
                raise ValueError(f"{out} was made with other settings: {'; '.join(bad)} "
                                 f"(use --overwrite to replace it, or another --out)")
            found = _find_request(f, x0s, t0s)
            nreq = len(json.loads(ds._py(f.attrs.get("requests", "[]"))))
        if found is not None:
            mode, seg_pos, start, sx, st = found
            x0s, t0s = x0s.copy(), t0s.copy()
            x0s[:len(sx)], t0s[:len(st)] = sx, st
        elif nreq == 0 or append:
            mode = "append"
        else:
            raise ValueError(f"{out} holds other initial states (another --seed, --n or --initial-states); "
                             f"use --append to add these, --overwrite to replace the file, or another --out")
    elif os.path.exists(out) and overwrite and os.path.isdir(out):
        raise ValueError(f"{out} is a directory")
    out_dir = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(out_dir):
        raise ValueError(f"output directory {out_dir} does not exist")

    client, own_client = (None, False)
    if backend == "dask":
        client, own_client = _connect(scheduler)

    info = {"seed": -1 if seed is None else int(seed), "round": int(round), "created": ds._created()}
    try:
        if mode == "new":
            writer = ds.TrajectoryWriter(out, attrs=attrs, K=int(points), n=prob.n, m=prob.m,
                                         min_interval=flush_interval)
        else:
            writer = ds.TrajectoryWriter(out, min_interval=flush_interval)
    except BaseException:
        if own_client:
            client.close()
        raise
    done_before = 0
    try:
        if mode in ("new", "append"):
            start = writer.add_request(x0s, t0s, info)
            if mode == "append" and int(writer.attrs.get("seed", -1)) != info["seed"]:
                writer.set_attr("seed", -1)  # several seeds: see the "requests" attribute
        elif mode == "extend":
            with ds.open_dataset(out) as f:
                c = int(json.loads(ds._py(f.attrs["requests"]))[seg_pos]["count"])
            writer.extend_request(seg_pos, x0s[c:], t0s[c:], ds.states_hash(x0s, t0s))
        writer.flush()
        have = writer.indices
        todo = [i for i in range(R) if (start + i) not in have]
        done_before = R - len(todo)
        result = {"out": out, "requested": R, "already_done": done_before, "solved": 0, "ok": 0, "failed": 0}
        if todo:
            lb, sc = _scale(prob)
            z = (x0s[todo] - lb) / sc
            order = np.asarray(todo)[chain_order(z)]
            chunks = _chunks(order, jobs, chunk_size)
            spec = {"problem": ds.canonical_json(prob.describe()), "options": asdict(opts),
                    "points": int(points), "warm": warm, "warm_radius": float(warm_radius),
                    "warm_max_iter": int(warm_max_iter)}
            tasks = [[(int(start + i), x0s[i], float(t0s[i])) for i in ch] for ch in chunks]
            prog = _Progress(len(todo), done_before, quiet, f"{prob.name} -> {os.path.basename(out)}")
            t_solve = time.perf_counter()
            try:
                with _sigterm_as_interrupt():
                    for rows in _run(spec, tasks, jobs, backend, client):
                        writer.add_rows(_to_columns(rows, writer, int(round), origins, start))
                        prog.update(rows)
                        for r in rows:
                            result["solved"] += 1
                            result["ok" if r["status"] == "ok" else "failed"] += 1
                        writer.maybe_flush()
            finally:
                prog.close()
            result["wall_time"] = time.perf_counter() - t_solve
        writer.close()
    except BaseException:
        with contextlib.suppress(Exception):
            writer.close()
        raise
    finally:
        if own_client:
            with contextlib.suppress(Exception):
                client.close()
    summary = ds.summarize(out)
    result.update(file_rows=summary["rows"], file_ok=summary["ok"], file_failed=summary["failed"],
                  total_time=time.perf_counter() - t_begin)
    if not quiet:
        wt = result.get("wall_time", 0.0)
        rate = f", {60.0 * result['solved'] / wt:.1f} trajectories/min" if wt > 0 else ""
        print(f"{out}: {summary['rows']} rows (ok {summary['ok']}, failed {summary['failed']}); this run solved "
              f"{result['solved']} (ok {result['ok']}, failed {result['failed']}, {done_before} already done) "
              f"in {wt:.1f} s{rate}", flush=True)
    return result


def _chunks(order: np.ndarray, jobs: int, chunk_size: int | None) -> list:
    """Consecutive pieces of the chain.  Default: guided self-scheduling, each chunk about
    remaining / (4 jobs) states, at most 16: large chunks first (neighbours for warm starts,
    little overhead), single states at the end (no worker idles while another finishes a long
    chunk)."""
    out, pos, L = [], 0, len(order)
    while pos < L:
        c = int(chunk_size) if chunk_size else max(1, min(16, math.ceil((L - pos) / (4 * jobs))))
        out.append(order[pos:pos + c])
        pos += c
    return out


def _to_columns(rows: list[dict], writer, round_: int, origins: np.ndarray, start: int) -> dict:
    codes = json.loads(writer.attrs["status_codes"])
    by_reason = {r: int(c) for c, r in codes.items()}
    status = []
    for r in rows:
        reason = r["status"]
        if reason not in by_reason:
            c = max(int(k) for k in codes) + 1
            if c > 127:
                c = 3
            else:
                codes[str(c)] = reason
                by_reason[reason] = c
                writer.set_attr("status_codes", ds.canonical_json(codes))
        status.append(by_reason[reason])
    cols = {"status": np.array(status, dtype=np.int8)}
    for k in ("index", "x0", "t0", "t", "J", "x", "u", "lam", "V", "solve_time", "iterations", "defect",
              "intervals", "method"):
        vals = [r[k] for r in rows if k in r]
        if len(vals) == len(rows):
            cols[k] = np.array(vals)
        else:  # failed rows lack trajectories: fill
            fill = ds.ROW_FIELDS[k][2]
            shape = ds.ROW_FIELDS[k][1](writer.K, writer.n, writer.m)
            cols[k] = np.array([np.asarray(r[k]) if k in r else np.full(shape, fill) for r in rows])
    cols["round"] = np.full(len(rows), round_, dtype=np.int32)
    cols["origin"] = np.array([origins[int(r["index"]) - start] for r in rows], dtype=np.int64)
    return cols


def _run(spec, tasks, jobs, backend, client):
    """Yield each chunk's rows as it completes."""
    if backend == "loky" and jobs == 1:
        for t in tasks:
            yield solve_chunk(spec, t)
        return
    from joblib import Parallel, delayed, parallel_config

    if backend == "loky":
        cfg = parallel_config(backend="loky", n_jobs=jobs, inner_max_num_threads=1)
    else:
        cfg = parallel_config(backend="dask", n_jobs=jobs, wait_for_workers_timeout=60, client=client)
    with cfg:
        par = Parallel(return_as="generator_unordered", pre_dispatch="2*n_jobs")
        yield from par(delayed(solve_chunk)(spec, t) for t in tasks)

