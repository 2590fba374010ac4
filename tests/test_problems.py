"""Each problem is written once; the CasADi, numpy and torch evaluations must agree."""
import casadi as ca
import numpy as np
import pytest
import torch

from examples import ArmInOtherUnits, BangBang, Reactor, TwoLinkArm
from factory.problems import LinearQuadratic, Quadrotor, Satellite, get_problem
from factory.problems.base import Problem

# the hard examples of our own too (m = 2 with u_d != 0, states 1e6 apart, a stiff exponential rate, bang-bang)
PROBLEMS = [Satellite(), Quadrotor("large"), Quadrotor("small", T=4.0), LinearQuadratic(), TwoLinkArm(),
            ArmInOtherUnits(), Reactor(), BangBang()]


def _random_xu(p, rng, B=64):
    lo, hi = p.x0_lb, p.x0_ub
    width = np.maximum(hi - lo, 1.0)
    x = rng.uniform(lo - 0.3 * width, hi + 0.3 * width, size=(B, p.n))
    x[:, :] += 0.0
    u = p.u_d + rng.normal(size=(B, p.m)) * (1 + np.abs(p.u_d))
    return x, u


@pytest.mark.parametrize("p", PROBLEMS, ids=lambda p: f"{p.name}-{p.params().get('domain', '')}")
def test_backends_agree(p):
    rng = np.random.default_rng(0)
    x, u = _random_xu(p, rng)
    xs, us = ca.SX.sym("x", p.n), ca.SX.sym("u", p.m)
    F = ca.Function("F", [xs, us], [p.f(xs, us), p.L(xs, us), p.M(xs)])
    f_ca, L_ca, M_ca = (np.array(v) for v in F.map(len(x))(x.T, u.T))
    xt, ut = torch.tensor(x, dtype=torch.float64), torch.tensor(u, dtype=torch.float64)
    f_t, L_t, M_t = p.f(xt, ut).numpy(), p.L(xt, ut).numpy(), p.M(xt).numpy()
    f_n, L_n, M_n = p.f(x, u), p.L(x, u), p.M(x)
    for a, b in [(f_ca.T, f_t), (L_ca.ravel(), L_t), (M_ca.ravel(), M_t), (f_n, f_t), (L_n, L_t), (M_n, M_t)]:
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10)


def test_torch_backend_differentiable():
    p = Quadrotor("small")
    x = torch.tensor(p.sample_x0(8, 0), requires_grad=True)
    u = torch.tensor(np.tile(p.u_d, (8, 1)), requires_grad=True)
    (p.f(x, u).square().sum() + p.L(x, u).sum() + p.M(x).sum()).backward()
    assert torch.isfinite(x.grad).all() and torch.isfinite(u.grad).all()


def test_hover_is_equilibrium():
    for p in PROBLEMS:
        x = np.zeros((1, p.n))
        u = p.u_d[None]
        np.testing.assert_allclose(p.f(x, u), 0.0, atol=1e-12)
        assert p.L(x, u)[0] == pytest.approx(0.0) and p.M(x)[0] == pytest.approx(0.0)


def test_satellite_matches_matrix_form():
    """Component code against the paper's matrix formulas E(v), R(v), S(w)."""
    p = Satellite()
    rng = np.random.default_rng(1)
    from factory.problems.satellite import B, H, J

    for _ in range(5):
        x = p.sample_x0(1, rng)[0]
        u = rng.normal(size=3)
        ph, th, ps = x[:3]
        w = x[3:]
        s, c, t = np.sin, np.cos, np.tan
        E = np.array([[1, s(ph) * t(th), c(ph) * t(th)], [0, c(ph), -s(ph)], [0, s(ph) / c(th), c(ph) / c(th)]])
        R = np.array([[c(th) * c(ps), c(th) * s(ps), -s(th)],
                      [s(ph) * s(th) * c(ps) - c(ph) * s(ps), s(ph) * s(th) * s(ps) + c(ph) * c(ps), c(th) * s(ph)],
                      [c(ph) * s(th) * c(ps) + s(ph) * s(ps), c(ph) * s(th) * s(ps) - s(ph) * c(ps), c(th) * c(ph)]])
        S = np.array([[0, w[2], -w[1]], [-w[2], 0, w[0]], [w[1], -w[0], 0]])
        ref = np.concatenate([E @ w, (S @ R @ H + B @ u) / J])
        np.testing.assert_allclose(p.f(x[None], u[None])[0], ref, rtol=1e-12)


def test_quadrotor_matches_matrix_form():
    p = Quadrotor("large")
    rng = np.random.default_rng(2)
    from factory.problems.quadrotor import G, JX, JY, JZ, MASS

    Jm = np.diag([JX, JY, JZ])
    for _ in range(5):
        x = p.sample_x0(1, rng)[0]
        x[9:] = rng.normal(size=3)
        u = p.u_d + rng.normal(size=4)
        ph, th, ps = x[6:9]
        vb, wb = x[3:6], x[9:]
        s, c, t = np.sin, np.cos, np.tan
        R = np.array([[c(th) * c(ps), c(th) * s(ps), -s(th)],
                      [s(th) * c(ps) * s(ph) - s(ps) * c(ph), s(th) * s(ps) * s(ph) + c(ps) * c(ph), c(th) * s(ph)],
                      [s(th) * c(ps) * c(ph) + s(ps) * s(ph), s(th) * s(ps) * c(ph) - c(ps) * s(ph), c(th) * c(ph)]])
        K = np.array([[1, s(ph) * t(th), c(ph) * t(th)], [0, c(ph), -s(ph)], [0, s(ph) / c(th), c(ph) / c(th)]])
        g = np.array([0, 0, G])
        ref = np.concatenate([R.T @ vb, -np.cross(wb, vb) - R @ g + np.array([0, 0, u[0]]) / MASS, K @ wb,
                              np.linalg.solve(Jm, -np.cross(wb, Jm @ wb) + u[1:])])
        np.testing.assert_allclose(p.f(x[None], u[None])[0], ref, rtol=1e-12, atol=1e-12)


