"""Closed-loop evaluation: exact LQR ratio 1, baselines, blow-ups, reports, CLI."""
import json

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from factory import solve
from factory.problems import LinearQuadratic, get_problem
from learner.evaluation.closed_loop import EvalConfig, closed_loop_costs, evaluate_policies, ratio_stats, simulate
from learner.model.lqr import LQRController, ZeroController, linearise


def _reference_file(path, problem, x0s, **kw):
    sols = [solve(problem, x0, **kw) for x0 in x0s]
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "ocfactory-trajectories"
        d = problem.describe()
        f.attrs["problem"] = d["problem"]
        f.attrs["problem_params"] = json.dumps(d["params"])
        f["x0"] = np.array(x0s)
        f["t0"] = np.zeros(len(x0s))
        f["J"] = np.array([s.J for s in sols])
        f["status"] = np.array([0 if s.success else 1 for s in sols], dtype=np.int8)
    return sols


def test_lqr_is_optimal_on_lq_toy():
    p = LinearQuadratic()
    x0 = p.sample_x0(8, 0)
    c = LQRController(p)
    np.testing.assert_allclose(c.P(0.0), p.riccati(0.0), rtol=1e-7, atol=1e-9)
    J = closed_loop_costs(p, c, x0)
    J_star = np.array([p.optimal_cost(x) for x in x0])
    np.testing.assert_allclose(J / J_star, 1.0, atol=1e-6)


def test_linearisation_of_satellite():
    p = get_problem("sat")
    A, B, Q, R, S, Qf = linearise(p)
    np.testing.assert_allclose(np.diag(Q), [0.5] * 3 + [5.0] * 3)
    np.testing.assert_allclose(R, 0.25 * np.eye(3))
    np.testing.assert_allclose(Qf, 0.5 * np.eye(6))
    np.testing.assert_allclose(A[:3, 3:], np.eye(3), atol=1e-12)


def test_zero_control_of_satellite_is_far_from_optimal():
    p = get_problem("sat")
    x0 = p.sample_x0(3, 1)
    J_star = np.array([solve(p, x).J for x in x0])
    J0 = closed_loop_costs(p, ZeroController(p), x0)
    Jl = closed_loop_costs(p, LQRController(p), x0)
    assert np.all(J0 / J_star > 5)
    assert np.all(Jl / J_star >= 1 - 1e-6) and np.all(Jl / J_star < 1.5)


def test_exploding_controller_is_counted_not_crashing():
    p = get_problem("quad", domain="small", T=4.0)
    x0 = p.sample_x0(3, 2)

    def bad(t, x):  # positive feedback on the altitude: blows up
        u = np.tile(p.u_d, (len(x), 1))
        u[:, 0] += 1e3 * x[:, 2] * (np.arange(len(x)) == 0)
        return u

    J, _ = simulate(p, bad, x0, config=EvalConfig(blowup=1e4))
    assert np.isinf(J[0]) and np.all(np.isfinite(J[1:]))
    st = ratio_stats(J / 1.0)
    assert st["n_inf"] == 1 and st["mean"] == np.inf and st["max"] == np.inf


def test_noise_is_seeded_and_hurts():
    p = get_problem("sat", T=5.0)
    x0 = p.sample_x0(2, 3)
    c = LQRController(p)
    a = closed_loop_costs(p, c, x0, sigma=0.05, config=EvalConfig(seed=1, noise_rate=10))
    b = closed_loop_costs(p, c, x0, sigma=0.05, config=EvalConfig(seed=1, noise_rate=10))
    c0 = closed_loop_costs(p, c, x0, config=EvalConfig(rtol=1e-7, atol=1e-7))
    np.testing.assert_allclose(a, b)
    assert np.all(a > c0)


