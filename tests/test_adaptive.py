"""IVP-enhanced adaptive sampling: a tiny real run, its data, and resume."""
import json

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from cli import learn_app
from factory.problems import get_problem
from learner import Policy
from learner.workflows.adaptive import AdaptiveConfig, reached_states

ARGS = ["adaptive", "--problem", "quad", "--domain", "small", "--T", "4", "--n", "5", "--grid", "0,2,3,4",
        "--jobs", "1", "--epochs", "15", "--later-epochs", "5", "--N", "10", "--points", "11", "--width", "16",
        "--depth", "2", "--reach-box", "1e3", "--policy-guesses",  # the barely trained policy lets the
        "--quiet"]  # quadrotor fall


def test_tiny_adaptive_run(tmp_path):
    out = tmp_path / "run"
    r = CliRunner().invoke(learn_app, ARGS + ["--out", str(out)])
    assert r.exit_code == 0, r.output
    p = get_problem("quad", domain="small", T=4.0)
    x0 = p.sample_x0(5, 0)
    for k, tk in enumerate([0.0, 2.0, 3.0]):
        with h5py.File(out / f"data_round{k}.h5", "r") as f:
            assert np.all(f["t0"][:] == tk)
            assert np.all(f["round"][:] == k)
            assert sorted(f["origin"][:]) == list(range(5))  # each continues one initial state
            assert np.allclose(f["t"][:, 0], tk) and np.allclose(f["t"][:, -1], 4.0)
            if k == 0:
                np.testing.assert_allclose(f["x0"][:], x0[f["origin"][:]])
            else:  # the states reached by round k-1's policy at t_k
                pol = Policy.load(out / f"policy_round{k - 1}.pt")
                reached = reached_states(p, pol, x0, tk, reach_box=1e3)
                np.testing.assert_allclose(f["x0"][:], reached[f["origin"][:]], rtol=1e-6, atol=1e-8)
                # solved from that policy's closed loops (the guard may add cold solves; a loop of this
                # barely trained policy from which IPOPT fails leaves its state to the cold strategy)
                codes = json.loads(f.attrs["method_codes"])
                assert {codes[str(c)] for c in f["method"][:]} & {"guess", "guess+cold"}
                req = json.loads(f.attrs["requests"])[0]
                assert req["guesses"]["source"] == f"policy_round{k - 1}.pt"
    with h5py.File(out / "train_round2.h5", "r") as f:
        assert len(f["x0"]) == 15 and sorted(set(f["round"][:])) == [0, 1, 2]
    meta = json.loads((out / "adaptive.json").read_text())
    assert all(meta["timings"][f"round{k}"]["trained"] for k in range(3))
    assert (out / "final.pt").exists()
    final = Policy.load(out / "final.pt")
    assert (final.width, final.depth) == (16, 2)
    # a rerun resumes: nothing left to do, same final policy
    before = (out / "final.pt").read_bytes()
    r = CliRunner().invoke(learn_app, ARGS + ["--out", str(out)])
    assert r.exit_code == 0 and r.output.count("done (kept") == 3
    assert (out / "final.pt").read_bytes() == before
    # a record of the version before the stage layer (rounds "trained", the final policy named at
    # the top) resumes the same way
    meta = json.loads((out / "adaptive.json").read_text())
    legacy = {"settings": meta["settings"], "final": str(out / "final.pt"),
              "timings": {k: {f: v for f, v in e.items() if f not in ("done", "seconds")}
                          for k, e in meta["timings"].items() if k != "final"}}
    (out / "adaptive.json").write_text(json.dumps(legacy, indent=2))
    r = CliRunner().invoke(learn_app, ARGS + ["--out", str(out)])
    assert r.exit_code == 0 and r.output.count("done (kept") == 3, r.output
    assert (out / "final.pt").read_bytes() == before
    # fine-tuning added afterwards: the rounds are kept, only the fine-tuning runs; changing the
    # fine-tuning settings redoes only the fine-tuning
    ft = ["--finetune-iters", "2", "--finetune-batch", "8"]
    r = CliRunner().invoke(learn_app, ARGS + ["--out", str(out)] + ft)
    assert r.exit_code == 0 and r.output.count("done (kept") == 3, r.output
    assert Policy.read_checkpoint(out / "final.pt")["history"]["finetune"]["config"]["loss"] == "log"
    r = CliRunner().invoke(learn_app, ARGS + ["--out", str(out)] + ft + ["--finetune-loss", "mean"])
    assert r.exit_code == 0 and r.output.count("done (kept") == 3, r.output
    assert "the rounds are kept, finetune redone" in r.output
    assert Policy.read_checkpoint(out / "final.pt")["history"]["finetune"]["config"]["loss"] == "mean"
    # a run of an earlier version, whose records lack an option added since (off: None), is not redone
    meta = json.loads((out / "adaptive.json").read_text())
    assert meta["settings"]["finetune"].pop("chunk") is None
    (out / "adaptive.json").write_text(json.dumps(meta))
    before = (out / "final.pt").read_bytes()
    r = CliRunner().invoke(learn_app, ARGS + ["--out", str(out)] + ft + ["--finetune-loss", "mean"])
    assert r.exit_code == 0 and "redone" not in r.output and (out / "final.pt").read_bytes() == before, r.output
    # a polish stage added before the fine-tuning: both redone, on top of the kept rounds
    r = CliRunner().invoke(learn_app, ARGS + ["--out", str(out), "--polish-epochs", "4"] + ft)
    assert r.exit_code == 0 and "polish / finetune settings changed" in r.output, r.output
    h = Policy.read_checkpoint(out / "final.pt")["history"]
    assert h["pretrain"]["epochs_done"] == 4 and h["pretrain"]["config"]["lr_step"] == 1
    assert h["pretrain"]["data"].endswith("train_round2.h5") and "finetune" in h
    assert Policy.read_checkpoint(out / "polished.pt")["history"]["pretrain"]["config"]["lr"] == 1e-3
    # other settings are refused
    r = CliRunner().invoke(learn_app, ARGS[:-1] + ["--seed", "3", "--out", str(out)])
    assert r.exit_code == 2 and "other settings" in r.output


