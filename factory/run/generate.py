"""Solve many open-loop problems in parallel into one resumable HDF5 file.

``generate(problem, x0s, out=...)`` (and ``ocfactory generate``) is three steps:

* **plan**: validate every option (:mod:`factory.solver.options`) and the states, check the output
  path and decide new file / resume / extend / append, all before anything is written; order
  the pending states along a greedy nearest-neighbour chain (in the domain box scaled to
  [0, 1]) and cut the chain into chunks whose sizes depend only on the number of pending
  states (never on the worker count, so results are the same at any ``jobs``);
* **run**: each chunk goes to a worker (in this process for one local job, else joblib
  ``loky`` processes with one BLAS thread each, or a dask.distributed cluster); a worker
  builds the collocation NLP once (the transcription cache of :mod:`factory.solver.collocation`)
  and solves its chunk in chain order with :func:`factory.solve`, passing the nearest solved
  state of the chunk (within ``warm_radius``), shifted, as a guess (``warm`` mode: "fallback"
  after a failed direct solve, "first" before it, "best" both, "off"), or in mode "guarded" its
  primal-dual solution as a warm start checked against another local minimum
  (:func:`factory.solver.collocation.solve_guarded`, checkpoints, back-fill).  Only the small
  problem description and the settings travel to workers, never solver objects;
* **write**: the main process is the only writer: rows are buffered and committed in atomic
  snapshots (see :mod:`factory.storage.dataset`), so a run killed at any moment leaves a readable file
  and the same call resumes it, solving only the missing indices.  SIGINT / SIGTERM stop the
  run within a second (also inside an IPOPT solve), the committed rows are kept.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from typing import Iterator

import numpy as np

from factory.storage import dataset as ds
from factory.common import interrupt
from factory.solver.collocation import Solution, solve, solve_guarded, solve_guessed
from factory.run.failures import failure_region, reasons_text, too_many_failures
from factory.solver.convergence import Resolution, resolve_intervals
from factory.common.files import check_output
from factory.solver.options import (CHUNK_DIVISOR, DEFAULT_GUESS_GUARD, DEFAULT_WARM_CHECKPOINT, DEFAULT_WARM_GUARD, MAX_CHUNK,
                      GenerateOptions, SolverOptions)
from factory.problems import Problem, from_description, get_problem, require_rebuildable
from factory.common.progress import Progress, verbosity
from factory.solver import messages
from factory.solver.gains import feedback_gains

__all__ = ["generate", "GenerateOptions", "ChunkSpec", "ClusterLost", "chain_order", "chunks", "domain_scale",
           "plan", "solve_chunk"]

_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "BLIS_NUM_THREADS",
                "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")


class ClusterLost(RuntimeError):
    """A dask run whose cluster has had no worker for ``dask_timeout`` seconds."""


# ------------------------------------------------------------------------------------------ worker
def limit_threads():
    """One BLAS / OpenMP thread per worker process (set before the numeric libraries start threads)."""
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


def domain_scale(problem: Problem) -> tuple[np.ndarray, np.ndarray]:
    """(lb, width) of the domain box, (n,) each: z = (x - lb) / width maps it to [0, 1]^n
    (a zero width counts as 1)."""
    lb, ub = np.asarray(problem.x0_lb, float), np.asarray(problem.x0_ub, float)
    width = ub - lb
    return lb, np.where(width > 1e-12, width, 1.0)


def _method_code(method: str) -> int:
    if method.endswith("+converged"):  # the cost's convergence check moved it to a finer mesh
        return 9
    if method.endswith("+refined"):  # factory.solve's own refinement (SolverOptions.refine)
        return 5
    if method.startswith("restart"):
        return 4
    for c, name in ds.METHOD_CODES.items():
        if name == method:
            return c
    return -1


@dataclass(frozen=True)
class ChunkSpec:
    """What a worker needs (JSON-able, small): the problem description, the solver options,
    K, the warm-start settings and whether to compute feedback gains."""

    problem: str
    options: dict
    points: int
    warm: str
    warm_radius: float
    warm_max_iter: int
    gains: bool = False
    warm_guard: float = DEFAULT_WARM_GUARD
    warm_checkpoint: int = DEFAULT_WARM_CHECKPOINT
    guess_guard: float = DEFAULT_GUESS_GUARD


def _row(idx: int, x0: np.ndarray, t0: float, K: int, prob: Problem, sol: Solution) -> dict:
    row = {"index": int(idx), "x0": x0, "t0": float(t0), "t": np.linspace(float(t0), prob.T, K),
           "status": ds.status_reason(sol.status), "iterations": sol.iterations, "defect": sol.defect,
           "intervals": sol.intervals, "method": _method_code(sol.method)}
    if sol.success:
        res = sol.resample(K)
        row.update(J=sol.J, t=res["t"], x=res["x"], u=res["u"], lam=res["lam"], V=res["V"],
                   mesh=float(t0) + (prob.T - float(t0)) * sol.transcription.frac_bound)
        if prob.n_g:  # the check's largest value, and the stored samples' own
            with np.errstate(all="ignore"):
                row["g_max"] = max(float(sol.violation), float(np.max(prob.g(res["x"], res["u"]))))
    return row


def _add_gain(row: dict, prob: Problem, sol: Solution) -> None:
    """The feedback gains at the row's sample times (from the solution's node grid; NaN if the
    Riccati integration fails, the row stays ok)."""

    try:
        row["gain"] = feedback_gains(prob, sol.t, sol.x, sol.u, sol.lam, prob.T, at=row["t"])
    except (RuntimeError, ValueError):
        row["gain"] = np.full((len(row["t"]), prob.m, prob.n), np.nan)


def solve_chunk(spec: ChunkSpec, tasks: list) -> list[dict]:
    """Worker: solve ``tasks`` = [(index, x0, t0) or (index, x0, t0, guess), ...] in order;
    return one row dict per task.

    A task with a guess (t, x, u, J) is solved from it (:func:`factory.solver.collocation.solve_guessed`,
    ``spec.guess_guard``) and not from a neighbour.
    Each state gets the nearest solved state of this chunk (within ``warm_radius``, scaled
    domain) as a shifted guess, or in mode "guarded" as a primal-dual warm start with a guard
    (:func:`factory.solver.collocation.solve_guarded`; every ``warm_checkpoint``-th state also solved
    cold; a checkpoint whose cold solve is lower by more than 1e-6 relative re-solves cold the
    states warm-accepted since the previous checkpoint, the better kept).  Only the chunk's own
    states are used, so the rows do not depend on the worker count.  Failed solves give rows
    with NaN trajectories and their status."""
    limit_threads()
    chunk = _Chunk(spec)
    for pos, task in enumerate(tasks):
        chunk.solve_task(pos, task)
    if chunk.rows:
        chunk.rows[-1]["messages"] = messages.take()  # the chunk's solver noise, counted
    return chunk.rows


class _Chunk:
    """The rows of one chunk and the solved states its later states start from."""

    #: solved states kept as warm-start candidates (the most recent)
    NEIGHBOURS = 32

    def __init__(self, spec: ChunkSpec):
        self.spec = spec
        self.prob = _problem_from(spec.problem)
        self.opts = SolverOptions(**spec.options)
        self.K = int(spec.points)
        self.lb, self.sc = domain_scale(self.prob)
        self.solved: list[tuple[np.ndarray, Solution]] = []  # (scaled state (n,), its solution)
        self.rows: list[dict] = []
        self.accepted: list[tuple[int, int]] = []  # guarded: (row position, solved position) warm-accepted since a checkpoint

    def solve_task(self, pos: int, task) -> None:
        """Solve the chunk's ``pos``-th task and append its row (a failure is recorded, never raised)."""
        idx, x0, t0 = task[:3]
        guess = task[3] if len(task) > 3 else None
        tstart = time.perf_counter()
        x0 = np.asarray(x0, float)
        z = (x0 - self.lb) / self.sc
        near = self._nearest(z)
        try:
            sol = self._solve(pos, x0, float(t0), guess, near)
            row = _row(idx, x0, t0, self.K, self.prob, sol)
            if sol.success and self.spec.gains:
                _add_gain(row, self.prob, sol)
            if sol.success:
                self._remember(z, sol, guess)
        except Exception as e:  # noqa: BLE001 - a row is never lost: record the failure
            row = {"index": int(idx), "x0": x0, "t0": float(t0), "t": np.linspace(float(t0), self.prob.T, self.K),
                   "status": "error", "error": f"{type(e).__name__}: {e}"}
        row["solve_time"] = time.perf_counter() - tstart
        self.rows.append(row)

    def _nearest(self, z: np.ndarray) -> Solution | None:
        """The solution of the nearest solved state within ``warm_radius`` (None: none, or warm off)."""
        if self.spec.warm == "off" or not self.solved:
            return None
        d = [float(np.linalg.norm(z - zz)) for zz, _ in self.solved]
        j = int(np.argmin(d))
        return self.solved[j][1] if d[j] <= self.spec.warm_radius else None

    def _solve(self, pos: int, x0: np.ndarray, t0: float, guess, near: Solution | None) -> Solution:
        spec, prob, opts = self.spec, self.prob, self.opts
        if guess is not None:
            return solve_guessed(prob, x0, guess, t0=t0, options=opts, max_iter=spec.warm_max_iter,
                                 guard=float(spec.guess_guard))
        if spec.warm == "guarded":
            check = pos % int(spec.warm_checkpoint) == 0
            sol = solve_guarded(prob, x0, near, t0=t0, options=opts, warm_max_iter=spec.warm_max_iter,
                                guard=float(spec.warm_guard), check=check)
            if not np.isnan(sol.rival_J):  # warm and cold compared
                if _cold_won(sol):
                    _backfill(prob, opts, self.K, self.rows, self.solved, self.accepted, spec.gains)
                self.accepted = []
            return sol
        guesses = [] if near is None else [near.shifted(x0, spec.warm_max_iter)]
        return solve(prob, x0, t0=t0, options=opts, guesses=guesses,
                     guess_mode="fallback" if spec.warm == "off" else spec.warm)

    def _remember(self, z: np.ndarray, sol: Solution, guess) -> None:
        """Keep a solved state as a warm-start candidate (and, guarded, a warm-accepted one for back-fill)."""
        self.solved.append((z, sol))
        if self.spec.warm == "guarded" and guess is None and sol.method.startswith("warm"):
            self.accepted.append((len(self.rows), len(self.solved) - 1))
        if len(self.solved) > self.NEIGHBOURS:
            self.solved.pop(0)
            self.accepted = [(r, q - 1) for r, q in self.accepted if q > 0]


