"""Closed-loop evaluation of feedback controllers against reference optima (cost ratios).

A controller is any callable ``u = c(t, x)`` with t a float [s] and x (B, n) -> u (B, m)
(numpy). Its output is saturated to the problem's control bounds (when it has them,
:meth:`factory.problems.Problem.saturate`) once before it is applied: by :func:`simulate`, or by
the controller itself when it says so (``saturates = True`` and its ``problem`` of the same key,
as the baselines of :mod:`learner.model.lqr` and :class:`learner.rl.ppo.PPOController`).  :func:`simulate`
integrates the whole batch of closed loops with scipy's DOP853 at a tight tolerance
(independent of the torch integrators used in training) with the running
cost as an extra state, and returns each state's total cost J = int L dt + M(x(T)).

Measurement noise (robustness): the controller sees x(t) + n(t), each component of n uniform
in [-sigma, sigma], held constant over intervals of 1 / noise_rate seconds (zero-order hold),
drawn from a seeded generator; with noise the integrator is classical RK4 with a few fixed
steps per hold interval (default 4 at 50 Hz: h = 5 ms).

A closed loop that blows up (non-finite or |x| > blowup) is frozen, and its cost and ratio
are reported as inf and counted, never crashing the run. A ratio below 1 - (1e-6 + the
reference's recorded defect) means the reference is not the optimum (a local minimum or an
inexact solve); such states are counted apart ("reference not optimal"), never silently as a
better controller.

Entry points, from the inside out: :func:`simulate` (one batch, one start time),
:func:`closed_loop_costs` (mixed start times), :func:`evaluate_controllers` (cost ratios of
several controllers at several noise levels) and :func:`evaluate_policies` (the ``oclearn
evaluate`` job: files in, report out).  Policy files other than oclearn checkpoints (a PPO model
``.zip``) are read by loaders the caller passes by file suffix: this module never imports
:mod:`learner.rl`, which builds on it.
"""
from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
from factory.solver.compiled import compiled
from factory.storage.statefiles import read_states, read_values
from factory.storage.dataset import read_dataset
from factory.common.progress import Progress
from factory.common.files import check_output_dir
from factory.common.interrupt import handled
from factory.problems import from_description, get_problem
from factory.common.settings import check, setting
from learner.model.lqr import LQRController, ZeroController
from learner.model.policy import Policy, check_problem
from learner.model.safety import DEFAULT_RATE, SafetyFilter
from learner.evaluation.report import unscored_text, write_report

BASELINES = ("zero", "lqr")
FILTERED = "+ CBF"  # the suffix of a controller's name behind the safety filter
REFERENCE_TOL = 1e-6  # ratios below 1 - (this + the reference's defect): the reference is not optimal
_MAX_NOISE_RATE = 1e4  # [Hz]; beyond it the fixed-step RK4 loop would run for hours


@dataclass
class EvalConfig:
    """Settings of an evaluation: integrator, noise levels, baselines (the training integrators
    use 1e-5; ``oclearn evaluate`` and ``oclearn demo`` both use these defaults)."""

    rtol: float = setting(1e-10, bounds="[1e-14, 1)",
                          help="relative tolerance of the DOP853 closed loops (oclearn evaluate: atol = rtol)")
    atol: float = setting(1e-10, bounds="(0, 1)", help="absolute tolerance of the DOP853 closed loops")
    noises: tuple[float, ...] = setting((0.0,), cli="--noise",
                                        help="measurement-noise levels sigma to evaluate at, each >= 0 (state units)")
    baselines: tuple[str, ...] = setting(BASELINES, help=f"controllers compared besides the policies, from "
                                                         f"{', '.join(BASELINES)} ('' for none)")
    noise_rate: float = setting(50.0, bounds=f"(0, {_MAX_NOISE_RATE:g}]", unit="Hz",
                                help="zero-order-hold rate of the measurement noise")
    noise_substeps: int = setting(4, bounds="[1, inf)", help="fixed RK4 steps per hold interval when there is noise")
    blowup: float = setting(1e6, bounds="(0, inf)", help="a state component beyond this magnitude counts as blown up")
    constraint_tol: float = setting(1e-3, bounds="(0, inf)",
                                    help="problems with path constraints: a closed loop whose largest constraint value "
                                         "exceeds this (in the constraint's units) counts as violating")
    safety_filter: bool = setting(False, help="problems with path constraints: also evaluate every controller "
                                                   "behind the control-barrier safety filter (rows 'NAME + CBF')")
    safety_rate: float = setting(DEFAULT_RATE, bounds="(0, inf)", unit="1/s",
                                 help="the safety filter's barrier rate a: larger brakes later, needs more control")
    seed: int = setting(0, bounds="[0, inf)", help="seed of the noise")
    n_plot: int = setting(3, bounds="[0, inf)", help="initial states whose closed-loop trajectories are plotted")

    def validate(self) -> "EvalConfig":
        """Raise ValueError for a setting that cannot work; returns self (noises, baselines as tuples)."""
        check(self)
        self.noises = tuple(float(s) for s in self.noises)
        if not self.noises:
            raise ValueError("give at least one noise level (0 for none)")
        for s in self.noises:
            if not (math.isfinite(s) and s >= 0):
                raise ValueError(f"noise levels must be finite and >= 0, got {s}")
        if len(set(self.noises)) != len(self.noises):
            raise ValueError(f"noise levels repeat: {list(self.noises)}")
        self.baselines = tuple(str(b).strip().lower() for b in self.baselines)
        for b in self.baselines:
            if b not in BASELINES:
                raise ValueError(f"unknown baseline {b!r} ({', '.join(BASELINES)})")
        if len(set(self.baselines)) != len(self.baselines):
            raise ValueError(f"baselines repeat: {list(self.baselines)}")
        return self


