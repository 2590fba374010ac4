"""The operations a problem may use agree on the three backends (CasADi, numpy, torch), in value
and in gradient, and the smooth variants keep their stated bounds.

Tolerance: every backend evaluates the same IEEE double formula (libm for the elementary
functions), so values differ by a few units in the last place (about 1e-16 relative each); a
relative 1e-12 leaves four orders of magnitude of margin, and an absolute 1e-14 covers the
results that cancel to about 0 (``smooth_abs`` near 0, ``atan2`` near the axis).
"""
import casadi as ca
import numpy as np
import pytest
import torch

from factory.problems.ops import get_ops

RTOL, ATOL = 1e-12, 1e-14
EPS = 0.05  # smoothing width of the smooth variants, in the units of the arguments
B = 200  # random points per operation

# name -> (operation on (ops, a, b), sampler of a (B,), sampler of b (B,))
CASES = {
    "log": (lambda o, a, b: o.log(a), lambda r: r.uniform(1e-3, 10.0, B), None),
    "abs": (lambda o, a, b: o.abs(a), lambda r: r.uniform(-3.0, 3.0, B), None),
    "atan2": (lambda o, a, b: o.atan2(a, b), lambda r: r.uniform(-2.0, 2.0, B), lambda r: r.uniform(-2.0, 2.0, B)),
    "minimum": (lambda o, a, b: o.minimum(a, b), lambda r: r.uniform(-2.0, 2.0, B), lambda r: r.uniform(-2.0, 2.0, B)),
    "maximum": (lambda o, a, b: o.maximum(a, b), lambda r: r.uniform(-2.0, 2.0, B), lambda r: r.uniform(-2.0, 2.0, B)),
    "power": (lambda o, a, b: o.power(a, b), lambda r: r.uniform(0.1, 3.0, B), lambda r: r.uniform(-2.5, 2.5, B)),
    "smooth_abs": (lambda o, a, b: o.smooth_abs(a, EPS), lambda r: r.uniform(-1.0, 1.0, B), None),
    "smooth_max": (lambda o, a, b: o.smooth_max(a, b, EPS), lambda r: r.uniform(-1.0, 1.0, B),
                   lambda r: r.uniform(-1.0, 1.0, B)),
    "smooth_min": (lambda o, a, b: o.smooth_min(a, b, EPS), lambda r: r.uniform(-1.0, 1.0, B),
                   lambda r: r.uniform(-1.0, 1.0, B)),
    # the existing ones, through the same comparison
    "tanh": (lambda o, a, b: o.tanh(a), lambda r: r.uniform(-3.0, 3.0, B), None),
    "sqrt": (lambda o, a, b: o.sqrt(a), lambda r: r.uniform(1e-3, 5.0, B), None),
}


def _inputs(name):
    rng = np.random.default_rng(sorted(CASES).index(name))
    _, sa, sb = CASES[name]
    a = sa(rng)
    b = sb(rng) if sb is not None else np.zeros(B)
    return a, b


def _casadi(fn, a, b):
    """Values and the gradients d/da, d/db from CasADi's own differentiation, (B,) each."""
    sa, sb = ca.SX.sym("a"), ca.SX.sym("b")
    expr = fn(get_ops("casadi"), sa, sb)
    F = ca.Function("F", [sa, sb], [expr, ca.gradient(expr, sa), ca.gradient(expr, sb)]).map(len(a))
    return [np.array(v).ravel() for v in F(a[None], b[None])]


def _torch(fn, a, b):
    at = torch.tensor(a, dtype=torch.float64, requires_grad=True)
    bt = torch.tensor(b, dtype=torch.float64, requires_grad=True)
    out = fn(get_ops("torch"), at, bt)
    ga, gb = torch.autograd.grad(out.sum(), [at, bt], allow_unused=True)
    grads = [np.zeros(len(a)) if g is None else g.numpy() for g in (ga, gb)]
    return [out.detach().numpy(), *grads]


