"""The control-barrier safety filter: relative degrees read from the expressions, the exact
projection onto the box and a half space (against an independent QP solver), untouched controls
away from the constraints, and closed loops that keep a constraint a plain controller breaks."""
from __future__ import annotations

import numpy as np
import pytest

from examples.obstacle import Obstacle
from factory.problems import Problem
from learner.evaluation.closed_loop import EvalConfig, closed_loop_costs
from learner.model.lqr import LQRController
from learner.model.safety import SafetyFilter, _project, barrier_degrees


class Rail(Problem):
    """A cart on a rail, x = (p [m], v [m/s]), u = a [m/s^2], |a| <= 1: p' = v, v' = a; p <= 1
    (degree 2), v <= 0.8 (a state bound, degree 1) and a + v <= 1.5 (degree 0)."""

    name = "rail"
    n, m = 2, 1
    constraint_names = ("before the wall", "a + v")

    def __init__(self):
        self.T = 3.0
        self.x0_lb, self.x0_ub = np.array([-1.0, 0.0]), np.array([0.0, 0.5])
        self.u_d, self.u_lb, self.u_ub = np.zeros(1), np.array([-1.0]), np.array([1.0])
        self.x_ub = np.array([np.inf, 0.8])

    def _f(self, x, u, ops):
        return [x[1], u[0]]

    def _L(self, x, u, ops):
        return (x[0] - 2.0) * (x[0] - 2.0) + 0.01 * u[0] * u[0]

    def _M(self, x, ops):
        return x[0] * x[0]

    def _g(self, x, u, ops):
        return [x[0] - 1.0, u[0] + x[1] - 1.5]


class Chain3(Rail):
    """A triple integrator with a position limit: relative degree 3."""

    name = "chain3"
    n = 3
    constraint_names = ("p",)

    def __init__(self):
        super().__init__()
        self.x0_lb, self.x0_ub, self.x_ub = np.zeros(3), np.full(3, 0.1), None

    def _f(self, x, u, ops):
        return [x[1], x[2], u[0]]

    def _g(self, x, u, ops):
        return [x[0] - 1.0]


def full_throttle(t, x):
    return np.ones((len(x), 1))


def test_relative_degrees_are_read_from_the_expressions():
    assert barrier_degrees(Obstacle()) == [2, 1, 1]  # the disc (position), vx <= 2, vx >= -2
    assert barrier_degrees(Rail()) == [2, 0, 1]  # wall, a + v (holds u), the speed bound
    with pytest.raises(ValueError, match="relative degree above 2"):
        SafetyFilter(full_throttle, Chain3())
    with pytest.raises(ValueError, match="no path constraints"):
        from factory.problems import get_problem

        SafetyFilter(full_throttle, get_problem("lq"))
    with pytest.raises(ValueError, match="rate must be finite and > 0"):
        SafetyFilter(full_throttle, Rail(), rate=0.0)


