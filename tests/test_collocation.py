"""The collocation solver against exact LQ solutions, PMP optimality and re-simulation."""
import casadi as ca
import numpy as np
import pytest

from factory import SolverOptions, get_problem, solve
from dataclasses import replace

from factory.solver.collocation import verify
from factory.problems import LinearQuadratic

SAT = get_problem("sat")
QUAD_S = get_problem("quad", domain="small")
QUAD_L = get_problem("quad", domain="large")


@pytest.mark.parametrize("scheme", ["legendre", "radau"])
def test_lq_matches_riccati(scheme):
    p = LinearQuadratic()
    for x0 in ([0.7, -0.4], [-1.0, 0.9]):
        sol = solve(p, x0, scheme=scheme)
        assert sol.success
        assert sol.J == pytest.approx(p.optimal_cost(x0), rel=1e-6)
        # costate = gradient of the Riccati value function, V = x^T P x
        lam = np.array([2 * p.riccati(t) @ x for t, x in zip(sol.t, sol.x)])
        np.testing.assert_allclose(sol.lam, lam, atol=1e-6 * np.abs(lam).max())
        V = np.array([x @ p.riccati(t) @ x for t, x in zip(sol.t, sol.x)])
        np.testing.assert_allclose(sol.V, V, rtol=1e-5, atol=1e-8)
        assert sol.V[0] == pytest.approx(sol.J, rel=1e-12)
        # the optimal control is the Riccati feedback
        u = np.array([-p.gain(t) @ x for t, x in zip(sol.t, sol.x)])
        np.testing.assert_allclose(sol.u, u, atol=1e-5)


def test_lq_start_time():
    p = LinearQuadratic()
    sol = solve(p, [0.3, 0.2], t0=1.0)
    assert sol.t[0] == 1.0 and sol.t[-1] == p.T
    assert sol.J == pytest.approx(p.optimal_cost([0.3, 0.2], t0=1.0), rel=1e-6)


def _dH_du(p, sol):
    xs, us, ls = ca.SX.sym("x", p.n), ca.SX.sym("u", p.m), ca.SX.sym("l", p.n)
    H = p.L(xs, us) + ca.dot(ls, p.f(xs, us))
    g = ca.Function("g", [xs, us, ls], [ca.gradient(H, us)])
    return np.array(g.map(len(sol.t))(sol.x.T, sol.u.T, sol.lam.T)).T  # (K, m)


@pytest.mark.parametrize("p", [SAT, QUAD_S, QUAD_L], ids=["sat", "quad-small", "quad-large"])
def test_random_states_converge_and_satisfy_pmp(p):
    rng = np.random.default_rng(3)
    for x0 in p.sample_x0(2, rng):
        sol = solve(p, x0)
        assert sol.success, sol.status
        assert sol.defect < 1e-5
        assert sol.x.shape == (len(sol.t), p.n) and sol.u.shape == (len(sol.t), p.m)
        np.testing.assert_allclose(sol.x[0], x0, atol=1e-8)
        # PMP: dH/du = L_u + lambda^T f_u = 0, to round-off at the collocation points and to
        # discretisation accuracy at the interval boundaries (extrapolated u, continuity costate)
        r = np.abs(_dH_du(p, sol))
        N = sol.intervals
        boundary = np.isclose(sol.t[:, None], np.linspace(0, p.T, N + 1)[None]).any(axis=1)
        scale = max(np.abs(sol.u - p.u_d).max(), 1e-3)
        assert r[~boundary].max() < 1e-9 * max(scale, 1.0)
        assert r[boundary].max() < 1e-2 * scale
        # terminal costate = dM/dx
        assert np.all(np.isfinite(sol.lam)) and np.all(np.diff(sol.t) > 0)
        # V decreases (L >= 0) and ends at M(x(T))
        assert np.all(np.diff(sol.V) <= 1e-9)
        assert sol.V[-1] == pytest.approx(float(p.M(sol.x[-1][None])[0]), rel=1e-9)


def test_J_converged_in_N():
    x0 = SAT.sample_x0(1, 7)[0]
    a, b = solve(SAT, x0), solve(SAT, x0, N=80)
    assert abs(a.J - b.J) / b.J < 1e-6


