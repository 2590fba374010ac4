"""The factory's options: one dataclass per command, with its defaults and its validation.

``SolverOptions`` holds every setting of the open-loop solver (:func:`factory.solve`), and
``GenerateOptions`` the settings of a dataset run (:func:`factory.run.generate.generate`) other than
the solver's.  Each ``validate()`` refuses NaN, inf, zero or negative values where they make no
sense, unknown choices and impossible combinations with a one-line ValueError naming the
option, before any work is done or any file is touched.  Each field is declared once
(:func:`factory.common.settings.setting`): the command line's options, their defaults and help
and the reference pages (docs/cli.md, docs/options.md) come from these declarations.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from typing import Any
from factory.common.settings import check, setting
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
#: state is also solved cold, the better kept (a loop that follows another local minimum lies
#: further above the optimum than a near-optimal policy's loops).
DEFAULT_GUESS_GUARD = 0.02
#: Seconds between commits of the dataset writer (at least; longer when the file is large).
DEFAULT_FLUSH_INTERVAL = 1.0
#: Largest failed fraction of a file's rows with which ``generate`` (and a round of ``oclearn
#: adaptive`` / ``fit``) still goes on: the data of a run above it misses exactly the hard states.
DEFAULT_ALLOW_FAILURES = 0.05
#: Largest number of states in one worker task.
MAX_CHUNK = 16
#: Guided chunking: a chunk holds about remaining / CHUNK_DIVISOR states (at most MAX_CHUNK, at
#: least 1).  A constant, not the worker count, so that chunks (and with them the neighbours
#: used for warm starts) and hence the results are the same at any --jobs.
CHUNK_DIVISOR = 8

SCHEMES = ("legendre", "radau")
MARCHING = ("auto", "none", "space", "time")
VERIFY_METHODS = ("cvodes", "scipy")
#: Mesh refinement after a failed verification: "adaptive" splits the failing intervals
#: (:mod:`factory.solver.mesh`); "doubling" re-solves with 2x the intervals everywhere.
MESHES = ("adaptive", "doubling")
#: The check of every solution's cost against the solution on a finer mesh: "auto" (on unless the
#: problem declares its step h, a mesh its author has checked), "on", "off".
CONVERGE = ("auto", "on", "off")
#: Largest relative change of J between a mesh and its refinement that counts as converged.
DEFAULT_COST_TOL = 1e-6
#: Warm-start modes (the nearest solved neighbour of the chunk, its trajectory shifted):
#: "fallback" (default) after a failed cold solve; "first" before the cold solve (less CPU, but
#: some states then land in another local minimum, better or worse); "best": both, the lower
#: cost kept; "guarded": a primal-dual warm start from the neighbour's solution, accepted unless
#: its cost exceeds the neighbour's prediction or the state is a checkpoint (then also a cold
#: solve, the better kept; :func:`factory.solver.collocation.solve_guarded`; a checkpoint that
#: finds a lower cost also re-solves cold the chunk's states warm-accepted since the previous
#: one); "off".
WARM_MODES = ("fallback", "first", "best", "guarded", "off")
BACKENDS = ("loky", "dask")


@dataclass
class SolverOptions:
    """Every setting of the open-loop solver (all recorded in dataset files).

    ``verify`` integrates every interval from its collocation state with a tight adaptive
    integrator under the solution's control and compares states and cost: the local defect, the
    gate of the status ``ok`` (:func:`factory.solver.collocation.verify`).  The open-loop
    re-simulation figure (``verify_open_loop``, ``Solution.open_loop_defect``) is never a gate: it
    grows past any tolerance on open-loop unstable dynamics.  A problem that declares no step
    ``h`` gets one derived from its linearisation (:func:`factory.solver.defaults.derived_step`).
    """

    N: int | None = setting(None, bounds="[1, inf)", none="T / the problem's step h, at least 10",
                            help="collocation intervals")
    degree: int = setting(4, bounds="[1, 9]", help="collocation degree d (points per interval)")
    scheme: str = setting("legendre", choices=SCHEMES, help="collocation points")
    tol: float = setting(1e-9, bounds="(0, inf)", help="IPOPT convergence tolerance")
    max_iter: int = setting(500, bounds="[1, inf)", help="IPOPT iterations per NLP solve")
    marching: str = setting("auto", choices=MARCHING,
                            help="auto: a direct solve, then space- and time-marching as fallbacks; space: "
                                 "always march from the target state; time: always grow the horizon")
    march_steps: int = setting(4, bounds="[1, inf)", help="initial marching steps (halved on failure)")
    restarts: int = setting(0, bounds="[0, inf)",
                            help="extra solves (100 IPOPT iterations each) from guesses bent by random smooth "
                                 "detours, the lowest cost kept")
    rescue: int = setting(4, bounds="[0, inf)",
                          help="restarts (as --restarts) tried only when every other strategy failed to converge, "
                               "before the state is written as failed")
    verify: bool = setting(True, help="check every solution by integrating its intervals (the local defect)")
    verify_rtol: float = setting(1e-10, bounds="(0, inf)", help="tolerance of the verification's integration")
    verify_method: str = setting("cvodes", choices=VERIFY_METHODS,
                                 help="verification integrator: cvodes (compiled SUNDIALS) or scipy "
                                      "(solve_ivp DOP853)")
    verify_open_loop: bool = setting(False, cli="--open-loop",
                                     help="also report the open-loop re-simulation defect (never a gate)")
    defect_tol: float = setting(1e-5, bounds="(0, inf)",
                                help="largest accepted verification defect (relative cost / scaled state error)")
    constraint_tol: float = setting(1e-6, bounds="(0, inf)",
                                    help="largest accepted path-constraint violation (in the constraint's units), "
                                         "between the collocation points and in re-simulation")
    seed: int = setting(0, bounds="[0, inf)", help="seed of the restart perturbations")
    refine: int = setting(4, bounds="[0, inf)",
                          help="refinement passes after a failed verification, each re-solved from the "
                               "coarser solution")
    mesh: str = setting("adaptive", choices=MESHES,
                        help="refinement: adaptive (split the intervals whose error exceeds defect_tol) or "
                             "doubling (2x the intervals everywhere)")
    converge: str = setting("auto", choices=CONVERGE,
                            help="check each cost against a re-solve on a finer mesh (refined where the two "
                                 "differ until J changes by at most cost_tol): auto (unless the problem declares "
                                 "its step h), on, off")
    cost_tol: float = setting(DEFAULT_COST_TOL, bounds="(0, inf)",
                              help="largest relative change of J between a mesh and its refinement accepted as "
                                   "converged")
    ipopt: dict = setting(factory=dict, help='extra IPOPT options, e.g. {"mumps_pivot_order": 7}')

    def validate(self) -> "SolverOptions":
        """Raise ValueError (one line naming the option) on a bad setting; return self."""
        check(self)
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

    def checks_convergence(self, problem) -> bool:
        """Whether each solution's cost is checked on a finer mesh (``converge``)."""
        if self.converge == "auto":
            return "h" not in problem.defaults("solver")
        return self.converge == "on"

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)