def saturates(controller, problem) -> bool:
    """Whether ``controller`` applies ``problem``'s control bounds itself: a true ``saturates``
    attribute and a ``problem`` with the same key (bounds included)."""
    own = getattr(controller, "problem", None)
    return bool(getattr(controller, "saturates", False)) and own is not None and own.key() == problem.key()


class ClosedLoop(tuple):
    """Result of :func:`simulate`, the pair (J, X): J (B,) total costs (inf if blown up); X (B,
    K, n) states at ``t_eval`` (None without ``t_eval``).  Attribute G (B,): the largest
    path-constraint value g met along each loop, on the trajectory (without noise: at every accepted
    DOP853 step and 3 points of its interpolant between; with noise: at the start of every RK4
    step, the control seeing that step's noise), never at trial stages, which a rejected step
    leaves off the trajectory (None for a problem without constraints; inf for a loop that blew
    up)."""

    def __new__(cls, J: np.ndarray, X: np.ndarray | None, G: np.ndarray | None = None):
        obj = super().__new__(cls, (J, X))
        obj.G = G
        return obj

    @property
    def J(self) -> np.ndarray:
        return self[0]

    @property
    def X(self) -> np.ndarray | None:
        return self[1]


def simulate(problem, controller, x0: np.ndarray, t0: float | np.ndarray = 0.0, sigma: float = 0.0,
             config: EvalConfig | None = None, t_eval: np.ndarray | None = None,
             on_time: Callable[[float], None] | None = None) -> ClosedLoop:
    """Closed loops from x0 (B, n) on [t0, T] [s] with measurement noise level sigma.

    All states of the batch share t0 (a scalar); use :func:`closed_loop_costs` for mixed t0.
    ``on_time(t)`` is called as the integration advances (for progress reports).  Torch runs on
    one intra-op thread meanwhile (restored after): the controller's batches are small, and
    thread start-up and synchronisation would dominate each call.
    """
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _simulate(problem, controller, x0, t0, sigma, config, t_eval, on_time)
    finally:
        torch.set_num_threads(threads)