def _cold_won(sol: Solution) -> bool:
    """A guarded solve whose cold solve beat the warm one by more than 1e-6 relative (the chain
    of warm starts may have run into another local minimum)."""
    return sol.success and not sol.method.startswith("warm") and bool(sol.rival_J > sol.J + 1e-6 * abs(sol.J))


def _backfill(prob: Problem, opts: SolverOptions, K: int, rows: list, solved: list, accepted: list,
              gains: bool = False) -> None:
    """Re-solve cold the warm-accepted states since the previous checkpoint; keep the better
    (rows[r] and solved[q] for (r, q) in ``accepted`` are replaced in place)."""
    for rpos, spos in accepted:
        z, old = solved[spos]
        tstart = time.perf_counter()
        cold = solve(prob, old.x0, t0=float(old.t0), options=opts)
        if cold.success and cold.J < old.J - 1e-9 * abs(old.J):
            cold.iterations += old.iterations
            cold.attempts = tuple(old.attempts) + tuple(cold.attempts)
            solved[spos] = (z, cold)
            spent = rows[rpos]["solve_time"] + time.perf_counter() - tstart
            rows[rpos] = _row(rows[rpos]["index"], old.x0, old.t0, K, prob, cold)
            if gains:
                _add_gain(rows[rpos], prob, cold)
            rows[rpos]["solve_time"] = spent
        else:
            rows[rpos]["iterations"] += cold.iterations
            rows[rpos]["solve_time"] += time.perf_counter() - tstart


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


