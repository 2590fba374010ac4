"""Supervised pre-training, direct optimisation and fine-tuning (API and tiny CLI runs)."""
import csv
import json
from dataclasses import replace

import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import factory
from cli import learn_app
from factory.problems import get_problem
from learner import Policy
from learner.training.checkpoint import side_paths
from learner.training.config import DOConfig, FinetuneConfig, SLConfig
from learner.simulation.rollout import rollout
from learner.training.train import direct, finetune, pretrain

torch.set_num_threads(1)
runner = CliRunner()


def write_dataset(path, problem, x0s, N=10, K=21, fail_rows=()):
    """A trajectory file in the factory's HDF5 layout (failed rows NaN, status 1)."""
    rows = []
    for i, x0 in enumerate(x0s):
        sol = factory.solve(problem, x0, N=N)
        assert sol.success
        r = sol.resample(K)
        rows.append((x0, sol.J, r))
    n, m, B = problem.n, problem.m, len(rows)
    arr = {"x0": np.array([r[0] for r in rows]), "t0": np.zeros(B), "J": np.array([r[1] for r in rows]),
           "status": np.zeros(B, np.int8)}
    for k in ("t", "x", "u", "lam", "V"):
        arr[k] = np.array([r[2][k] for r in rows])
    for i in fail_rows:
        arr["status"][i] = 3
        for k in ("J", "t", "x", "u", "lam", "V"):
            arr[k][i] = np.nan
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "ocfactory-trajectories"
        f.attrs["problem"] = problem.name
        f.attrs["problem_params"] = json.dumps(problem.params())
        f.attrs["n"], f.attrs["m"] = n, m
        for k, v in arr.items():
            f.create_dataset(k, data=v)
    return path


@pytest.fixture(scope="module")
def lq_data(tmp_path_factory):
    d = tmp_path_factory.mktemp("lq")
    p = get_problem("lq", T=2.0)
    train = write_dataset(d / "train.h5", p, p.sample_x0(80, 0), N=16, K=21, fail_rows=(3,))
    val = write_dataset(d / "val.h5", p, p.sample_x0(6, 1), N=16, K=21)
    return p, train, val


@pytest.fixture(scope="module")
def sat_data(tmp_path_factory):
    d = tmp_path_factory.mktemp("sat")
    p = get_problem("sat", T=2.0)
    return p, write_dataset(d / "train.h5", p, p.sample_x0(6, 0), N=8, K=11)


def test_configs_have_paper_defaults():
    assert SLConfig.for_problem("sat").epochs == 100 and SLConfig.for_problem("sat").batch == 1024
    q = SLConfig.for_problem("quadrotor", "large")
    assert (q.epochs, q.lr, q.batch, q.lr_step, q.lr_gamma) == (2000, 1e-2, 4096, 500, 0.5)
    assert SLConfig.for_problem("quad", "small").lr == 1e-3
    assert SLConfig.for_problem("quad", "large", sampling="adaptive").lr == 5e-3
    d = DOConfig.for_problem("quad")
    assert (d.iters, d.batch, d.lr, d.method, d.rtol, d.atol) == (3000, 2048, 1e-2, "rk23", 1e-5, 1e-5)
    s = DOConfig.for_problem("sat")
    assert (s.iters, s.batch, s.method) == (2000, 1024, "rk45")
    f = FinetuneConfig.for_problem("quad")
    assert (f.iters, f.lr, f.batch, f.method) == (100, 1e-4, 2048, "rk23")
    assert (d.loss, f.loss, f.lr_final, f.margin) == ("mean", "log", None, 0.0)  # DO as the paper; FT: log J
    pol = SLConfig.for_problem("quad", "large", sampling="adaptive").polish(400)
    assert (pol.epochs, pol.lr, pol.lr_step, pol.lr_gamma, pol.batch) == (400, 1e-3, 100, 0.5, 4096)
    assert SLConfig.for_problem("sat", width=32).net.width == 32
    with pytest.raises(ValueError, match="unknown"):
        DOConfig.for_problem("sat", bogus=1)


def test_sl_on_lq_recovers_riccati_gain(lq_data, tmp_path):
    p, train, val = lq_data
    cfg = SLConfig(epochs=200, lr=1e-2, batch=256, lr_step=60, lr_gamma=0.5, val_every=25, seed=0,
                   dtype="float64")
    pi = pretrain(train, tmp_path / "pre.pt", cfg, val_data=val, log=None)
    # the network's feedback gain (least-squares fit of u = -K x over states near the origin)
    # against the Riccati gain K(t), over the whole horizon
    xs = np.random.default_rng(0).uniform(-0.3, 0.3, (200, 2))
    for t in (0.0, 0.5, 1.0, 1.4, 1.7, 1.9):
        u = pi(np.full(200, t), xs)
        K_fit = -np.linalg.lstsq(xs, u, rcond=None)[0][:, 0]
        K = p.gain(t)[0]
        assert np.abs(K_fit - K).max() < 0.08 * np.abs(K).max(), (t, K_fit, K)
    h = Policy.read_checkpoint(tmp_path / "pre.pt")["history"]["pretrain"]
    assert h["trajectories"] == 79 and h["best_loss"] < 1e-4  # the failed row is skipped


