"""Closed-loop rollouts: accuracy against scipy, gradients against finite differences."""
import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from factory.problems import get_problem
from learner import Policy
from learner.simulation.rollout import RolloutError, rollout

torch.set_num_threads(1)


def _scipy_cost(problem, pi, x0, T, rtol=1e-10):
    """Reference closed loop with scipy's DOP853 (numpy dynamics, policy in float64)."""
    n = problem.n

    def fun(t, z):
        x = z[None, :n]
        u = pi(np.array([t]), x)
        return np.concatenate([problem.f(x, u)[0], np.atleast_1d(problem.L(x, u))])

    out = []
    for x in x0:
        s = solve_ivp(fun, (0.0, T), np.concatenate([x, [0.0]]), method="DOP853", rtol=rtol, atol=rtol)
        assert s.success
        xT = s.y[:n, -1]
        out.append((s.y[n, -1] + float(problem.M(xT[None])[0]), xT))
    return np.array([o[0] for o in out]), np.array([o[1] for o in out])


@pytest.mark.parametrize("method", ["rk23", "rk45"])
def test_matches_solve_ivp(method):
    p = get_problem("sat", T=2.0)
    pi = Policy.for_problem(p, seed=0).double()
    x0 = p.sample_x0(3, 1)
    J_ref, xT_ref = _scipy_cost(p, pi, x0, 2.0)
    tol = 1e-8 if method == "rk45" else 1e-7
    r = rollout(pi, p, torch.as_tensor(x0), method=method, rtol=tol, atol=tol, norm="max")
    assert r.steps > 5 and r.nfe > r.steps
    np.testing.assert_allclose(r.J.detach().numpy(), J_ref, rtol=2e-6)
    np.testing.assert_allclose(r.xT.detach().numpy(), xT_ref, rtol=1e-5, atol=1e-6)
    # looser tolerance: fewer steps, still close
    r5 = rollout(pi, p, torch.as_tensor(x0), method=method, rtol=1e-5, atol=1e-5)
    assert r5.steps < r.steps
    np.testing.assert_allclose(r5.J.detach().numpy(), J_ref, rtol=1e-3)


def test_fixed_step_modes_converge():
    p = get_problem("lq", T=2.0)
    pi = Policy.for_problem(p, seed=0).double()
    x0 = torch.as_tensor(p.sample_x0(4, 0))
    J_ref, _ = _scipy_cost(p, pi, x0.numpy(), 2.0)
    err = {}
    for meth, order in [("euler", 1), ("midpoint", 2), ("rk23", 3), ("rk4", 4)]:
        e1 = np.abs(rollout(pi, p, x0, method=meth, n_steps=20).J.detach().numpy() - J_ref).max()
        e2 = np.abs(rollout(pi, p, x0, method=meth, step_size=0.05).J.detach().numpy() - J_ref).max()
        err[meth] = (e1, e2)
        assert e2 < e1 * 2.0 ** (-order + 0.6), (meth, e1, e2)
    with pytest.raises(ValueError, match="no error estimate"):
        rollout(pi, p, x0, method="rk4")


def test_float32_and_trajectory():
    p = get_problem("sat", T=1.0)
    pi = Policy.for_problem(p, seed=0)
    r = rollout(pi, p, torch.as_tensor(p.sample_x0(5, 0), dtype=torch.float32), method="rk45", return_traj=True)
    assert r.J.dtype == torch.float32 and r.J.shape == (5,)
    assert r.x.shape == (r.steps + 1, 5, 6) and r.t[0] == 0.0 and r.t[-1] == pytest.approx(1.0)
    assert torch.allclose(r.J, r.running + r.terminal)


def _param_fd(pi, p, x0, kw, idx, eps=1e-6):
    w = pi.net[0].weight
    g = []
    for (i, j) in idx:
        with torch.no_grad():
            w[i, j] += eps
        jp = float(rollout(pi, p, x0, **kw).J.mean())
        with torch.no_grad():
            w[i, j] -= 2 * eps
        jm = float(rollout(pi, p, x0, **kw).J.mean())
        with torch.no_grad():
            w[i, j] += eps
        g.append((jp - jm) / (2 * eps))
    return np.array(g)


