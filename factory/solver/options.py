"""The factory's options: one dataclass per command, with its defaults and its validation.

``SolverOptions`` holds every setting of the open-loop solver (:func:`factory.solve`), and
``GenerateOptions`` the settings of a dataset run (:func:`factory.run.generate.generate`) other than
the solver's.  Each ``validate()`` refuses NaN, inf, zero or negative values where they make no
sense, unknown choices and impossible combinations with a one-line ValueError naming the
option, before any work is done or any file is touched.  The command line takes its defaults
from these dataclasses.
"""
from __future__ import annotations

import json
import math
import numbers
from dataclasses import asdict, dataclass, field, fields
from typing import Any
from factory.solver.defaults import derived_step

#: Default number of samples per trajectory on the output grid (K equally spaced times t0..T).
DEFAULT_POINTS = 101
#: Default warm-start radius (Euclidean distance in the domain box scaled to [0, 1]^n).
DEFAULT_WARM_RADIUS = 1.0
#: IPOPT iterations allowed to a solve from a neighbour's shifted trajectory.
DEFAULT_WARM_MAX_ITER = 60
#: Mode "guarded": the largest relative excess of a warm-started cost over its prediction from
#: the neighbour (:func:`factory.solver.collocation.predicted_cost`) accepted without a cold solve.
DEFAULT_WARM_GUARD = 0.02
#: Mode "guarded": every k-th state of a chunk (in chain order, the first included) is also
#: solved cold (a checkpoint), the better result kept.
DEFAULT_WARM_CHECKPOINT = 4
#: Per-state guesses (e.g. a policy's closed loops, ``ocfactory generate --guess-policy``): a
#: solution from the guess is accepted without a cold solve when the guess's own cost (the closed
#: loop's) and the solution's differ by at most this fraction of the solution's; otherwise the
#: state is also solved cold, the better kept (a closed loop well above its solution's cost
#: may follow another local minimum).
DEFAULT_GUESS_GUARD = 0.02
#: Seconds between commits of the dataset writer (at least; longer when the file is large).
DEFAULT_FLUSH_INTERVAL = 1.0
#: Largest number of states in one worker task.
MAX_CHUNK = 16
#: Guided chunking: a chunk holds about remaining / CHUNK_DIVISOR states (at most MAX_CHUNK, at
#: least 1).  A constant, not the worker count, so that chunks (and with them the neighbours
#: used for warm starts) and hence the results are the same at any --jobs.
CHUNK_DIVISOR = 8

SCHEMES = ("legendre", "radau")
MARCHING = ("auto", "none", "space", "time")
VERIFY_METHODS = ("cvodes", "scipy")
#: Warm-start modes (the nearest solved neighbour of the chunk, its trajectory shifted):
#: "fallback" (default) after a failed cold solve; "first" before the cold solve (less CPU, but
#: some states then land in another local minimum, better or worse);
#: "best": both, the lower cost kept; "guarded": a primal-dual warm start from the neighbour's
#: solution, accepted unless its cost exceeds the neighbour's prediction or the state is a
#: checkpoint (then also a cold solve, the better kept; :func:`factory.solver.collocation.solve_guarded`;
#: a checkpoint that finds a lower cost also re-solves cold the chunk's states warm-accepted
#: since the previous one); "off".
WARM_MODES = ("fallback", "first", "best", "guarded", "off")
BACKENDS = ("loky", "dask")


def _int(name: str, v, lo: int, hi: int | None = None) -> None:
    if isinstance(v, bool) or not isinstance(v, numbers.Integral):
        raise ValueError(f"{name} must be an integer, got {v!r}")
    if v < lo or (hi is not None and v > hi):
        rng = f">= {lo}" if hi is None else f"in {lo}..{hi}"
        raise ValueError(f"{name} must be {rng}, got {v}")


def _pos(name: str, v, allow_zero: bool = False) -> None:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {v!r}") from None
    if not math.isfinite(x) or x < 0 or (x == 0 and not allow_zero):
        raise ValueError(f"{name} must be a finite number {'>= 0' if allow_zero else '> 0'}, got {v}")


