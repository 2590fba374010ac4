"""Regret mining (learner.workflows.mining, `oclearn fit --mine`): fresh states solved from the policy's own
loops, the highest-regret ones as anchors of more fine-tuning whose last iterate is kept."""
import json
from dataclasses import replace

import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cli import learn_app
from factory.problems import get_problem
from learner.workflows.fit import FitConfig
from learner.workflows.mining import MineConfig, mine
from learner.model.policy import Policy


def _tiny_fit(out, *extra):
    args = ["fit", "-p", "lq", "--out", str(out), "--n", "6", "--jobs", "1", "--epochs", "5",
            "--finetune-iters", "2", "--finetune-batch", "16", "--n-test", "3", "--n-sweep", "0",
            "--mine", "12", "--mine-top", "4", "--mine-iters", "3", *extra]
    return CliRunner().invoke(learn_app, args)


def test_fit_mines_the_highest_regret_states_and_keeps_the_last_iterate(tmp_path):
    out = tmp_path / "fit"
    r = _tiny_fit(out)
    assert r.exit_code == 0, r.output
    assert "[2/5] regret mining" in r.output
    s = json.loads((out / "fit.json").read_text())
    m = s["mining"]
    assert s["final"] == m["final"] == str(out / "mining" / "final.pt")
    assert s["results"]["fit"]["mean"] >= 1 - 1e-6  # the mined policy is what was evaluated
    assert m["pool_ok"] == 12 and m["regret"]["max"] >= m["regret"]["median"] >= 1 - 1e-6
    # the anchors are the pool's 4 states of highest regret J_pi / J, with the pool's optima
    J_pi, J = np.load(out / "mining" / "regret.npy")
    with h5py.File(out / "mining" / "pool.h5") as f:
        order = np.argsort(f["index"][()])
        x_pool = f["x0"][()][order]
    with h5py.File(out / "mining" / "anchors.h5") as f:
        order = np.argsort(f["index"][()])
        x_anchor, J_anchor = f["x0"][()][order], f["J"][()][order]
    top = np.argsort(-(J_pi / J), kind="stable")[:4]
    np.testing.assert_allclose(x_anchor, x_pool[top])
    np.testing.assert_allclose(J_anchor, J[top], rtol=1e-8)
    assert m["anchors_regret"] == pytest.approx([float((J_pi / J)[top].min()), float((J_pi / J)[top].max())])
    # the final policy is the fine-tuning's last iterate, anchored on that file
    final = Policy.load(out / "mining" / "final.pt")
    last = Policy.load(out / "mining" / "mined.last.pt")
    for k, v in final.state_dict().items():
        assert torch.equal(v, last.state_dict()[k])
    ft = final.history["finetune"]["config"]
    assert ft["anchors"] == str(out / "mining" / "anchors.h5") and ft["iters"] == 3 and ft["seed"] == 1
    # a rerun resumes: nothing mined or trained again
    before = {p.name: p.stat().st_mtime_ns for p in (out / "mining").iterdir()}
    r = _tiny_fit(out)
    assert r.exit_code == 0, r.output
    assert {p.name: p.stat().st_mtime_ns for p in (out / "mining").iterdir()} == before