# ------------------------------------------------------------------------------------------ main API
def shutdown_workers() -> None:
    """End joblib's reusable worker pool, so that its workers' CPU time is accounted to this
    process (RUSAGE_CHILDREN: a child's time counts once it has ended and been waited for)."""
    try:
        from joblib.externals.loky import get_reusable_executor

        get_reusable_executor().shutdown(wait=True)
    except Exception:  # noqa: BLE001 - accounting only
        pass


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


def solver_settings(prob: Problem, opts: SolverOptions, gen: GenerateOptions) -> dict:
    """Every setting that determines the solutions (the ``solver`` attribute)."""
    s = asdict(opts)
    s.update(intervals=opts.intervals(prob), warm_start=str(gen.warm), warm_radius=float(gen.warm_radius),
             warm_max_iter=int(gen.warm_max_iter), gains=bool(gen.gains))
    if gen.warm == "guarded":  # recorded only where used: files of the other modes keep their settings
        s.update(warm_guard=float(gen.warm_guard), warm_checkpoint=int(gen.warm_checkpoint))
    return s


# ------------------------------------------------------------------------------------------ plan
@dataclass
class Plan:
    """A validated request: the problem, the requested states and start times (R,), the
    origins, the file's attributes, and how the file is used ("new", "same", "extend",
    "append"; request position ``seg_pos`` and first index ``start``)."""

    prob: Problem
    out: str
    x0s: np.ndarray
    t0s: np.ndarray
    origins: np.ndarray
    attrs: dict
    info: dict
    mode: str = "new"
    seg_pos: int | None = None
    start: int = 0


