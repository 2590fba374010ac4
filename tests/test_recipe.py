"""The recipes of ``oclearn pretrain`` / ``finetune``: the best one by default, chosen from what the
problem and the data allow and said in one line; ``--recipe paper`` and given options win."""
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cli import learn_app
from factory.problems import Problem, get_problem
from learner.training.recipe import GAIN_EPOCHS, finetune_config, lqr_gain_problem, sl_choice
from tests.test_heads import lq_file

torch.set_num_threads(1)
runner = CliRunner()


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("recipe")
    p = get_problem("lq", T=2.0)
    return lq_file(d / "gains.h5", p, 20), lq_file(d / "plain.h5", p, 20, gains=False)


def _pretrain(tmp_path, data, *extra):
    out = tmp_path / "pre.pt"
    r = runner.invoke(learn_app, ["pretrain", "--data", str(data), "--no-progress", "--out", str(out), *extra])
    assert r.exit_code == 0, r.output
    ckpt = torch.load(out, weights_only=False)
    return r.output.splitlines()[0], ckpt["history"]["pretrain"]["config"]


def test_best_is_the_default_and_uses_the_head_and_the_gain_loss_on_data_with_gains(files, tmp_path):
    line, cfg = _pretrain(tmp_path, files[0], "--epochs", "2")
    assert line.startswith("recipe best: LQR-residual head (no control bound), gain loss weight 1")
    assert "as given: epochs" in line and "--recipe paper" in line
    assert cfg["net"]["head"] == "lqr-residual" and cfg["gain_weight"] == 1.0 and cfg["epochs"] == 2


def test_without_gains_best_keeps_the_head_and_names_the_missing_gains(files, tmp_path):
    line, cfg = _pretrain(tmp_path, files[1], "--epochs", "2")
    assert "LQR-residual head" in line and "ocfactory generate --gains" in line
    assert cfg["net"]["head"] == "lqr-residual" and cfg["gain_weight"] == 0.0


def test_paper_and_given_options_win(files, tmp_path):
    line, cfg = _pretrain(tmp_path, files[0], "--epochs", "2", "--recipe", "paper")
    assert line.startswith("recipe paper") and cfg["net"]["head"] == "plain" and cfg["gain_weight"] == 0.0
    line, cfg = _pretrain(tmp_path, files[0], "--epochs", "2", "--head", "plain")
    assert "as given: head, epochs" in line
    assert cfg["net"]["head"] == "plain" and cfg["gain_weight"] == 1.0


def test_the_choice_follows_the_problem():
    sat = get_problem("sat")
    choice, line = sl_choice(sat, True, "best", {})
    assert choice == {"head": "lqr-residual", "gain_weight": 1.0, "epochs": GAIN_EPOCHS} and GAIN_EPOCHS == 300
    choice, line = sl_choice(get_problem("sat", u_max=0.5), True, "best", {})
    assert choice == {} and "control bound" in line

    class NoControlCost(Problem):  # L_uu = 0: the LQR of the linearisation does not exist
        n, m, T = 2, 1, 1.0
        x0_lb, x0_ub = -np.ones(2), np.ones(2)
        def _f(self, x, u, ops): return [x[1], u[0]]
        def _L(self, x, u, ops): return x[0] * x[0]
        def _M(self, x, ops): return x[0] * x[0]

    p = NoControlCost().check()
    assert lqr_gain_problem(p) is not None and lqr_gain_problem(sat) is None
    choice, line = sl_choice(p, True, "best", {})
    assert choice == {} and "no LQR gain" in line
    with pytest.raises(ValueError, match="unknown recipe"):
        sl_choice(sat, True, "fast", {})


def test_finetune_recipes():
    sat = get_problem("sat")
    cfg, line = finetune_config(sat)
    assert cfg.loss == "log" and line.startswith("recipe best")
    cfg, line = finetune_config(sat, "paper")
    assert cfg.loss == "mean" and line.startswith("recipe paper")
    cfg, line = finetune_config(sat, "paper", loss="log", iters=3)
    assert cfg.loss == "log" and cfg.iters == 3 and "given: loss log" in line