def test_corrupted_solution_is_caught():
    x0 = SAT.sample_x0(1, 4)[0]
    sol = solve(SAT, x0)
    assert verify(SAT, sol) < 1e-5 and verify(SAT, sol, method="scipy") < 1e-5
    tr = sol.transcription
    bad = sol.w.copy()
    bad[tr.ix_u[5]] += 0.05  # a small control error on one interval
    sol._nlp = replace(sol._nlp, w=bad)
    assert verify(SAT, sol) > 1e-4
    assert verify(SAT, sol, method="scipy") > 1e-4


def test_failed_verification_is_reported_not_good(monkeypatch):
    import factory.solver.collocation as C

    monkeypatch.setattr(C, "verify", lambda *a, **k: 1.0)
    sol = solve(SAT, SAT.sample_x0(1, 5)[0])
    assert not sol.success and sol.status == "failed:verification"


def test_warm_start_is_faster():
    x0 = QUAD_L.sample_x0(1, 8)[0]
    cold = solve(QUAD_L, x0)
    near = x0 + 0.02 * (QUAD_L.x0_ub - QUAD_L.x0_lb)
    warm = solve(QUAD_L, near, warm_start=cold)
    cold2 = solve(QUAD_L, near)
    assert warm.success and warm.method == "warm"
    assert warm.J == pytest.approx(cold2.J, rel=1e-7)
    assert warm.iterations < cold2.iterations


@pytest.mark.parametrize("marching", ["space", "time"])
def test_explicit_marching_agrees(marching):
    x0 = QUAD_S.sample_x0(1, 9)[0]
    direct = solve(QUAD_S, x0, marching="none")
    marched = solve(QUAD_S, x0, marching=marching)
    assert marched.success and marched.method == f"{marching}-march"
    assert marched.J == pytest.approx(direct.J, rel=1e-7)


def test_restarts_keep_the_best():
    x0 = QUAD_S.sample_x0(1, 10)[0]
    base = solve(QUAD_S, x0)
    best = solve(QUAD_S, x0, restarts=2)
    assert best.success and best.J <= base.J * (1 + 1e-9)


def test_control_bounds_are_respected():
    p = get_problem("sat", u_max=0.2)
    x0 = np.array([0.9, -0.8, 0.7, 0.6, -0.6, 0.5])
    sol = solve(p, x0, N=80)  # the saturated control has kinks: finer intervals
    free = solve(SAT, x0)
    assert sol.success, (sol.status, sol.defect)
    tr = sol.transcription
    assert np.abs(sol.w[tr.ix_u]).max() <= 0.2 + 1e-6  # at the collocation points
    assert np.abs(sol.u).max() <= 0.2 + 1e-12  # reported values are clipped
    assert np.abs(sol.w[tr.ix_u]).max() >= 0.2 - 1e-6  # the bound is active
    assert sol.J > free.J


def test_resample_grid():
    sol = solve(SAT, SAT.sample_x0(1, 11)[0])
    r = sol.resample(21)
    assert r["t"][0] == 0 and r["t"][-1] == SAT.T and r["x"].shape == (21, 6) and r["u"].shape == (21, 3)
    np.testing.assert_allclose(r["x"][0], sol.x0)
    np.testing.assert_allclose(sol.control(sol.t[1:-1]), sol.u[1:-1], atol=1e-9)


@pytest.mark.parametrize("bad, match", [
    (dict(x0=[1, 2]), "components"),
    (dict(x0=[np.nan] * 6), "NaN"),
    (dict(x0=[0] * 6, T=-1.0), "T must be > 0"),
    (dict(x0=[0] * 6, t0=30.0), "start time"),
    (dict(x0=[0] * 6, N=0), "N must be"),
    (dict(x0=[0] * 6, scheme="gauss"), "scheme"),
])
def test_bad_input(bad, match):
    with pytest.raises(ValueError, match=match):
        solve("sat", **bad)
    with pytest.raises(ValueError, match="unknown problem"):
        solve("nope", [0.0])


def test_options_json_round_trip():
    import json

    o = SolverOptions(N=12, degree=3)
    assert SolverOptions(**json.loads(o.to_json())) == o


def test_failed_verification_is_refined():
    x0 = SAT.sample_x0(1, 12)[0]
    coarse = solve(SAT, x0, N=10, refine=0, defect_tol=1e-6)
    assert coarse.status == "failed:verification"
    fine = solve(SAT, x0, N=10, refine=2, defect_tol=1e-6, mesh="doubling")
    assert fine.success and fine.method.endswith("+refined")
    assert fine.intervals in (20, 40) and fine.transcription.N == fine.intervals
    assert [a.method for a in fine.attempts][-1] == "refine"
    assert fine.J == pytest.approx(solve(SAT, x0).J, rel=1e-6)