def _states(prob: Problem, x0s, n, seed, t0, origin) -> tuple[np.ndarray, np.ndarray, np.ndarray, int | None]:
    """(x0s (R, n), t0s (R,), origins (R,), seed) of a request; ValueError if malformed."""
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
    if not np.all((t0s >= 0) & (t0s < prob.T)):
        raise ValueError(f"start time t0 must be in [0, T={prob.T:g})")
    origins = np.full(R, -1, dtype=np.int64) if origin is None else np.asarray(origin, dtype=np.int64).reshape(-1)
    if len(origins) != R:
        raise ValueError(f"origin must have {R} entries")
    return x0s, t0s, origins, seed


def plan(prob: Problem, out: str, x0s, n, seed, t0, origin, round_: int, opts: SolverOptions,
         gen: GenerateOptions) -> Plan:
    """Validate a request and decide how the file is used (read-only: nothing is written)."""
    x0s, t0s, origins, seed = _states(prob, x0s, n, seed, t0, origin)
    attrs = ds.make_attrs(prob, solver_settings(prob, opts, gen), int(gen.points), seed)
    info = {"seed": -1 if seed is None else int(seed), "round": int(round_), "created": ds._created()}
    p = Plan(prob, out, x0s, t0s, origins, attrs, info)
    if os.path.exists(out) and not gen.overwrite:
        with ds.open_dataset(out) as f:
            bad = ds.settings_mismatch(f.attrs, attrs)
            if bad:
                raise ValueError(f"{out} was made with other settings: {'; '.join(bad)} "
                                 f"(use --overwrite to replace it, or another --out)")
            found = _find_request(f, x0s, t0s)
            nreq = len(json.loads(ds._py(f.attrs.get("requests", "[]"))))
        if found is not None:
            p.mode, p.seg_pos, p.start, sx, st = found
            p.x0s, p.t0s = x0s.copy(), t0s.copy()
            p.x0s[:len(sx)], p.t0s[:len(st)] = sx, st  # the stored states (equal to 1e-10)
        elif nreq == 0 or gen.append:
            p.mode = "append"
        else:
            raise ValueError(f"{out} holds other initial states (another --seed, --n or --initial-states); "
                             f"use --append to add these, --overwrite to replace the file, or another --out")
    return p


def chunks(order: np.ndarray, chunk_size: int | None = None) -> list[np.ndarray]:
    """Consecutive pieces of the chain.  Default: guided self-scheduling, each chunk about
    remaining / CHUNK_DIVISOR states, at most MAX_CHUNK: large chunks first (neighbours for warm
    starts, little overhead), single states at the end (no worker idles while another finishes
    a long chunk).  Independent of the worker count, so the same states make the same chunks."""
    out, pos, L = [], 0, len(order)
    while pos < L:
        c = int(chunk_size) if chunk_size else max(1, min(MAX_CHUNK, math.ceil((L - pos) / CHUNK_DIVISOR)))
        out.append(order[pos:pos + c])
        pos += c
    return out


def _tasks(p: Plan, todo: list[int], chunk_size: int | None, guesses: dict | None = None) -> list[list]:
    """The pending states in chain order, cut into chunks of (index, x0, t0) tasks, with the
    state's guess appended where ``guesses`` (request position -> guess) has one."""
    lb, sc = domain_scale(p.prob)
    order = np.asarray(todo)[chain_order((p.x0s[todo] - lb) / sc)]
    g = guesses or {}
    return [[(int(p.start + i), p.x0s[i], float(p.t0s[i])) + ((g[int(i)],) if int(i) in g else ()) for i in ch]
            for ch in chunks(order, chunk_size)]