def test_bad_network_is_refused_before_any_solve(tmp_path):
    r = CliRunner().invoke(learn_app, ARGS + ["--out", str(tmp_path / "run"), "--activation", "sigmoidal"])
    assert r.exit_code == 2 and "activation" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "run" / "data_round0.h5").exists()


def test_bad_grid():
    with pytest.raises(ValueError, match="grid"):
        AdaptiveConfig(grid=(0, 5, 3, 16)).validate(16.0)
    with pytest.raises(ValueError, match="grid"):
        AdaptiveConfig(grid=(0, 10)).validate(16.0)
    with pytest.raises(ValueError, match="grid"):
        AdaptiveConfig(grid=(0, float("nan"), 16)).validate(16.0)


@pytest.mark.parametrize("extra,msg", [
    (["--finetune-iters", "2", "--finetune-loss", "foo"], "unknown finetune.loss 'foo'"),
    (["--finetune-loss", "mean"], "--finetune-loss needs --finetune-iters"),
    (["--polish-lr", "1e-3"], "--polish-lr needs --polish-epochs"),
    (["--epochs", "0"], "sl.epochs must be an integer >= 1"),
    (["--later-epochs", "0"], "later_epochs must be"),
    (["--polish-epochs", "4", "--polish-lr", "nan"], "polish lr must be a finite number"),
    (["--finetune-iters", "2", "--finetune-lr", "-1"], "finetune.lr must be > 0"),
    (["--grid", "0,nan,4"], "grid must increase from 0 to T=4"),
    (["--n", "0"], "n must be an integer >= 1"),
])
def test_every_stage_is_checked_before_round_0(tmp_path, monkeypatch, extra, msg):
    import factory.run.generate

    monkeypatch.setattr(factory.run.generate, "generate", lambda *a, **k: pytest.fail("round 0 started"))
    args = [a for a in ARGS]
    for opt in ("--grid", "--n"):  # replace, not repeat, an option of ARGS
        if opt in extra:
            i = args.index(opt)
            del args[i:i + 2]
    r = CliRunner().invoke(learn_app, args + ["--out", str(tmp_path / "run")] + extra)
    assert r.exit_code == 2 and r.output == f"error: {r.output[7:]}" and msg in r.output, r.output
    assert r.output.count("\n") == 1 and not (tmp_path / "run").exists()


