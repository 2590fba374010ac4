"""Every policy shipped in models/ loads from a fresh clone, matches its manifest hash, and
controls its own problem (finite closed-loop costs from states of its box)."""
import hashlib
import json
import os

import numpy as np
import pytest
import torch

from learner.evaluation.closed_loop import EvalConfig, closed_loop_costs, policy_controller
from learner.model.policy import Policy

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODELS = os.path.join(ROOT, "models")
MANIFEST = json.load(open(os.path.join(MODELS, "manifest.json"))) if os.path.isfile(
    os.path.join(MODELS, "manifest.json")) else {}


def test_every_shipped_file_is_in_the_manifest():
    files = sorted(f for f in os.listdir(MODELS) if f.endswith((".pt", ".zip")))
    assert files, "no shipped policies"
    assert files == sorted(e["file"] for e in MANIFEST.values())


@pytest.mark.parametrize("name", sorted(MANIFEST))
def test_shipped_policy(name):
    e = MANIFEST[name]
    path = os.path.join(MODELS, e["file"])
    assert hashlib.sha256(open(path, "rb").read()).hexdigest() == e["sha256"]
    assert e["command"].split()[0] in ("oclearn", "ocfactory", "python")
    if e["file"].endswith(".zip"):  # a PPO model (oclearn ppo)
        pytest.importorskip("stable_baselines3")
        if int(np.__version__.split(".")[0]) < 2:
            pytest.skip("the shipped PPO models were saved with numpy 2: their pickles need numpy >= 2")
        from factory.problems import from_description
        from learner.rl.ppo import PPOController

        prob = from_description(e["problem"])
        controller = PPOController(path, prob)
    else:
        pi = Policy.load(path, dtype=torch.float64)
        assert pi.problem_desc == e["problem"]
        prob = pi.make_problem()
        controller = policy_controller(pi)
    x0 = prob.sample_x0(4, 0)
    J = closed_loop_costs(prob, controller, x0, 0.0, config=EvalConfig(rtol=1e-6, atol=1e-6))
    assert np.all(np.isfinite(J)) and np.all(J > 0)
    if "test" in e:
        assert e["test"]["mean"] >= 1 - 1e-6 and e["test"]["max"] >= e["test"]["mean"]


def test_ship_model_records_an_evaluate_report(tmp_path):
    """python -m benchmarks.ship_model --eval-report: the test figures of an `oclearn evaluate` run."""
    import subprocess
    import sys

    name = sorted(MANIFEST)[0]
    src = os.path.join(MODELS, MANIFEST[name]["file"])
    stats = {"n": 3, "n_inf": 0, "mean": 1.01, "max": 1.02, "median": 1.005, "std": 0.0}
    rep = tmp_path / "report.json"
    rep.write_text(json.dumps({"meta": {"command": "oclearn evaluate ..."}, "results": [
        {"controller": "mine", "sigma": 0.0, "stats": stats},
        {"controller": "mine", "sigma": 0.05, "stats": {**stats, "mean": 2.0}}]}))
    run = lambda *a: subprocess.run([sys.executable, "-m", "benchmarks.ship_model", *a], cwd=ROOT,  # noqa: E731
                                    capture_output=True, text=True)
    r = run("copy", "--policy", src, "--command", "oclearn pretrain ...", "--eval-report", str(rep),
            "--models", str(tmp_path / "m"))
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "m" / "manifest.json").read_text())["copy"]
    assert m["test"] == {k: stats[k] for k in ("n", "mean", "max", "median", "n_inf")}
    assert m["evaluation"] == "oclearn evaluate ..." and m["problem"] == MANIFEST[name]["problem"]
    assert hashlib.sha256((tmp_path / "m" / "copy.pt").read_bytes()).hexdigest() == m["sha256"]
    r = run("x", "--policy", src, "--command", "c", "--eval-report", str(rep), "--label", "other",
            "--models", str(tmp_path / "m2"))
    assert r.returncode != 0 and r.stderr.startswith("error: --eval-report") and not (tmp_path / "m2").exists()


def test_policy_gains_of_an_lqr_residual_policy_are_the_lqr_gains():
    """benchmarks.policy_gains: at x* the LQR-residual head's Jacobian is -K_lqr(t) exactly."""
    from benchmarks.policy_gains import gains
    from learner.model.lqr import LQRController

    name = next((n for n, e in MANIFEST.items() if n == "paper_quad-large_ours_large"), None)
    if name is None:
        pytest.skip("policy not shipped")
    path = os.path.join(MODELS, MANIFEST[name]["file"])
    times = [0.0, 7.5, 15.0]
    g, med = gains(path, times, 8, 0)
    lqr = LQRController(Policy.load(path).make_problem())
    want = [np.linalg.norm(lqr.K(t), 2) for t in times]
    np.testing.assert_allclose(g, want, rtol=1e-3)  # the head's tabulated gain: 1e-4 of max |K|
    assert np.isfinite(med) and med > 0