@pytest.mark.parametrize("name", sorted(CASES))
def test_backends_agree_in_value_and_gradient(name):
    fn = CASES[name][0]
    a, b = _inputs(name)
    v_ca, ga_ca, gb_ca = _casadi(fn, a, b)
    v_np = np.asarray(fn(get_ops("numpy"), a, b), dtype=float)
    v_t, ga_t, gb_t = _torch(fn, a, b)
    np.testing.assert_allclose(v_np, v_ca, rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(v_t, v_ca, rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(ga_t, ga_ca, rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(gb_t, gb_ca, rtol=RTOL, atol=ATOL)
    assert np.all(np.isfinite(v_ca)) and np.all(np.isfinite(ga_ca))


def test_smooth_variants_keep_their_bounds_and_smoothness():
    o = get_ops("numpy")
    x = np.linspace(-1.0, 1.0, 2001)
    y = np.cos(7 * x)
    sa = o.smooth_abs(x, EPS)
    assert np.all(sa <= np.abs(x) + 1e-15) and np.all(sa >= np.abs(x) - EPS) and o.smooth_abs(0.0, EPS) == 0.0
    sm = o.smooth_max(x, y, EPS)
    assert np.all(sm >= np.maximum(x, y) - 1e-15) and np.all(sm <= np.maximum(x, y) + EPS / 2 + 1e-15)
    sn = o.smooth_min(x, y, EPS)
    assert np.all(sn <= np.minimum(x, y) + 1e-15) and np.all(sn >= np.minimum(x, y) - EPS / 2 - 1e-15)
    # a second derivative exists at the kink (what IPOPT's Newton steps need): d2/dx2 sqrt(x^2 + e^2) at 0 = 1/e
    s = ca.SX.sym("s")
    hess = ca.Function("h", [s], [ca.hessian(get_ops("casadi").smooth_abs(s, EPS), s)[0]])
    assert float(hess(0.0)) == pytest.approx(1.0 / EPS, rel=1e-12)


def test_torch_takes_python_floats_and_keeps_dtype_and_gradients():
    o = get_ops("torch")
    x = torch.tensor([0.5, 1.5, 2.5], dtype=torch.float64, requires_grad=True)
    outs = [o.maximum(x, 1.0), o.minimum(2.0, x), o.power(2.0, x), o.power(x, 2.0), o.atan2(1.0, x),
            o.smooth_max(x, 1.0, EPS), o.log(x), o.abs(x - 1.0)]
    assert all(v.dtype == torch.float64 and v.shape == x.shape for v in outs)
    g, = torch.autograd.grad(sum(v.sum() for v in outs), [x])
    assert torch.isfinite(g).all()
    np.testing.assert_allclose(o.power(2.0, x).detach().numpy(), 2.0 ** x.detach().numpy(), rtol=RTOL)
    # no tensor at all: plain floats, as the other functions give
    assert o.maximum(1.0, 2.0) == 2.0 and o.atan2(1.0, 1.0) == pytest.approx(np.pi / 4, rel=1e-15)
    assert o.log(1.0) == 0.0 and o.abs(-2.0) == 2.0 and o.power(2.0, 3.0) == 8.0


def test_a_problem_written_with_the_new_operations_evaluates_alike_on_every_backend():
    from factory.problems import Problem

    def f(x, u, ops):
        return [x[1], ops.smooth_max(u[0], -1.0, 0.1) + ops.atan2(x[0], 2.0 + ops.abs(x[1]))]

    def L(x, u, ops):
        return ops.log(1.0 + x[0] * x[0]) + ops.power(1.0 + u[0] * u[0], 1.5) - 1.0

    def M(x, ops):
        return ops.smooth_abs(x[0], 0.01) + ops.maximum(x[1], 0.0) ** 2 + ops.minimum(x[1], 0.0) ** 2

    p = Problem.from_functions(f, L, M, n=2, m=1, T=1.0, x0_box=([-1, -1], [1, 1]), u_d=[0.0], name="ops")
    rng = np.random.default_rng(3)
    x, u = rng.uniform(-1, 1, (50, 2)), rng.uniform(-2, 2, (50, 1))
    xs, us = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    F = ca.Function("F", [xs, us], [p.f(xs, us), p.L(xs, us), p.M(xs)]).map(len(x))
    f_ca, L_ca, M_ca = (np.array(v) for v in F(x.T, u.T))
    xt, ut = torch.tensor(x), torch.tensor(u)
    for got, want in [(p.f(x, u), f_ca.T), (p.L(x, u), L_ca.ravel()), (p.M(x), M_ca.ravel()),
                      (p.f(xt, ut).numpy(), f_ca.T), (p.L(xt, ut).numpy(), L_ca.ravel()), (p.M(xt).numpy(), M_ca.ravel())]:
        np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL)