def test_report_files_and_cli(tmp_path):
    p = get_problem("sat", T=5.0)
    x0s = p.sample_x0(3, 4)
    data = tmp_path / "val.h5"
    _reference_file(data, p, x0s)
    from learner import Policy

    pi = Policy.for_problem(p, x_lb=p.x0_lb, x_ub=p.x0_ub, width=8, depth=1)
    pol = tmp_path / "untrained.pt"
    pi.save(pol)
    from cli import learn_app

    out = tmp_path / "rep"
    r = CliRunner().invoke(learn_app, ["evaluate", "--policy", str(pol), "--data", str(data), "--out", str(out),
                                       "--noise", "0,0.01", "--rtol", "1e-7", "--noise-rate", "10"])
    assert r.exit_code == 0, r.output
    rep = json.loads((out / "report.json").read_text())
    names = {(x["controller"], x["sigma"]) for x in rep["results"]}
    assert names == {(c, s) for c in ("untrained", "zero", "lqr") for s in (0.0, 0.01)}
    lqr = next(x for x in rep["results"] if x["controller"] == "lqr" and x["sigma"] == 0)
    assert 1 <= lqr["stats"]["mean"] < 1.5
    assert (out / "cdf_sigma0.png").exists() and (out / "cdf_sigma0.01.png").exists()
    assert (out / "trajectories.png").exists()
    lines = (out / "costs.csv").read_text().splitlines()
    assert len(lines) == 1 + 3 * 6
    assert "| lqr |" in (out / "report.md").read_text()


def test_cli_bad_input(tmp_path):
    from cli import learn_app

    r = CliRunner().invoke(learn_app, ["evaluate", "--data", str(tmp_path / "missing.h5")])
    assert r.exit_code == 2
    r = CliRunner().invoke(learn_app, ["evaluate", "--data", "x.h5", "--initial-states", "y.npy"])
    assert r.exit_code == 2 and "either" in r.output
    np.save(tmp_path / "x0.npy", np.zeros((2, 6)))
    np.save(tmp_path / "J.npy", np.ones(3))
    r = CliRunner().invoke(learn_app, ["evaluate", "--initial-states", str(tmp_path / "x0.npy"),
                                       "--reference-costs", str(tmp_path / "J.npy"), "--problem", "sat"])
    assert r.exit_code == 2 and "reference costs" in r.output


def test_reference_states_files(tmp_path):
    p = get_problem("sat")
    x0 = p.sample_x0(2, 5)
    J = np.array([solve(p, x).J for x in x0])
    np.save(tmp_path / "x0.npy", x0)
    np.savetxt(tmp_path / "J.csv", J, delimiter=",")
    ev = evaluate_policies([], None, str(tmp_path / "r"), EvalConfig(rtol=1e-7, atol=1e-7, baselines=("lqr",)),
                           initial_states=str(tmp_path / "x0.npy"), reference_costs=str(tmp_path / "J.csv"),
                           problem="sat", echo=None)
    assert ev["results"][0]["stats"]["n"] == 2


def test_batched_evaluation_matches_single_states():
    p = get_problem("quad", domain="small")
    c = LQRController(p)
    x0 = p.sample_x0(6, 7)
    Jb, _ = simulate(p, c, x0, config=EvalConfig(rtol=1e-10, atol=1e-10))
    Js = [simulate(p, c, x[None], config=EvalConfig(rtol=1e-12, atol=1e-12))[0][0] for x in x0]
    np.testing.assert_allclose(Jb, Js, rtol=1e-8)


# ----------------------------------------------------------------------------- control bounds, references
def _bounded_references(n=3):
    p = get_problem("sat", T=5.0, u_max=0.5)
    x0 = p.sample_x0(n, 4)
    sols = [solve(p, x) for x in x0]
    assert all(s.success for s in sols)
    return p, x0, np.array([s.J for s in sols]), np.array([s.defect for s in sols])


def test_controls_are_saturated_to_the_bounds():
    p, x0, J_star, defect = _bounded_references()
    lqr = LQRController(p)
    u = lqr(0.0, x0)
    assert np.all(np.abs(u) <= 0.5) and np.any(np.abs(u) == 0.5)  # the bound is active
    free = LQRController(get_problem("sat", T=5.0))  # designed without bounds, not saturating itself
    assert np.any(np.abs(free(0.0, x0)) > 0.5)
    cfg = EvalConfig(rtol=1e-8, atol=1e-8)
    for c in (lqr, free):  # evaluation applies the bounds to any controller
        ratio = closed_loop_costs(p, c, x0, config=cfg) / J_star
        assert np.all(ratio >= 1 - (1e-6 + defect)), ratio
    np.testing.assert_allclose(closed_loop_costs(p, free, x0, config=cfg), closed_loop_costs(p, lqr, x0, config=cfg))