class _LoopRhs:
    """Right-hand side of a batch of B closed loops on the stacked state y (B * (n + 1),): each
    row x (n,) and its running cost.  A row that blows up (non-finite or beyond ``blowup``) is
    frozen (zero derivative, ``blown`` set); ``on_time(t)`` hears of every 1% of [t0, T]."""

    def __init__(self, problem, controller, B: int, n: int, t0: float, blowup: float,
                 on_time: Callable[[float], None] | None):
        self.controller, self.B, self.n, self.blowup = controller, B, n, blowup
        self.t0, self.T, self.on_time, self.reported = t0, problem.T, on_time, -math.inf
        self.blown = np.zeros(B, bool)
        self.fL = _batched_dynamics(problem, B)
        self.sat = (lambda u: u) if saturates(controller, problem) else problem.saturate  # the bounds, once per call
        self.g = compiled(problem).g.map(B) if problem.n_g else None
        self.g_state, self.m = compiled(problem).g_state, problem.m
        self.gmax = np.full(B, -np.inf)
        self.record = False  # the next call is on the trajectory: record its constraint values

    def track(self, x: np.ndarray, u: np.ndarray | None) -> None:
        """Fold the constraint values at states x (B, n) on the loops, controls u (B, m), into
        ``gmax`` (u may be None when the constraints depend on x only)."""
        if self.g is None:
            return
        u = np.zeros((self.B, self.m)) if u is None else u
        with np.errstate(invalid="ignore"):
            self.gmax = np.fmax(self.gmax, np.array(self.g(x.T, u.T)).max(axis=0))

    def track_dense(self, sol, times: np.ndarray) -> None:
        """:meth:`track` at ``times`` on a dense output ``sol`` of the stacked state (the control
        evaluated there again when the constraints depend on it)."""
        for t in times:
            xs = sol(t).reshape(self.B, self.n + 1)[:, :self.n]
            xs = np.where(self.blown[:, None], 0.0, xs)
            u = None
            if not self.g_state:
                u = self.sat(np.asarray(self.controller(t, xs), float))
            self.track(xs, u)

    def with_noise(self, noise: np.ndarray | None) -> Callable[[float, np.ndarray], np.ndarray]:
        """rhs(t, y) -> y' with the controller seeing x + noise (noise (B, n) or None)."""
        return lambda t, y: self(t, y, noise)

    def __call__(self, t: float, y: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        if self.on_time is not None and t - self.reported >= 0.01 * (self.T - self.t0):
            self.reported = t
            self.on_time(t)
        Y = y.reshape(self.B, self.n + 1)
        x = Y[:, :self.n]
        bad = ~np.all(np.isfinite(x), axis=1) | (np.abs(x).max(axis=1) > self.blowup)
        self.blown[bad] = True
        xs = np.where(self.blown[:, None], 0.0, x)
        u = self.sat(np.asarray(self.controller(t, xs + noise if noise is not None else xs), float))
        out = np.array(self.fL(xs.T, u.T)).T  # (B, n + 1): f and L
        if self.record:
            self.record = False
            self.track(xs, u)
        out[self.blown] = 0.0
        out[~np.isfinite(out)] = 0.0
        return out.ravel()


def _rk4_step(rhs: Callable[[float, np.ndarray], np.ndarray], t: float, y: np.ndarray, h: float) -> np.ndarray:
    """One classical RK4 step of size h [s] from (t, y)."""
    k1 = rhs(t, y)
    k2 = rhs(t + h / 2, y + h / 2 * k1)
    k3 = rhs(t + h / 2, y + h / 2 * k2)
    k4 = rhs(t + h, y + h * k3)
    return y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def _integrate_held_noise(loop: _LoopRhs, y: np.ndarray, t0: float, sigma: float, cfg: EvalConfig,
                          t_eval: np.ndarray | None) -> tuple[np.ndarray, list | None]:
    """Zero-order-held noise: classical RK4 with ``noise_substeps`` steps per hold interval (the
    right-hand side is smooth inside each interval; adaptive restarts would dominate).  Returns
    the final y and, with ``t_eval``, [the states (K, B, n) at the grid values nearest before]."""
    B, n, T = loop.B, loop.n, loop.T
    Xs = [] if t_eval is not None else None
    rng = np.random.default_rng(cfg.seed)
    edges = np.append(np.arange(t0, T, 1.0 / cfg.noise_rate), T)
    for a, b in zip(edges[:-1], edges[1:]):
        rhs = loop.with_noise(rng.uniform(-sigma, sigma, size=(B, n)))
        hs = (b - a) / cfg.noise_substeps
        for i in range(cfg.noise_substeps):
            t = a + i * hs
            if Xs is not None:
                for te in t_eval[(t_eval >= t) & (t_eval < t + hs)]:
                    Xs.append(y.reshape(B, n + 1)[:, :n].copy())  # nearest grid value (hs << spacing)
            loop.record = True  # k1 is evaluated at the step's start, on the trajectory
            y = _rk4_step(rhs, t, y, hs)
    if loop.g is not None:  # the final state
        loop.record = True
        rhs(T, y)
    if Xs is not None and len(Xs) < len(t_eval):
        Xs.append(y.reshape(B, n + 1)[:, :n].copy())
    return y, ([np.stack(Xs, axis=0)] if Xs else Xs)


def _integrate_pieces(loop: _LoopRhs, y: np.ndarray, t0: float, breakpoints, cfg: EvalConfig,
                      t_eval: np.ndarray | None) -> tuple[np.ndarray, list | None]:
    """Without noise: one DOP853 integration per piece between the controller's breakpoints
    (times where u(t, x) has a kink in t, e.g. the LQR head's gain knots: a high-order step
    across a kink would be rejected down to the tolerance, a restart at it costs a few function
    calls).  Returns the final y and, with ``t_eval``, the states per piece [(K_j, B, n)] ([] if an
    integration failed: every loop then counts as blown up)."""
    from scipy.integrate import solve_ivp

    B, n = loop.B, loop.n
    Xs = [] if t_eval is not None else None
    edges = _pieces(t0, loop.T, breakpoints)
    rhs = loop.with_noise(None)
    for j, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
        last = j == len(edges) - 2
        te = None if t_eval is None else t_eval[(t_eval >= a) & ((t_eval <= b) if last else (t_eval < b))]
        dense = te is not None and len(te) > 0
        if loop.g is not None:  # stepped here: the constraints on every accepted step, nothing kept
            y, X, ok = _tracked_piece(loop, rhs, a, b, y, cfg, te if dense else None)
            if not ok:
                loop.blown[:] = True
                break
            if dense:
                Xs.append(X.reshape(len(te), B, n + 1)[:, :, :n])
            continue
        r = solve_ivp(rhs, (a, b), y, method="DOP853", rtol=cfg.rtol, atol=cfg.atol, dense_output=dense)
        if not r.success:  # should not happen with frozen blow-ups
            loop.blown[:] = True
            break
        if dense:  # the DOP853 interpolant, as solve_ivp's own t_eval
            Xs.append(r.sol(te).T.reshape(len(te), B, n + 1)[:, :, :n])
        y = r.y[:, -1]
    if Xs is not None and sum(len(a) for a in Xs) < len(t_eval):
        Xs = []  # a failed integration: no states (J is inf)
    return y, Xs


def _tracked_piece(loop: _LoopRhs, rhs, a: float, b: float, y: np.ndarray, cfg: EvalConfig,
                   te: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None, bool]:
    """One DOP853 piece on [a, b] stepped as solve_ivp steps it, the path constraints tracked at
    its start, every accepted step's end and 3 points of the step's interpolant between (each
    interpolant dropped after its step).  Returns the final y, the stacked states (K, B (n + 1))
    at ``te`` (None without) and whether the integration succeeded."""
    from scipy.integrate import DOP853

    loop.track_dense(lambda t: y, [a])
    solver = DOP853(rhs, a, y, b, rtol=cfg.rtol, atol=cfg.atol)
    X = np.empty((0 if te is None else len(te), len(y)))
    while solver.status == "running":
        solver.step()
        if solver.status == "failed":
            return y, None, False
        sol, t_old, t_new = solver.dense_output(), solver.t_old, solver.t
        loop.track_dense(sol, [t_old + (t_new - t_old) * f for f in (0.25, 0.5, 0.75)] + [t_new])
        if te is not None:
            sel = (te >= t_old) & (te <= t_new) if t_old == a else (te > t_old) & (te <= t_new)
            if sel.any():
                X[sel] = sol(te[sel]).T
    return solver.y, X, True


def _simulate(problem, controller, x0, t0, sigma, config, t_eval, on_time) -> ClosedLoop:
    """:func:`simulate` on any number of torch threads."""
    cfg = config or EvalConfig()
    x0 = np.atleast_2d(np.asarray(x0, float))
    B, n = x0.shape
    t0 = float(t0)
    loop = _LoopRhs(problem, controller, B, n, t0, cfg.blowup, on_time)
    y = np.concatenate([x0, np.zeros((B, 1))], axis=1).ravel()
    if sigma > 0:
        y, Xs = _integrate_held_noise(loop, y, t0, sigma, cfg, t_eval)
    else:
        y, Xs = _integrate_pieces(loop, y, t0, getattr(controller, "breakpoints", None), cfg, t_eval)
    Y = y.reshape(B, n + 1)
    J = Y[:, n] + problem.M(Y[:, :n])
    J = np.where(loop.blown | ~np.isfinite(J), np.inf, J)
    X = None
    if Xs is not None:
        X = np.concatenate(Xs, axis=0).transpose(1, 0, 2) if Xs else np.zeros((B, 0, n))
    G = None if loop.g is None else np.where(loop.blown, np.inf, loop.gmax)
    return ClosedLoop(J, X, G)


def _pieces(t0: float, T: float, breakpoints) -> list[float]:
    """[t0, the breakpoints strictly inside (t0, T) in order, T]."""
    if breakpoints is None:
        return [t0, T]
    inner = np.unique(np.asarray(breakpoints, float).reshape(-1))
    return [t0] + [float(b) for b in inner if t0 < b < T] + [T]


_FL_CACHE: dict = {}


def _batched_dynamics(problem, B: int):
    """CasADi function (x (n, B), u (m, B)) -> ([f; L] (n + 1, B)), compiled once per size."""

    key = (problem.key(), B)
    if key not in _FL_CACHE:
        _FL_CACHE[key] = compiled(problem).fL.map(B)
    return _FL_CACHE[key]


def closed_loop_costs(problem, controller, x0: np.ndarray, t0: np.ndarray | float = 0.0, sigma: float = 0.0,
                      config: EvalConfig | None = None,
                      on_time: Callable[[float], None] | None = None, violations: bool = False):
    """Closed-loop costs (B,) for initial states x0 (B, n) with (possibly different) start times t0 [s];
    with ``violations`` (J (B,), G (B,)): also the largest path-constraint value of each loop
    (:class:`ClosedLoop`; G is None for a problem without constraints)."""
    x0 = np.atleast_2d(np.asarray(x0, float))
    t0 = np.broadcast_to(np.asarray(t0, float), (len(x0),))
    J = np.empty(len(x0))
    G = np.empty(len(x0)) if problem.n_g else None
    for tv in np.unique(t0):
        sel = t0 == tv
        r = simulate(problem, controller, x0[sel], float(tv), sigma, config, on_time=on_time)
        J[sel] = r.J
        if G is not None:
            G[sel] = r.G
    return (J, G) if violations else J


def ratio_stats(ratios: np.ndarray, tol: np.ndarray | float = REFERENCE_TOL) -> dict:
    """mean, std, max, min, median, p90 of the finite ratios, plus counts: n, n_inf (blown up) and
    n_ref_not_optimal (ratios below 1 - tol, tol (B,) or a scalar: the reference is not optimal)."""
    r = np.asarray(ratios, float)
    fin = r[np.isfinite(r)]
    out = {"n": int(r.size), "n_inf": int(r.size - fin.size), "n_ref_not_optimal": int(np.sum(r < 1.0 - tol))}
    if fin.size == 0:
        return {**out, **{k: math.inf for k in ("mean", "std", "max", "min", "median", "p90")}}
    rs = np.where(np.isfinite(r), r, np.inf)  # blown-up states count as the worst
    method = "linear" if out["n_inf"] == 0 else "higher"  # no interpolation towards inf
    median, p90 = (float(np.percentile(rs, q, method=method)) for q in (50, 90))
    out.update(mean=float(fin.mean()) if out["n_inf"] == 0 else math.inf, std=float(fin.std()),
               max=float(rs.max()), min=float(fin.min()), median=median, p90=p90)
    return out


@dataclass
class References:
    """Converged reference solutions: initial states x0 (N, n), start times t0 (N,) [s], optimal
    costs J (N,), their verification defects (N,) (zeros when the file has none), the problem
    description of an ocfactory file (None for plain state files), the rows dropped (no
    converged reference: they cannot be scored) and how many for each reason."""

    x0: np.ndarray
    t0: np.ndarray
    J: np.ndarray
    defect: np.ndarray
    description: dict | None
    dropped: int
    unscored: dict[str, int] = field(default_factory=dict)


def load_reference(path: str, reference_costs: str | None = None) -> References:
    """Initial states, start times and optimal costs of converged reference solutions.

    ``path``: an ocfactory HDF5 file (x0, t0, J, status and, if present, defect; rows with
    status != 0 are dropped and counted) or, with ``reference_costs``, a .npy/.csv file of
    initial states (N, n) and a .npy/.csv file of costs (N,).
    """
    if reference_costs is None:
        if not os.path.isfile(path):
            raise ValueError(f"reference data not found: {path}")
        try:
            d = read_dataset(path, fields=["x0", "t0", "J", "status", "defect"])
            defect = d["defect"]
        except KeyError:  # a file without recorded defects
            d = read_dataset(path, fields=["x0", "t0", "J", "status"])
            defect = np.zeros(len(d["J"]))
        desc = {"problem": str(d["problem"]["problem"]), "params": d["problem"]["params"] or {}}
        x0, t0, J, status = d["x0"], d["t0"], d["J"], d["status"]
        ok = (status == 0) & np.isfinite(J)
        defect = np.where(np.isfinite(defect), defect, 0.0)
        names, counts = np.unique(d["status_names"][status != 0].astype(str), return_counts=True)
        reasons = {str(k): int(v) for k, v in zip(names, counts)}
        if ((status == 0) & ~np.isfinite(J)).any():
            reasons["cost not finite"] = int(((status == 0) & ~np.isfinite(J)).sum())
        return References(x0[ok], t0[ok], J[ok], defect[ok], desc, int((~ok).sum()), reasons)

    x0 = read_states(path)
    J = read_values(reference_costs, "reference costs")
    if len(J) != len(x0):
        raise ValueError(f"{len(x0)} initial states but {len(J)} reference costs")
    ok = np.isfinite(J)
    unscored = {"reference cost not finite": int((~ok).sum())} if (~ok).any() else {}
    return References(x0[ok], np.zeros(int(ok.sum())), J[ok], np.zeros(int(ok.sum())), None, int((~ok).sum()),
                      unscored)


def evaluate_controllers(problem, controllers: dict, x0, t0, J_ref, config: EvalConfig | None = None,
                         defect: np.ndarray | None = None, echo: Callable[[str], None] | None = None) -> dict:
    """Cost ratios J / J_ref of every controller at every noise level of ``config.noises``.

    controllers: name -> callable u(t, x); x0 (B, n), t0 (B,) [s], J_ref (B,) reference costs,
    defect (B,) their verification defects (ratios below 1 - (1e-6 + defect) count as
    "reference not optimal"). Progress per controller and noise level goes through
    :class:`factory.common.progress.Progress` (silent when ``echo`` is None).
    Returns {"results": [{controller, sigma, stats, J (B,), ratio (B,), seconds}], "config": ...};
    for a problem with path constraints each result also has ``violation`` (B,), the largest
    constraint value of each loop, and its stats ``max_violation`` (of max(G, 0)) and
    ``n_violating`` (loops above ``config.constraint_tol``, blown-up ones included); a controller
    behind a safety filter adds ``filter_infeasible_calls`` (the states of its calls where no
    bounded control met a barrier condition, :class:`learner.model.safety.SafetyFilter`).
    """
    import time


    cfg = (config or EvalConfig()).validate()
    tol = REFERENCE_TOL + (np.zeros(len(J_ref)) if defect is None else np.asarray(defect, float))
    results = []
    with Progress("evaluate", total=len(controllers) * len(cfg.noises),
                  verbosity=0 if echo is None else None) as bar:
        for name, c in controllers.items():
            for s in cfg.noises:
                bar.update(0, controller=name, sigma=s)
                tic = time.perf_counter()
                before = getattr(c, "infeasible", None)  # a safety filter's count of unmet calls
                J, G = closed_loop_costs(problem, c, x0, t0, s, cfg, on_time=lambda t: bar.update(0, t=float(t)),
                                         violations=True)
                ratio = J / J_ref
                # a loop that breaks a constraint may well cost less than the constrained optimum
                st = ratio_stats(ratio, tol if G is None else np.where(G <= cfg.constraint_tol, tol, np.inf))
                res = {"controller": name, "sigma": s, "stats": st, "J": J, "ratio": ratio,
                       "seconds": time.perf_counter() - tic}
                if G is not None:  # the path constraints: the largest value, and the loops beyond the tolerance
                    st.update(max_violation=float(np.max(np.maximum(G, 0.0))) if len(G) else 0.0,
                              n_violating=int(np.sum(~(G <= cfg.constraint_tol))))
                    res["violation"] = G
                if isinstance(before, int):
                    st["filter_infeasible_calls"] = int(c.infeasible - before)
                results.append(res)
                bar.message(f"{name:>16} sigma={s:<6g} mean {st['mean']:.4g}  max {st['max']:.4g}  median "
                            f"{st['median']:.4g}  inf {st['n_inf']}  ref. not optimal {st['n_ref_not_optimal']}"
                            + (f"  violating {st['n_violating']} (max {st['max_violation']:.3g})" if G is not None else "")
                            + f"  ({res['seconds']:.1f} s)")
                bar.update(1)
    return {"results": results, "config": asdict(cfg)}


def widened_box(problem, reach_box: float) -> tuple[np.ndarray, np.ndarray, float]:
    """(mid (n,), far (n,), blowup): the initial-state box's centre, its half-widths widened by
    ``reach_box`` half-widths per side (a zero width counts as 1), and a freezing threshold for
    :class:`EvalConfig` at a few times that box, so that a runaway loop stops costing steps of a
    shared batch long before it would reach the default 1e6."""
    lb, ub = np.asarray(problem.x0_lb, float), np.asarray(problem.x0_ub, float)
    mid, half = (lb + ub) / 2, np.where(ub - lb > 1e-12, (ub - lb) / 2, 0.5)
    far = (1.0 + float(reach_box)) * half
    return mid, far, float(np.max(np.abs(mid) + 4 * far))


def policy_controller(policy):
    """Adapter: a learner Policy (evaluated in float64, no grad) as a numpy controller."""
    import torch

    pi = policy.to(torch.float64).eval()
    with torch.no_grad():
        u = pi.fused()  # the folded network (the same u to round-off, fewer operations per call)

    def c(t, x):
        with torch.no_grad():
            return u(float(t), torch.as_tensor(x, dtype=torch.float64)).numpy()

    c.breakpoints = pi.breakpoints()  # (K,) times [s] of kinks in t, or None (see simulate)
    return c


def policy_labels(policies: Sequence[str], labels: Sequence[str] | None = None) -> list[str]:
    """One name per policy file: ``labels`` in order if given (as many as policies, unique), else
    the file stems (made unique with primes)."""
    if labels:
        labels = [str(x).strip() for x in labels]
        if len(labels) != len(policies):
            raise ValueError(f"{len(labels)} labels for {len(policies)} policies: give one --label per --policy")
        for x in labels:
            if not x or "\n" in x or "|" in x:
                raise ValueError(f"label {x!r} must be non-empty, one line, without '|'")
        if len(set(labels)) != len(labels):
            raise ValueError(f"labels repeat: {labels}")
        return labels
    names: list[str] = []
    for path in policies:
        name = os.path.splitext(os.path.basename(path))[0]
        while name in names:
            name += "'"
        names.append(name)
    return names


# loader(path, problem) -> controller: reads a policy file that is not an oclearn checkpoint
Loader = Callable[[str, Any], Callable]


def load_policy_file(path: str, problem) -> Callable:
    """The controller of an oclearn policy checkpoint (:func:`policy_controller`, float64);
    ValueError if it was trained for another problem."""
    import torch

    pi = Policy.load(path, dtype=torch.float64)
    check_problem(pi.problem_desc, problem)
    return policy_controller(pi)


# file suffix -> why a loader is needed; files of these kinds are evaluated only through a loader
# that the caller passes (the evaluation never imports learner.rl, which depends on it)
NEEDS_LOADER = {".zip": "PPO models (.zip) need the rl extra and a loader: install it (pip install -e .[rl]) "
                        "and pass loaders={'.zip': learner.rl.ppo.PPOController}"}


def policy_loader(path: str, loaders: dict[str, Loader] | None = None) -> Loader | None:
    """The loader of the policy file ``path`` by its suffix: the one ``loaders`` maps it to, else
    None for an oclearn checkpoint (``.pt``, and any suffix not in :data:`NEEDS_LOADER`: the file
    is read as a checkpoint); ValueError for a suffix that needs a loader none was given for."""
    suffix = os.path.splitext(str(path))[1]
    if loaders and suffix in loaders:
        return loaders[suffix]
    if suffix in NEEDS_LOADER:
        raise ValueError(f"{path}: {NEEDS_LOADER[suffix]}")
    return None


def _check_job(cfg: EvalConfig, out: str, policies: Sequence[str], labels: Sequence[str] | None, data: str | None,
               initial_states: str | None, reference_costs: str | None) -> list[str]:
    """ValueError for inconsistent inputs of :func:`evaluate_policies`; returns the policies' labels."""
    check_output_dir(out, "report folder")
    names = policy_labels(policies, labels)
    clash = set(names) & set(cfg.baselines)
    if clash:
        raise ValueError(f"policy label {sorted(clash)[0]!r} is also a baseline's name: give another --label")
    if cfg.safety_filter:
        clash = set(names) & {f"{c} {FILTERED}" for c in [*names, *cfg.baselines]}
        if clash:
            raise ValueError(f"policy label {sorted(clash)[0]!r} is also a filtered controller's name: give another "
                             "--label")
    if (data is None) == (initial_states is None):
        raise ValueError("give either --data FILE.h5 or --initial-states FILE with --reference-costs FILE")
    if initial_states is not None and reference_costs is None:
        raise ValueError("--initial-states needs --reference-costs")
    for p in policies:
        if not os.path.isfile(p):
            raise ValueError(f"policy file not found: {p}")
    return names


def _job_problem(problem, ref: References, loaded: Sequence[Policy | Loader]):
    """The problem of the evaluation: ``problem`` (a Problem or a name), else the data file's,
    else the first oclearn checkpoint's; ValueError if none tells."""
    if isinstance(problem, str):
        return get_problem(problem)
    if problem is not None:
        return problem
    if ref.description is not None:
        return from_description(ref.description)
    pi = next((pi for pi in loaded if isinstance(pi, Policy)), None)
    if pi is None:
        raise ValueError("cannot tell the problem: give a policy or an ocfactory data file")
    return pi.make_problem()


def _check_references(ref: References, problem) -> None:
    """ValueError unless the reference states fit ``problem`` and can start a closed loop."""
    x0, t0 = ref.x0, ref.t0
    if x0.ndim != 2 or x0.shape[1] != problem.n:
        raise ValueError(f"initial states have {x0.shape[-1]} components but problem {problem.name} has n={problem.n}")
    if len(x0) == 0:
        raise ValueError("no converged reference solutions to compare against")
    if not np.all(np.isfinite(x0)):
        raise ValueError("initial states contain NaN or inf")
    if np.any(t0 >= problem.T):
        raise ValueError(f"start times must be < T = {problem.T:g}")


def _job_controllers(names: Sequence[str], policies: Sequence[str], loaded: Sequence[Policy | Loader], problem,
                     baselines: Sequence[str], t0: np.ndarray, cfg: EvalConfig | None = None) -> dict:
    """label -> controller: the policies (checkpoints checked against ``problem``, other files
    through their loaders), then the baselines (the LQR from the earliest start time); with
    ``cfg.safety_filter`` each of them also behind the safety filter (``NAME + CBF``,
    :class:`learner.model.safety.SafetyFilter`)."""
    controllers = {}
    for name, path, pi in zip(names, policies, loaded):
        if isinstance(pi, Policy):
            check_problem(pi.problem_desc, problem)
            controllers[name] = policy_controller(pi)
        else:
            controllers[name] = pi(path, problem)
    for b in baselines:
        controllers[b] = ZeroController(problem) if b == "zero" else LQRController(problem, t0=float(np.min(t0)))
    if not controllers:
        raise ValueError("nothing to evaluate: give --policy or --baselines")
    if cfg is not None and cfg.safety_filter:
        controllers.update({f"{name} {FILTERED}": SafetyFilter(c, problem, rate=cfg.safety_rate)
                            for name, c in list(controllers.items())})
    return controllers


def _trajectories(problem, controllers: dict, x0: np.ndarray, t0: np.ndarray, cfg: EvalConfig) -> dict | None:
    """Noise-free closed-loop states on 101 times of [t0, T] from the first ``cfg.n_plot`` states
    (for the report's plot), or None when there are none or their start times differ."""
    sel = np.arange(min(cfg.n_plot, len(x0)))
    if not len(sel) or not np.all(t0[sel] == t0[0]):
        return None
    tt = np.linspace(float(t0[0]), problem.T, 101)
    curves = {name: simulate(problem, c, x0[sel], float(t0[0]), 0.0, cfg, t_eval=tt).X
              for name, c in controllers.items()}
    return {"problem": problem, "t": tt, "curves": curves}


def evaluate_policies(policies: Sequence[str], data: str | None, out: str, config: EvalConfig | None = None, *,
                      labels: Sequence[str] | None = None, initial_states: str | None = None,
                      reference_costs: str | None = None, problem=None,
                      echo: Callable[[str], None] | None = print, command: str | None = None,
                      loaders: dict[str, Loader] | None = None) -> dict:
    """The ``oclearn evaluate`` job: check everything, load policies and references, evaluate,
    write the report into the folder ``out`` (see :func:`learner.evaluation.report.write_report`).

    ``loaders``: file suffix -> ``loader(path, problem) -> controller`` for policy files that are
    not oclearn checkpoints (:func:`policy_loader`), e.g. ``{".zip": PPOController}``.  Every input
    is checked before any closed loop runs; nothing is written unless the whole evaluation
    finishes. Returns :func:`evaluate_controllers`' dict plus "paths" of the files and "unscored" (the line on
    the states without a converged reference, which no ratio covers).
    """
    import torch

    cfg = (config or EvalConfig()).validate()
    names = _check_job(cfg, out, policies, labels, data, initial_states, reference_costs)
    kinds = [policy_loader(p, loaders) for p in policies]
    ref = load_reference(data or initial_states, reference_costs)
    loaded = [Policy.load(p, dtype=torch.float64) if k is None else k for p, k in zip(policies, kinds)]
    problem = _job_problem(problem, ref, loaded)
    _check_references(ref, problem)
    x0, t0, J_ref = ref.x0, ref.t0, ref.J
    controllers = _job_controllers(names, policies, loaded, problem, cfg.baselines, t0, cfg)
    if echo:
        echo(f"evaluating {len(controllers)} controllers at {len(cfg.noises)} noise levels on {len(x0)} states of "
             f"{problem.name} ({unscored_text(ref.dropped, len(x0) + ref.dropped, ref.unscored)})")
    try:
        with handled():  # Ctrl-C and SIGTERM
            ev = evaluate_controllers(problem, controllers, x0, t0, J_ref, cfg, defect=ref.defect, echo=echo)
            traj = _trajectories(problem, controllers, x0, t0, cfg)
    except KeyboardInterrupt:
        raise KeyboardInterrupt("interrupted; no report written: rerun the same command to evaluate again") from None
    meta = {"problem": problem.name, "problem_params": problem.params(), "data": data or initial_states,
            "policies": list(policies), "labels": names, "noises": list(cfg.noises), "dropped": ref.dropped,
            "unscored": {"count": ref.dropped, "of": len(x0) + ref.dropped, "by_reason": dict(ref.unscored)},
            "command": command}
    ev["paths"] = write_report(out, ev, x0, J_ref, meta, traj)
    ev["unscored"] = unscored_text(ref.dropped, len(x0) + ref.dropped, ref.unscored)
    return ev