def test_cli_pretrain_resume_and_errors(sat_data, tmp_path):
    p, train = sat_data
    out = tmp_path / "pre.pt"
    args = ["pretrain", "--data", str(train), "--out", str(out), "--batch", "32", "--lr", "0.01",
            "--val-every", "1", "--no-progress", "--width", "16", "--depth", "2"]
    r = runner.invoke(learn_app, args + ["--epochs", "2"])
    assert r.exit_code == 0, r.output
    best, last, csv_path = side_paths(out)
    with open(csv_path, "a") as fh:  # a row written after the last checkpoint by a killed run
        fh.write("3,0.5,,0.01,1.0\n")
    r = runner.invoke(learn_app, args + ["--epochs", "4", "--resume"])
    assert r.exit_code == 0, r.output
    assert "resuming pre-training at epoch 2" in r.output
    rows = list(csv.DictReader(open(csv_path)))
    assert [int(r_["epoch"]) for r_ in rows] == [1, 2, 3, 4]
    pi = Policy.load(best, problem=p)
    assert pi.width == 16 and pi.depth == 2
    assert Policy.read_checkpoint(last)["train_state"]["epoch"] == 4
    r = runner.invoke(learn_app, ["pretrain", "--data", str(tmp_path / "missing.h5"), "--out", str(out)])
    assert r.exit_code == 2 and "error:" in r.output and "missing.h5" in r.output
    bad = tmp_path / "bad.h5"
    with h5py.File(bad, "w") as f:
        f.attrs["format"] = "something-else"
    r = runner.invoke(learn_app, ["pretrain", "--data", str(bad), "--out", str(out)])
    assert r.exit_code == 2 and "not an ocfactory trajectory file" in r.output


def test_cli_direct_and_finetune(sat_data, tmp_path):
    p, train = sat_data
    do = tmp_path / "do.pt"
    r = runner.invoke(learn_app, ["direct", "--problem", "sat", "--T", "1.0", "--iters", "3", "--batch", "8",
                                  "--n-val", "4", "--val-every", "2", "--method", "rk23", "--rtol", "1e-3",
                                  "--atol", "1e-3", "--out", str(do), "--no-progress", "--width", "8"])
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader(open(side_paths(do)[2])))
    assert [r_["iter"] for r_ in rows] == ["0", "1", "2", "3"] and rows[0]["val_cost"] and rows[-1]["event"] == "final"
    r = runner.invoke(learn_app, ["direct", "--problem", "sat", "--T", "1.0", "--iters", "5", "--batch", "8",
                                  "--n-val", "4", "--val-every", "2", "--method", "rk23", "--rtol", "1e-3",
                                  "--atol", "1e-3", "--out", str(do), "--no-progress", "--width", "8", "--resume"])
    assert r.exit_code == 0 and "resuming direct at iteration 3" in r.output, r.output
    assert Policy.read_checkpoint(side_paths(do)[1])["train_state"]["iter"] == 5
    # resuming with settings that change what is optimised is refused; the run is left intact
    before = open(side_paths(do)[1], "rb").read()
    r = runner.invoke(learn_app, ["direct", "--problem", "sat", "--T", "1.0", "--iters", "6", "--batch", "8",
                                  "--n-val", "4", "--val-every", "2", "--method", "rk23", "--rtol", "1e-3",
                                  "--atol", "1e-3", "--out", str(do), "--no-progress", "--width", "8", "--resume",
                                  "--lr", "0.5", "--loss", "log"])
    assert r.exit_code == 2 and "other settings (loss, lr)" in r.output, r.output
    assert open(side_paths(do)[1], "rb").read() == before
    r = runner.invoke(learn_app, ["direct", "--problem", "sat", "--iters", "1", "--loss", "median",
                                  "--out", str(tmp_path / "x.pt")])
    assert r.exit_code == 2 and "unknown loss 'median'" in r.output, r.output
    pre = tmp_path / "pre.pt"
    r = runner.invoke(learn_app, ["pretrain", "--data", str(train), "--out", str(pre), "--epochs", "2",
                                  "--batch", "32", "--no-progress", "--width", "8"])
    assert r.exit_code == 0, r.output
    ft = tmp_path / "ft.pt"
    r = runner.invoke(learn_app, ["finetune", "--policy", str(pre), "--out", str(ft), "--iters", "2",
                                  "--batch", "8", "--n-val", "4", "--val-every", "1", "--rtol", "1e-3",
                                  "--atol", "1e-3", "--clip-grad", "1.0", "--no-progress", "--lr", "1e-3",
                                  "--lr-final", "1e-4"])
    assert r.exit_code == 0, r.output
    lrs = [float(r_["lr"]) for r_ in csv.DictReader(open(side_paths(ft)[2])) if not r_["event"]]
    assert lrs == pytest.approx([1e-3, 5.5e-4])  # the cosine from lr to lr_final
    r = runner.invoke(learn_app, ["finetune", "--policy", str(pre), "--out", str(tmp_path / "ft2.pt"),
                                  "--lr", "1e-4", "--lr-final", "1e-3"])
    assert r.exit_code == 2 and "lr_final must be <= lr" in r.output
    h = Policy.load(ft, problem=p).history
    assert "pretrain" in h and h["finetune"]["config"]["method"] == "rk45" and h["finetune"]["iters_done"] >= 0
    # --anchors once: one file (the checkpoint records a path); repeated: all of them
    for files, recorded in (([train], str(train)), ([train, train], [str(train), str(train)])):
        out = tmp_path / f"fa{len(files)}.pt"
        r = runner.invoke(learn_app, ["finetune", "--policy", str(pre), "--out", str(out), "--iters", "1", "--batch", "8",
                                      "--n-val", "4", "--rtol", "1e-3", "--atol", "1e-3", "--no-progress",
                                      "--anchor-batch", "4"] + [a for f in files for a in ("--anchors", str(f))])
        assert r.exit_code == 0, r.output
        assert Policy.load(out, problem=p).history["finetune"]["config"]["anchors"] == recorded
    r = runner.invoke(learn_app, ["direct", "--problem", "nosuch", "--out", str(do)])
    assert r.exit_code == 2 and "unknown problem" in r.output


