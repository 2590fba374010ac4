"""Policy: evaluation API, scaling guards, bounds, persistence, problem check, export."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from factory.problems import get_problem
from learner import Policy

torch.set_num_threads(1)


@pytest.fixture
def quad_policy():
    return Policy.for_problem(get_problem("quad"), seed=0)


def test_call_numpy_torch_batched_unbatched(quad_policy):
    pi = quad_policy
    x = get_problem("quad").sample_x0(5, 0)
    t = np.linspace(0, 16, 5)
    u = pi(t, x)
    assert isinstance(u, np.ndarray) and u.shape == (5, 4)
    ut = pi(torch.as_tensor(t, dtype=torch.float32), torch.as_tensor(x, dtype=torch.float32))
    assert isinstance(ut, torch.Tensor) and ut.shape == (5, 4) and ut.requires_grad
    np.testing.assert_allclose(ut.detach().numpy(), u, rtol=1e-6, atol=1e-6)
    u1 = pi(t[2], x[2])
    assert u1.shape == (4,)
    np.testing.assert_allclose(u1, u[2], rtol=1e-6, atol=1e-6)
    # scalar t broadcasts over the batch
    np.testing.assert_allclose(pi(4.0, x), pi(np.full(5, 4.0), x), rtol=1e-6)
    with pytest.raises(ValueError, match="n=12"):
        pi(t, x[:, :5])


def test_zero_output_is_nominal_and_fused_matches():
    p = get_problem("quad")
    pi = Policy.for_problem(p, seed=1)
    for mod in pi.net:
        if isinstance(mod, torch.nn.Linear) and mod is pi.net[-1]:
            torch.nn.init.zeros_(mod.weight), torch.nn.init.zeros_(mod.bias)
    np.testing.assert_allclose(pi(0.0, p.sample_x0(3, 0)), np.tile(p.u_d, (3, 1)), rtol=1e-6)
    pi = Policy.for_problem(p, seed=2).double()
    x = torch.as_tensor(p.sample_x0(7, 1))
    np.testing.assert_allclose(pi.fused()(3.5, x).detach().numpy(),
                               pi(torch.full((7,), 3.5, dtype=torch.float64), x).detach().numpy(), rtol=1e-10)


def test_zero_width_range_is_guarded():
    # w_b = 0 in every quadrotor initial state: lb == ub must not divide by zero
    p = get_problem("quad")
    assert np.all(p.x0_lb[9:] == p.x0_ub[9:])
    pi = Policy(12, 4, 16.0, p.x0_lb, p.x0_ub, u_d=p.u_d)
    assert torch.all(pi.x_ub > pi.x_lb)
    assert np.all(np.isfinite(pi(1.0, p.sample_x0(4, 0))))


def test_control_bounds_squash():
    pi = Policy(2, 1, 1.0, [-1, -1], [1, 1], u_scale=100.0, u_lb=[-0.5], u_ub=[2.0], problem=None)
    u = pi(np.zeros(50), np.random.default_rng(0).uniform(-30, 30, (50, 2)))
    assert np.all(u >= -0.5) and np.all(u <= 2.0)
    p = get_problem("sat", u_max=0.3)
    pi = Policy.for_problem(p)
    assert pi.bounded and np.all(np.abs(pi(0.0, p.sample_x0(20, 0) * 50)) <= 0.3 + 1e-6)


def test_save_load_roundtrip_refuses_wrong_problem(tmp_path, quad_policy):
    p = get_problem("quad")
    quad_policy.history = {"note": "unit test"}
    path = tmp_path / "q.pt"
    quad_policy.save(path)
    pi = Policy.load(path, problem=p)
    x = p.sample_x0(4, 3)
    np.testing.assert_allclose(pi(2.0, x), quad_policy(2.0, x), rtol=1e-6)
    assert pi.history == {"note": "unit test"}
    ck = Policy.read_checkpoint(path)
    assert ck["problem"]["problem"] == "quadrotor" and "torch" in ck["versions"]
    assert pi.make_problem().describe() == p.describe()
    Policy.load(path, problem=p.describe())  # descriptions work too
    with pytest.raises(ValueError, match="trained for problem quadrotor"):
        Policy.load(path, problem=get_problem("quad", domain="small"))
    with pytest.raises(ValueError, match="trained for problem quadrotor"):
        Policy.load(path, problem=get_problem("sat"))
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable policy"):
        Policy.load(tmp_path / "junk.pt")


def test_import_learner_is_light():
    """Deploying a policy needs torch, numpy and the problem definitions: no CasADi, h5py or scipy,
    and of the factory only its problems and common files."""
    code = ("import sys, learner; from learner import Policy; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'casadi', 'h5py', 'scipy'})); "
            "print(sorted(m for m in sys.modules if m.startswith('factory.') "
            "and not m.startswith(('factory.problems', 'factory.common', 'factory.version'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["[]", "[]"]


def test_export_onnx_and_torchscript_match(tmp_path, quad_policy):
    import onnx
    from onnx.reference import ReferenceEvaluator

    from cli import learn_app

    path = tmp_path / "q.pt"
    quad_policy.save(path)
    p = get_problem("quad")
    x = p.sample_x0(6, 5).astype(np.float32)
    t = np.linspace(0, 16, 6).astype(np.float32)
    ref = quad_policy(t, x)
    runner = CliRunner()
    r = runner.invoke(learn_app, ["export", "--policy", str(path), "--format", "torchscript"])
    assert r.exit_code == 0, r.output
    ts = torch.jit.load(str(tmp_path / "q.ts"))
    np.testing.assert_allclose(ts(torch.from_numpy(t), torch.from_numpy(x)).detach().numpy(), ref, rtol=1e-5, atol=1e-5)
    r = runner.invoke(learn_app, ["export", "--policy", str(path), "--format", "onnx", "--out",
                                  str(tmp_path / "q.onnx")])
    assert r.exit_code == 0, r.output
    model = onnx.load(str(tmp_path / "q.onnx"))
    meta = {e.key: e.value for e in model.metadata_props}
    assert json.loads(meta["problem"])["problem"] == "quadrotor" and meta["n"] == "12"
    u = ReferenceEvaluator(model).run(None, {"t": t, "x": x})[0]
    np.testing.assert_allclose(u, ref, rtol=1e-5, atol=1e-5)
    r = runner.invoke(learn_app, ["export", "--policy", str(path), "--format", "pickle"])
    assert r.exit_code == 2 and "unknown export format" in r.output


def test_export_refuses_bad_outputs_in_one_line(tmp_path, quad_policy):
    from cli import learn_app

    path = tmp_path / "q.pt"
    quad_policy.save(path)
    runner = CliRunner()
    r = runner.invoke(learn_app, ["export", "--policy", str(path), "--out", str(tmp_path / "missing" / "q.onnx")])
    assert r.exit_code == 2 and r.output.startswith("error: folder of exported model") and r.output.count("\n") == 1
    r = runner.invoke(learn_app, ["export", "--policy", str(path), "--format", "ts"])
    assert r.exit_code == 2 and "unknown export format 'ts'" in r.output
    r = runner.invoke(learn_app, ["export", "--policy", str(path), "--out", str(tmp_path)])
    assert r.exit_code == 2 and "is a directory" in r.output
    assert sorted(f.name for f in tmp_path.iterdir()) == ["q.pt"]


def test_policy_save_refuses_device_paths():
    import os

    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    with pytest.raises(ValueError, match="not a regular file"):
        Policy.for_problem(get_problem("sat")).save("/dev/full")
    import stat

    assert stat.S_ISCHR(os.stat("/dev/full").st_mode)


def test_squash_keeps_u_d_and_takes_one_sided_and_infinite_bounds():
    """A zero network output gives u_d whatever the bounds (u_d off their middle, one side
    infinite); outputs stay inside; the slope at u_d is 1; the fused path agrees."""
    inf = float("inf")
    pi = Policy(2, 3, 1.0, [-1, -1], [1, 1], u_d=[0.5, 0.0, 1.0], u_scale=1.0,
                u_lb=[0.0, -inf, -2.0], u_ub=[2.0, 0.3, inf], problem=None)
    assert pi.squash == "ud" and pi.bounded
    z = torch.zeros(5, 3)
    assert torch.allclose(pi.output(z), pi.u_d.expand(5, 3), atol=0)
    big = pi.output(torch.tensor([[1e3, 1e3, 1e3], [-1e3, -1e3, -1e3]]))
    assert torch.all(big[0, :2] <= torch.tensor([2.0, 0.3])) and big[0, 2] == pytest.approx(1e3 + 1.0)
    assert torch.all(big[1, [0, 2]] >= torch.tensor([0.0, -2.0])) and big[1, 1] == pytest.approx(-1e3)
    o = torch.zeros(1, 3, requires_grad=True)
    pi.output(o).sum().backward()
    assert torch.allclose(o.grad, torch.ones(1, 3))
    x = torch.rand(7, 2) * 2 - 1
    assert torch.allclose(pi.fused()(0.3, x), pi(torch.full((7,), 0.3), x), atol=1e-6)


def test_old_checkpoints_keep_their_squashing(tmp_path):
    """A checkpoint written before the u_d-centred squashing (no "squash" in its config) loads
    with the former mid-centred form, so its controls are unchanged."""
    pi = Policy(2, 1, 1.0, [-1, -1], [1, 1], u_d=[0.5], u_lb=[-0.5], u_ub=[2.0], problem=None, squash="mid")
    ck = pi.checkpoint()
    del ck["config"]["squash"]
    torch.save(ck, tmp_path / "old.pt")
    old = Policy.load(tmp_path / "old.pt")
    x = np.random.default_rng(0).uniform(-1, 1, (6, 2))
    assert old.squash == "mid" and np.allclose(old(np.zeros(6), x), pi(np.zeros(6), x))