def test_the_projection_is_the_nearest_point_of_the_box_and_the_half_space():
    """Against IPOPT on the same QPs (m = 3, one control unbounded, v partly outside the box):
    the same point to IPOPT's tolerance."""
    import casadi as ca

    rng = np.random.default_rng(3)
    R, m = 40, 3
    lo, hi = np.array([-1.0, -2.0, -np.inf]), np.array([1.0, 0.5, np.inf])
    v = rng.normal(size=(R, m)) * 1.5  # partly outside the box (as in Dykstra's steps)
    a = rng.normal(size=(R, m))
    b = (a * np.clip(v, lo, hi)).sum(axis=1) + rng.uniform(0.0, 2.0, size=R)  # the box point nearest v breaks it
    w, bad = _project(v, a, b, lo, hi)
    assert not bad.any()
    z, vp, ap = ca.SX.sym("z", m), ca.SX.sym("v", m), ca.SX.sym("a", m)
    qp = ca.nlpsol("qp", "ipopt", {"x": z, "p": ca.vertcat(vp, ap), "f": ca.sumsqr(z - vp), "g": ca.dot(ap, z)},
                   {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": 1e-12})
    for i in range(R):
        r = qp(x0=np.clip(v[i], lo, hi), p=np.r_[v[i], a[i]], lbx=lo, ubx=hi, lbg=b[i], ubg=np.inf)
        np.testing.assert_allclose(w[i], np.array(r["x"]).ravel(), atol=1e-6)
    assert np.all((a * w).sum(axis=1) >= b - 1e-9) and np.all(w >= lo) and np.all(w <= hi)
    # a half space that misses the box: the box point doing the most for it, counted
    w, bad = _project(np.zeros((1, 2)), np.array([[1.0, -1.0]]), np.array([5.0]), np.full(2, -1.0), np.ones(2))
    assert bad.all() and np.allclose(w, [[1.0, -1.0]])


def test_controls_away_from_the_constraints_are_untouched_and_near_them_kept():
    p = Rail()
    f = SafetyFilter(full_throttle, p, rate=2.0)
    far = np.array([[-1.0, 0.0]])  # every condition holds with a = 1
    assert np.array_equal(f(0.0, far), full_throttle(0.0, far))
    # near the wall: psi_wall = h'' + 2 a h' + a^2 h = -u - 4 v + 4 (1 - p) at rate a = 2;
    # near the speed bound: psi_speed = -a + 2 (0.8 - v)
    near = np.array([[0.5, 0.6], [0.0, 0.79]])
    u = f(0.0, near)
    np.testing.assert_allclose(u[:, 0], [-0.4, 0.02], atol=1e-12)
    psi, _ = f.conditions(near, u)
    assert np.all(psi >= -1e-12) and np.isclose(psi[0, 0], 0.0, atol=1e-12) and np.isclose(psi[1, 2], 0, atol=1e-12)


def test_closed_loops_behind_the_filter_keep_every_constraint():
    """Full throttle on the rail runs through the wall and over the speed limit; the LQR on the
    obstacle cuts through the disc at speed.  Behind the filter (at a rate low enough to brake
    in time with |a| <= 2) both keep every constraint."""
    cfg = EvalConfig(rtol=1e-8, atol=1e-8)
    p = Rail()
    x0 = p.sample_x0(4, 0)
    _, G = closed_loop_costs(p, full_throttle, x0, config=cfg, violations=True)
    assert np.all(G > 0.1)
    f = SafetyFilter(full_throttle, p, rate=2.0)
    _, G = closed_loop_costs(p, f, x0, config=cfg, violations=True)
    assert np.all(G <= 1e-6) and f.infeasible == 0 and f.calls > 0
    ob = Obstacle()
    x0 = ob.sample_x0(3, 1)
    lqr = LQRController(ob)
    _, G = closed_loop_costs(ob, lqr, x0, config=cfg, violations=True)
    assert np.all(G > 0.1)
    _, G = closed_loop_costs(ob, SafetyFilter(lqr, ob, rate=5.0), x0, config=cfg, violations=True)
    assert np.all(G <= 1e-6)


def test_several_broken_conditions_get_the_exact_qp():
    """Two conditions whose half spaces form a narrow wedge (alternating projections crawl there):
    the exact nearest point, against IPOPT; conditions no bounded control meets are counted."""
    import casadi as ca

    f = SafetyFilter(full_throttle, Obstacle())  # m = 2, scaled box [-1, 1]^2
    t1, t2 = 1.5, 1.55
    a = np.array([[[np.cos(t1), np.sin(t1)], [np.cos(t2), -np.sin(t2)]]])
    b = np.array([[0.02, 0.02]])  # the apex near x = 0.44, inside the box
    v0 = np.zeros((1, 2))
    v, bad = f._solve(v0, a, b)
    z = ca.SX.sym("z", 2)
    qp = ca.nlpsol("qp", "ipopt", {"x": z, "f": ca.sumsqr(z), "g": ca.mtimes(ca.DM(a[0]), z)},
                   {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": 1e-12})
    ref = np.array(qp(x0=[0.5, 0.0], lbx=-1, ubx=1, lbg=b[0], ubg=np.inf)["x"]).ravel()
    assert not bad.any() and np.all(a[0] @ v[0] >= b[0] - 1e-9)
    np.testing.assert_allclose(v[0], ref, atol=1e-6)
    v, bad = f._solve(v0, a, np.array([[0.1, 5.0]]))  # the second is out of the box's reach
    assert bad.all() and np.all(np.abs(v) <= 1.0)


def test_the_qp_beyond_the_enumerated_sizes_gives_the_same_point(monkeypatch):
    """Above _ENUMERATE controls the QP goes to CasADi's qrqp: the same answer as the active-set
    enumeration on a case both solve (two broken conditions, m = 2, forced down that path)."""
    import learner.model.safety as safety

    f = SafetyFilter(full_throttle, Obstacle())
    a = np.array([[[1.0, 0.2], [0.3, 1.0]]])
    b = np.array([[0.5, 0.4]])
    v0 = np.zeros((1, 2))
    exact, bad = f._solve(v0, a, b)
    assert not bad.any()
    monkeypatch.setattr(safety, "_ENUMERATE", 1)
    other, bad = f._solve(v0, a, b)
    assert not bad.any()
    np.testing.assert_allclose(other, exact, atol=1e-8)