@pytest.mark.parametrize("loss", ["mean", "log"])
def test_finetune_lowers_mean_cost_of_fixed_batch(lq_data, tmp_path, loss):
    p, train, _ = lq_data
    cfg = SLConfig(epochs=1, lr=1e-3, batch=64, seed=1)
    pre = pretrain(train, tmp_path / "pre.pt", cfg, log=None)  # a rough pre-trained policy
    x0 = torch.as_tensor(p.sample_x0(64, 123), dtype=torch.float32)

    def cost(pi):
        with torch.no_grad():
            return float(rollout(pi, p, x0, method="rk45", rtol=1e-6, atol=1e-6).J.mean())

    ft_cfg = FinetuneConfig(iters=30, lr=1e-3, batch=128, method="rk45", val_every=5, n_val=32, seed=0, loss=loss)
    ft = finetune(pre, tmp_path / "ft.pt", ft_cfg, problem=p, log=None)
    before, after = cost(pre), cost(ft)
    optimum = float(np.mean([p.optimal_cost(x) for x in x0.numpy()]))
    assert after < before - 0.25 * (before - optimum), (before, after, optimum)
    assert after >= optimum * (1 - 1e-3)


def test_validation_sees_the_training_noise_with_the_same_draws(lq_data, tmp_path, monkeypatch):
    """With --noise the best-validation policy is chosen under that noise (common random numbers
    across validations), not noise-free, where the starting policy would usually win."""
    import learner.training.train as tr

    p, _, _ = lq_data
    seen = []
    real = tr.rollout

    def spy(policy, problem, x0, **kw):
        if x0.shape[0] == 8:  # validation (training batches have 16)
            g = kw.get("generator")
            seen.append((kw.get("noise"), None if g is None else g.get_state().clone()))
        return real(policy, problem, x0, **kw)

    monkeypatch.setattr(tr, "rollout", spy)
    direct(p, tmp_path / "do.pt", DOConfig(iters=4, batch=16, method="rk45", val_every=2, n_val=8, seed=0,
                                           noise=0.05), log=None)
    assert len(seen) >= 2 and all(s == 0.05 for s, _ in seen)
    assert all(torch.equal(seen[0][1], g) for _, g in seen)
    seen.clear()
    direct(p, tmp_path / "do0.pt", DOConfig(iters=2, batch=16, method="rk45", val_every=2, n_val=8, seed=0), log=None)
    assert seen and all(s is None for s, _ in seen)


