"""python -m benchmarks.reproduce: a tiny satellite table end to end, its report, and a resumed rerun."""
from __future__ import annotations

import glob
import json
import os
import subprocess
import sys

import pytest
import torch

from benchmarks import reproduce

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))


def _run(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=ROOT)
    return subprocess.run([sys.executable, "-m", "benchmarks.reproduce", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True)


@pytest.fixture(scope="module")
def tiny_satellite(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    r = _run("--table", "satellite", "--tiny", "--out", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    return out


def test_report_has_every_row_and_the_papers_numbers(tiny_satellite):
    md = (tiny_satellite / "paper_satellite.md").read_text()
    sub = reproduce.make_subs("satellite", reproduce.ReproConfig(tiny=True))[0]
    for row, label in sub.rows:
        assert f"| {label} [{row}]" in md, row
    paper = reproduce.PAPER["satellite"]
    for row in ("sl", "do", "ppo"):
        assert f"{paper[row]['mean']:.4g}" in md and f"{paper[row]['max']:.4g}" in md, row
    assert "| 118 |" in md and "| 1.03 |" in md  # zero control and LQR, mean
    # the commands that ran, as typed, and the shared test set: 3 states, seed 12345
    assert "ocfactory generate -p sat --T 2.5 --n 3 --seed 12345 --restarts 0" in md
    assert "oclearn pretrain --data" in md and "oclearn evaluate --data" in md


def test_rows_are_evaluated_on_the_same_test_states(tiny_satellite):
    res = {os.path.basename(os.path.dirname(p)): json.load(open(p))
           for p in glob.glob(str(tiny_satellite / "satellite" / "*" / "result.json"))}
    assert {"sl", "sl_ft", "do", "ours", "zero", "lqr"} <= set(res)
    n = {len(r) for v in res.values() for r in v["ratios"].values()}
    assert n == {3}
    assert len(res["sl"]["stats"]) == 3  # three seeds
    # ratios are J / J* against converged references: never below 1 by more than the tolerance
    for v in res.values():
        for rs in v["ratios"].values():
            assert all(x >= 1 - 1e-5 for x in rs)
    # the zero control is the same controller for everyone: its ratio mean matches its stats
    z = res["zero"]
    assert z["stats"]["zero"]["mean"] == pytest.approx(sum(z["ratios"]["zero"]) / 3, rel=1e-12)
    inf = res["sl"]["inference"]["uniform SL, seed 0"]
    assert inf["torch_b1_us"] > 0 and inf["torch_b1024_ms"] > 0


def test_rerun_skips_finished_rows(tiny_satellite):
    results = sorted(glob.glob(str(tiny_satellite / "satellite" / "*" / "result.json")))
    policies = sorted(glob.glob(str(tiny_satellite / "satellite" / "**" / "*.pt"), recursive=True))
    data = sorted(glob.glob(str(tiny_satellite / "satellite" / "*.h5")))
    before = {p: os.path.getmtime(p) for p in results + policies + data}
    r = _run("--table", "satellite", "--tiny", "--out", str(tiny_satellite))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "$ " not in r.stdout  # no command ran again
    assert {p: os.path.getmtime(p) for p in before} == before
    assert (tiny_satellite / "paper_satellite.md").exists()


def test_ship_copies_every_learned_row_with_its_manifest_entry(tiny_satellite, tmp_path):
    import hashlib
    import json

    from factory.problems import from_description
    from learner.model.policy import Policy

    models = tmp_path / "models"
    r = _run("--table", "satellite", "--tiny", "--out", str(tiny_satellite), "--ship", "--models", str(models))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "$ " not in r.stdout  # shipping trains nothing
    manifest = json.loads((models / "manifest.json").read_text())
    res = {p.split(os.sep)[-2]: json.load(open(p))
           for p in glob.glob(str(tiny_satellite / "satellite" / "*" / "result.json"))}
    # every .pt policy and PPO's best-validation model (not its last iterate)
    want = {lab for v in res.values() for lab, p in v["policies"].items() if p.endswith((".pt", "model.zip"))}
    assert {e["label"] for e in manifest.values()} == want and "paper_satellite_sl_seed1" in manifest
    for name, e in manifest.items():
        path = models / e["file"]
        assert hashlib.sha256(path.read_bytes()).hexdigest() == e["sha256"]
        assert e["command"].startswith("python -m benchmarks.reproduce")
        if e["file"].endswith(".zip"):
            from learner.rl.ppo import PPOController

            assert e["kind"] == "ppo" and PPOController(str(path), from_description(e["problem"])).meta["validation"]
            continue
        assert "train_state" not in torch.load(path, weights_only=True)  # resume state stays behind
        pi = Policy.load(str(path))
        assert pi.problem_desc == e["problem"]
        assert e["test"] == {k: res[e["row"]]["stats"][e["label"]][k] for k in ("n", "mean", "max", "median", "n_inf")}
    assert len(manifest["paper_satellite_sl_seed1"]["stages"]) == 1  # its own pretraining command
    before = sorted(os.listdir(os.path.join(ROOT, "models")))
    r = _run("--table", "satellite", "--tiny", "--out", str(tiny_satellite), "--ship")  # tiny: into OUT/models
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tiny_satellite / "models" / "manifest.json").exists()
    assert sorted(os.listdir(os.path.join(ROOT, "models"))) == before
    r = _run("--table", "satellite", "--tiny", "--out", str(tmp_path / "empty"), "--ship", "--models", str(models))
    assert r.returncode == 2 and r.stderr.startswith("error: --ship")


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    r = _run("--table", "satellite", "--rows", "nope", "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and r.stderr.startswith("error: --rows")
    assert not (tmp_path / "x").exists()
    r = _run("--table", "cartpole")
    assert r.returncode == 2 and r.stderr.startswith("error: --table")


def test_max_per_100_is_the_median_of_the_block_maxima():
    ratios = [1.0] * 300
    ratios[5], ratios[150], ratios[299] = 3.0, 1.5, 1.2  # block maxima 3.0, 1.5, 1.2
    assert reproduce.max_per_100(ratios) == 1.5
    assert reproduce.max_per_100(ratios[:250]) == 2.25  # two whole blocks (3.0, 1.5); the rest ignored
    assert reproduce.max_per_100(ratios[:150]) is None  # one block: no spread to speak of


def test_ratios_near_one_keep_their_digits():
    assert reproduce.fmt(1.00003) == "1.00003" and reproduce.fmt(1.0) == "1" and reproduce.fmt(1.026) == "1.026"
    assert reproduce.fmt(125.94) == "125.9" and reproduce.fmt(0.00279) == "0.00279" and reproduce.fmt(None) == "-"


def test_horizons_pick_the_quad_small_subtables_that_run():
    cfg = reproduce.ReproConfig(table="quad-small", horizons=(8,)).validate()
    assert [cfg.runs(s) for s in reproduce.make_subs("quad-small", cfg)] == [False, True, False]
    for bad, table in (((5,), "quad-small"), ((4,), "satellite"), ((), "quad-small")):
        with pytest.raises(ValueError, match="^--horizons"):
            reproduce.ReproConfig(table=table, horizons=bad).validate()
    r = _run("--table", "quad-small", "--horizons", "eight")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and r.stderr.startswith("error: --horizons")