def _guesses(p: Plan, todo: list[int], opts: SolverOptions, source, quiet: bool) -> dict:
    """request position -> (t (K,), x (K, n), u (K, m), J) from ``source`` for the pending states
    (those it gives no finite trajectory for are solved as without guesses); ValueError (one
    line) on a malformed answer."""
    tic = time.perf_counter()
    got = source(p.prob, opts, p.x0s[todo], p.t0s[todo])
    if len(got) != len(todo):
        raise ValueError(f"the guess source returned {len(got)} guesses for {len(todo)} states")
    n, m = p.prob.n, p.prob.m
    out = {}
    form = f"a guess must be None or (t (K,), x (K, {n}), u (K, {m}), J) with t increasing over [t0, T]"
    for i, g in zip(todo, got):
        if g is None:
            continue
        try:
            t, x, u, J = (np.asarray(g[0], float), np.asarray(g[1], float), np.asarray(g[2], float), float(g[3]))
        except (TypeError, ValueError, IndexError):
            raise ValueError(f"{form}; got {type(g).__name__}") from None
        K = len(t) if t.ndim == 1 else 0
        if K < 2 or x.shape != (K, n) or u.shape != (K, m):
            raise ValueError(f"{form}; got shapes {t.shape}, {x.shape}, {u.shape}")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u)) and np.all(np.isfinite(t))):
            continue  # no usable trajectory (e.g. a loop that blew up): solved as without a guess
        if np.any(np.diff(t) <= 0) or t[0] > p.t0s[i] + 1e-9 or t[-1] < p.prob.T - 1e-9:
            raise ValueError(f"{form}; got times {t[0]:g} .. {t[-1]:g} for t0 = {p.t0s[i]:g}, T = {p.prob.T:g}")
        out[int(i)] = (t, x, u, J)
    if not quiet and verbosity() > 0:
        print(f"guesses from {_label(source)}: {len(out)} of {len(todo)} states "
              f"in {time.perf_counter() - tic:.1f} s", flush=True)
    return out


def _label(source) -> str:
    return str(getattr(source, "label", "guess source"))


def _open_writer(p: Plan, gen: GenerateOptions, opts: SolverOptions) -> ds.TrajectoryWriter:
    if p.mode == "new":
        w = ds.TrajectoryWriter(p.out, attrs=p.attrs, K=int(gen.points), n=p.prob.n, m=p.prob.m,
                                min_interval=gen.flush_interval,
                                optional=(("gain",) if gen.gains else ()) + ("mesh",) + (("g_max",) if p.prob.n_g else ()),
                                mesh_width=ds.mesh_width(opts.intervals(p.prob)))
    else:
        w = ds.TrajectoryWriter(p.out, min_interval=gen.flush_interval)
    try:
        if p.mode != "new" and w.attrs.get("method_codes") != ds.method_codes_json(w.attrs):
            w.set_attr("method_codes", ds.method_codes_json(w.attrs))  # a file of an earlier version
        if p.mode in ("new", "append"):
            p.start = w.add_request(p.x0s, p.t0s, p.info)
            if p.mode == "append" and int(w.attrs.get("seed", -1)) != p.info["seed"]:
                w.set_attr("seed", -1)  # several seeds: see the "requests" attribute
        elif p.mode == "extend":
            c = int(w.requests[p.seg_pos]["count"])
            w.extend_request(p.seg_pos, p.x0s[c:], p.t0s[c:], ds.states_hash(p.x0s, p.t0s))
        w.flush()
    except BaseException:
        w.abort()
        raise
    return w


# ------------------------------------------------------------------------------------------ main API
_SAID: set[str] = set()  # the resolution notes said in this process


def recorded_N(path: str) -> tuple[bool, int | None]:
    """(whether ``path`` is a trajectory file that records its solver settings, the N it records:
    None for the problem's own step or a file made before N was resolved)."""
    if not os.path.isfile(path):
        return False, None
    try:
        with ds.open_dataset(path) as f:
            solver = ds.read_attrs(f).get("solver")
    except (OSError, ValueError, KeyError):
        return False, None
    if not isinstance(solver, dict):
        return False, None
    return True, solver.get("N")


def _kept_N(prob: Problem, opts: SolverOptions, gen: GenerateOptions,
            out: str) -> tuple[SolverOptions, Resolution | None]:
    """``opts`` and a resolution when N needs no resolving: the check is off or N given, or
    ``out`` exists (resumed or extended) and keeps the N it records, so that a file made before
    the resolution, or at another N, resumes as it was made, or every row's cost is checked on
    finer meshes (``SolverOptions.converge``); (opts, None) when it needs resolving."""
    if not gen.check_convergence or opts.N is not None:
        return opts, Resolution(None, (), True, "")
    exists, N = recorded_N(out) if not gen.overwrite else (False, None)
    if exists:
        return replace(opts, N=N), Resolution(N, (), True, "")
    if opts.checks_convergence(prob):  # each row's mesh is refined where its J needs it: a uniformly
        return opts, Resolution(None, (), True, "")  # finer start would add intervals everywhere
    return opts, None


def _resolved(prob: Problem, opts: SolverOptions, gen: GenerateOptions) -> tuple[SolverOptions, Resolution]:
    """``opts`` with the N of :func:`factory.solver.convergence.resolve_intervals` where it
    changed N, and the resolution; its note said once per process on stderr (a warning, not a
    summary: also when ``gen.quiet``; not with the command line's -q)."""
    res = resolve_intervals(prob, opts)
    if res.note and res.note not in _SAID and verbosity() != 0:
        _SAID.add(res.note)
        print(res.note, file=sys.stderr, flush=True)
    return (opts if res.N is None else replace(opts, N=res.N)), res