def _choice(name: str, v, choices) -> None:
    if v not in choices:
        raise ValueError(f"{name} must be one of {', '.join(choices)}, got {v!r}")


@dataclass
class SolverOptions:
    """Every setting of the open-loop solver (all recorded in dataset files).

    N: collocation intervals (None: T / the problem's step ``h``, at least 10; a problem that
        declares no ``h`` gets one derived from its linearisation, :func:`factory.solver.defaults.derived_step`).
    degree: collocation degree d (points per interval).
    scheme: "legendre" or "radau".
    tol: IPOPT convergence tolerance.
    max_iter: IPOPT iteration limit per NLP solve.
    marching: "auto" (direct solve, then space- and time-marching as fallbacks), "none",
        "space" (always march from the target state), "time" (always grow the horizon).
    march_steps: initial number of marching steps (halved adaptively on failure).
    restarts: extra solves (at most 100 IPOPT iterations each) from initial guesses bent by
        random smooth detours; the best cost is kept.
    verify: integrate every interval from its collocation state with a tight adaptive integrator
        under the solution's control and compare states and cost (the local defect, the gate of
        the status ``ok``; see :func:`factory.solver.collocation.verify`).
    verify_rtol: tolerance of that integration.
    verify_open_loop: also report the open-loop re-simulation figure (the whole horizon from
        x0; ``Solution.open_loop_defect``): off by default, never a gate (it grows past any
        tolerance on open-loop unstable dynamics).
    verify_method: "cvodes" (compiled SUNDIALS, default) or "scipy" (solve_ivp DOP853).
    defect_tol: largest accepted verification defect (relative cost / scaled state error).
    seed: seed of the restart perturbations.
    refine: on a failed verification, re-solve up to this many times with 2x the intervals,
        starting from the coarse solution's polynomials (the result keeps the finer grid).
    ipopt: extra IPOPT options (override the defaults, e.g. {"mumps_pivot_order": 7}).
    """

    N: int | None = None
    degree: int = 4
    scheme: str = "legendre"
    tol: float = 1e-9
    max_iter: int = 500
    marching: str = "auto"
    march_steps: int = 4
    restarts: int = 0
    verify: bool = True
    verify_rtol: float = 1e-10
    verify_method: str = "cvodes"
    verify_open_loop: bool = False
    defect_tol: float = 1e-5
    seed: int = 0
    refine: int = 1
    ipopt: dict = field(default_factory=dict)

    def validate(self) -> "SolverOptions":
        """Raise ValueError (one line naming the option) on a bad setting; return self."""
        if self.N is not None:
            _int("N", self.N, 1)
        _int("degree", self.degree, 1, 9)
        _choice("scheme", self.scheme, SCHEMES)
        _pos("tol", self.tol)
        _int("max_iter", self.max_iter, 1)
        _choice("marching", self.marching, MARCHING)
        _int("march_steps", self.march_steps, 1)
        _int("restarts", self.restarts, 0)
        if not isinstance(self.verify, bool):
            raise ValueError(f"verify must be true or false, got {self.verify!r}")
        if not isinstance(self.verify_open_loop, bool):
            raise ValueError(f"verify_open_loop must be true or false, got {self.verify_open_loop!r}")
        _pos("verify_rtol", self.verify_rtol)
        _choice("verify_method", self.verify_method, VERIFY_METHODS)
        _pos("defect_tol", self.defect_tol)
        _int("seed", self.seed, 0)
        _int("refine", self.refine, 0)
        if not isinstance(self.ipopt, dict):
            raise ValueError(f"ipopt must be a dict of IPOPT options, got {type(self.ipopt).__name__}")
        return self

    def intervals(self, problem) -> int:
        """Collocation intervals for ``problem``: N, or T / h with the problem's step h (its
        declared ``defaults("solver")["h"]``, else :func:`factory.solver.defaults.derived_step`)."""
        if self.N is not None:
            return int(self.N)
        h = problem.defaults("solver").get("h")
        if h is None:
            h = derived_step(problem)
        return max(10, int(math.ceil(problem.T / h - 1e-9)))

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)