def test_mine_ranks_by_the_policy_s_own_regret_and_redoes_what_changed(tmp_path):
    """A barely trained policy: regrets far apart. The anchors are the top states by J_pi / J with
    J_pi from an independent closed-loop evaluation; a rerun with another top keeps the pool, one
    from another policy redoes everything."""
    from learner.evaluation.closed_loop import EvalConfig, closed_loop_costs, policy_controller

    p = get_problem("lq")
    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    Policy.for_problem(p, width=8, depth=1, seed=0).save(a)
    Policy.for_problem(p, width=8, depth=1, seed=1).save(b)
    cfg = MineConfig(pool=8, top=3, iters=2, batch=8, anchor_batch=4, jobs=1)
    m = tmp_path / "m"
    s = mine(p, str(a), str(m), cfg, log=None)
    with h5py.File(m / "pool.h5") as f:
        order = np.argsort(f["index"][()])
        x_pool, J = f["x0"][()][order], f["J"][()][order]
    J_pi = closed_loop_costs(p, policy_controller(Policy.load(a, dtype=torch.float64)), x_pool, 0.0,
                             config=EvalConfig(rtol=1e-8, atol=1e-8))
    regret = J_pi / J
    assert regret.max() > 1.01 and np.ptp(regret) > 1e-3  # distinguishable
    with h5py.File(m / "anchors.h5") as f:
        x_anchor = f["x0"][()][np.argsort(f["index"][()])]
    np.testing.assert_allclose(x_anchor, x_pool[np.argsort(-regret)[:3]])
    assert s["anchors_regret"] == pytest.approx([np.sort(regret)[-3], regret.max()], rel=1e-6)
    pool_time = (m / "pool.h5").stat().st_mtime_ns
    said = []
    s2 = mine(p, str(a), str(m), replace(cfg, top=2), log=said.append)  # only the anchors and after redone
    assert any("redoing anchors.h5" in line for line in said) and (m / "pool.h5").stat().st_mtime_ns == pool_time
    with h5py.File(m / "anchors.h5") as f:
        assert len(f["x0"]) == 2
    assert s2["anchors_regret"][0] == pytest.approx(np.sort(regret)[-2], rel=1e-6)
    assert mine(p, str(a), str(m), replace(cfg, top=2, jobs=2), log=None) == s2  # jobs: nothing to redo
    # a folder of the version before the stage layer (stage.json: the policy, its sha256 and the
    # settings, no stage entries) resumes: done, or only the summary left to write
    rec = json.loads((m / "stage.json").read_text())
    digest = rec["settings"].pop("policy_sha256")
    legacy = json.dumps({"policy": rec["policy"], "policy_sha256": digest, "settings": rec["settings"]})
    made = {f.name: f.stat().st_mtime_ns for f in m.iterdir() if f.name != "stage.json"}
    (m / "stage.json").write_text(legacy)
    assert mine(p, str(a), str(m), replace(cfg, top=2), log=None) == s2
    assert {f.name: f.stat().st_mtime_ns for f in m.iterdir() if f.name != "stage.json"} == made
    (m / "stage.json").write_text(legacy)
    (m / "mining.json").unlink()
    assert mine(p, str(a), str(m), replace(cfg, top=2), log=None) == s2
    assert all((m / f).stat().st_mtime_ns == made[f] for f in ("pool.h5", "regret.npy", "anchors.h5", "mined.pt"))
    said = []
    s3 = mine(p, str(b), str(m), cfg, log=said.append)  # another policy: all of it
    assert any("redoing pool.h5" in line for line in said) and s3["policy_sha256"] != s["policy_sha256"]


@pytest.mark.parametrize("over, match", [
    ({"mine": 10, "mine_top": 20}, "mine_top"),
    ({"mine": 10, "mine_seed": 12345}, "test, sweep or training seed"),
    ({"mine": 10, "mine_iters": 0}, "mine_iters"),
    ({"mine": -1}, "mine"),
    ({"mine": 10, "mine_seed": 0}, "training seed"),
    ({"mine": 300, "finetune_lr_final": 2e-4}, "finetune-lr-final"),
    ({"mine_top": 10}, "without mine"),
])
def test_bad_mining_settings_are_refused(over, match):
    with pytest.raises(ValueError, match=match):
        FitConfig(**over).validate()


def test_bad_mining_option_is_one_line_on_the_command_line(tmp_path):
    r = CliRunner().invoke(learn_app, ["fit", "-p", "lq", "--out", str(tmp_path / "f"), "--mine", "10",
                                       "--mine-top", "20"])
    assert r.exit_code == 2 and "mine_top" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "f").exists()