def test_divergence_guard_rejects_nan_steps(lq_data, tmp_path, monkeypatch):
    import learner.training.train as tr

    p, _, _ = lq_data
    calls = {"n": 0}
    real = tr.rollout

    def flaky(policy, problem, x0, **kw):
        res = real(policy, problem, x0, **kw)
        if x0.shape[0] == 16:  # training batches only
            calls["n"] += 1
            if calls["n"] in (3, 4):
                res.J = res.J * float("nan")
        return res

    monkeypatch.setattr(tr, "rollout", flaky)
    logs = []
    cfg = DOConfig(iters=5, batch=16, lr=1e-2, method="rk45", val_every=2, n_val=8, seed=0)
    pi = direct(p, tmp_path / "do.pt", cfg, log=logs.append)
    assert sum("nan-loss" in s for s in logs) == 2
    rows = list(csv.DictReader(open(side_paths(tmp_path / "do.pt")[2])))
    events = [r["event"] for r in rows]
    assert events.count("nan-loss") == 2
    lrs = [float(r["lr"]) for r in rows]
    assert lrs[-1] == pytest.approx(1e-2 / 4)
    for path in side_paths(tmp_path / "do.pt")[:2]:
        q = Policy.load(path)
        assert all(torch.isfinite(v).all() for v in q.state_dict().values())
    assert Policy.read_checkpoint(side_paths(tmp_path / "do.pt")[1])["history"]["direct"]["rejects"] == 2
    assert np.isfinite(pi(0.0, np.ones((3, 2)))).all()


def test_training_batches_cover_the_widened_box(lq_data, tmp_path, monkeypatch):
    import learner.training.train as tr

    p, _, _ = lq_data
    seen, real = [], tr.rollout

    def spy(policy, problem, x0, **kw):
        seen.append((x0.shape[0], x0.detach().clone()))
        return real(policy, problem, x0, **kw)

    monkeypatch.setattr(tr, "rollout", spy)
    cfg = DOConfig(iters=3, batch=512, lr=1e-3, method="rk45", rtol=1e-3, atol=1e-3, val_every=10, n_val=8,
                   margin=0.1)
    direct(p, tmp_path / "do.pt", cfg, log=None)
    train = torch.cat([x for b, x in seen if b == 512])
    val = torch.cat([x for b, x in seen if b == 8])
    lo, hi, w = torch.tensor(p.x0_lb), torch.tensor(p.x0_ub), torch.tensor(p.x0_ub - p.x0_lb)
    assert (train.min(0).values < lo - 0.05 * w).all() and (train.max(0).values > hi + 0.05 * w).all()
    assert (train >= lo - 0.1 * w - 1e-6).all() and (train <= hi + 0.1 * w + 1e-6).all()
    assert (val >= lo).all() and (val <= hi).all()  # validation stays on the domain


def test_pretrain_warm_start_from_init(lq_data, tmp_path):
    p, train, val = lq_data
    first = pretrain(train, tmp_path / "a.pt", SLConfig(epochs=3, lr=1e-2, batch=128, seed=0), log=None)
    h0 = Policy.read_checkpoint(tmp_path / "a.pt")["history"]["pretrain"]["best_loss"]
    second = pretrain(train, tmp_path / "b.pt", SLConfig(epochs=1, lr=1e-3, batch=128, seed=0), init=first, log=None)
    h1 = Policy.read_checkpoint(tmp_path / "b.pt")["history"]["pretrain"]["best_loss"]
    assert h1 < 1.5 * h0 and torch.equal(second.x_lb, first.x_lb)
    with pytest.raises(ValueError, match="trained for problem"):
        pretrain(train, tmp_path / "c.pt", SLConfig(epochs=1), init=Policy.for_problem(get_problem("sat")), log=None)


def test_resume_check_reads_old_checkpoints_as_they_ran(lq_data):
    from dataclasses import asdict

    from learner.training.checkpoint import SettingsMismatch, check_resume as _check_resume

    p, _, _ = lq_data
    pi = Policy.for_problem(p, width=4, depth=1)
    old = asdict(FinetuneConfig(iters=5))
    del old["loss"], old["lr_final"], old["margin"]  # recorded before these settings existed
    pi.history = {"finetune": {"config": old}}
    _check_resume(pi, "finetune", FinetuneConfig(iters=50, loss="mean"), "x.last.pt")  # longer: fine
    with pytest.raises(SettingsMismatch, match=r"other settings \(loss\)"):
        _check_resume(pi, "finetune", FinetuneConfig(iters=5), "x.last.pt")  # today's default: log J


