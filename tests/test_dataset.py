"""The HDF5 trajectory file: writer snapshots, readers, summary, merge (no solving: fast)."""
import json
import os
import shutil

import h5py
import numpy as np
import pytest

from factory.storage import dataset as ds
from factory.problems import get_problem

K = 5


def _attrs(seed=0, T=20.0, solver=None):
    prob = get_problem("sat", T=T)
    return ds.make_attrs(prob, solver or {"N": 40, "tol": 1e-9}, K, seed), prob


def _rows(idx, n=6, m=3, status=0):
    B = len(idx)
    rows = {"index": np.asarray(idx), "x0": np.arange(B * n, dtype=float).reshape(B, n) + idx[0],
            "t0": np.zeros(B), "J": np.arange(B, dtype=float) + 1, "status": np.full(B, status, np.int8),
            "t": np.tile(np.linspace(0, 20, K), (B, 1)), "x": np.ones((B, K, n)), "u": np.ones((B, K, m)),
            "lam": np.ones((B, K, n)), "V": np.ones((B, K)), "solve_time": np.full(B, 0.1),
            "iterations": np.full(B, 7)}
    if status:
        for k in ("x", "u", "lam", "V", "J"):
            rows[k] = np.full_like(rows[k], np.nan)
    return rows


def _make(path, n_rows=4, seed=0, T=20.0, status=0, solver=None):
    attrs, prob = _attrs(seed, T, solver)
    w = ds.TrajectoryWriter(path, attrs=attrs, K=K, n=6, m=3)
    x0s = np.arange(n_rows * 6, dtype=float).reshape(n_rows, 6) + 100 * seed
    start = w.add_request(x0s, np.zeros(n_rows), {"seed": seed, "round": 0})
    w.add_rows(_rows(list(range(start, start + n_rows)), status=status))
    w.close()
    return x0s


def test_layout_plain_h5py(tmp_path):
    p = tmp_path / "a.h5"
    _make(p)
    with h5py.File(p, "r") as f:
        assert f.attrs["format"] == "ocfactory-trajectories"
        assert f.attrs["format_version"] == ds.FORMAT_VERSION
        assert f.attrs["problem"] == "satellite"
        assert json.loads(f.attrs["problem_params"])["T"] == 20.0
        assert json.loads(f.attrs["status_codes"])["0"] == "ok"
        for k in ("n", "m", "points", "solver", "software_version", "created", "seed"):
            assert k in f.attrs
        assert f["x"].shape == (4, K, 6) and f["x"].dtype == np.float64
        assert f["status"].dtype == np.int8 and f["index"].dtype == np.int64
        assert f["round"].dtype == np.int32 and f["origin"][()].tolist() == [-1] * 4
        for name in ds.ROW_FIELDS:
            d = f[name]
            assert d.maxshape[0] is None and d.chunks is not None and d.compression == "gzip"
        assert f["requested_x0"].shape == (4, 6)


def test_writer_appends_and_reopens(tmp_path):
    p = tmp_path / "a.h5"
    _make(p, 3)
    w = ds.TrajectoryWriter(p)
    assert w.indices == {0, 1, 2} and w.requested == 3
    w.add_rows(_rows([1, 2], status=1))
    w.close()
    d = ds.read_dataset(p)  # rows in index order; equal indices keep their commit order
    assert d["index"].tolist() == [0, 1, 1, 2, 2]
    assert list(d["status_names"]) == ["ok", "ok", "not_converged", "ok", "not_converged"]
    assert np.isnan(d["x"][2]).all() and not np.isnan(d["x"][1]).any()
    with h5py.File(p, "r") as f:  # a finished file: sorted on disk, self-contained, no side files
        assert f["index"][()].tolist() == [0, 1, 1, 2, 2] and "parts" not in f.attrs
        assert not f["x"].is_virtual
    assert sorted(os.listdir(tmp_path)) == ["a.h5"]
    ok = ds.read_dataset(p, ok_only=True)
    assert len(ok["index"]) == 3 and ok["problem"]["problem"] == "satellite"
    assert not os.path.exists(str(p) + ".lock")


def test_snapshot_keeps_open_readers_consistent(tmp_path):
    p = tmp_path / "a.h5"
    _make(p, 2)
    with h5py.File(p, "r") as reader:
        w = ds.TrajectoryWriter(p)
        w.add_rows(_rows([5, 6, 7]))
        w.flush()
        assert reader["index"].shape == (2,)  # the old snapshot, untouched
        w.close()
    with h5py.File(p, "r") as f:
        assert f["index"].shape == (5,)


def test_single_writer_lock_and_stale_tmp(tmp_path):
    p = tmp_path / "a.h5"
    _make(p, 1)
    stale = tmp_path / "a.h5.tmp999999"
    stale.write_bytes(b"garbage")
    w = ds.TrajectoryWriter(p)
    assert not stale.exists()
    with pytest.raises(ValueError, match="another process"):
        ds.TrajectoryWriter(p)
    w.close()
    ds.TrajectoryWriter(p).close()


def test_summary(tmp_path):
    p = tmp_path / "a.h5"
    _make(p, 4)
    w = ds.TrajectoryWriter(p)
    w.add_rows(_rows([4], status=2))
    w.close()
    s = ds.summarize(p)
    assert s["rows"] == 5 and s["ok"] == 4 and s["failed_by_reason"] == {"verification": 1}
    assert s["J"]["mean"] == pytest.approx(2.5)
    assert "satellite" in ds.format_summary(s)