@dataclass
class GenerateOptions:
    """The settings of a dataset run other than the solver's (``ocfactory generate``).

    points: K samples per trajectory (equally spaced times t0..T).
    jobs: worker processes (loky) or concurrent tasks (dask).
    backend: "loky" (local processes) or "dask" (a dask.distributed cluster at ``scheduler``,
        an address "tcp://HOST:PORT" or a ``distributed.Client``).
    warm: warm-start mode, one of WARM_MODES.  warm_radius: largest distance (domain box scaled
        to [0, 1]^n) of a neighbour used.  warm_max_iter: IPOPT iterations of that attempt.
        warm_guard, warm_checkpoint: mode "guarded" only (DEFAULT_WARM_GUARD, DEFAULT_WARM_CHECKPOINT;
        with it a warm_max_iter of about 15 measured best: a warm start that needs more seldom pays).
    guess_guard: runs with per-state guesses (``generate(..., guesses=...)``) only: see
        DEFAULT_GUESS_GUARD; the guess's solve is capped at warm_max_iter IPOPT iterations.
    chunk_size: states per worker task (None: guided, see CHUNK_DIVISOR).
    flush_interval: seconds between commits at least.
    dask_timeout: seconds a dask run waits for a worker (at start and when all are lost) [s].
    quiet: no progress and no summary line.  overwrite: replace a file made otherwise.
    append: add other initial states to an existing file as a new request.
    check_convergence: for a problem that declares no step ``h`` and no explicit solver N, solve
        the first few requested states at N and 2N before the run and warn (one stderr line naming
        the N to use) if J is not converged (:func:`factory.solver.convergence.convergence_check`); the rows
        written are the same either way.
    gains: also store the neighbouring-optimal feedback gains K = du*/dx at every sample (dataset
        ``gain`` (N, K, m, n); :func:`factory.solver.gains.feedback_gains`); part of the file's settings.
    """

    points: int = DEFAULT_POINTS
    jobs: int = 1
    backend: str = "loky"
    scheduler: Any = None
    warm: str = "fallback"
    warm_radius: float = DEFAULT_WARM_RADIUS
    warm_max_iter: int = DEFAULT_WARM_MAX_ITER
    warm_guard: float = DEFAULT_WARM_GUARD
    warm_checkpoint: int = DEFAULT_WARM_CHECKPOINT
    guess_guard: float = DEFAULT_GUESS_GUARD
    chunk_size: int | None = None
    flush_interval: float = DEFAULT_FLUSH_INTERVAL
    dask_timeout: float = 60.0
    quiet: bool = False
    overwrite: bool = False
    append: bool = False
    check_convergence: bool = True
    gains: bool = False

    def validate(self) -> "GenerateOptions":
        """Raise ValueError (one line naming the option) on a bad setting; return self."""
        _int("points", self.points, 2)
        _int("jobs", self.jobs, 1)
        _choice("backend", self.backend, BACKENDS)
        _choice("warm", self.warm, WARM_MODES)
        _pos("warm_radius", self.warm_radius, allow_zero=True)
        _int("warm_max_iter", self.warm_max_iter, 1)
        _pos("warm_guard", self.warm_guard, allow_zero=True)
        _int("warm_checkpoint", self.warm_checkpoint, 1)
        _pos("guess_guard", self.guess_guard, allow_zero=True)
        if self.chunk_size is not None:
            _int("chunk_size", self.chunk_size, 1)
        _pos("flush_interval", self.flush_interval, allow_zero=True)
        _pos("dask_timeout", self.dask_timeout)
        if not isinstance(self.check_convergence, bool):
            raise ValueError(f"check_convergence must be true or false, got {self.check_convergence!r}")
        if not isinstance(self.gains, bool):
            raise ValueError(f"gains must be true or false, got {self.gains!r}")
        if self.overwrite and self.append:
            raise ValueError("overwrite and append exclude each other")
        if self.backend == "loky" and self.scheduler is not None:
            raise ValueError("scheduler is only used with backend dask")
        return self


def option_names(cls) -> set[str]:
    """The field names of an options dataclass."""
    return {f.name for f in fields(cls)}