def _resolved_plan(prob: Problem, out: str, request: tuple, opts: SolverOptions, gen: GenerateOptions):
    """The plan of ``request`` = (x0s, n, seed, t0, origin, round) at the N the run solves at
    (:func:`_kept_N`, else :func:`_resolved`: a bad request is refused before the resolution's
    solves); returns (plan, options, resolution)."""
    opts, resolution = _kept_N(prob, opts, gen, out)
    p = plan(prob, out, *request, opts, gen)
    if resolution is None:
        opts, resolution = _resolved(prob, opts, gen)
        if opts.N is not None:
            p = plan(prob, out, *request, opts, gen)
    return p, opts, resolution


def _problem_for(problem, domain: str | None, T: float | None, gen: GenerateOptions) -> Problem:
    """The checked problem; ValueError when other processes solve (jobs > 1, dask) and cannot rebuild it,
    or when gains are asked of a problem with path constraints."""
    prob = get_problem(problem, domain=domain, T=T)
    if gen.backend == "dask" or gen.jobs > 1:
        require_rebuildable(prob, "the workers")
    if gen.gains and prob.n_g:
        raise ValueError(f"--gains: {prob.label()} has path constraints, and the neighbouring-optimal gains "
                         "(a Riccati equation along the trajectory) do not know where they are active")
    return prob


def generate(problem, x0s=None, out=None, *, n: int | None = None, seed: int | None = None, t0=0.0,
             options: SolverOptions | None = None, settings: GenerateOptions | None = None, round: int = 0,
             origin=None, domain: str | None = None, T: float | None = None, guesses=None, **kw) -> dict:
    """Solve the open-loop problems from many initial states into the HDF5 file ``out``.

    problem: a name or a Problem (``domain``/``T`` apply to a name).
    x0s: (N, n) initial states; None: sample ``n`` uniformly from the domain with ``seed``
    (default 0; recorded in the file, -1 for given states unless ``seed`` is passed).
    t0: start time, a number or (N,) array (solve on [t0, T]).
    options: the solver's settings.  settings: the run's (:class:`GenerateOptions`: points,
    jobs, backend, scheduler, warm, chunk_size, quiet, overwrite, append, ...); keyword
    arguments override its fields (``jobs=2, quiet=True``).
    Resuming: if ``out`` exists with the same problem and settings and the same requested
    states, only the missing indices are solved; other settings are refused (ValueError, file
    untouched) unless ``overwrite``; other states are refused unless ``append`` (adds them as a
    new request).  round/origin: recorded per row (adaptive sampling).
    guesses: None, or a guess source: a callable ``(problem, options, x0s (B, n), t0s (B,)) ->``
    B entries, each None or (t (K,), x (K, n), u (K, m), J) (a trajectory on [t0, T], e.g. a
    policy's closed loop, with its cost; :func:`factory.solver.collocation.node_times` are the times
    where it is used exactly), called in this process for the pending states only, before the
    file is written (a source that fails leaves the file as it was); each state
    with a guess is solved from it with ``settings.guess_guard`` (:func:`factory.solver.collocation.
    solve_guessed`).  A new request (not a resumed or extended one) records its ``label``
    attribute, if any, and the guard.
    Returns a summary dict (counts of this run and of the file, ``failed_by_reason`` of the file,
    ``solver_messages``: the solver noise captured (:mod:`factory.solver.messages`);
    ``failures``: the one-line error when more of the file's or of this run's rows failed than
    ``allow_failures`` allows, or none is ok, else None; ``unconverged``: the warning when J is not
    converged in N even at the largest N tried, else None).  SIGINT / SIGTERM raise
    :class:`factory.common.interrupt.Interrupted` after committing the rows received.
    """
    t_begin = time.perf_counter()
    unknown = set(kw) - {f for f in GenerateOptions.__dataclass_fields__}
    if unknown:
        raise ValueError(f"unknown generate option(s): {', '.join(sorted(unknown))}")
    gen = replace(settings or GenerateOptions(), **kw).validate()
    opts = replace(options or SolverOptions()).validate()
    if out is None:
        raise ValueError("an output file (out=...) is required")
    out = check_output(out, "output file")
    prob = _problem_for(problem, domain, T, gen)
    messages.take()  # solver noise from before this run is not this run's
    p, opts, resolution = _resolved_plan(prob, out, (x0s, n, seed, t0, origin, round), opts, gen)
    if guesses is not None:
        if not callable(guesses):
            raise ValueError("guesses must be a callable guess source (see generate's docstring)")
        p.info["guesses"] = {"source": _label(guesses), "guard": float(gen.guess_guard)}
    client, own_client = _connect(gen.scheduler) if gen.backend == "dask" else (None, False)
    try:
        result = _run_and_write(p, opts, gen, client, guesses)
    finally:
        if own_client:
            with contextlib.suppress(Exception):
                client.close()
    result["total_time"] = time.perf_counter() - t_begin
    # rows checked one by one on finer meshes are converged whatever the initial N was
    result["unconverged"] = None if resolution.converged or opts.checks_convergence(prob) else resolution.note
    _report(prob, out, result, gen)
    return result