def test_adaptive_output_folder_is_checked(tmp_path):
    (tmp_path / "file").write_text("x")
    r = CliRunner().invoke(learn_app, ARGS + ["--out", str(tmp_path / "file")])
    assert r.exit_code == 2 and "not a directory" in r.output
    r = CliRunner().invoke(learn_app, ARGS + ["--out", str(tmp_path / "missing" / "run")])
    assert r.exit_code == 2 and "does not exist" in r.output


def test_fit_runs_the_whole_recipe_and_resumes(tmp_path):
    """`oclearn fit`: adaptive rounds, polish, fine-tuning, a test set with restarts, evaluation
    with baselines, fit.json with the compute used; a rerun resumes (nothing solved again)."""
    import json

    out = tmp_path / "fit"
    args = ["fit", "-p", "lq", "--out", str(out), "--n", "4", "--jobs", "1", "--epochs", "5",
            "--later-epochs", "2", "--polish-epochs", "4", "--finetune-iters", "2", "--finetune-batch", "16",
            "--n-test", "3", "--n-sweep", "40", "--restarts", "2", "--recipe", "adaptive", "--anchors"]
    r = CliRunner().invoke(learn_app, args)
    assert r.exit_code == 0, r.output
    s = json.loads((out / "fit.json").read_text())
    assert s["reference"]["converged"] and s["reference"]["checks"][0]["change_to_2N"] <= 1e-5
    assert s["sweep"]["n"] == 40 and 0 <= s["sweep"]["diverged"] <= 40 and s["sweep"]["median"] > 0
    # the per-state criterion: every sweep state solved (or counted unscored), each loop against its own J*
    ps = s["sweep"]["per_state"]
    assert ps["scored"] + ps["unscored"] == 40 and ps["served"] + ps["not_served"] == ps["scored"]
    assert 1 - 1e-6 <= ps["ratio_median"] <= ps["ratio_max"] and "per state" in r.output
    # flagged sweep states are solved and scored against their optima
    from learner.workflows.fit import FitConfig, check_flagged

    prob = get_problem("lq")
    c = check_flagged(prob, s["final"], prob.sample_x0(2, 7), s["reference"]["N"], FitConfig(test_restarts=0, jobs=1),
                       str(tmp_path / "check.h5"))
    assert c["solved"] == 2 and 1 - 1e-6 <= c["mean"] <= c["max"]
    # a rerun after new fine-tuning flags other states: they replace the file's (not refused)
    c = check_flagged(prob, s["final"], prob.sample_x0(3, 8), s["reference"]["N"], FitConfig(test_restarts=0, jobs=1),
                       str(tmp_path / "check.h5"))
    assert c["solved"] == 3 and c["of"] == 3
    assert set(s["results"]) == {"fit", "zero", "lqr"} and s["results"]["lqr"]["mean"] == pytest.approx(1, abs=1e-6)
    assert s["results"]["fit"]["mean"] >= 1 - 1e-6 and s["cpu_seconds_this_run"] > 0
    assert (out / "report" / "report.md").exists() and (out / "adaptive" / "final.pt").exists()
    # the LQ toy has no control bounds: every round's SL uses the gain loss on stored gains
    meta = json.loads((out / "adaptive" / "adaptive.json").read_text())
    assert meta["settings"]["sl"]["gain_weight"] == 1.0 and meta["settings"]["polish"]["gain_weight"] == 1.0
    with h5py.File(out / "adaptive" / "data_round1.h5") as f:
        assert f["gain"].shape == (f["u"].shape[0], f["u"].shape[1], 1, 2) and np.isfinite(f["gain"][()]).all()
        assert json.loads(f.attrs["solver"])["restarts"] == 0  # later rounds: no restarts
    with h5py.File(out / "adaptive" / "data_round0.h5") as f:
        assert json.loads(f.attrs["solver"])["restarts"] == 2  # round 0's solves: --restarts 2
    ft_cfg = Policy.load(out / "adaptive" / "final.pt").history["finetune"]["config"]
    assert ft_cfg["anchors"] == str(out / "adaptive" / "data_round0.h5")  # --anchors: round 0's optima
    assert s["config"]["recipe"] == "adaptive" and s["config"]["anchors"] is True
    with h5py.File(out / "adaptive" / "train_round1.h5") as f:  # and the rounds still merge
        assert len(f["x0"]) == 8
    mtime = (out / "test.h5").stat().st_mtime_ns
    r = CliRunner().invoke(learn_app, args)
    assert r.exit_code == 0, r.output
    assert (out / "test.h5").stat().st_mtime_ns == mtime  # the finished test set is not solved again
    assert "closed-loop evaluation: done (kept" in r.output  # fit.json records its stages
    # a fit.json of the version before the stage layer (the summary only): every stage resumes from its files
    legacy = {k: v for k, v in json.loads((out / "fit.json").read_text()).items() if k not in ("settings", "timings")}
    (out / "fit.json").write_text(json.dumps(legacy))
    r = CliRunner().invoke(learn_app, args)
    assert r.exit_code == 0 and "round 0: done (kept" in r.output, r.output
    assert (out / "test.h5").stat().st_mtime_ns == mtime
    assert json.loads((out / "fit.json").read_text())["results"] == s["results"]