# --------------------------------------------------------------------------- options layer
@pytest.mark.parametrize("cls,over,name", [
    (SLConfig, {"epochs": 0}, "epochs"), (SLConfig, {"batch": 0}, "batch"), (SLConfig, {"lr": float("nan")}, "lr"),
    (SLConfig, {"lr": -1.0}, "lr"), (SLConfig, {"lr_gamma": 0.0}, "lr_gamma"), (SLConfig, {"val_every": 0}, "val_every"),
    (SLConfig, {"weight_decay": float("inf")}, "weight_decay"), (SLConfig, {"dtype": "float16"}, "dtype"),
    (SLConfig, {"device": "foo"}, "device"), (SLConfig, {"threads": 0}, "threads"),
    (SLConfig, {"width": 0}, "width"), (SLConfig, {"activation": "sigmoid"}, "activation"),
    (DOConfig, {"iters": 0}, "iters"), (DOConfig, {"batch": 0}, "batch"), (DOConfig, {"rtol": 0.0}, "rtol"),
    (DOConfig, {"atol": float("nan")}, "atol"), (DOConfig, {"n_val": 0}, "n_val"), (DOConfig, {"noise": -1.0}, "noise"),
    (DOConfig, {"method": "rk4"}, "method"), (DOConfig, {"method": "rk4", "step_size": 0.0}, "step_size"),
    (DOConfig, {"method": "foo"}, "method"), (DOConfig, {"norm": "l1"}, "norm"), (DOConfig, {"loss": "median"}, "loss"),
    (DOConfig, {"lr_final": 1.0}, "lr_final"), (DOConfig, {"margin": 1.0}, "margin"),
    (DOConfig, {"clip_grad": 0.0}, "clip_grad"), (DOConfig, {"explode_factor": 0.5}, "explode_factor"),
    (DOConfig, {"lr_backoff": 1.0}, "lr_backoff"), (DOConfig, {"max_steps": 0}, "max_steps"),
    (FinetuneConfig, {"loss": "foo"}, "loss"), (FinetuneConfig, {"device": "tpu"}, "device"),
])
def test_validate_refuses_bad_options_naming_them(cls, over, name):
    net = {k: over.pop(k) for k in ("width", "activation") if k in over}
    cfg = cls(**over)
    if net:
        from dataclasses import replace

        cfg.net = replace(cfg.net, **net)
    with pytest.raises(ValueError, match=name) as e:
        cfg.validate()
    assert "\n" not in str(e.value)


def test_validate_accepts_the_defaults():
    for cls in (SLConfig, DOConfig, FinetuneConfig):
        cls().validate()
    DOConfig(method="rk4", step_size=0.1).validate()
    for name in ("sat", "quad", "lq"):
        p = get_problem(name)
        SLConfig.for_problem(p).validate(), DOConfig.for_problem(p).validate(), FinetuneConfig.for_problem(p).validate()


def test_resolve_device():
    from learner.model.device import resolve_device

    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="unknown device 'foo'"):
        resolve_device("foo")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="^CUDA is not available$"):
            resolve_device("cuda")


@pytest.mark.parametrize("args,msg", [
    (["direct", "-p", "lq", "--iters", "0"], "iters must be an integer >= 1"),
    (["direct", "-p", "lq", "--batch", "0"], "batch must be"),
    (["direct", "-p", "lq", "--rtol", "0"], "rtol must be > 0"),
    (["direct", "-p", "lq", "--n-val", "0"], "n_val must be"),
    (["direct", "-p", "lq", "--noise", "-1"], "noise must be >= 0"),
    (["direct", "-p", "lq", "--method", "rk4", "--step-size", "0"], "step_size must be > 0"),
    (["direct", "-p", "lq", "--method", "rk4"], "fixed-step only"),
    (["direct", "-p", "lq", "--device", "foo"], "unknown device 'foo'"),
    (["direct", "-p", "lq", "--out", "/dev/full"], "not a regular file"),
    (["direct", "-p", "lq", "--out", "/nonexistent_dir_xyz/do.pt"], "does not exist"),
])
def test_cli_direct_refuses_before_any_work(tmp_path, monkeypatch, args, msg):
    import learner.training.train as tr

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(tr, "rollout", lambda *a, **k: pytest.fail("work started"))
    if "/dev/full" in args and not __import__("os").path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    r = runner.invoke(learn_app, args)
    assert r.exit_code == 2 and msg in r.output and r.output.count("\n") == 1, r.output
    assert r.output.startswith("error: ")
    assert list(tmp_path.iterdir()) == []  # nothing written
    if "/dev/full" in args:
        import stat

        assert stat.S_ISCHR(__import__("os").stat("/dev/full").st_mode)


