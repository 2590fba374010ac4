"""The adaptive mesh: the split rule, non-uniform transcriptions, and the hard examples of our own
(m = 2 with a nonzero u_d, a stiff badly scaled reactor, bang-bang arcs) at the defaults."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from cli import factory_app
from examples import ArmInOtherUnits, TwoLinkArm
from factory.solver import mesh
from factory.storage.dataset import mesh_width, read_dataset
from factory.solver.collocation import SolveRun, SolverOptions, interval_errors, solve, verify
from factory.solver.transcription import mesh_key, transcription


def test_refined_mesh_splits_the_failing_intervals_only():
    frac = np.linspace(0, 1, 9)
    state = np.full(8, 1e-9)
    cost = np.zeros(8)
    state[3] = 1e-3  # 100x the tolerance
    new = mesh.refined_mesh(frac, state, cost, 1e-5, 4, 1000)
    assert len(new) - 1 == 16 and new[0] == 0.0 and new[-1] == 1.0 and np.all(np.diff(new) > 0)
    # interval 3 in ceil((1e-3 / 1e-6)^(1/5)) = 4 pieces; the rest padded to a multiple of 8
    assert sum(1 for v in new if frac[3] < v < frac[4]) == 3
    assert mesh.refined_mesh(frac, np.zeros(8), np.zeros(8), 1e-5, 4, 1000) is None  # nothing fails
    assert mesh.refined_mesh(frac, state, cost, 1e-5, 4, 10) is None  # over the budget
    # a cost share counts against the interval's fraction of the horizon
    assert mesh.failing(frac, np.zeros(8), np.full(8, 2e-6), 1e-5).all()
    assert not mesh.failing(frac, np.zeros(8), np.full(8, 1e-6), 1e-5).any()
    with pytest.raises(ValueError, match="increasing fractions"):
        mesh_key([0.0, 0.6, 0.5, 1.0])


def test_a_non_uniform_mesh_solves_like_the_uniform_one():
    """The same problem on the uniform mesh of 16 and on a graded mesh of 16: both verified, the
    same cost to the discretisation error, and the grid says which mesh."""
    p = TwoLinkArm()
    x0 = np.array([0.3, -0.2, 0.5, 0.0])
    frac = tuple(np.linspace(0, 1, 17) ** 1.5)
    a = solve(p, x0, N=64, converge="off")
    opts = SolverOptions().validate()
    run = SolveRun(p, x0, 0.0, opts)
    run.use(opts, transcription(p, frac, 4, "legendre"))
    b = run.solution("direct", run.nlp(x0, 0.0, run.tr.initial_guess(x0, 0.0)), time.perf_counter())
    assert a.success and b.success and b.grid[0] == mesh_key(frac) and b.intervals == 16
    assert b.transcription.uniform is False and np.allclose(b.transcription.steps(0.0).sum(), p.T)
    assert b.J == pytest.approx(a.J, rel=1e-4) and verify(p, b) < 1e-4
    state, cost = interval_errors(p, b)
    assert state.shape == (16,) and cost.shape == (16,) and np.all(np.isfinite(state))
    assert np.allclose(b.x[0], x0) and np.allclose(b.t[[0, -1]], [0.0, p.T])


def test_two_link_arm_at_the_defaults():
    """m = 2, u_d the holding torque: from a corner of the box the default solve is ok, its cost
    converged in the mesh (within 1e-5 of a 4x finer uniform mesh)."""
    p = TwoLinkArm()
    assert np.all(np.abs(p.u_d) > 1.0)
    x0 = p.x0_lb.copy()
    s = solve(p, x0)
    assert s.success and s.method.endswith("+converged")
    ref = solve(p, x0, N=4 * s.intervals, refine=0, converge="off")
    assert ref.success and abs(s.J - ref.J) <= 1e-5 * abs(ref.J)
    assert np.isclose(np.abs(s.u).max(axis=0), [30.0, 10.0], atol=1e-6).all()  # both bounds are active


def test_reactor_generate_reports_minutes_and_meshes(tmp_path):
    """The stiff, badly scaled reactor through generate at the defaults: every row ok, the file says
    its time unit, the intervals of each row are recorded."""
    import h5py

    out = tmp_path / "reactor.h5"
    r = CliRunner().invoke(factory_app, ["generate", "-p", "examples.reactor:Reactor", "--n", "2", "--seed", "4",
                                         "--points", "11", "--out", str(out), "-q"])
    assert r.exit_code == 0, r.output
    with h5py.File(out) as f:
        assert list(f["status"][()]) == [0, 0] and f.attrs["time_unit"] == "min"
        assert np.all(f["intervals"][()] >= 8) and np.all(np.isfinite(f["J"][()]))
        # each row's mesh: its boundaries' times, NaN after the last (width max(16 N0, 512) + 1)
        N0 = json.loads(f.attrs["solver"])["intervals"]
        mesh, N = f["mesh"][()], f["intervals"][()]
        assert mesh.shape == (2, mesh_width(N0))
        for row, k in zip(mesh, N):
            assert np.isfinite(row).sum() == k + 1 and np.all(np.isnan(row[k + 1:]))
            assert row[0] == 0.0 and row[k] == pytest.approx(10.0) and np.all(np.diff(row[:k + 1]) > 0)
    # the adaptive mesh's rows differ from a uniform mesh's: unequal intervals
    assert len(set(np.round(np.diff(mesh[0][:N[0] + 1]), 9))) > 1
    assert read_dataset(out, optional=["mesh"])["mesh"].shape == mesh.shape


def test_a_state_every_strategy_fails_is_rescued_by_restarts(monkeypatch):
    """Before a state is written as failed, ``rescue`` restarts are tried (here the direct solve,
    the only stage with marching "none", is made to fail)."""
    from factory.solver import collocation as col

    monkeypatch.setattr(col.DirectSolve, "__call__", lambda self, run: run.record("direct", None, 0))
    p = TwoLinkArm()
    x0 = np.array([0.2, 0.1, -0.3, 0.4])
    lost = solve(p, x0, marching="none", rescue=0, converge="off")
    assert lost.status == "failed:not_converged" and [a.method for a in lost.attempts] == ["direct"]
    saved = solve(p, x0, marching="none", converge="off")  # the default: 4 rescue restarts
    assert saved.success and saved.method.startswith("restart")
    assert [a.method for a in saved.attempts][:2] == ["direct", "restart1"]


def test_the_caches_of_non_uniform_meshes_are_bounded(monkeypatch):
    """Each refined row has its own mesh: the transcriptions and the compiled NLPs of non-uniform
    meshes are kept least recently used first, so a long run does not grow without bound."""
    from factory.solver import transcription as trm

    monkeypatch.setattr(trm, "MESH_CACHE", 3)
    monkeypatch.setattr(trm, "SHARED_CACHE", 2)
    p = TwoLinkArm()
    meshes = [tuple(np.linspace(0, 1, k + 1) ** 1.2) for k in (8, 9, 10, 11)]
    for m in meshes:
        transcription(p, m, 4, "legendre")
    key = p.key()
    kept = [k for k in trm._CACHE if k[0] == key and isinstance(k[1], tuple)]
    shared = [k for k in trm._SHARED if k[0] == key and not k[-1]]
    assert len(kept) <= 3 and len(shared) <= 2
    assert (key, mesh_key(meshes[-1]), 4, "legendre") in trm._CACHE  # the newest is kept



def test_states_in_badly_scaled_units_solve_like_the_original():
    """IPOPT sees states and defects in powers of ten near the box's half widths (nlp_scales): the arm in
    units 1e6 apart has the same optimum, from a state where the unscaled NLP failed its
    verification (cost 616 instead of 6.75)."""
    from factory.solver.transcription import nlp_scales
    p, q = TwoLinkArm(), ArmInOtherUnits()
    assert np.array_equal(nlp_scales(q)[0], [1e3, 1e3, 1e-3, 1e-3]) and np.array_equal(nlp_scales(q)[1], [1, 1])
    assert np.array_equal(nlp_scales(p)[0], np.ones(4))  # well scaled: solved as written
    x0 = p.x0_lb + np.random.default_rng(0).random(4) * (p.x0_ub - p.x0_lb)  # (0.137, -0.230, -0.918, -0.967)
    a, b = solve(p, x0), solve(q, x0 * np.array(q.D))
    assert a.status == "ok" and b.status == "ok"
    # both converged in the mesh to the default cost tolerance 1e-6: equal within a few of it
    assert b.J == pytest.approx(a.J, rel=5e-6)
    assert np.allclose(b.x[-1] / np.array(q.D), a.x[-1], atol=1e-4)