@dataclass
class GenerateOptions:
    """The settings of a dataset run other than the solver's (``ocfactory generate``).

    Warm starts (``warm``) take the nearest solved neighbour of the chunk, its trajectory shifted
    (see WARM_MODES).  With per-state guesses (``generate(..., guesses=...)``) a solution from the
    guess is accepted without a cold solve when the guess's own cost and the solution's differ by
    at most ``guess_guard``; the guess's solve is capped at ``warm_max_iter`` IPOPT iterations.
    ``check_convergence``: for a problem that declares no step ``h``, no explicit solver N and
    rows that are not checked one by one (``SolverOptions.converge`` off), three states of the box (seed 0, the same for every file of the problem) are solved at N and
    2N before the run and N is doubled until J is converged, at most three times
    (:func:`factory.solver.convergence.resolve_intervals`); the run then solves at that N and
    says so, or warns that J is not converged even there (and ``ocfactory generate`` exits 1).  ``gains`` stores the neighbouring-optimal
    feedback gains (dataset ``gain`` (N, K, m, n); :func:`factory.solver.gains.feedback_gains`).
    """

    points: int = setting(DEFAULT_POINTS, bounds="[2, inf)",
                          help="samples per trajectory (K equally spaced times t0..T)")
    jobs: int = setting(1, bounds="[1, inf)", short="-j",
                        help="worker processes (loky) or concurrent tasks (dask)")
    backend: str = setting("loky", choices=BACKENDS,
                           help="loky (local processes) or dask (a dask.distributed cluster at the scheduler)")
    scheduler: Any = setting(None, none="none",
                             help="dask scheduler: an address tcp://HOST:PORT or a distributed.Client")
    warm: str = setting("fallback", choices=WARM_MODES,
                        help="warm start from the nearest solved neighbour: fallback (after a failed cold "
                             "solve), first, best, guarded or off")
    warm_radius: float = setting(DEFAULT_WARM_RADIUS, bounds="[0, inf)",
                                 help="largest distance of a neighbour used (domain box scaled to [0, 1]^n)")
    warm_max_iter: int = setting(DEFAULT_WARM_MAX_ITER, bounds="[1, inf)",
                                 help="IPOPT iterations of a warm-started solve")
    warm_guard: float = setting(DEFAULT_WARM_GUARD, bounds="[0, inf)",
                                help="mode guarded: largest relative excess of a warm cost over its prediction "
                                     "accepted without a cold solve")
    warm_checkpoint: int = setting(DEFAULT_WARM_CHECKPOINT, bounds="[1, inf)",
                                   help="mode guarded: every k-th state of a chunk is also solved cold")
    guess_guard: float = setting(DEFAULT_GUESS_GUARD, bounds="[0, inf)",
                                 help="with per-state guesses: also solve cold where the guess's cost and the "
                                      "solution's differ by more than this fraction")
    chunk_size: int | None = setting(None, bounds="[1, inf)", none="guided (see CHUNK_DIVISOR)",
                                     help="states per worker task")
    flush_interval: float = setting(DEFAULT_FLUSH_INTERVAL, bounds="[0, inf)", unit="s",
                                    help="time between commits of the writer, at least")
    dask_timeout: float = setting(60.0, bounds="(0, inf)", unit="s",
                                  help="wait for a dask worker (at start and when all are lost)")
    quiet: bool = setting(False, short="-q", help="no progress bar and no summary")
    overwrite: bool = setting(False, help="replace an existing file made otherwise")
    append: bool = setting(False, help="add other initial states to an existing file as a new request")
    check_convergence: bool = setting(True, help="for a problem that declares no step, no --N and --converge off: "
                                                 "double N until J is converged (checked on 3 states of the box)")
    gains: bool = setting(False, help="also store the feedback gains K = du*/dx at every sample "
                                      "(dataset gain (rows, points, m, n))")
    allow_failures: float = setting(DEFAULT_ALLOW_FAILURES, bounds="[0, 1]",
                                    help="largest fraction of the file's rows that may fail: above it the run "
                                         "ends with an error (exit 1; the rows are kept)")

    def validate(self) -> "GenerateOptions":
        """Raise ValueError (one line naming the option) on a bad setting; return self."""
        check(self)
        if self.overwrite and self.append:
            raise ValueError("overwrite and append exclude each other")
        if self.backend == "loky" and self.scheduler is not None:
            raise ValueError("scheduler is only used with backend dask")
        return self


def option_names(cls) -> set[str]:
    """The field names of an options dataclass."""
    return {f.name for f in fields(cls)}