def test_adaptive_mesh_splits_only_where_the_error_is():
    """The default refinement splits the failing intervals: a non-uniform mesh with fewer
    intervals than doubling, verified, with the converged cost."""
    x0 = SAT.sample_x0(1, 12)[0]
    sol = solve(SAT, x0, N=10, defect_tol=1e-6)
    assert sol.success and sol.method.endswith("+refined") and "refine" in [a.method for a in sol.attempts]
    frac = sol.transcription.frac_bound
    assert sol.grid[0] == tuple(frac) and len(set(np.round(np.diff(frac), 12))) > 1  # unequal intervals
    assert sol.intervals == len(frac) - 1 and sol.intervals % 8 == 0 and sol.defect <= 1e-6
    assert sol.J == pytest.approx(solve(SAT, x0).J, rel=1e-6)
    # the stored samples come from the polynomials of the final mesh
    res = sol.resample(21)
    assert np.allclose(res["x"][0], x0) and np.all(np.isfinite(res["u"]))


def test_cost_converged_in_the_mesh():
    """converge on: the solution is re-solved on finer meshes until J changes by at most
    cost_tol; an impossible tolerance says so in the status once the passes are spent."""
    from examples.bangbang import BangBang

    p = BangBang()
    x0 = np.array([1.31, -0.36])
    plain = solve(p, x0, converge="off")
    sol = solve(p, x0)  # auto: on, the problem declares no step
    assert plain.success and sol.success and sol.method.endswith("+converged")
    assert sol.intervals > plain.intervals
    fine = solve(p, x0, N=8 * sol.intervals, converge="off", refine=0)
    assert fine.success
    assert abs(sol.J - fine.J) <= 1e-5 * abs(fine.J) < abs(plain.J - fine.J)
    capped = solve(p, x0, cost_tol=1e-15)
    assert capped.status == "failed:mesh_convergence" and np.isfinite(capped.J)
    assert solve(SAT, x0=SAT.sample_x0(1, 3)[0]).method == "direct"  # a declared step: not checked


def test_bounds_set_after_construction_are_not_ignored():
    p = get_problem("sat")
    x0 = np.array([0.9, -0.8, 0.7, 0.6, -0.6, 0.5])
    free = solve(p, x0)
    p.u_lb, p.u_ub = -0.3 * np.ones(3), 0.3 * np.ones(3)
    bounded = solve(p, x0, N=80)
    assert np.abs(bounded.u).max() <= 0.3 + 1e-12 < np.abs(free.u).max()


def test_solve_reports_its_strategy_and_takes_guesses():
    x0 = SAT.sample_x0(1, 13)[0]
    base = solve(SAT, x0)
    assert base.method == "direct" and base.intervals == 40
    assert [(a.method, a.iterations) for a in base.attempts] == [("direct", base.iterations)]
    near = x0 + 0.01
    g = base.shifted(near, max_iter=60)
    assert np.allclose(g.w[base.transcription.ix_bound[0]], near)  # the shift starts at the new state
    first = solve(SAT, near, guesses=[g], guess_mode="first")
    cold = solve(SAT, near)
    assert first.success and first.method == "warm-neighbour" and first.attempts[0].method == "warm-neighbour"
    assert first.J == pytest.approx(cold.J, rel=1e-8) and first.iterations < cold.iterations
    # "fallback": the guess only after a failed direct solve (4 iterations are too few)
    fb = solve(SAT, near, guesses=[g], max_iter=4)
    assert [a.method for a in fb.attempts] == ["direct", "warm-neighbour"] and fb.method == "warm-neighbour"
    assert fb.attempts[0].status != "Solve_Succeeded" and fb.iterations == sum(a.iterations for a in fb.attempts)
    with pytest.raises(ValueError, match="guess_mode"):
        solve(SAT, near, guesses=[g], guess_mode="sometimes")


def test_one_layout_of_the_decision_vector():
    from factory.solver.collocation import transcription

    tr = transcription(QUAD_S, 5, 3, "radau")
    ix = np.concatenate([tr.ix_bound.ravel(), tr.ix_x.ravel(), tr.ix_u.ravel()])
    assert sorted(ix.tolist()) == list(range(tr.nw))
    ig = np.concatenate([tr.ig_bound.ravel(), tr.ig_coll.ravel()])
    assert sorted(ig.tolist()) == list(range(tr.ng)) and tr.nlp["g"].shape[0] == tr.ng