def test_cli_device_cuda_without_cuda(tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    r = runner.invoke(learn_app, ["direct", "-p", "lq", "--device", "cuda", "--out", str(tmp_path / "d.pt")])
    assert r.exit_code == 2 and r.output == "error: CUDA is not available\n", r.output


@pytest.mark.parametrize("args,msg", [(["--epochs", "0"], "epochs must be"), (["--batch", "0"], "batch must be"),
                                      (["--lr", "nan"], "lr must be a finite number")])
def test_cli_pretrain_refuses_before_any_work(lq_data, tmp_path, args, msg):
    _, train, _ = lq_data
    r = runner.invoke(learn_app, ["pretrain", "--data", str(train), "--out", str(tmp_path / "p.pt")] + args)
    assert r.exit_code == 2 and msg in r.output and r.output.count("\n") == 1, r.output
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- full disk, Ctrl-C, progress
def _tiny_do(**kw):
    return DOConfig(**{"iters": 4, "batch": 8, "lr": 1e-2, "method": "rk45", "rtol": 1e-4, "atol": 1e-4,
                       "val_every": 2, "n_val": 4, "seed": 0, **kw})


def _state(path):
    return Policy.read_checkpoint(path)["state_dict"]


def test_full_disk_keeps_old_files_and_leaves_no_temporaries(lq_data, tmp_path, monkeypatch):
    import errno

    import learner.model.policy as pol
    from factory.common.files import DiskFull

    p, _, _ = lq_data
    out = tmp_path / "do.pt"
    direct(p, out, _tiny_do(iters=2), log=None, progress=False)
    before = {f.name: f.read_bytes() for f in tmp_path.iterdir()}
    real_save = torch.save

    def full(obj, f, *a, **k):  # writes a part, then the disk is full
        with open(f, "wb") as fh:
            fh.write(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(pol.torch, "save", full)
    with pytest.raises(DiskFull, match="^disk full while writing .*do"):
        direct(p, out, _tiny_do(iters=4), resume=True, log=None, progress=False)
    monkeypatch.setattr(pol.torch, "save", real_save)
    after = {f.name: f.read_bytes() for f in tmp_path.iterdir()}
    assert not [n for n in after if ".tmp" in n]
    for name in ("do.pt", "do.last.pt"):
        assert after[name] == before[name]
    # the CLI says it in one line, exit 2
    monkeypatch.setattr(pol.torch, "save", full)
    r = runner.invoke(learn_app, ["direct", "-p", "lq", "--T", "2", "--iters", "2", "--batch", "8", "--n-val", "4",
                                  "--method", "rk45", "--rtol", "1e-4", "--atol", "1e-4", "--no-progress",
                                  "--out", str(tmp_path / "cli.pt")])
    errors = [line for line in r.output.splitlines() if line.startswith("error:")]
    assert r.exit_code == 2 and errors == [f"error: disk full while writing {tmp_path / 'cli.pt'}"], r.output
    assert not [f for f in tmp_path.iterdir() if ".tmp" in f.name]


@pytest.mark.parametrize("sig,noise", [("SIGINT", 0.0), ("SIGTERM", 0.0), ("SIGINT", 0.05)])
def test_interrupt_keeps_last_checkpoint_and_resumes_exactly(lq_data, tmp_path, sig, noise):
    """Also with measurement noise: its generator's state is saved and restored too."""
    import os
    import signal

    from learner.training.callbacks import Callback, TrainingInterrupted

    p, _, _ = lq_data

    class KillAt(Callback):  # the signal arrives during step 3 (after the checkpoint of step 2)
        def on_step(self, rec):
            if rec.done == 3:
                os.kill(os.getpid(), getattr(signal, sig))

    cfg = _tiny_do(noise=noise)
    ref = direct(p, tmp_path / "ref.pt", cfg, log=None, progress=False)
    old = signal.getsignal(signal.SIGTERM)
    with pytest.raises(TrainingInterrupted, match="--resume") as e:
        direct(p, tmp_path / "do.pt", cfg, log=None, progress=False, callbacks=[KillAt()])
    assert isinstance(e.value, KeyboardInterrupt) and "after 3 of 4" in str(e.value)
    assert "from the last checkpoint at iteration 2" in str(e.value)
    assert signal.getsignal(signal.SIGTERM) == old  # the handler is restored
    assert Policy.read_checkpoint(tmp_path / "do.last.pt")["train_state"]["iter"] == 2
    resumed = direct(p, tmp_path / "do.pt", cfg, resume=True, log=None, progress=False)
    for a, b in zip(_state(tmp_path / "ref.last.pt").values(), _state(tmp_path / "do.last.pt").values()):
        assert torch.equal(a, b)
    assert all(torch.equal(a, b) for a, b in zip(ref.state_dict().values(), resumed.state_dict().values()))
    ref_rows = [r[:-2] for r in csv.reader(open(tmp_path / "ref.csv"))]
    rows = [r[:-2] for r in csv.reader(open(tmp_path / "do.csv"))]
    strip = lambda rs: [r[:7] for r in rs]  # noqa: E731 - without seconds and event
    assert strip(rows) == strip(ref_rows)


def test_last_checkpoint_saved_once_at_the_end_and_final_validation_is_protected(lq_data, tmp_path, monkeypatch):
    """The last checkpoint is written once after the final validation (not also before it), and
    SIGTERM during that validation is a TrainingInterrupted like one during an iteration."""
    import os
    import signal

    import learner.training.checkpoint as ck
    import learner.training.train as tr
    from learner.training.callbacks import Callback, TrainingInterrupted

    p, _, _ = lq_data
    saves, real_save = [], ck.Checkpointer.save

    def counted(self, which, done):
        saves.append((which, done))
        real_save(self, which, done)

    monkeypatch.setattr(ck.Checkpointer, "save", counted)
    direct(p, tmp_path / "a.pt", _tiny_do(), log=None, progress=False)
    assert [s for s in saves if s[0] == "last"] == [("last", 2), ("last", 4)]

    class AfterLast(Callback):
        done = False

        def on_step(self, rec):
            AfterLast.done = rec.done == 4

    real_rollout = tr.rollout

    def rollout_then_term(*a, **k):  # the final validation's rollout gets SIGTERM
        if AfterLast.done:
            os.kill(os.getpid(), signal.SIGTERM)
        return real_rollout(*a, **k)

    monkeypatch.setattr(tr, "rollout", rollout_then_term)
    saves.clear()
    with pytest.raises(TrainingInterrupted, match="after 4 of 4; .*at iteration 2"):
        direct(p, tmp_path / "b.pt", _tiny_do(), log=None, progress=False, callbacks=[AfterLast()])
    assert [s for s in saves if s[0] == "last"] == [("last", 2)]
    assert Policy.read_checkpoint(tmp_path / "b.last.pt")["train_state"]["iter"] == 2


def test_progress_plain_lines_and_quiet(lq_data, tmp_path, capsys):
    from factory.common.progress import set_verbosity, verbosity

    _, train, _ = lq_data
    pretrain(train, tmp_path / "a.pt", SLConfig(epochs=2, batch=256, seed=0), log=None)
    err = capsys.readouterr().err
    assert "pretrain: 2/2 (100%)" in err and "loss" in err
    level = verbosity()
    set_verbosity(0)
    try:
        pretrain(train, tmp_path / "b.pt", SLConfig(epochs=2, batch=256, seed=0), log=print)
    finally:
        set_verbosity(level)
    cap = capsys.readouterr()
    assert cap.err == "" and "pre-training on" not in cap.out


def test_package_face_exports_functions():
    """The package top binds the public functions, not the modules of the same name."""
    import importlib

    importlib.import_module("learner.simulation.rollout")
    importlib.import_module("learner.workflows.adaptive")
    from learner import adaptive, evaluate, finetune, pretrain, rollout, rollout_cost, run_pipeline_demo

    assert callable(rollout) and rollout.__name__ == "rollout" and adaptive.__name__ == "adaptive"
    assert callable(rollout_cost) and run_pipeline_demo.__module__ == "learner.workflows.pipeline"
    assert evaluate.__name__ == "evaluate_policies" and callable(pretrain) and callable(finetune)
    from factory import Problem, generate, solve

    assert callable(generate) and generate.__module__ == "factory.run.generate" and callable(solve)
    assert isinstance(Problem, type)


def test_cli_interrupt_prints_how_to_resume(lq_data, tmp_path, monkeypatch):
    import learner.training.train as tr
    from learner.training.callbacks import TrainingInterrupted

    def interrupted(*a, **k):
        raise TrainingInterrupted("interrupted after 2 of 5; rerun with --resume to continue from x.last.pt")

    monkeypatch.setattr(tr, "direct", interrupted)
    r = runner.invoke(learn_app, ["direct", "-p", "lq", "--out", str(tmp_path / "d.pt")])
    assert r.exit_code == 130, r.output
    assert r.stderr == "error: interrupted after 2 of 5; rerun with --resume to continue from x.last.pt\n"


def test_demo_options_are_checked_first(tmp_path):
    from learner.workflows.pipeline import DemoConfig

    with pytest.raises(ValueError, match="finetune_iters must be an integer >= 1"):
        DemoConfig(out=str(tmp_path / "d"), finetune_iters=0).validate()
    r = runner.invoke(learn_app, ["demo", "--out", str(tmp_path / "d"), "--epochs", "0"])
    assert r.exit_code == 2 and "epochs must be" in r.output and not (tmp_path / "d").exists()


def test_training_rollouts_compile_only_when_it_pays():
    """compile=None compiles only runs long enough to repay the one-off compilation."""
    from learner.training.config import COMPILE_MIN_WORK, DOConfig

    assert DOConfig(iters=10, batch=2048).use_compile() is False
    assert DOConfig(iters=COMPILE_MIN_WORK // 1024, batch=1024).use_compile() is None  # the rollout decides
    assert DOConfig(iters=10, batch=2048, compile=True).use_compile() is True
    assert DOConfig(iters=10 ** 4, batch=2048, compile=False).use_compile() is False


def test_anchor_regret_is_the_mean_of_the_worst_tail():
    from learner.training.train import anchor_regret

    J = torch.tensor([1.0, 2.0, 4.0, 8.0], requires_grad=True)
    J_star = torch.tensor([1.0, 1.0, 1.0, 1.0])
    r = anchor_regret(J, J_star, 0.5)  # the worst two: log 8 and log 4
    assert float(r.detach()) == pytest.approx((np.log(8.0) + np.log(4.0)) / 2)
    r.backward()
    assert J.grad.tolist() == pytest.approx([0.0, 0.0, 0.5 / 4.0, 0.5 / 8.0])
    assert float(anchor_regret(J.detach(), J_star, 0.01)) == pytest.approx(np.log(8.0))  # at least one


def test_anchored_finetune_lowers_the_anchors_worst_regret(lq_data, sat_data, tmp_path):
    from learner.training.train import anchor_regret, load_anchors

    p, train, _ = lq_data
    pre = pretrain(train, tmp_path / "pre.pt", SLConfig(epochs=1, lr=1e-3, batch=64, seed=1), log=None)
    xa, Ja = load_anchors(train, p, torch.float32, "cpu")
    assert xa.shape == (79, p.n) and torch.all(Ja > 0)  # the failed row is left out
    x2, J2 = load_anchors([train, str(train)], p, torch.float32, "cpu")  # several files: concatenated
    assert torch.equal(x2, torch.cat([xa, xa])) and torch.equal(J2, torch.cat([Ja, Ja]))
    FinetuneConfig(anchors=[str(train), str(train)]).validate()
    with pytest.raises(ValueError, match="anchors must be a path or a list of paths"):
        FinetuneConfig(anchors=[]).validate()

    def worst(pi):
        with torch.no_grad():
            return float(anchor_regret(rollout(pi, p, xa, method="rk45", rtol=1e-6, atol=1e-6).J, Ja, 0.25))

    cfg = FinetuneConfig(iters=30, lr=3e-3, batch=16, method="rk45", val_every=5, n_val=16, seed=0, loss="log",
                         anchors=str(train), anchor_batch=64, anchor_weight=4.0, anchor_tail=0.25)
    ft = finetune(pre, tmp_path / "ft.pt", cfg, problem=p, log=None)
    last = Policy.load(side_paths(tmp_path / "ft.pt")[1])
    assert max(worst(ft), worst(last)) < 0.5 * worst(pre), (worst(pre), worst(ft), worst(last))
    # a stopped anchored run resumes (its anchor sampler's state is in the checkpoint)
    short = replace(cfg, iters=3, val_every=1)
    finetune(pre, tmp_path / "r.pt", short, problem=p, log=None)
    assert "anchor_generator" in Policy.read_checkpoint(side_paths(tmp_path / "r.pt")[1])["train_state"]
    finetune(pre, tmp_path / "r.pt", replace(short, iters=5), problem=p, log=None, resume=True)
    assert Policy.read_checkpoint(side_paths(tmp_path / "r.pt")[1])["train_state"]["iter"] == 5
    with pytest.raises(ValueError, match="anchor_tail must be > 0 and <= 1"):
        FinetuneConfig(anchor_tail=1.5).validate()
    _, sat_train = sat_data  # anchors of another problem: refused before any iteration
    with pytest.raises(ValueError, match="the anchors are states of another problem"):
        finetune(pre, tmp_path / "ft2.pt", FinetuneConfig(iters=1, anchors=str(sat_train)), problem=p, log=None)


@pytest.mark.parametrize("loss", ["mean", "log"])
def test_chunked_direct_step_equals_the_whole_batch(tmp_path, loss):
    """DOConfig.chunk rolls the batch out a few states at a time and accumulates the gradient:
    with a fixed step (the same steps for every chunk) the loss and the updated parameters equal
    those of one rollout of the whole batch; with anchors too."""
    p = get_problem("lq")
    anchors = tmp_path / "anchors.h5"
    write_dataset(anchors, p, np.random.default_rng(3).uniform(-1, 1, size=(6, p.n)))
    cfg = DOConfig(iters=2, batch=10, method="rk4", step_size=p.T / 20, val_every=1, n_val=4, seed=0,
                   dtype="float64", loss=loss, anchors=str(anchors), anchor_batch=4, compile=False)
    whole = direct(p, tmp_path / "whole.pt", cfg, log=None, progress=False)
    parts = direct(p, tmp_path / "parts.pt", replace(cfg, chunk=3), log=None, progress=False)
    for a, b in zip(whole.parameters(), parts.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)
    rows = [list(csv.DictReader(open(tmp_path / f"{k}.csv"))) for k in ("whole", "parts")]
    assert [float(r["loss"]) for r in rows[0][:2]] == pytest.approx([float(r["loss"]) for r in rows[1][:2]], rel=1e-12)
    with pytest.raises(ValueError, match="chunk"):
        DOConfig(chunk=0).validate()