def _report(prob: Problem, out: str, result: dict, gen: GenerateOptions) -> None:
    """Add the file's counts to ``result`` (``file_rows``, ``file_ok``, ``file_failed``,
    ``failed_by_reason``, ``failures``: the one-line error when more rows failed than
    ``gen.allow_failures`` allows, else None) and print the run's summary (unless quiet): the
    counts, the failures by reason and where they concentrate, the convergence warning again
    (``result["unconverged"]``)."""
    summary = ds.summarize(out)
    result.update(file_rows=summary["rows"], file_ok=summary["ok"], file_failed=summary["failed"],
                  failed_by_reason=summary["failed_by_reason"])
    region = ""
    if summary["failed"]:
        d = ds.read_dataset(out, fields=["x0", "status"])
        region = failure_region(d["x0"], d["status"] != 0, getattr(prob, "state_names", ()))
    allowed = float(gen.allow_failures)
    result["failures"] = (
        too_many_failures(out, summary["rows"], summary["failed"], summary["failed_by_reason"], allowed, region)
        or too_many_failures(f"{out} (this run)", result["solved"], result["failed"], summary["failed_by_reason"],
                             allowed, region)
        or (f"{out}: none of its {summary['rows']} rows is ok" if summary["rows"] and not summary["ok"] else None))
    if gen.quiet or verbosity() == 0:
        return
    wt = result["wall_time"]
    rate = f", {60.0 * result['solved'] / wt:.1f} trajectories/min" if wt > 0 else ""
    why = f": {reasons_text(summary['failed_by_reason'])}; {region}" if summary["failed"] else ""
    print(f"{out}: {summary['rows']} rows (ok {summary['ok']}, failed {summary['failed']}{why}); this run solved "
          f"{result['solved']} (ok {result['ok']}, failed {result['failed']}, {result['already_done']} already "
          f"done) in {wt:.1f} s{rate}", flush=True)
    if result.get("solver_messages"):
        print(messages.summary(result["solver_messages"]), file=sys.stderr, flush=True)
    if result.get("unconverged"):  # said before the solves too, and maybe lost in their output
        print(result["unconverged"], file=sys.stderr, flush=True)


def _run_and_write(p: Plan, opts: SolverOptions, gen: GenerateOptions, client, source=None) -> dict:
    """Open the writer, solve the pending states, commit their rows; the writer is closed
    (pending rows committed) whatever happens."""
    guesses = None
    if source is not None:  # asked before the file is touched: a failing source leaves nothing behind
        done = set() if p.mode in ("new", "append") else \
            {int(i) for i in ds.read_dataset(p.out, fields=["index"])["index"]}
        pending = [i for i in range(len(p.x0s)) if p.mode in ("new", "append") or (p.start + i) not in done]
        guesses = _guesses(p, pending, opts, source, gen.quiet) if pending else {}
    writer = _open_writer(p, gen, opts)
    try:
        with interrupt.handled():
            have = writer.indices
            todo = [i for i in range(len(p.x0s)) if (p.start + i) not in have]
            result = {"out": p.out, "requested": len(p.x0s), "already_done": len(p.x0s) - len(todo), "solved": 0,
                      "ok": 0, "failed": 0, "wall_time": 0.0, "solver_messages": {}}
            if todo:
                spec = ChunkSpec(ds.canonical_json(p.prob.describe()), asdict(opts), int(gen.points), gen.warm,
                                 float(gen.warm_radius), int(gen.warm_max_iter), bool(gen.gains),
                                 float(gen.warm_guard), int(gen.warm_checkpoint), float(gen.guess_guard))
                t_solve = time.perf_counter()
                # closing(): on an error or an interrupt the pool / the cluster's futures are
                # released now, not when the generator is garbage-collected
                with contextlib.closing(_run(spec, _tasks(p, todo, gen.chunk_size, guesses), gen, client)) as rows:
                    _write(p, writer, rows, result, Progress(f"{p.prob.name} -> {os.path.basename(p.out)}",
                                                             len(todo), 0, verbosity=0 if gen.quiet else None))
                result["wall_time"] = time.perf_counter() - t_solve
        writer.close()
    except BaseException:
        with contextlib.suppress(Exception):
            writer.close(finish=False)  # commit what is pending as a shard: the run stays resumable
        raise
    return result