@pytest.mark.parametrize("kw,rtol", [(dict(method="rk4", n_steps=40), 1e-6),
                                     (dict(method="rk45", rtol=1e-9, atol=1e-9), 1e-4)])
def test_gradient_matches_finite_differences(kw, rtol):
    p = get_problem("sat", T=1.0)
    pi = Policy.for_problem(p, seed=3).double()
    x0 = torch.as_tensor(p.sample_x0(4, 2))
    idx = [(0, 0), (3, 2), (10, 5), (20, 6)]
    pi.zero_grad()
    rollout(pi, p, x0, **kw).J.mean().backward()
    g = np.array([float(pi.net[0].weight.grad[i, j]) for i, j in idx])
    fd = _param_fd(pi, p, x0, kw, idx)
    np.testing.assert_allclose(g, fd, rtol=rtol, atol=rtol * np.abs(fd).max())
    # gradient with respect to the initial state too
    x0r = x0.clone().requires_grad_(True)
    rollout(pi, p, x0r, **kw).J.sum().backward()
    e = torch.zeros_like(x0)
    e[1, 3] = 1e-6
    d = (rollout(pi, p, x0 + e, **kw).J.sum() - rollout(pi, p, x0 - e, **kw).J.sum()) / 2e-6
    assert float(x0r.grad[1, 3]) == pytest.approx(float(d), rel=10 * rtol, abs=1e-8)


def test_measurement_noise():
    p = get_problem("sat", T=1.0)
    pi = Policy.for_problem(p, seed=0).double()
    x0 = torch.as_tensor(p.sample_x0(6, 0))
    J0 = rollout(pi, p, x0, method="rk23").J
    g = lambda: torch.Generator().manual_seed(5)  # noqa: E731
    J1 = rollout(pi, p, x0, method="rk23", noise=0.05, generator=g()).J
    J2 = rollout(pi, p, x0, method="rk23", noise=0.05, generator=g()).J
    assert torch.equal(J1, J2) and not torch.allclose(J0, J1)
    Jf = rollout(pi, p, x0, method="rk4", n_steps=20, noise=[0.05] * 6, generator=g()).J
    assert torch.isfinite(Jf).all()
    assert torch.allclose(rollout(pi, p, x0, method="rk23", noise=0.0).J, J0)


def test_divergence_raises():
    p = get_problem("lq", T=1.0)
    x0 = torch.ones(2, 2, dtype=torch.float64)
    with pytest.raises(RolloutError):
        rollout(lambda t, x: x[:, :1] * float("nan"), p, x0, method="rk23")
    with pytest.raises(RolloutError):
        rollout(lambda t, x: x[:, :1] * 0.0, p, x0, method="rk45", rtol=1e-12, atol=1e-14, max_steps=5)
    with pytest.raises(ValueError, match="unknown method"):
        rollout(lambda t, x: x[:, :1], p, x0, method="rk99")


def test_rollout_cost_numpy_and_divergence():
    from learner.simulation.rollout import rollout_cost

    p = get_problem("lq", T=1.0)
    pi = Policy.for_problem(p, seed=0)
    x0 = p.sample_x0(5, 0)
    J = rollout_cost(pi, p, x0, method="rk45", chunk=2)
    assert J.shape == (5,) and np.all(np.isfinite(J)) and np.all(J > 0)
    assert next(pi.parameters()).dtype == torch.float32  # the caller's policy is left alone
    J_ref = rollout(pi.double(), p, torch.as_tensor(x0), method="rk45", rtol=1e-7, atol=1e-7).J.detach().numpy()
    np.testing.assert_allclose(J, J_ref, rtol=1e-6)
    assert np.all(np.isnan(rollout_cost(lambda t, x: x[:, :1] * float("nan"), p, x0)))


