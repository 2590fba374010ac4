"""The indirect (PMP + solve_bvp) baseline against exact LQ costs and the collocation solver."""
import numpy as np
import pytest

import factory
from factory.solver.indirect import IndirectSolution, solve_indirect
from factory.problems import LinearQuadratic, get_problem


@pytest.mark.parametrize("x0", [[1.0, 0.5], [-0.3, 0.9], [0.0, -1.0]])
def test_lq_matches_riccati(x0):
    p = LinearQuadratic()
    r = solve_indirect(p, x0)
    assert isinstance(r, IndirectSolution) and r.success, r.status
    assert abs(r.J - p.optimal_cost(x0)) <= 1e-5 * p.optimal_cost(x0)
    # costate = dV/dx = 2 P(t) x, control u = -K(t) x on the mesh
    k = len(r.t) // 2
    P = p.riccati(r.t[k])
    np.testing.assert_allclose(r.lam[k], 2 * P @ r.x[k], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(r.u[k], -p.gain(r.t[k]) @ r.x[k], rtol=1e-4, atol=1e-6)
    assert r.x.shape == (len(r.t), 2) and r.u.shape == (len(r.t), 1)
    np.testing.assert_allclose(r.x[0], x0, atol=1e-9)
    d = r.at([0.0, 1.5])  # dense output
    assert d["x"].shape == (2, 2) and d["u"].shape == (2, 1) and d["lam"].shape == (2, 2)
    np.testing.assert_allclose(d["u"][1], -p.gain(1.5) @ d["x"][1], rtol=1e-4, atol=1e-6)


def test_lq_nonzero_t0_and_bounds():
    p = LinearQuadratic()
    r = solve_indirect(p, [0.5, 0.5], t0=1.0)
    assert r.success and r.t[0] == 1.0
    assert abs(r.J - p.optimal_cost([0.5, 0.5], t0=1.0)) <= 1e-5 * r.J


class BoxedLQ(LinearQuadratic):
    def __init__(self, **kw):
        super().__init__(**kw)
        self.u_lb, self.u_ub = np.array([-0.5]), np.array([0.5])


def test_control_bounds_clip():
    p, x0 = BoxedLQ(), [1.0, 0.5]
    r = solve_indirect(p, x0)
    assert r.success and np.all(np.abs(r.u) <= 0.5 + 1e-12) and r.J > LinearQuadratic().optimal_cost(x0)
    assert np.isclose(r.u.min(), -0.5)
    d = factory.solve(p, x0)  # the saturated optimum agrees with collocation (kink: loose)
    assert d.success and abs(d.J - r.J) <= 1e-3 * r.J


def _agree(p, X, **kw):
    for x0 in X:
        d = factory.solve(p, x0)
        r = solve_indirect(p, x0, time_limit=20, **kw)
        assert d.success and r.success, (x0, d.status, r.status)  # easy states: both converge
        assert abs(d.J - r.J) <= 1e-4 * abs(r.J), (x0, d.J, r.J)
        np.testing.assert_allclose(r.x[-1], r.sol(np.array([p.T]))[: p.n, 0])
        np.testing.assert_allclose(r.lam[0], d.lam[0], rtol=1e-3, atol=1e-4 * np.abs(d.lam[0]).max())


def test_satellite_agrees_with_collocation():
    p = get_problem("sat")
    X = p.sample_x0(2, 7)
    _agree(p, X)


def test_quadrotor_small_agrees_with_collocation():
    p = get_problem("quad", domain="small", T=16)
    _agree(p, p.sample_x0(2, 3))


def test_bad_input():
    p = get_problem("sat")
    with pytest.raises(ValueError):
        solve_indirect(p, np.zeros(5))
    with pytest.raises(ValueError):
        solve_indirect(p, [np.nan] * 6)
    with pytest.raises(ValueError):
        solve_indirect(p, np.zeros(6), t0=p.T)
    with pytest.raises(ValueError):
        solve_indirect("no-such-problem", np.zeros(6))
    with pytest.raises(ValueError):
        solve_indirect(p, np.zeros(6), tol=0)


def test_zero_state_and_timeout():
    p = get_problem("sat")
    r = solve_indirect(p, np.zeros(6))
    assert r.success and abs(r.J) < 1e-12
    r = solve_indirect(get_problem("quad"), get_problem("quad").x0_ub, time_limit=1e-3)
    assert r.status == "failed:timeout" and not r.success and np.isnan(r.J)
    r = solve_indirect(get_problem("sat"), get_problem("sat").x0_ub, max_bvp_calls=1)  # march cut short
    assert not r.success and r.steps <= 1 and np.isnan(r.J)