def test_merge_and_dedup(tmp_path):
    a, b, c = tmp_path / "a.h5", tmp_path / "b.h5", tmp_path / "c.h5"
    xa = _make(a, 3, seed=0)
    xb = _make(b, 2, seed=1)
    s = ds.merge([a, b], c)
    assert s["rows"] == 5 and s["requested"] == 5
    d = ds.read_dataset(c)
    assert d["index"].tolist() == [0, 1, 2, 3, 4]
    assert np.array_equal(d["requested_x0"], np.vstack([xa, xb]))
    assert d["attrs"]["seed"] == -1
    # the same request twice (e.g. a file and a partial copy): each index once
    s2 = ds.merge([a, a], tmp_path / "d.h5")
    assert s2["rows"] == 3 and s2["requested"] == 3
    with pytest.raises(ValueError, match="exists"):
        ds.merge([a, b], c)
    with pytest.raises(ValueError, match="also an input"):
        ds.merge([a, b], a, overwrite=True)


def test_merge_refuses_other_settings(tmp_path):
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    _make(a, 2)
    _make(b, 2, T=10.0)
    with pytest.raises(ValueError, match="problem_params"):
        ds.merge([a, b], tmp_path / "c.h5")
    assert not (tmp_path / "c.h5").exists()
    # the solver's search settings (restarts, their seed) may differ: each input's are kept
    r, tol = tmp_path / "r.h5", tmp_path / "tol.h5"
    _make(r, 2, seed=1, solver={"N": 40, "tol": 1e-9, "restarts": 2, "seed": 5})
    s = ds.merge([a, r], tmp_path / "ar.h5")
    assert s["rows"] == 4
    with h5py.File(tmp_path / "ar.h5", "r") as f:
        inputs = json.loads(f.attrs["merged_from"])
    assert json.loads(inputs[1]["solver"])["restarts"] == 2 and "restarts" not in json.loads(inputs[0]["solver"])
    _make(tol, 2, seed=2, solver={"N": 40, "tol": 1e-6})
    with pytest.raises(ValueError, match="tol"):  # but not the discretisation or the tolerances
        ds.merge([a, tol], tmp_path / "atol.h5")


def test_not_a_trajectory_file(tmp_path):
    p = tmp_path / "x.h5"
    with h5py.File(p, "w") as f:
        f["a"] = 1
    with pytest.raises(ValueError, match="not an ocfactory"):
        ds.read_dataset(p)
    with pytest.raises(FileNotFoundError):
        ds.read_dataset(tmp_path / "missing.h5")


def test_merge_of_a_run_in_progress_is_finished_and_self_contained(tmp_path):
    a, c = tmp_path / "a.h5", tmp_path / "c.h5"
    attrs, _ = _attrs()
    w = ds.TrajectoryWriter(a, attrs=attrs, K=K, n=6, m=3)
    w.add_request(np.arange(18.0).reshape(3, 6), np.zeros(3), {"seed": 0, "round": 0})
    w.add_rows(_rows([1, 2]))
    w.flush()  # committed as a shard: the input is in progress
    with h5py.File(a, "r") as f:
        assert "parts" in f.attrs
    ds.merge([a], c)
    w.abort()
    with h5py.File(c, "r") as f:
        assert "parts" not in f.attrs and not f["x"].is_virtual
    shutil.rmtree(tmp_path / "a.h5.parts")
    os.remove(a)
    d = ds.read_dataset(c)
    assert d["index"].tolist() == [1, 2] and d["J"].tolist() == [1.0, 2.0]
    assert ds.check_file(c).shards == 0


def test_merge_keeps_status_codes_and_refuses_other_code_tables(tmp_path):
    a, b, c = tmp_path / "a.h5", tmp_path / "b.h5", tmp_path / "c.h5"
    _make(a, 2, seed=0, status=1)
    _make(b, 2, seed=1, status=2)
    ds.merge([a, b], c)
    assert ds.read_dataset(c)["status_names"].tolist() == ["not_converged"] * 2 + ["verification"] * 2
    with h5py.File(b, "a") as f:  # b met a new reason (the next free code): kept
        table = json.loads(f.attrs["status_codes"])
        f.attrs["status_codes"] = ds.canonical_json({**table, "4": "diverged"})
        f["status"][0] = 4
    ds.merge([a, b], c, overwrite=True)
    assert ds.read_dataset(c)["status_names"].tolist() == ["not_converged"] * 2 + ["diverged", "verification"]
    for changed, match in [({"1": "verification", "2": "not_converged"}, "status code 1 means"),
                           ({"5": "ok"}, "status 'ok' has code")]:
        with h5py.File(b, "a") as f:
            f.attrs["status_codes"] = ds.canonical_json({**table, **changed})
        with pytest.raises(ValueError, match=match) as e:
            ds.merge([a, b], tmp_path / "d.h5")
        assert "\n" not in str(e.value) and not (tmp_path / "d.h5").exists()


def test_writer_never_copies_a_parts_attribute_it_was_given(tmp_path):
    attrs, _ = _attrs()
    w = ds.TrajectoryWriter(tmp_path / "a.h5", attrs={**attrs, "parts": '[{"file": "elsewhere.h5"}]'},
                            K=K, n=6, m=3)
    w.add_request(np.zeros((1, 6)), np.zeros(1), {"seed": 0, "round": 0})
    w.add_rows(_rows([0]))
    w.close()
    with h5py.File(tmp_path / "a.h5", "r") as f:
        assert "parts" not in f.attrs
    assert ds.read_dataset(tmp_path / "a.h5")["index"].tolist() == [0]