def test_lagrange_basis():
    from factory.solver.lagrange import LagrangeBasis, collocation_nodes

    tau = collocation_nodes(4, "legendre")
    b = LagrangeBasis(tau)
    s = np.linspace(0, 1, 7)
    np.testing.assert_allclose(b.at(s), b.values(s), atol=1e-12)
    np.testing.assert_allclose(b.at(tau), np.eye(5), atol=1e-12)
    np.testing.assert_allclose(b.at(s).sum(axis=1), 1.0, atol=1e-12)
    # exact for degree-4 polynomials: p = s^3, p' = 3 s^2, int_0^1 p = 1/4
    p = tau ** 3
    np.testing.assert_allclose(p @ b.derivatives(s), 3 * s ** 2, atol=1e-10)
    assert p @ b.integrals([1.0])[:, 0] == pytest.approx(0.25, rel=1e-12)
    sym = ca.SX.sym("s")
    f = ca.Function("f", [sym], [ca.vertcat(*b.at(sym))])
    np.testing.assert_allclose(np.array(f(0.3)).ravel(), b.at(np.array([0.3]))[0], rtol=1e-12, atol=1e-12)  # CasADi vs numpy


def test_sigint_stops_ipopt_mid_solve():
    import os
    import signal

    from factory.common import interrupt
    from hooks import at_stop_checks

    x0 = QUAD_L.sample_x0(1, 14)[0]
    calls = []

    def hook():
        calls.append(1)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGINT)

    with at_stop_checks(hook), pytest.raises(interrupt.Interrupted, match="SIGINT"):
        solve(QUAD_L, x0, marching="none", max_iter=3000)
    assert len(calls) == 3  # IPOPT stopped at the iteration that saw the signal
    assert solve(QUAD_L, x0).success  # the flag does not outlive the interrupted call


@pytest.mark.parametrize("bad, match", [
    (dict(tol=-1.0), "tol"), (dict(tol=float("nan")), "tol"), (dict(tol=float("inf")), "tol"),
    (dict(max_iter=0), "max_iter"), (dict(defect_tol=float("nan")), "defect_tol"), (dict(defect_tol=0.0), "defect_tol"),
    (dict(verify_rtol=-1e-9), "verify_rtol"), (dict(march_steps=0), "march_steps"), (dict(restarts=-1), "restarts"),
    (dict(refine=-1), "refine"), (dict(N=2.5), "N"), (dict(marching="sideways"), "marching"),
    (dict(verify_method="euler"), "verify_method"), (dict(degree=12), "degree"),
])
def test_solver_options_refuse_bad_values(bad, match):
    with pytest.raises(ValueError, match=match) as e:
        SolverOptions(**bad).validate()
    assert "\n" not in str(e.value)


def test_unstable_problem_verifies_by_local_defect():
    """The cart-pole (open-loop unstable, exp(4.6 t)): every solve from across its box is ok at
    the defaults, with J converged in N, while the open-loop re-simulation figure of the same
    solutions is far off (round-off amplified over 5 s): it is reported, never the gate."""
    from examples import CartPole
    from factory.solver.collocation import open_loop_defect

    p = CartPole()
    corners = np.array([[1, 1, 0.6, 1], [-1, 0.5, -0.6, -1], [0.3, -1, 0.2, 0.7]], float)
    for x0 in np.vstack([corners, p.sample_x0(1, 3)]):
        sol = solve(p, x0)
        assert sol.success, (x0, sol.status, sol.defect)
        assert sol.defect < 1e-6
        assert open_loop_defect(p, sol) > 1e-3  # the figure the gate used to be
        # an independent uniform mesh of twice the final intervals (no check of its own: sol's J
        # is converged in the mesh to 1e-6; the uniform one has kinks between its points)
        fine = solve(p, x0, N=2 * sol.intervals, converge="off")
        assert fine.success and abs(fine.J - sol.J) / sol.J < 1e-4