def test_registry_names_and_errors():
    assert isinstance(get_problem("sat"), Satellite) and isinstance(get_problem("satellite"), Satellite)
    q = get_problem("quad")
    assert q.domain == "large" and q.T == 16.0
    assert get_problem("quadrotor", domain="small", T=8).T == 8.0
    with pytest.raises(ValueError, match="unknown problem"):
        get_problem("nope")
    for bad_T in (0, -1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="T must be > 0 and finite"):
            get_problem("sat", T=bad_T)
    with pytest.raises(ValueError, match="T must be > 0 and finite"):
        get_problem(get_problem("sat"), T=float("inf"))  # a re-timed instance too
    with pytest.raises(ValueError, match="domain"):
        get_problem("quad", domain="medium")
    with pytest.raises(ValueError, match="no domain"):
        get_problem("sat", domain="small")


def test_user_problem_by_module_path(tmp_path, monkeypatch):
    (tmp_path / "my_pkg_mod.py").write_text(
        "import numpy as np\n"
        "from factory.problems import Problem\n"
        "class Cart(Problem):\n"
        "    name = 'cart'; n = 2; m = 1\n"
        "    def __init__(self, T=2.0):\n"
        "        self.T = T; self.x0_lb = -np.ones(2); self.x0_ub = np.ones(2); self.u_d = np.zeros(1)\n"
        "    def _f(self, x, u, ops): return [x[1], u[0]]\n"
        "    def _L(self, x, u, ops): return x[0] * x[0] + u[0] * u[0]\n"
        "    def _M(self, x, ops): return 10 * (x[0] * x[0] + x[1] * x[1])\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    p = get_problem("my_pkg_mod:Cart", T=3.0)
    assert isinstance(p, Problem) and p.T == 3.0
    assert p.describe() == {"problem": "my_pkg_mod:Cart", "params": {"T": 3.0}}
    from factory import solve

    sol = solve(p, [0.5, 0.0], N=20)
    assert sol.success and sol.J > 0
    with pytest.raises(ValueError, match="cannot load"):
        get_problem("my_pkg_mod:Nope")


def test_describe_round_trip():
    from factory.problems import from_description

    for p in PROBLEMS:
        q = from_description(p.describe())
        assert type(q) is type(p) and q.params() == p.params()


def test_check_x0():
    p = Satellite()
    with pytest.raises(ValueError, match="n=6"):
        p.check_x0([1, 2])
    with pytest.raises(ValueError, match="NaN"):
        p.check_x0([0, 0, 0, 0, 0, np.nan])


# ---------------------------------------------------------------------------------- bad definitions
class _Good(Problem):
    name, n, m = "toy", 2, 1

    def __init__(self, T: float = 1.0):
        self.T = T
        self.x0_lb, self.x0_ub = -np.ones(2), np.ones(2)
        self.u_d = np.zeros(1)

    def _f(self, x, u, ops):
        return [x[1], u[0]]

    def _L(self, x, u, ops):
        return x[0] * x[0] + u[0] * u[0]

    def _M(self, x, ops):
        return x[0] * x[0] + x[1] * x[1]


class _ShortF(_Good):
    def _f(self, x, u, ops):
        return [x[1]]


class _VectorL(_Good):
    def _L(self, x, u, ops):
        return ops.pack([x[0], x[1]])


class _WrongBox(_Good):
    def __init__(self, T: float = 1.0):
        super().__init__(T)
        self.x0_ub = np.ones(3)


class _NaNf(_Good):
    def _f(self, x, u, ops):
        return [ops.sqrt(x[0]), u[0]]  # NaN for x[0] < 0, inside the box


class _UdOutside(_Good):
    def __init__(self, T: float = 1.0):
        super().__init__(T)
        self.u_lb, self.u_ub = np.array([0.5]), np.array([1.0])


@pytest.mark.parametrize("cls, match", [
    (_ShortF, "f returns 1 components per state, expected n = 2"),
    (_VectorL, "L must be one number per state"),
    (_WrongBox, "x0_ub has 3 components, expected 2"),
    (_NaNf, "f is not finite at x ="),
    (_UdOutside, "u_d lies outside the control bounds"),
])
def test_bad_problem_definitions_are_one_line_errors(cls, match):
    with pytest.raises(ValueError, match=match) as e:
        get_problem(cls())
    assert "problem toy" in str(e.value) and "\n" not in str(e.value)
    _Good().check()  # the good one passes


def test_bad_problem_on_the_command_line_is_exit_2(tmp_path, monkeypatch):
    import sys
    import types

    from typer.testing import CliRunner

    from cli import factory_app

    mod = types.ModuleType("bad_problems_for_test")
    mod.NaNf = _NaNf
    monkeypatch.setitem(sys.modules, "bad_problems_for_test", mod)
    r = CliRunner().invoke(factory_app, ["generate", "-p", "bad_problems_for_test:NaNf", "--n", "2",
                                         "--out", str(tmp_path / "x.h5")])
    assert r.exit_code == 2 and "f is not finite" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "x.h5").exists()
