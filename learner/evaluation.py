"""Closed-loop evaluation of feedback controllers against reference optima (cost ratios).

A controller is any callable ``u = c(t, x)`` with t a float [s] and x (B, n) -> u (B, m)
(numpy).  :func:`simulate` integrates the whole batch of closed loops with scipy's DOP853 at a
tight tolerance (independent of the torch integrators used in training) with the running cost
as an extra state, and returns each state's total cost J = int L dt + M(x(T)).

Measurement noise (robustness): the controller sees x(t) + n(t), each component of n uniform
in [-sigma, sigma], held constant over intervals of 1 / noise_rate seconds (zero-order hold),
drawn from a seeded generator; with noise the integrator is classical RK4 with a few fixed
steps per hold interval (default 4 at 50 Hz: h = 5 ms).

A closed loop that blows up (non-finite or |x| > blowup) is frozen, and its cost and ratio
are reported as inf and counted, never crashing the run.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass

import numpy as np
from scipy.integrate import solve_ivp


@dataclass
class EvalConfig:
    """Settings of the evaluation integrator and of the measurement noise.

    rtol, atol: DOP853 tolerances (the training integrators use 1e-5).
    noise_rate: zero-order-hold rate [Hz] of the measurement noise.
    noise_substeps: fixed RK4 steps per hold interval when there is noise.
    blowup: a state component beyond this magnitude counts as blown up.
    seed: seed of the noise.
    """

    rtol: float = 1e-8
    atol: float = 1e-8
    noise_rate: float = 50.0
    noise_substeps: int = 4
    blowup: float = 1e6
    seed: int = 0


def simulate(problem, controller, x0: np.ndarray, t0: float | np.ndarray = 0.0, sigma: float = 0.0,
             config: EvalConfig | None = None, t_eval: np.ndarray | None = None):
    """Closed loops from x0 (B, n) on [t0, T]. Returns (J (B,), X (B, K, n) at t_eval or None).

    All states of the batch share t0 (a scalar); use :func:`evaluate_costs` for mixed t0.
    """
    cfg = config or EvalConfig()
    x0 = np.atleast_2d(np.asarray(x0, float))
    B, n = x0.shape
    t0 = float(t0)
    T = problem.T
    blown = np.zeros(B, bool)
    fL = _batched_dynamics(problem, B)

    def rhs_factory(noise):
        def rhs(t, y):
            Y = y.reshape(B, n + 1)
            x = Y[:, :n]
            bad = ~np.all(np.isfinite(x), axis=1) | (np.abs(x).max(axis=1) > cfg.blowup)
            blown[bad] = True
            xs = np.where(blown[:, None], 0.0, x)
            u = np.asarray(controller(t, xs + noise if noise is not None else xs), float)
            out = np.array(fL(xs.T, u.T)).T  # (B, n + 1): f and L
            out[blown] = 0.0
            out[~np.isfinite(out)] = 0.0
            return out.ravel()
        return rhs

    y = np.concatenate([x0, np.zeros((B, 1))], axis=1).ravel()
    Xs = [] if t_eval is not None else None
    if sigma > 0:
        # zero-order-held noise: classical RK4 with `noise_substeps` steps per hold interval (the
        # right-hand side is smooth inside each interval; adaptive restarts would dominate)
        rng = np.random.default_rng(cfg.seed)
        edges = np.append(np.arange(t0, T, 1.0 / cfg.noise_rate), T)
        for a, b in zip(edges[:-1], edges[1:]):
            rhs = rhs_factory(rng.uniform(-sigma, sigma, size=(B, n)))
            hs = (b - a) / cfg.noise_substeps
            for i in range(cfg.noise_substeps):
                t = a + i * hs
                if Xs is not None:
                    for te in t_eval[(t_eval >= t) & (t_eval < t + hs)]:
                        Xs.append(y.reshape(B, n + 1)[:, :n].copy())  # nearest grid value (hs << spacing)
                k1 = rhs(t, y)
                k2 = rhs(t + hs / 2, y + hs / 2 * k1)
                k3 = rhs(t + hs / 2, y + hs / 2 * k2)
                k4 = rhs(t + hs, y + hs * k3)
                y = y + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if Xs is not None and len(Xs) < len(t_eval):
            Xs.append(y.reshape(B, n + 1)[:, :n].copy())
        Xs = [np.stack(Xs, axis=0)] if Xs else Xs
    else:
        r = solve_ivp(rhs_factory(None), (t0, T), y, method="DOP853", rtol=cfg.rtol, atol=cfg.atol, t_eval=t_eval)
        if not r.success:  # should not happen with frozen blow-ups
            blown[:] = True
        elif Xs is not None:
            Xs.append(r.y.T.reshape(len(t_eval), B, n + 1)[:, :, :n])
        y = r.y[:, -1]
    Y = y.reshape(B, n + 1)
    J = Y[:, n] + problem.M(Y[:, :n])
    J = np.where(blown | ~np.isfinite(J), np.inf, J)
    X = None
    if Xs is not None:
        X = np.concatenate(Xs, axis=0).transpose(1, 0, 2) if Xs else np.zeros((B, 0, n))
    return J, X


_FL_CACHE: dict = {}


def _batched_dynamics(problem, B: int):
    """CasADi function (x (n, B), u (m, B)) -> ([f; L] (n + 1, B)), compiled once per size."""
    from factory.compiled import compiled

    key = (problem.key(), B)
    if key not in _FL_CACHE:
        _FL_CACHE[key] = compiled(problem).fL.map(B)
    return _FL_CACHE[key]


def evaluate_costs(problem, controller, x0: np.ndarray, t0: np.ndarray | float = 0.0, sigma: float = 0.0,
                   config: EvalConfig | None = None) -> np.ndarray:
    """Closed-loop costs (B,) for initial states x0 (B, n) with (possibly different) start times."""
    x0 = np.atleast_2d(np.asarray(x0, float))
    t0 = np.broadcast_to(np.asarray(t0, float), (len(x0),))
    J = np.empty(len(x0))
    for tv in np.unique(t0):
        sel = t0 == tv
        J[sel], _ = simulate(problem, controller, x0[sel], float(tv), sigma, config)
    return J


def ratio_stats(ratios: np.ndarray) -> dict:
    """mean, std, max, min, median, p90 of the finite ratios, plus counts (n, n_inf)."""
    r = np.asarray(ratios, float)
    fin = r[np.isfinite(r)]
    out = {"n": int(r.size), "n_inf": int(r.size - fin.size)}
    if fin.size == 0:
        return {**out, **{k: math.inf for k in ("mean", "std", "max", "min", "median", "p90")}}
    rs = np.where(np.isfinite(r), r, np.inf)  # blown-up states count as the worst
    method = "linear" if out["n_inf"] == 0 else "higher"  # no interpolation towards inf
    median, p90 = (float(np.percentile(rs, q, method=method)) for q in (50, 90))
    out.update(mean=float(fin.mean()) if out["n_inf"] == 0 else math.inf, std=float(fin.std()),
               max=float(rs.max()), min=float(fin.min()), median=median, p90=p90)
    return out


def load_reference(path: str, reference_costs: str | None = None):
    """Initial states, start times and optimal costs of converged reference solutions.

    ``path``: an ocfactory HDF5 file (x0, t0, J, status; rows with status != 0 are dropped and
    counted) or, with ``reference_costs``, a .npy/.csv file of initial states (N, n) and a
    .npy/.csv file of costs (N,).  Returns (problem description or None, x0, t0, J, dropped).
    """
    if reference_costs is None:
        from factory.dataset import read_dataset

        d = read_dataset(path, fields=["x0", "t0", "J", "status"])
        desc = {"problem": str(d["problem"]["problem"]), "params": d["problem"]["params"] or {}}
        x0, t0, J, status = d["x0"], d["t0"], d["J"], d["status"]
        ok = (status == 0) & np.isfinite(J)
        return desc, x0[ok], t0[ok], J[ok], int((~ok).sum())
    x0 = _read_array(path)
    J = _read_array(reference_costs).reshape(-1)
    x0 = np.atleast_2d(x0)
    if len(J) != len(x0):
        raise ValueError(f"{len(x0)} initial states but {len(J)} reference costs")
    ok = np.isfinite(J)
    return None, x0[ok], np.zeros(int(ok.sum())), J[ok], int((~ok).sum())


def _read_array(path: str) -> np.ndarray:
    try:
        if path.endswith(".npy"):
            return np.load(path).astype(float)
        return np.loadtxt(path, delimiter=",", ndmin=1).astype(float)
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read {path}: {e}") from None


def evaluate(problem, controllers: dict, x0, t0, J_ref, noises=(0.0,), config: EvalConfig | None = None,
             echo=None) -> dict:
    """Cost ratios of every controller at every noise level.

    controllers: name -> callable u(t, x).  Returns {"results": [{controller, sigma, stats,
    J (B,), ratio (B,), seconds}], "config": ...}.
    """
    cfg = config or EvalConfig()
    results = []
    for name, c in controllers.items():
        for s in noises:
            tic = time.perf_counter()
            J = evaluate_costs(problem, c, x0, t0, float(s), cfg)
            ratio = J / J_ref
            res = {"controller": name, "sigma": float(s), "stats": ratio_stats(ratio), "J": J, "ratio": ratio,
                   "seconds": time.perf_counter() - tic}
            results.append(res)
            if echo:
                st = res["stats"]
                echo(f"{name:>16} sigma={s:<6g} mean {st['mean']:.4g}  max {st['max']:.4g}  median "
                     f"{st['median']:.4g}  inf {st['n_inf']}  ({res['seconds']:.1f} s)")
    return {"results": results, "config": asdict(cfg)}


def policy_controller(policy):
    """Adapter: a learner Policy (evaluated in float64, no grad) as a numpy controller."""
    import torch

    pi = policy.to(torch.float64).eval()

    def c(t, x):
        with torch.no_grad():
            return pi(torch.full((len(x),), float(t), dtype=torch.float64),
                      torch.as_tensor(x, dtype=torch.float64)).numpy()

    return c


def run_evaluation(policies: list[str], data: str | None, out: str, noises=(0.0,), baselines=("zero", "lqr"),
                   seed: int = 0, initial_states: str | None = None, reference_costs: str | None = None,
                   problem=None, n_plot: int = 3, config: EvalConfig | None = None, echo=print,
                   command: str | None = None) -> dict:
    """The ``oclearn evaluate`` job: load policies and references, evaluate, write the report."""
    from factory.problems import from_description, get_problem

    from .lqr import LQRController, ZeroController
    from .policy import Policy
    from .report import write_report

    if (data is None) == (initial_states is None):
        raise ValueError("give either --data FILE.h5 or --initial-states FILE with --reference-costs FILE")
    if initial_states is not None and reference_costs is None:
        raise ValueError("--initial-states needs --reference-costs")
    desc, x0, t0, J_ref, dropped = load_reference(data or initial_states, reference_costs)
    loaded = []
    for p in policies:
        if not os.path.exists(p):
            raise ValueError(f"policy file not found: {p}")
        loaded.append((p, Policy.load(p, dtype=__import__("torch").float64)))
    if problem is None:
        if desc is not None:
            problem = from_description(desc)
        elif loaded:
            problem = loaded[0][1].make_problem()
        else:
            raise ValueError("cannot tell the problem: give a policy or an ocfactory data file")
    elif isinstance(problem, str):
        problem = get_problem(problem)
    if x0.ndim != 2 or x0.shape[1] != problem.n:
        raise ValueError(f"initial states have {x0.shape[-1]} components but problem {problem.name} has n={problem.n}")
    if len(x0) == 0:
        raise ValueError("no converged reference solutions to compare against")
    cfg = config or EvalConfig(seed=seed)
    cfg.seed = seed
    controllers = {}
    names = set()
    for path, pi in loaded:
        from .policy import check_problem

        check_problem(pi.problem_desc, problem)
        name = os.path.splitext(os.path.basename(path))[0]
        while name in names:
            name += "'"
        names.add(name)
        controllers[name] = policy_controller(pi)
    for b in baselines:
        if b == "zero":
            controllers["zero"] = ZeroController(problem)
        elif b == "lqr":
            t0s = float(np.min(t0)) if len(t0) else 0.0
            controllers["lqr"] = LQRController(problem, t0=t0s)
        elif b:
            raise ValueError(f"unknown baseline {b!r} (zero, lqr)")
    if not controllers:
        raise ValueError("nothing to evaluate: give --policy or --baselines")
    if echo:
        echo(f"evaluating {len(controllers)} controllers on {len(x0)} states of {problem.name} "
             f"({dropped} unconverged references dropped)")
    ev = evaluate(problem, controllers, x0, t0, J_ref, noises, cfg, echo=echo)
    sel = np.arange(min(n_plot, len(x0)))
    traj = None
    if len(sel) and np.all(t0[sel] == t0[0]):
        tt = np.linspace(float(t0[0]), problem.T, 101)
        curves = {name: simulate(problem, c, x0[sel], float(t0[0]), 0.0, cfg, t_eval=tt)[1]
                  for name, c in controllers.items()}
        traj = {"problem": problem, "t": tt, "curves": curves}
    meta = {"problem": problem.name, "problem_params": problem.params(), "data": data or initial_states,
            "policies": policies, "noises": list(map(float, noises)), "dropped": dropped,
            "command": command}
    paths = write_report(out, ev, x0, J_ref, meta, traj)
    ev["paths"] = paths
    return ev