def test_local_defect_rejects_a_wrong_solution_of_an_unstable_problem():
    from examples import CartPole

    p = CartPole()
    sol = solve(p, np.array([0.5, 0.0, 0.3, 0.0]))
    assert sol.success
    tr = sol.transcription
    bad = sol.w.copy()
    bad[tr.ix_u[10]] += 0.05  # a small control error on one interval
    sol._nlp = replace(sol._nlp, w=bad)
    assert verify(p, sol) > 1e-4 and verify(p, sol, method="scipy") > 1e-4


def test_open_loop_figure_is_optional_and_reported():
    x0 = SAT.sample_x0(1, 4)[0]
    plain = solve(SAT, x0)
    both = solve(SAT, x0, verify_open_loop=True)
    assert np.isnan(plain.open_loop_defect) and 0 <= both.open_loop_defect < 1e-5
    assert both.J == plain.J and both.defect == plain.defect


# two chain neighbours of the large quadrotor domain (T = 16) where a primal-dual warm start from
# the first lands in another local minimum for the second, about 2 % above the cold solve's
QUAD_NB = [-38.42400910621238, -16.345141341341723, 37.20688208190765, 0.7824616887357672, 0.3663445318525582,
           0.4957727013230955, -0.4796760936490613, -0.22892450820771326, 2.5084564930891293, 0.0, 0.0, 0.0]
QUAD_X = [-4.582842463289168, -24.03560251337631, 34.249143871603536, 0.005142759391317142, 0.7377052598641596,
          0.7932963817748968, -0.2878344000665322, -0.3449723113157017, 2.7591375750877782, 0.0, 0.0, 0.0]


def test_guard_rejects_a_warm_start_in_another_local_minimum():
    from factory.solver.collocation import predicted_cost, solve_guarded

    quad = get_problem("quad", domain="large", T=16.0)
    nb = solve(quad, QUAD_NB)
    cold = solve(quad, QUAD_X)
    warm = solve(quad, QUAD_X, warm_start=nb, warm_max_iter=60)
    assert nb.success and cold.success and warm.success and warm.method == "warm"
    assert warm.J > cold.J * 1.01  # the warm start's basin is worse
    assert warm.J > predicted_cost(nb, warm) * 1.02  # ... and above the neighbour's prediction
    g = solve_guarded(quad, QUAD_X, nb, warm_max_iter=60, guard=0.02)
    assert g.success and g.method == "direct" and g.J == pytest.approx(cold.J, rel=1e-9)
    assert g.rival_J == pytest.approx(warm.J, rel=1e-9)
    assert g.iterations == warm.iterations + cold.iterations
    assert [a.method for a in g.attempts] == ["warm", "direct"]
    # a loose guard trusts the warm start
    loose = solve_guarded(quad, QUAD_X, nb, warm_max_iter=60, guard=1.0)
    assert loose.method == "warm" and loose.J == pytest.approx(warm.J, rel=1e-9) and np.isnan(loose.rival_J)


def test_guarded_warm_start_accepts_a_close_neighbour_and_checkpoints():
    from factory.solver.collocation import predicted_cost, solve_guarded

    x0 = SAT.sample_x0(1, 13)[0]
    nb = solve(SAT, x0)
    near = x0 + 0.01
    cold = solve(SAT, near)
    g = solve_guarded(SAT, near, nb, warm_max_iter=60)
    assert g.success and g.method == "warm" and g.J == pytest.approx(cold.J, rel=1e-8)
    assert g.iterations < cold.iterations and np.isnan(g.rival_J)
    # second-order prediction: close to the cost at 1 % of the box
    assert predicted_cost(nb, g) == pytest.approx(g.J, rel=1e-3)
    # a checkpoint solves cold as well; on a tie the warm result is kept
    c = solve_guarded(SAT, near, nb, warm_max_iter=60, check=True)
    assert c.method == "warm" and c.rival_J == pytest.approx(cold.J, rel=1e-8)
    assert c.iterations == g.iterations + cold.iterations
    # a capped warm start that fails is followed by the cold strategy (no march from the neighbour)
    f = solve(SAT, near, warm_start=nb, warm_max_iter=1)
    assert [a.method for a in f.attempts] == ["warm", "direct"] and f.method == "direct"
    assert f.J == pytest.approx(cold.J, rel=1e-8)
    assert solve_guarded(SAT, near, None).method == "direct"
    with pytest.raises(ValueError, match="warm_max_iter"):
        solve(SAT, near, warm_start=nb, warm_max_iter=0)
    with pytest.raises(ValueError, match="guard"):
        solve_guarded(SAT, near, nb, guard=-1.0)