def test_problem_saturate_clips_where_bounds_are_set():
    inf = np.inf
    quad = get_problem("quad", u_lb=[0.0, -inf, -inf, -inf], u_ub=[inf, inf, inf, 0.5])
    u = np.array([[-1.0, -2.0, 3.0, 4.0], [1.0, 2.0, -3.0, 0.1]])
    np.testing.assert_array_equal(quad.saturate(u), [[0.0, -2.0, 3.0, 0.5], [1.0, 2.0, -3.0, 0.1]])
    np.testing.assert_array_equal(quad.saturate(u[0]), [0.0, -2.0, 3.0, 0.5])  # (m,)
    free = get_problem("sat")
    assert free.saturate(u) is u  # no bounds: unchanged


def test_simulate_saturates_once_per_right_hand_side(monkeypatch):
    p, x0, _, _ = _bounded_references()
    calls = {"saturate": 0, "controller": 0}
    real = type(p).saturate

    def counted(self, u):
        calls["saturate"] += self is p  # the simulated problem's bounds
        return real(self, u)

    monkeypatch.setattr(type(p), "saturate", counted)
    lqr, free = LQRController(p), LQRController(get_problem("sat", T=5.0))
    for c in (lqr, free, lambda t, x: free(t, x)):  # saturating itself / to another problem / plain callable
        calls.update(saturate=0, controller=0)

        def wrapped(t, x, c=c):
            calls["controller"] += 1
            return c(t, x)

        wrapped.saturates, wrapped.problem = getattr(c, "saturates", False), getattr(c, "problem", None)
        simulate(p, wrapped, x0[:1], config=EvalConfig(rtol=1e-6, atol=1e-6))
        assert calls["controller"] > 0 and calls["saturate"] == calls["controller"], (c, calls)


def test_ratios_below_one_count_as_reference_not_optimal(capsys):
    from learner.evaluation.closed_loop import evaluate_controllers
    from learner.evaluation.report import markdown_table

    p, x0, J_bounded, defect = _bounded_references()
    free = get_problem("sat", T=5.0)  # without bounds the LQR beats the bounded optimum: not a better controller
    ev = evaluate_controllers(free, {"lqr": LQRController(free)}, x0, np.zeros(3), J_bounded,
                              EvalConfig(rtol=1e-8, atol=1e-8), defect=defect, echo=None)
    st = ev["results"][0]["stats"]
    assert st["n_ref_not_optimal"] == 3 and st["min"] < 1
    assert "| ref. not optimal |" in markdown_table(ev["results"]).splitlines()[0]
    assert ratio_stats(np.array([1.0, 1 - 1e-7, 0.9]))["n_ref_not_optimal"] == 1
    assert ratio_stats(np.array([0.99]), tol=np.array([0.02]))["n_ref_not_optimal"] == 0  # within the defect


def test_report_lists_reference_not_optimal(tmp_path):
    from learner.evaluation.closed_loop import evaluate_controllers
    from learner.evaluation.report import write_report

    p = LinearQuadratic()
    x0 = p.sample_x0(2, 0)
    J_star = np.array([p.optimal_cost(x) for x in x0])
    ev = evaluate_controllers(p, {"lqr": LQRController(p)}, x0, np.zeros(2), J_star * 1.5,
                              EvalConfig(rtol=1e-8, atol=1e-8), echo=None)
    write_report(str(tmp_path / "r"), ev, x0, J_star * 1.5, {"problem": "lq"})
    md = (tmp_path / "r" / "report.md").read_text()
    assert "Reference not optimal" in md and "lqr, sigma 0: 2 states" in md
    assert not [f for f in (tmp_path / "r").iterdir() if ".tmp" in f.name]  # atomic writes leave no temp files


# ----------------------------------------------------------------------------- options, labels, progress, Ctrl-C
@pytest.mark.parametrize("bad", [dict(rtol=0.0), dict(rtol=float("nan")), dict(atol=-1e-8), dict(rtol=1e-20),
                                 dict(noises=(float("nan"),)), dict(noises=(float("inf"),)), dict(noises=(-0.1,)),
                                 dict(noises=()), dict(noises=(0.0, 0.0)), dict(noise_rate=0.0),
                                 dict(noise_rate=float("inf")), dict(noise_substeps=0), dict(baselines=("pid",)),
                                 dict(baselines=("lqr", "lqr")), dict(blowup=0.0), dict(seed=-1), dict(n_plot=-1)])
def test_eval_config_refuses_bad_settings(bad):
    with pytest.raises(ValueError):
        EvalConfig(**bad).validate()