def test_constant_component_is_packed_without_trying_to_stack_each_call(monkeypatch):
    """A problem with a constant component (a float, not a (B,) tensor) goes through the ops
    shim; whether the components stack is decided once, not by an exception per call."""
    from factory.problems import Problem

    class Drift(Problem):
        name, n, m, T = "drift", 2, 1, 1.0
        x0_lb, x0_ub, u_d = -np.ones(2), np.ones(2), np.zeros(1)

        def _f(self, x, u, ops):
            return [x[1] + u[0], 0.0]

        def _L(self, x, u, ops):
            return x[0] * x[0] + u[0] * u[0]

        def _M(self, x, ops):
            return x[1] * x[1]

    real_stack, calls = torch.stack, []

    def stack(parts, *a, **k):
        calls.append(all(isinstance(q, torch.Tensor) for q in parts))
        return real_stack(parts, *a, **k)

    monkeypatch.setattr(torch, "stack", stack)
    x0 = torch.tensor([[0.5, -0.3], [-0.2, 0.4]], dtype=torch.float64)
    r = rollout(lambda t, x: -x[:, :1], Drift(), x0, method="rk4", n_steps=10)
    assert all(calls), "torch.stack was tried on a non-tensor component"
    # x1 is constant, x0' = x1 - x0: x0(1) = x1 + (x0(0) - x1) e^-1
    expect = x0[:, 1] + (x0[:, 0] - x0[:, 1]) * np.exp(-1.0)
    torch.testing.assert_close(r.xT[:, 0], expect, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(r.xT[:, 1], x0[:, 1])


def test_compiled_graphs_are_cached_by_problem_key(monkeypatch):
    """Two module:Class problems with one class name and the same parameters get two graphs."""
    import importlib

    from factory.problems import LinearQuadratic

    ro = importlib.import_module("learner.simulation.rollout")  # the module (the package exports the function)

    monkeypatch.setattr(torch, "compile", lambda fn, **kw: fn)  # the cache, not the compiler
    monkeypatch.setattr(ro, "_COMPILED", {})
    a = type("Twin", (LinearQuadratic,), {"__module__": "models_a"})()
    b = type("Twin", (LinearQuadratic,), {"__module__": "models_b"})()
    assert type(a).__qualname__ == type(b).__qualname__ and a.params_json() == b.params_json()
    pi = Policy.for_problem(get_problem("lq"), seed=0)
    fa = ro._compiled(a, "rk23", pi, "step", 1e-5, 1e-5, "rms")
    assert ro._compiled(a, "rk23", pi, "step", 1e-5, 1e-5, "rms") is fa
    assert ro._compiled(b, "rk23", pi, "step", 1e-5, 1e-5, "rms") is not fa
    assert ro._compiled(a, "rk23", pi, "step", 1e-6, 1e-6, "rms") is not fa  # tolerances are in the graph


def _ro():
    import importlib

    return importlib.import_module("learner.simulation.rollout")


def test_auto_compile_decision():
    """compile=None compiles float32 CPU training rollouts of a large batch only."""
    ro = _ro()
    p = get_problem("lq")
    pi = Policy.for_problem(p, seed=0)
    big = torch.zeros(ro.AUTO_COMPILE_MIN_BATCH, p.n)
    assert ro.auto_compile(pi, p, big)
    assert not ro.auto_compile(pi, p, big[:-1])
    assert not ro.auto_compile(pi, p, big.double())
    with torch.no_grad():
        assert not ro.auto_compile(pi, p, big)
    assert not ro.auto_compile(lambda t, x: x[:, :1], p, big)
    with pytest.raises(ValueError, match="compile=True needs"):
        rollout(lambda t, x: x[:, :1], p, big[:2], compile=True)


def test_compile_failure_falls_back_to_eager_with_one_warning(monkeypatch):
    """Without a working compiler (here: a compile that raises on its first call) the rollout
    warns once and runs eagerly, with the eager result."""
    ro = _ro()

    def broken(fn, **kw):
        def call(*a):
            raise RuntimeError("InvalidCxxCompiler: No working C++ compiler found")
        return call

    monkeypatch.setattr(torch, "compile", broken)
    monkeypatch.setattr(ro, "_COMPILED", {})
    monkeypatch.setattr(ro, "_WARNED", [])
    p = get_problem("lq", T=1.0)
    pi = Policy.for_problem(p, seed=0).double()
    x0 = torch.as_tensor(p.sample_x0(3, 0))
    J = rollout(pi, p, x0, method="rk23").J
    with pytest.warns(RuntimeWarning, match="torch.compile is unavailable"):
        Jc = rollout(pi, p, x0, method="rk23", compile=True).J
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Jc2 = rollout(pi, p, x0, method="rk23", compile=True).J  # no second warning
    torch.testing.assert_close(Jc, J, rtol=1e-12, atol=0)
    torch.testing.assert_close(Jc2, J, rtol=1e-12, atol=0)


def test_compiled_step_matches_eager_and_finite_differences(monkeypatch):
    """The compiled whole RK23 step (stages + error estimate in one graph; tiny network, n = 2)
    gives the eager rollout's steps, costs and gradients to round-off, in float64 (exact tanh)
    and float32 (rational tanh), and its gradient matches finite differences.  The graph is
    captured and differentiated as in production (dynamo + AOT autograd); the "aot_eager"
    backend skips inductor's code generation, which takes minutes on a small loaded CPU."""
    ro = _ro()
    monkeypatch.setattr(ro, "COMPILE_BACKEND", "aot_eager")
    monkeypatch.setattr(ro, "_COMPILED", {})
    p = get_problem("lq", T=1.0)
    pi = Policy.for_problem(p, seed=3, width=8, depth=2).double()
    x0 = torch.as_tensor(p.sample_x0(4, 2))
    kw = dict(method="rk23", rtol=1e-7, atol=1e-7)

    def run(compile, pol=pi, x=x0):
        pol.zero_grad()
        r = rollout(pol, p, x, compile=compile, **kw)
        r.J.mean().backward()
        return r, pol.net[0].weight.grad.clone()

    re, ge = run(False)
    rc, gc = run(True)
    assert (rc.steps, rc.rejected, rc.nfe) == (re.steps, re.rejected, re.nfe) and re.steps > 10
    torch.testing.assert_close(rc.J, re.J, rtol=1e-12, atol=0)
    torch.testing.assert_close(gc, ge, rtol=1e-10, atol=1e-12)
    idx = [(0, 0), (7, 1)]
    fd = _param_fd(pi, p, x0, dict(kw, compile=True), idx)
    np.testing.assert_allclose([float(gc[i, j]) for i, j in idx], fd, rtol=1e-4, atol=1e-4 * np.abs(fd).max())
    # float32: the rational tanh inside the compiled graph, the library tanh eagerly
    pi32, x32 = pi.float(), x0.float()
    re32, ge32 = run(False, pi32, x32)
    rc32, gc32 = run(True, pi32, x32)
    assert rc32.steps == re32.steps
    torch.testing.assert_close(rc32.J, re32.J, rtol=1e-5, atol=0)
    torch.testing.assert_close(gc32, ge32, rtol=1e-4, atol=1e-5 * float(ge32.abs().max()))


def test_rational_tanh_value_and_gradient():
    """The compiled float32 graphs' activation: tanh's value to float32 round-off, and tanh's
    gradient 1 - y^2 (saturating beyond the clamp)."""
    from learner.model.policy import rational_tanh

    x = torch.linspace(-10.0, 10.0, 2001, dtype=torch.float32, requires_grad=True)
    y = rational_tanh(x)
    y.sum().backward()
    ref = torch.tanh(x.detach())
    assert float((y.detach() - ref).abs().max()) < 5e-7
    assert float((x.grad - (1.0 - ref * ref)).abs().max()) < 1e-6
