"""Policy heads (plain / LQR-residual) and gain-augmented (Sobolev) supervised learning."""
import json

import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from factory.problems import get_problem
from learner import Policy
from learner.training.config import DOConfig, FinetuneConfig, NetConfig, SLConfig
from learner.model.lqr import LQRController
from learner.model.policy import interp_gain, squash
from learner.simulation.rollout import rollout
from learner.training.train import direct, pretrain, sobolev_terms

torch.set_num_threads(1)
runner = CliRunner()


def vanderpol():
    from examples.vanderpol import VanDerPol

    return VanDerPol()


def scramble(policy: Policy, seed: int, std: float = 0.7) -> Policy:
    """Random network weights, far from any initialisation: the head's identities hold for any."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in policy.net.parameters():
            p.copy_(std * torch.randn(p.shape, generator=g, dtype=torch.float64))
    return policy


def transition(p, t: float) -> np.ndarray:
    """(n, n) closed-loop state transition from 0 to t of the LQ toy's optimal feedback: with
    [X; Y](t) = expm(H (t - T)) [I; Qf] (H the Hamiltonian matrix), P = Y X^-1 and x(t) = X(t) X(0)^-1 x0."""
    from scipy.linalg import expm

    n = p.n
    H = np.block([[p.A, -p.B @ np.linalg.inv(p.R) @ p.B.T], [-p.Q, -p.A.T]])
    X = [(expm(H * (s - p.T)) @ np.vstack([np.eye(n), p.Qf]))[:n] for s in (t, 0.0)]
    return X[0] @ np.linalg.inv(X[1])


def lq_file(path, p, n_traj, K=11, seed=0, gains=True):
    """A trajectory file of the LQ toy's exact optimal trajectories (closed loop under the Riccati
    gain), u = -K(t) x and, if ``gains``, the dataset ``gain`` = du*/dx = -K(t) (rows, K, m, n)."""
    ts = np.linspace(0.0, p.T, K)
    x0s = p.sample_x0(n_traj, seed)
    gain = np.stack([-p.gain(t) for t in ts])  # (K, m, n)
    x = np.einsum("kij,bj->bki", np.stack([transition(p, t) for t in ts]), x0s)  # (N, K, n)
    u = np.einsum("kmn,bkn->bkm", gain, x)
    arr = {"x0": x0s, "t0": np.zeros(n_traj), "J": np.array([p.optimal_cost(x0) for x0 in x0s]),
           "status": np.zeros(n_traj, np.int8), "t": np.tile(ts, (n_traj, 1)), "x": x, "u": u}
    if gains:
        arr["gain"] = np.broadcast_to(gain, (n_traj,) + gain.shape).copy()
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "ocfactory-trajectories"
        f.attrs["problem"] = p.name
        f.attrs["problem_params"] = json.dumps(p.params())
        f.attrs["n"], f.attrs["m"] = p.n, p.m
        for k, v in arr.items():
            f.create_dataset(k, data=v)
    return path


@pytest.fixture(scope="module")
def lq_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("lqg")
    p = get_problem("lq", T=2.0)
    return p, lq_file(d / "g.h5", p, 40), lq_file(d / "nog.h5", p, 40, gains=False), lq_file(d / "v.h5", p, 5, seed=1)


# --------------------------------------------------------------------------- the LQR-residual head
@pytest.mark.parametrize("make", [lambda: get_problem("lq"), lambda: get_problem("sat"), vanderpol],
                         ids=["lq", "satellite", "vanderpol-bounded"])
def test_lqr_head_is_the_lqr_at_the_target_for_any_weights(make):
    p = make()
    fresh = Policy.for_problem(p, seed=0, head="lqr-residual").double()
    ctrl = LQRController(p)
    xr = p.sample_x0(5, 9)
    # a fresh residual is zero: the policy is the LQR everywhere (through the squashing if bounded)
    lqr = torch.as_tensor(p.u_d - (xr - p.x_target) @ ctrl.K(0.4 * p.T).T)
    if fresh.bounded:
        lqr = squash(lqr, fresh.squash_params(), fresh.squash)
    assert np.abs(fresh(0.4 * p.T, xr) - lqr.numpy()).max() < 1e-3 * max(1.0, float(lqr.abs().max()))
    pi = scramble(fresh, 1)
    xs = torch.as_tensor(p.x_target, dtype=torch.float64)
    ud = torch.as_tensor(p.u_d, dtype=torch.float64)
    # the table holds the LQR gain at its knots (the analytic Riccati gain for the LQ toy)
    G = pi.lqr_K.shape[0]
    assert pi.lqr_t[0] == 0 and pi.lqr_t[-1] == p.T
    for i in (0, G // 3, G - 2, G - 1):
        tn = float(pi.lqr_t[i])
        np.testing.assert_allclose(pi.lqr_K[i].numpy(), ctrl.K(tn), rtol=1e-9, atol=1e-9)
        if p.name == "lq":
            np.testing.assert_allclose(pi.lqr_K[i].numpy(), p.gain(tn), rtol=1e-7, atol=1e-8)
    fused = pi.fused()
    scale = np.abs(pi.lqr_K.numpy()).max()
    for t in (0.0, 0.123 * p.T, 0.5 * p.T, 0.977 * p.T, 0.9999 * p.T, p.T):
        K = pi.lqr_gain(torch.tensor([t], dtype=torch.float64))[0]
        assert np.abs(K.numpy() - ctrl.K(t)).max() < 2e-4 * scale  # cubic Hermite between knots
        # the float path: another order of the same float64 operations, so agreement to rounding (1e-12 of the gains' scale)
        assert torch.allclose(K, interp_gain(pi.lqr_t, pi.lqr_K, t, dK=pi.lqr_dK), rtol=1e-12, atol=1e-12 * scale)
        assert torch.allclose(pi(t, xs), ud, atol=1e-12)
        J = torch.func.jacrev(lambda x: pi(t, x))(xs)  # reverse mode through the forward pass
        assert (J + K).abs().max() < 1e-6
        Jf = torch.func.jacrev(lambda x: fused(t, x.unsqueeze(0))[0])(xs)  # the rollouts' closure
        assert (Jf + K).abs().max() < 1e-6 and torch.allclose(fused(t, xs.unsqueeze(0))[0], ud, atol=1e-12)
    # away from the target the residual does act (the weights are not zero); the rollouts'
    # fused closure is the same function
    x = torch.as_tensor(p.sample_x0(4, 3), dtype=torch.float64)
    assert torch.allclose(fused(0.3, x), pi(0.3, x), atol=1e-12)
    assert torch.allclose(fused(torch.tensor(0.3, dtype=torch.float64), x), pi(0.3, x), atol=1e-12)
    lqr = torch.as_tensor(ctrl(0.3, x.numpy()))
    assert (pi(0.3, x) - lqr).abs().max() > 1e-3


def test_lqr_head_with_zero_residual_is_optimal_on_lq(monkeypatch):
    import importlib

    ro = importlib.import_module("learner.simulation.rollout")

    monkeypatch.setattr(ro, "COMPILE_BACKEND", "aot_eager")  # the production graph, no code generation
    monkeypatch.setattr(ro, "_COMPILED", {})
    p = get_problem("lq")
    pi = scramble(Policy.for_problem(p, seed=0, head="lqr-residual").double(), 2)
    with torch.no_grad():
        pi.net[-1].weight.zero_()  # a constant network output: r = 0, whatever the bias
    x0 = torch.as_tensor(p.sample_x0(6, 4), dtype=torch.float64)
    with torch.no_grad():
        r = rollout(pi, p, x0, method="rk45", rtol=1e-10, atol=1e-10)
    J_opt = np.array([p.optimal_cost(x) for x in x0.numpy()])
    np.testing.assert_allclose(r.J.numpy(), J_opt, rtol=1e-6)
    # the compiled whole RK step (this head's constants ride along with the folded parameters):
    # the eager loop's steps, costs and gradients (a residual that acts)
    pr = scramble(Policy.for_problem(p, seed=1, head="lqr-residual").double(), 1)
    out = []
    for comp in (False, True):
        pr.zero_grad()
        rr = rollout(pr, p, x0, method="rk23", rtol=1e-7, atol=1e-7, compile=comp)
        rr.J.mean().backward()
        out.append((rr, torch.cat([q.grad.reshape(-1) for q in pr.parameters()])))
    (re, ge), (rc, gc) = out
    assert (rc.steps, rc.nfe) == (re.steps, re.nfe) and ge.abs().max() > 1e-6
    torch.testing.assert_close(rc.J, re.J, rtol=1e-12, atol=0)
    torch.testing.assert_close(gc, ge, rtol=0, atol=1e-9 * float(ge.abs().max()))
    # a plain policy with random weights is far from it
    plain = scramble(Policy.for_problem(p, seed=0).double(), 2)
    with torch.no_grad():
        assert (rollout(plain, p, x0, method="rk45").J.numpy() > 1.05 * J_opt).any()


@pytest.mark.parametrize("make", [lambda: get_problem("sat"), lambda: get_problem("quad"), vanderpol],
                         ids=["satellite", "quadrotor", "vanderpol"])
def test_gain_table_is_a_c1_cubic_within_its_tolerance(make):
    """The head's gain table: cubic Hermite through the Riccati gain and its exact slope, within
    tol x max |K| everywhere on [0, T] (checked on a grid 16x finer than the knots), C1 at the
    knots, and with far fewer knots than linear interpolation needs at the same tolerance."""
    from learner.model.lqr import gain_table

    p = make()
    ctrl = LQRController(p)
    tk, K, dK = gain_table(p, tol=1e-4)
    scale = np.abs(K).max()
    for i in (0, len(tk) // 2, len(tk) - 1):  # the slopes are dK/dt (central differences)
        t0 = min(max(float(tk[i]), 1e-5), p.T - 1e-5)
        fd = (ctrl.K(t0 + 1e-6) - ctrl.K(t0 - 1e-6)) / 2e-6
        np.testing.assert_allclose(ctrl.dK(t0), fd, atol=1e-5 * max(1.0, np.abs(fd).max()))
    tkt, Kt, dKt = (torch.as_tensor(a) for a in (tk, K, dK))
    fine = np.unique(np.concatenate([np.linspace(a, b, 17) for a, b in zip(tk[:-1], tk[1:])]))
    err = max(np.abs(interp_gain(tkt, Kt, float(s), dK=dKt).numpy() - ctrl.K(float(s))).max() for s in fine)
    assert err <= 1.5e-4 * scale
    # batched and float paths agree; the interpolant's slope is continuous across an inner knot
    Kb = interp_gain(tkt, Kt, torch.as_tensor(fine), dK=dKt).numpy()
    np.testing.assert_allclose(Kb, np.stack([interp_gain(tkt, Kt, float(s), dK=dKt).numpy() for s in fine]),
                               atol=1e-12 * scale)
    j, e = len(tk) // 2, 1e-7 * float(tk[-1] - tk[0])
    left = (interp_gain(tkt, Kt, float(tk[j]), dK=dKt) - interp_gain(tkt, Kt, float(tk[j]) - e, dK=dKt)) / e
    right = (interp_gain(tkt, Kt, float(tk[j]) + e, dK=dKt) - interp_gain(tkt, Kt, float(tk[j]), dK=dKt)) / e
    assert (left - right).abs().max() < 1e-3 * max(1.0, float(np.abs(dK).max()))
    # the slopes are what buys the accuracy: linear interpolation on the same knots errs 10x more
    err_lin = max(np.abs(interp_gain(tkt, Kt, float(s)).numpy() - ctrl.K(float(s))).max() for s in fine)
    assert err_lin > 10 * err and len(tk) < 100


def test_closed_loops_restart_at_the_heads_gain_knots():
    """The evaluator integrates piecewise between the head's knots (its gain is piecewise linear
    in t): the same costs as one integration across them, in fewer right-hand-side calls."""
    from learner.evaluation.closed_loop import EvalConfig, policy_controller, simulate

    p = vanderpol()
    pi = scramble(Policy.for_problem(p, seed=0, head="lqr-residual").double(), 5, std=0.3)
    assert pi.breakpoints() is not None and Policy.for_problem(p, seed=0).breakpoints() is None
    c = policy_controller(pi)
    assert np.array_equal(c.breakpoints, pi.lqr_t.numpy())
    calls = {"pieces": 0, "across": 0}

    def counted(key, with_breakpoints):
        def f(t, x):
            calls[key] += 1
            return c(t, x)
        if with_breakpoints:
            f.breakpoints = c.breakpoints
        return f

    x0, cfg, te = p.sample_x0(6, 2), EvalConfig(rtol=1e-10, atol=1e-10), np.array([0.3 * p.T, p.T])
    a = simulate(p, counted("pieces", True), x0, config=cfg, t_eval=te)
    b = simulate(p, counted("across", False), x0, config=cfg, t_eval=te)
    np.testing.assert_allclose(a.J, b.J, rtol=1e-6)  # the one across the kinks is the less accurate
    np.testing.assert_allclose(a.X, b.X, rtol=1e-6, atol=1e-8)
    assert a.X.shape == (6, 2, p.n) and calls["pieces"] < calls["across"]
    # J at t_eval's end is the cost of the whole horizon, also when t_eval stops earlier
    short = simulate(p, c, x0, config=cfg, t_eval=np.array([0.5 * p.T]))
    np.testing.assert_allclose(short.J, a.J, rtol=1e-8)


@pytest.mark.parametrize("head", ["plain", "lqr-residual"])
@pytest.mark.parametrize("make,act", [(lambda: get_problem("sat"), "tanh"), (vanderpol, "tanh"),
                                      (lambda: get_problem("lq"), "elu"), (lambda: get_problem("lq"), "silu"),
                                      (lambda: get_problem("lq"), "gelu"), (lambda: get_problem("lq"), "softplus"),
                                      (lambda: get_problem("lq"), "relu")])
def test_exact_jacobians_match_torch_func(make, act, head):
    p = make()
    pi = scramble(Policy.for_problem(p, seed=0, width=8, depth=2, activation=act, head=head).double(), 5)
    x = torch.as_tensor(p.sample_x0(6, 1), dtype=torch.float64)
    t = torch.linspace(0.0, p.T, 3, dtype=torch.float64).repeat(2)  # repeated times: the deduplicated anchor
    assert torch.allclose(pi(t, x), pi.control(t, x), rtol=1e-12, atol=1e-12)  # two float64 paths: rounding only
    ref = torch.func.vmap(torch.func.jacrev(lambda ti, xi: pi(ti, xi), argnums=1))(t, x)
    for mode in ("forward", "reverse"):
        u, J = pi.jacobian(t, x, mode)
        assert torch.allclose(J, ref, atol=1e-12, rtol=1e-10), mode
        assert torch.allclose(u, pi(t, x), rtol=1e-12, atol=1e-12)  # the Jacobian's forward pass: rounding only


# --------------------------------------------------------------------------- persistence and export
def test_checkpoint_round_trip_and_old_checkpoints_load_as_plain(tmp_path):
    p = vanderpol()
    pi = scramble(Policy.for_problem(p, seed=0, head="lqr-residual").double(), 3).float()
    pi.save(tmp_path / "h.pt")
    back = Policy.load(tmp_path / "h.pt", problem=p)
    assert back.head == "lqr-residual" and back.config()["head"] == "lqr-residual"
    assert torch.equal(back.lqr_K, pi.lqr_K) and torch.equal(back.lqr_t, pi.lqr_t)
    assert torch.equal(back.x_target, pi.x_target)
    x = torch.as_tensor(p.sample_x0(5, 0), dtype=torch.float32)
    assert torch.equal(back(1.7, x), pi(1.7, x))
    # a checkpoint written before heads existed (no "head" nor "x_target" in its config)
    plain = Policy.for_problem(p, seed=0)
    ck = plain.checkpoint()
    del ck["config"]["head"], ck["config"]["x_target"]
    torch.save(ck, tmp_path / "old.pt")
    old = Policy.load(tmp_path / "old.pt")
    assert old.head == "plain" and "lqr_K" not in old.state_dict() and torch.equal(old(0.5, x), plain(0.5, x))
    assert torch.equal(back.lqr_dK, pi.lqr_dK)
    # a checkpoint written before the table stored slopes: linear interpolation between its knots
    ck = pi.checkpoint()
    del ck["state_dict"]["lqr_dK"]
    torch.save(ck, tmp_path / "linear.pt")
    lin = Policy.load(tmp_path / "linear.pt", problem=p)
    assert lin.lqr_dK is None and "lqr_dK" not in lin.state_dict()
    tk, K = lin.lqr_t, lin.lqr_K
    tm = 0.5 * float(tk[3] + tk[4])
    assert torch.allclose(lin.lqr_gain(torch.tensor([tm], dtype=torch.float64))[0], 0.5 * (K[3] + K[4]), atol=1e-12)
    x0 = x[:1] + 0.1
    assert torch.allclose(lin.fused()(tm, x0), lin(tm, x0), atol=1e-5)
    with pytest.raises(ValueError, match="unknown head 'lqr'"):
        Policy.for_problem(p, head="lqr")
    with pytest.raises(ValueError, match="head"):
        NetConfig(head="foo").validate()


def test_export_of_the_lqr_head(tmp_path):
    from learner.model.export import export_policy

    p = vanderpol()
    pi = scramble(Policy.for_problem(p, seed=0, head="lqr-residual").double(), 4).float()
    t = np.array([0.0, 1.1, 2.5, 6.0], np.float32)
    x = np.vstack([p.x_target, p.sample_x0(3, 2)]).astype(np.float32)
    ref = pi(t, x)
    ts = torch.jit.load(export_policy(pi, str(tmp_path / "h.ts"), "torchscript"))
    with torch.no_grad():
        np.testing.assert_allclose(ts(torch.from_numpy(t), torch.from_numpy(x)).numpy(), ref, rtol=1e-5, atol=1e-6)
    onnx = pytest.importorskip("onnx")
    pytest.importorskip("onnxscript")
    from onnx.reference import ReferenceEvaluator

    model = onnx.load(export_policy(pi, str(tmp_path / "h.onnx"), "onnx"))
    assert {e.key: e.value for e in model.metadata_props}["head"] == "lqr-residual"
    np.testing.assert_allclose(ReferenceEvaluator(model).run(None, {"t": t, "x": x})[0], ref, rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------- the gain loss
@pytest.mark.parametrize("make,head", [(lambda: get_problem("lq"), "lqr-residual"), (vanderpol, "plain")])
def test_gain_loss_gradient_matches_finite_differences(make, head):
    p = make()
    pi = scramble(Policy.for_problem(p, seed=0, width=3, depth=2, head=head).double(), 6, std=0.5)
    g = torch.Generator().manual_seed(0)
    B = 5
    t = torch.rand(B, generator=g, dtype=torch.float64) * p.T
    x = torch.as_tensor(p.sample_x0(B, 7), dtype=torch.float64)
    u = torch.randn(B, p.m, generator=g, dtype=torch.float64)
    K = torch.randn(B, p.m, p.n, generator=g, dtype=torch.float64)

    def loss():
        lu, lg = sobolev_terms(pi, t, x, u, K)
        return lu + 0.7 * lg

    pi.zero_grad()
    loss().backward()
    eps = 1e-6
    with torch.no_grad():
        for prm in pi.net.parameters():
            flat = prm.view(-1)
            for i in range(flat.numel()):
                v = float(flat[i])
                flat[i] = v + eps
                lp = float(loss())
                flat[i] = v - eps
                lm = float(loss())
                flat[i] = v
                assert abs((lp - lm) / (2 * eps) - float(prm.grad.view(-1)[i])) < 1e-7 * max(1.0, abs(lp))


def _reference_sl(data, cfg: SLConfig) -> dict:
    """The supervised loop as it was before the gain term (u MSE only), for the bit-identity check."""
    from learner.training.data import load_samples

    tr = load_samples(data)
    p = get_problem("lq", T=2.0)
    torch.manual_seed(cfg.seed)
    u_lo, u_hi = tr.u.min(0), tr.u.max(0)
    u_scale = np.maximum(u_hi - p.u_d, p.u_d - u_lo)
    u_scale = np.where(u_scale > 1e-9, u_scale, 1.0)
    pi = Policy(p.n, p.m, p.T, tr.x.min(0), tr.x.max(0), u_d=p.u_d, u_scale=u_scale, width=cfg.net.width,
                depth=cfg.net.depth, activation=cfg.net.activation, problem=p.describe()).train()
    T_, X_, U_ = (torch.as_tensor(a, dtype=torch.float32) for a in (tr.t, tr.x, tr.u))
    sc = pi.u_scale
    opt = torch.optim.Adam(pi.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.lr_step, gamma=cfg.lr_gamma)
    gen = torch.Generator().manual_seed(cfg.seed)
    for _ in range(cfg.epochs):
        perm = torch.randperm(len(T_), generator=gen)
        for j in range(0, len(T_), cfg.batch):
            idx = perm[j:j + cfg.batch]
            loss = (((pi(T_[idx], X_[idx]) - U_[idx]) / sc) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        sched.step()
    return pi.state_dict()


def test_gain_weight_zero_is_bit_identical_to_plain_sl(lq_files, tmp_path):
    p, with_gain, without_gain, _ = lq_files
    cfg = SLConfig(epochs=3, batch=64, lr=1e-2, net=NetConfig(width=8, depth=2), val_every=1)
    pretrain(with_gain, tmp_path / "a.pt", cfg, log=None, progress=False)
    pretrain(without_gain, tmp_path / "b.pt", SLConfig(epochs=3, batch=64, lr=1e-2, net=NetConfig(width=8, depth=2),
                                                        val_every=1, gain_weight=0.0), log=None, progress=False)
    a = Policy.read_checkpoint(tmp_path / "a.last.pt")["state_dict"]
    b = Policy.read_checkpoint(tmp_path / "b.last.pt")["state_dict"]
    ref = _reference_sl(without_gain, cfg)
    assert a.keys() == b.keys() == ref.keys()
    assert all(torch.equal(a[k], b[k]) and torch.equal(a[k], ref[k]) for k in a)


def _gain_error(policy: Policy, data) -> float:
    from learner.training.data import load_samples

    s = load_samples(data)
    pi = policy.double()
    t, x, u, K = (torch.as_tensor(a, dtype=torch.float64) for a in (s.t, s.x, s.u, s.gain))
    with torch.no_grad():
        return float(sobolev_terms(pi, t, x, u, K)[1])


def test_gain_weight_lowers_the_gain_error_at_equal_epochs(lq_files, tmp_path):
    p, with_gain, _, val = lq_files
    base = dict(epochs=25, batch=64, lr=1e-2, net=NetConfig(width=16, depth=2), val_every=5, seed=0)
    plain = pretrain(with_gain, tmp_path / "p.pt", SLConfig(**base), val_data=val, log=None, progress=False)
    sob = pretrain(with_gain, tmp_path / "s.pt", SLConfig(**base, gain_weight=1.0), val_data=val, log=None,
                   progress=False)
    e0, e1 = _gain_error(plain, val), _gain_error(sob, val)
    assert e1 < 0.5 * e0, (e0, e1)
    hist = Policy.read_checkpoint(tmp_path / "s.pt")["history"]["pretrain"]
    assert hist["config"]["gain_weight"] == 1.0
    assert (tmp_path / "s.csv").read_text().splitlines()[0].endswith(",gain_loss")


def test_gain_weight_without_gains_and_bad_heads_are_refused(lq_files, tmp_path):
    from cli import learn_app

    p, _, without_gain, _ = lq_files
    with pytest.raises(ValueError, match=r"nog\.h5 has no gain dataset.*ocfactory generate --gains"):
        pretrain(without_gain, tmp_path / "x.pt", SLConfig(epochs=1, gain_weight=0.5), log=None)
    r = runner.invoke(learn_app, ["pretrain", "--data", str(without_gain), "--out", str(tmp_path / "y.pt"),
                                  "--gain-weight", "1"])
    assert r.exit_code == 2 and r.output.startswith("error: ") and r.output.count("\n") == 1
    assert "ocfactory generate --gains" in r.output and not (tmp_path / "y.pt").exists()
    r = runner.invoke(learn_app, ["pretrain", "--data", str(without_gain), "--out", str(tmp_path / "y.pt"),
                                  "--gain-weight", "-1"])
    assert r.exit_code == 2 and "gain_weight" in r.output
    r = runner.invoke(learn_app, ["direct", "-p", "lq", "--head", "lqr", "--out", str(tmp_path / "d.pt")])
    assert r.exit_code == 2 and "unknown head 'lqr'" in r.output and not (tmp_path / "d.pt").exists()


def test_lqr_head_trains_in_sl_direct_and_finetune(lq_files, tmp_path):
    from learner.evaluation.closed_loop import policy_controller
    from learner.training.train import finetune

    p, _, without_gain, _ = lq_files
    net = NetConfig(width=8, depth=1, head="lqr-residual")
    pre = pretrain(without_gain, tmp_path / "pre.pt", SLConfig(epochs=2, batch=64, net=net), log=None, progress=False)
    assert pre.head == "lqr-residual"
    do = direct(p, tmp_path / "do.pt", DOConfig(iters=2, batch=16, n_val=4, val_every=1, method="rk45", net=net),
                log=None, progress=False)
    assert do.head == "lqr-residual"
    ft = finetune(tmp_path / "pre.pt", tmp_path / "ft.pt", FinetuneConfig(iters=2, batch=16, n_val=4, val_every=1,
                                                                    method="rk45"), problem=p, log=None, progress=False)
    assert ft.head == "lqr-residual"
    # evaluation's numpy adapter: the LQR law at the target
    c = policy_controller(Policy.load(tmp_path / "ft.pt"))
    np.testing.assert_allclose(c(0.4, np.zeros((1, 2))), np.zeros((1, 1)), atol=1e-6)
    r = runner.invoke(__import__("cli").learn_app, ["pretrain", "--data", str(without_gain), "--out",
                                                      str(tmp_path / "c.pt"), "--head", "lqr-residual",
                                                      "--epochs", "1", "--width", "4", "--depth", "1"])
    assert r.exit_code == 0, r.output
    assert Policy.load(tmp_path / "c.pt").head == "lqr-residual"


def test_lqr_head_takes_times_that_carry_a_gradient():
    """t from an ODE solver's step sizes may require grad (torchdiffeq): the head's per-time
    anchor then skips the deduplication (torch.unique has no derivative), same values."""
    p = get_problem("lq")
    pi = scramble(Policy.for_problem(p, seed=0, head="lqr-residual").double(), 2)
    x = torch.as_tensor(p.sample_x0(4, 1))
    t = torch.tensor([0.3, 0.3, 0.5, 0.5], dtype=torch.float64, requires_grad=True)
    u = pi(t, x)
    u.sum().backward()
    assert t.grad is not None and torch.isfinite(t.grad).all()
    # with and without the deduplicated anchor: the same float64 operations in another order
    torch.testing.assert_close(u.detach(), pi(t.detach(), x), rtol=1e-12, atol=1e-12)