def test_cli_takes_its_defaults_from_eval_config():
    import typer

    from cli import learn_app

    params = {p.name: p for p in typer.main.get_command(learn_app).commands["evaluate"].params}
    cfg = EvalConfig()
    assert all(params[k].default is None for k in ("rtol", "noise", "baselines", "seed", "noise_rate"))
    assert f"(default: {cfg.rtol:g})" in params["rtol"].help and cfg.rtol == cfg.atol == 1e-10
    assert f"(default: {cfg.noise_rate:g})" in params["noise_rate"].help
    assert f"(default: {cfg.seed})" in params["seed"].help
    assert f"(default: {','.join(cfg.baselines)})" in params["baselines"].help
    assert f"(default: {','.join(f'{s:g}' for s in cfg.noises)})" in params["noise"].help


def _lq_reference(tmp_path):
    p = LinearQuadratic()
    x0 = p.sample_x0(2, 0)
    np.save(tmp_path / "x0.npy", x0)
    np.save(tmp_path / "J.npy", np.array([p.optimal_cost(x) for x in x0]))
    from learner import Policy

    pol = tmp_path / "pol.pt"
    Policy.for_problem(p, x_lb=p.x0_lb, x_ub=p.x0_ub, width=4, depth=1).save(pol)
    return ["--initial-states", str(tmp_path / "x0.npy"), "--reference-costs", str(tmp_path / "J.npy"),
            "--problem", "lq", "--rtol", "1e-7"], str(pol)


def test_cli_labels_name_the_policies(tmp_path):
    from cli import learn_app

    args, pol = _lq_reference(tmp_path)
    out = tmp_path / "rep"
    r = CliRunner().invoke(learn_app, ["evaluate", *args, "--policy", pol, "--label", "SL (3 x 4)",
                                       "--policy", pol, "--label", "copy", "--out", str(out), "--baselines", ""])
    assert r.exit_code == 0, r.output
    rep = json.loads((out / "report.json").read_text())
    assert [x["controller"] for x in rep["results"]] == ["SL (3 x 4)", "copy"]
    for extra in (["--policy", pol, "--label", "one"], ["--label", "a", "--label", "a", "--policy", pol],
                  ["--label", "zero"]):
        r = CliRunner().invoke(learn_app, ["evaluate", *args, "--policy", pol, *extra, "--out", str(tmp_path / "x")])
        assert r.exit_code == 2 and r.output.count("error:") == 1, r.output
        assert not (tmp_path / "x").exists()


def test_progress_lines_per_controller_and_noise_level_without_a_terminal(capsys):
    from learner.evaluation.closed_loop import evaluate_controllers

    p = LinearQuadratic()
    x0 = p.sample_x0(2, 0)
    J_star = np.array([p.optimal_cost(x) for x in x0])
    evaluate_controllers(p, {"zero": ZeroController(p), "lqr": LQRController(p)}, x0, np.zeros(2), J_star,
                         EvalConfig(rtol=1e-7, atol=1e-7, noises=(0.0, 0.01), noise_rate=5), echo=print)
    err = capsys.readouterr().err.splitlines()
    for name in ("zero", "lqr"):
        for s in ("0 ", "0.01"):
            assert any(line.strip().startswith(name) and f"sigma={s}" in line for line in err), err
    assert any(line.startswith("evaluate: 4/4 (100%)") for line in err), err


@pytest.mark.parametrize("sig", [None, "SIGTERM"])
def test_ctrl_c_during_evaluate_exits_130_and_writes_nothing(tmp_path, monkeypatch, sig):
    import os
    import signal

    import learner.evaluation.closed_loop as evaluation
    from cli import learn_app

    args, pol = _lq_reference(tmp_path)

    def interrupted(*a, **kw):
        if sig is None:
            raise KeyboardInterrupt
        os.kill(os.getpid(), getattr(signal, sig))
        raise AssertionError(f"{sig} did not stop the evaluation")

    monkeypatch.setattr(evaluation, "closed_loop_costs", interrupted)
    r = CliRunner().invoke(learn_app, ["evaluate", *args, "--out", str(tmp_path / "rep")])
    assert r.exit_code == 130 and "error: interrupted" in r.output and "rerun" in r.output, r.output
    assert "Traceback" not in r.output and not (tmp_path / "rep").exists()