def test_fit_head_and_gain_weight_follow_the_control_bounds():
    """fit's default head and gain loss: LQR-residual and on without control bounds, plain and
    off with them (see unbounded);
    an explicit weight wins; the rounds store gains exactly when an SL stage uses them."""
    from examples.cartpole import CartPole
    from examples.spring_chain import SpringChain
    from examples.vanderpol import VanDerPol
    from learner.workflows.fit import FitConfig
    from learner.training.recipe import unbounded

    assert [unbounded(p) for p in (SpringChain(), get_problem("sat"), VanDerPol(), CartPole())] == [1, 1, 0, 0]
    assert not unbounded(get_problem("quad", u_lb=[0, -1, -1, -1]))  # one finite bound is enough
    a = FitConfig(recipe="adaptive").adaptive_config(SpringChain())
    assert a.sl.gain_weight == 1 and a.polish.gain_weight == 1 and a.gains()
    assert a.sl.net.head == "lqr-residual" and a.polish.net.head == "lqr-residual"
    b = FitConfig().adaptive_config(VanDerPol())
    assert not b.gains() and b.sl.net.head == "plain"
    # the recipe follows the gain loss: uniform (one round, restarts, anchored fine-tuning) with it
    u = FitConfig().adaptive_config(SpringChain())
    assert u.grid == (0.0, 3.0) and u.n == 1000 and u.polish is None and u.restarts == 1 and u.anchor_round0
    assert u.sl.epochs == 300 and u.finetune.iters == 80 and u.sl.gain_weight == 1 and u.gains()
    assert b.grid == (0.0, 3.75, 5.25, 6.0) and b.n == 500 and b.polish is not None and b.restarts == 0
    assert not b.anchor_round0 and b.finetune.iters == 120
    assert FitConfig(gain_weight=0).recipe_for(SpringChain()) == "adaptive"
    assert FitConfig(recipe="uniform").adaptive_config(VanDerPol()).grid == (0.0, 6.0)
    assert not FitConfig(anchors=False, restarts=0).adaptive_config(SpringChain()).anchor_round0
    assert not FitConfig(finetune_iters=0).adaptive_config(SpringChain()).anchor_round0  # nothing to anchor
    r = FitConfig(n=7, grid=(0.0, 1.0, 3.0)).resolved(SpringChain())
    assert (r.n, r.grid, r.recipe, r.head) == (7, (0.0, 1.0, 3.0), "uniform", "lqr-residual")
    with pytest.raises(ValueError, match="unknown recipe 'ivp'"):
        FitConfig(recipe="ivp").validate()
    assert FitConfig(head="plain").adaptive_config(SpringChain()).sl.net.head == "plain"
    assert not FitConfig(gain_weight=0).adaptive_config(SpringChain()).gains()
    assert FitConfig(gain_weight=0.1).adaptive_config(VanDerPol()).sl.gain_weight == 0.1
    with pytest.raises(ValueError, match="gain_weight"):
        FitConfig(gain_weight=-1).validate()