def _write(p: Plan, writer: ds.TrajectoryWriter, results: Iterator[list], result: dict, prog: Progress) -> None:
    """Buffer each chunk's rows, commit when due, report progress."""
    total_time = 0.0
    with prog:
        for rows in results:
            writer.add_rows(_to_columns(rows, writer, int(p.info["round"]), p.origins, p.start))
            for r in rows:
                for k, v in r.get("messages", {}).items():
                    result["solver_messages"][k] = result["solver_messages"].get(k, 0) + int(v)
                result["solved"] += 1
                result["ok" if r["status"] == "ok" else "failed"] += 1
                total_time += float(r.get("solve_time", 0.0))
            prog.update(len(rows), ok=result["ok"], failed=result["failed"],
                        mean=f"{total_time / max(result['solved'], 1):.3f} s")
            writer.maybe_flush()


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
    if "mesh" in writer.dims.optional:  # each row's boundaries, padded with NaN
        W = writer.dims.mesh_width
        mesh = np.full((len(rows), W), np.nan)
        for i, r in enumerate(rows):
            if "mesh" in r:
                if len(r["mesh"]) > W:  # the refinements stop at the budget the width is made for
                    raise RuntimeError(f"row {r['index']}: a mesh of {len(r['mesh']) - 1} intervals exceeds the "
                                       f"file's mesh width {W}")
                mesh[i, :len(r["mesh"])] = r["mesh"]
        cols["mesh"] = mesh
    for k in ("index", "x0", "t0", "t", "J", "x", "u", "lam", "V", "solve_time", "iterations", "defect",
              "intervals", "method", *(k for k in writer.dims.optional if k != "mesh")):
        vals = [r[k] for r in rows if k in r]
        if len(vals) == len(rows):
            cols[k] = np.array(vals)
        else:  # failed rows lack trajectories: fill
            fill = writer.dims.fill(k)
            shape = writer.dims.tail(k)
            cols[k] = np.array([np.asarray(r[k]) if k in r else np.full(shape, fill) for r in rows])
    cols["round"] = np.full(len(rows), round_, dtype=np.int32)
    cols["origin"] = np.array([origins[int(r["index"]) - start] for r in rows], dtype=np.int64)
    return cols




def _run(spec: ChunkSpec, tasks: list, gen: GenerateOptions, client) -> Iterator[list]:
    """Yield each chunk's rows as it completes (in this process for one local job)."""
    if gen.backend == "loky" and gen.jobs == 1:
        for t in tasks:
            yield solve_chunk(spec, t)
        return
    if gen.backend == "dask":
        yield from _run_dask(spec, tasks, gen, client)
        return
    from joblib import Parallel, delayed, parallel_config

    with parallel_config(backend="loky", n_jobs=gen.jobs, inner_max_num_threads=1):
        par = Parallel(return_as="generator_unordered", pre_dispatch="2*n_jobs")
        yield from par(delayed(solve_chunk)(spec, t) for t in tasks)


def _run_dask(spec: ChunkSpec, tasks: list, gen: GenerateOptions, client) -> Iterator[list]:
    """At most ``jobs`` chunks in flight on the cluster; a cluster without any worker for
    ``dask_timeout`` seconds fails the run (RuntimeError; the rows received are kept)."""
    import asyncio

    from distributed import wait

    queue, running, lost_since = list(tasks), [], None
    try:
        while queue or running:
            while queue and len(running) < gen.jobs:
                running.append(client.submit(solve_chunk, spec, queue.pop(0), pure=False))
            try:
                with client.as_current():
                    done, _ = wait(running, timeout=1.0, return_when="FIRST_COMPLETED")
            except (TimeoutError, asyncio.TimeoutError):
                done = set()
            for fut in [f for f in running if f in done]:
                running.remove(fut)
                yield fut.result()
            if done:
                lost_since = None
            elif not client.scheduler_info().get("workers"):
                lost_since = lost_since or time.monotonic()
                if time.monotonic() - lost_since > gen.dask_timeout:
                    raise ClusterLost(f"no dask worker for {gen.dask_timeout:g} s: the cluster lost all its "
                                       f"workers; rerun the same command to resume")
    finally:
        for fut in running:
            fut.cancel()