def test_report_folder_must_be_a_folder(tmp_path):
    from cli import learn_app

    args, _ = _lq_reference(tmp_path)
    (tmp_path / "file").write_text("keep")
    for out in (str(tmp_path / "file"), "/dev/null", str(tmp_path / "missing" / "rep")):
        r = CliRunner().invoke(learn_app, ["evaluate", *args, "--out", out])
        assert r.exit_code == 2 and "error:" in r.output, r.output
    assert (tmp_path / "file").read_text() == "keep" and not (tmp_path / "missing").exists()


def test_policy_files_without_a_built_in_loader_need_one(tmp_path):
    """The evaluation reads oclearn checkpoints itself; other kinds (a PPO model .zip) only
    through a loader the caller passes by suffix, and without one it refuses before any work."""
    p = LinearQuadratic()
    x0 = p.sample_x0(2, 0)
    np.save(tmp_path / "x0.npy", x0)
    np.save(tmp_path / "J.npy", np.array([p.optimal_cost(x) for x in x0]))
    model = tmp_path / "model.zip"
    model.write_bytes(b"not read by the evaluation")
    kw = dict(initial_states=str(tmp_path / "x0.npy"), reference_costs=str(tmp_path / "J.npy"), problem="lq",
              echo=None)
    cfg = EvalConfig(rtol=1e-7, atol=1e-7, baselines=())
    with pytest.raises(ValueError, match=r"model\.zip: PPO models \(\.zip\) need the rl extra and a loader"):
        evaluate_policies([str(model)], None, str(tmp_path / "r"), cfg, **kw)
    assert not (tmp_path / "r").exists()
    seen = []

    def loader(path, problem):
        seen.append((path, problem.name))
        return ZeroController(problem)

    ev = evaluate_policies([str(model)], None, str(tmp_path / "r"), cfg, loaders={".zip": loader}, **kw)
    assert seen == [(str(model), p.name)]
    assert [r["controller"] for r in ev["results"]] == ["model"]
    J_zero = closed_loop_costs(p, ZeroController(p), x0, config=cfg)
    np.testing.assert_array_equal(ev["results"][0]["J"], J_zero)


def test_plot_functions_return_figures_and_draw_into_given_axes(tmp_path):
    """The plots are Figures drawn into the caller's Axes / Figure; the PNG writers use Figures
    of their own (nothing left open in pyplot, no backend chosen for the caller)."""
    from types import SimpleNamespace

    import matplotlib
    from matplotlib.figure import Figure

    from factory.solver.plotting import plot_solution, solution_figure
    from learner.evaluation.report import cdf_figure, plot_cdfs, plot_trajectories, trajectories_figure

    backend = matplotlib.rcParams["backend"]
    results = [{"controller": "a", "sigma": 0.0, "ratio": np.array([1.0, 1.5, np.inf])},
               {"controller": "b", "sigma": 0.1, "ratio": np.array([2.0, 3.0, 4.0])}]
    fig = Figure()
    ax = fig.subplots()
    assert cdf_figure(results, 0.0, ax) is fig
    assert len(ax.lines) == 1 and ax.get_xscale() == "log"
    t = np.linspace(0.0, 1.0, 5)
    curves = {"a": np.ones((2, 5, 3)), "b": 2 * np.ones((2, 5, 3))}
    fig = Figure()
    assert trajectories_figure(None, t, curves, fig) is fig
    assert len(fig.axes) == 2 and all(len(a.lines) == 2 for a in fig.axes)
    p = get_problem("sat")
    sol = SimpleNamespace(problem=p, t=t, x=np.zeros((5, p.n)), u=np.zeros((5, p.m)), J=1.0, status="ok")
    fig = Figure()
    axes = fig.subplots(2, 1)
    assert solution_figure(sol, axes) is fig
    assert len(axes[0].lines) == p.n and len(axes[1].lines) == p.m

    import matplotlib.pyplot as plt

    open_before = plt.get_fignums()
    paths = plot_cdfs(str(tmp_path), results)
    assert sorted(paths) == ["cdf_0", "cdf_0.1"]
    plot_trajectories(str(tmp_path / "traj.png"), None, t, curves)
    plot_solution(sol, str(tmp_path / "sol.png"))
    for f in [*paths.values(), tmp_path / "traj.png", tmp_path / "sol.png"]:
        assert open(f, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    assert plt.get_fignums() == open_before
    assert matplotlib.rcParams["backend"] == backend