def test_fit_reference_intervals_double_until_converged(tmp_path, monkeypatch):
    """The test references' N doubles while J changes by more than ref_rtol between N and 2N,
    at most max_doublings times, and says so when it never converged, unless every test row's
    cost is checked by the mesh anyway (a problem that declares no step h: --converge auto)."""
    from examples.vanderpol import VanDerPol
    from learner.workflows.fit import FitConfig, _reference_intervals
    from factory.solver.options import SolverOptions

    prob = get_problem("sat")  # declares its step h: the rows are not checked one by one
    N0 = SolverOptions().intervals(prob)
    x = np.array([[0.5, -0.3, 0.2, 0.0, 0.0, 0.0]])
    r = _reference_intervals(prob, x, FitConfig(ref_rtol=1e-13, max_doublings=1), str(tmp_path / "a.json"))
    assert r["N"] == 2 * N0 and not r["converged"] and "NOT converged" in r["note"]
    assert [c["N"] for c in r["checks"]] == [N0, 2 * N0]
    loose = _reference_intervals(prob, x, FitConfig(ref_rtol=0.5), str(tmp_path / "b.json"))
    assert loose["N"] == N0 and loose["converged"]
    again = _reference_intervals(prob, x, FitConfig(ref_rtol=1e-13), str(tmp_path / "a.json"))
    assert again == r  # cached for reruns
    # no h: each test row's J is converged by the mesh, to cost_tol; that counts where cost_tol <= ref_rtol
    vdp, x = VanDerPol(), np.array([[2.0, -2.0]])  # J changes by about 2e-7 between N and 2N
    r = _reference_intervals(vdp, x, FitConfig(ref_rtol=1e-7, max_doublings=0), str(tmp_path / "c.json"))
    assert not r["converged"] and "NOT converged" in r["note"]  # the mesh's default cost_tol 1e-6 is looser
    import learner.workflows.fit as fit_mod
    from functools import partial

    monkeypatch.setattr(fit_mod, "SolverOptions", partial(SolverOptions, cost_tol=1e-8))
    r = _reference_intervals(vdp, x, FitConfig(ref_rtol=1e-7, max_doublings=0), str(tmp_path / "d.json"))
    assert r["converged"] and "NOT" not in r["note"] and "converged by the mesh" in r["note"]


def test_reached_states_drop_runaway_loops():
    """A policy that lets the cart-pole's pendulum fall: the loops that leave the widened box are
    NaN (not solved from), the others are the closed loop's state."""
    import torch

    from examples.cartpole import CartPole

    prob = CartPole()
    pi = Policy.for_problem(prob, width=8, depth=1, seed=0)
    with torch.no_grad():
        for prm in pi.parameters():
            prm.zero_()  # zero output: u = u_d = 0, the pendulum falls
    x0 = np.array([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.5, 0.0]])  # upright at rest / tilted
    x = reached_states(prob, pi, x0, 3.0, reach_box=1.0)
    np.testing.assert_allclose(x[0], 0.0, atol=1e-12)  # the equilibrium stays
    assert np.all(np.isnan(x[1]))  # fell over: |theta| > 0.6 + 0.6
    assert np.all(np.isfinite(reached_states(prob, pi, x0, 3.0, reach_box=1e9)[1]))


def test_round_with_no_state_left_is_skipped(tmp_path):
    """Every closed loop runs away: the round is skipped (no solve), the last policy kept, and the
    run still ends with a final policy, polished on the data of the rounds that ran."""
    args = [a for a in ARGS if a != "--quiet"]
    args[args.index("--reach-box") + 1] = "0"
    r = CliRunner().invoke(learn_app, args + ["--polish-epochs", "1", "--out", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    meta = json.loads((tmp_path / "run" / "adaptive.json").read_text())
    skipped = [k for k in (1, 2) if meta["timings"][f"round{k}"].get("skipped")]
    assert skipped and all(not (tmp_path / "run" / f"data_round{k}.h5").exists() for k in skipped)
    assert (tmp_path / "run" / "final.pt").exists()


def test_settings_of_an_earlier_version_agree_only_on_the_listed_added_options():
    from factory.common.stage import same_settings
    from learner.workflows.adaptive import ADDED_SETTINGS

    def _same(a, b):
        return same_settings(a, b, ADDED_SETTINGS)

    assert _same({"a": 1}, {"a": 1, "chunk": None})  # an option added since, at its old value
    assert _same({"ft": {"a": 1}}, {"ft": {"a": 1, "chunk": None}})
    assert not _same({"a": 1}, {"a": 1, "chunk": 512})  # that option used
    assert not _same({"a": 1}, {"a": 1, "other": None})  # an option not known to be added later
    assert not _same({"a": 1}, {"a": 2})


def test_served_compares_each_loop_with_its_own_optimum(tmp_path, monkeypatch):
    """The sweep's per-state criterion: J <= 10 J* of the same state is served, above it (or a
    blown-up loop) is not, and a state whose solve fails is unscored with its reason."""
    from factory.solver.collocation import solve
    from learner.workflows.fit import FitConfig, served

    prob = get_problem("lq")
    x0 = prob.sample_x0(4, 3)
    J_opt = np.array([solve(prob, x).J for x in x0])
    J = J_opt * np.array([1.001, 9.0, 11.0, np.inf])  # served, served, not, not (blown up)
    cfg = FitConfig(jobs=1)
    out = served(prob, x0, J, 20, cfg, str(tmp_path / "optima.h5"))
    assert (out["scored"], out["unscored"], out["served"], out["not_served"]) == (4, 0, 2, 2)
    assert out["ratio_max"] == np.inf and out["ratio_median"] == pytest.approx(10.0, rel=1e-3)
    assert np.allclose(out["not_served_x0"][1], x0[2]) and out["not_served_ratio"][1] == pytest.approx(11.0, rel=1e-3)
    # a rerun resumes the file; states no solve can verify (a defect tolerance below round-off) are unscored
    assert served(prob, x0, J, 20, cfg, str(tmp_path / "optima.h5"))["not_served"] == 2
    import learner.workflows.fit as fit_mod

    real = fit_mod.SolverOptions
    monkeypatch.setattr(fit_mod, "SolverOptions", lambda **kw: real(**kw, defect_tol=1e-18, refine=1, rescue=0))
    bad = served(prob, x0, J, 20, cfg, str(tmp_path / "failed.h5"))
    assert (bad["unscored"], bad["scored"], bad["not_served"]) == (4, 0, 0) and bad["unscored_by_reason"] == {"verification": 4}
