"""Readers: index order, one open, read_problem, info --check, files of format version 1."""
import json
import os

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from cli import factory_app
from factory.storage import dataset as ds
from factory.problems import get_problem

K = 5


def _sat():
    return get_problem("sat", T=20.0)


def _write(path, order, status=None):
    """A file whose rows were committed in ``order`` (as workers finished)."""
    prob = _sat()
    w = ds.TrajectoryWriter(path, attrs=ds.make_attrs(prob, {"N": 40}, K, 0), K=K, n=6, m=3)
    R = len(order)
    w.add_request(np.arange(R * 6, dtype=float).reshape(R, 6), np.zeros(R), {"seed": 0, "round": 0})
    for i in order:
        x = np.full((1, K, 6), float(i))
        w.add_rows({"index": [i], "x0": x[:, 0], "x": x, "u": np.full((1, K, 3), -float(i)), "J": [i + 1.0],
                    "t": np.linspace(0, 20, K)[None], "status": [0 if status is None else status[i]]})
        w.flush()
    w.close()


def test_same_rows_in_any_completion_order_read_the_same(tmp_path):
    from learner.training.data import load_samples

    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    _write(a, [0, 1, 2, 3, 4])
    _write(b, [3, 0, 4, 2, 1])
    with h5py.File(b, "r") as f:  # the finished file is in index order on disk
        assert f["index"][()].tolist() == [0, 1, 2, 3, 4]
    da, db = ds.read_dataset(a), ds.read_dataset(b)
    for k in ds.ROW_FIELDS:
        if k != "solve_time":
            assert np.array_equal(da[k], db[k], equal_nan=True), k
    sa, sb = load_samples(a), load_samples(b)
    assert np.array_equal(sa.x, sb.x) and np.array_equal(sa.u, sb.u) and np.array_equal(sa.J, sb.J)


def _v1_file(path, order):
    """A file as format version 1 wrote it: rows in completion order, no checksums."""
    prob = _sat()
    attrs = ds.make_attrs(prob, {"N": 40}, K, 0)
    attrs["format_version"] = 1
    R = len(order)
    attrs["requests"] = json.dumps([{"start": 0, "count": R, "sha256": "x", "seed": 0, "round": 0}])
    idx = np.asarray(order)
    data = {"x0": np.tile(idx[:, None], (1, 6)).astype(float), "t0": np.zeros(R), "J": idx + 1.0,
            "status": np.zeros(R, np.int8), "t": np.tile(np.linspace(0, 20, K), (R, 1)),
            "x": np.tile(idx[:, None, None], (1, K, 6)).astype(float), "u": np.ones((R, K, 3)),
            "lam": np.ones((R, K, 6)), "V": np.ones((R, K)), "solve_time": np.full(R, 0.1),
            "iterations": np.full(R, 3, np.int32), "defect": np.zeros(R), "round": np.zeros(R, np.int32),
            "origin": np.full(R, -1, np.int64), "index": idx.astype(np.int64), "intervals": np.full(R, 40, np.int32),
            "method": np.zeros(R, np.int8), "requested_x0": np.tile(np.arange(R)[:, None], (1, 6)).astype(float),
            "requested_t0": np.zeros(R)}
    with h5py.File(path, "w") as f:
        for k, v in attrs.items():
            f.attrs[k] = v
        for k, v in data.items():
            f.create_dataset(k, data=v, maxshape=(None,) + v.shape[1:], chunks=True, compression="gzip",
                             shuffle=True)


def test_format_version_1_files_read_and_resume(tmp_path):
    from learner.training.data import load_samples

    p = tmp_path / "v1.h5"
    _v1_file(p, [2, 0, 1])
    d = ds.read_dataset(p)
    assert d["index"].tolist() == [0, 1, 2] and d["x0"][:, 0].tolist() == [0, 1, 2]
    assert load_samples(p).n_trajectories == 3
    assert ds.check_file(p).rows == 3
    assert ds.read_problem(p).name == "satellite"
    w = ds.TrajectoryWriter(p)  # a run of this version extends it and leaves version 2, sorted
    w.add_request(np.full((1, 6), 3.0), np.zeros(1), {"seed": 1, "round": 0})
    w.add_rows({"index": [3], "x0": np.full((1, 6), 3.0), "status": [0]})
    w.close()
    with h5py.File(p, "r") as f:
        assert f.attrs["format_version"] == ds.FORMAT_VERSION
        assert f["index"][()].tolist() == [0, 1, 2, 3]
        assert f["requested_x0"].shape == (4, 6)
    assert sorted(os.listdir(tmp_path)) == ["v1.h5"]


def test_load_samples_opens_the_file_once(tmp_path, monkeypatch):
    from learner.training.data import load_samples

    p = tmp_path / "a.h5"
    _write(p, [1, 0])
    opened = []
    real = h5py.File.__init__

    def counting(self, name, *a, **kw):
        if isinstance(name, (str, os.PathLike)):  # (h5py wraps open file ids in File objects too)
            opened.append(os.fspath(name))
        real(self, name, *a, **kw)

    monkeypatch.setattr(h5py.File, "__init__", counting)
    s = load_samples(p)
    assert opened == [str(p)] and s.n_trajectories == 2 and s.problem["problem"] == "satellite"


def test_read_problem_and_description(tmp_path):
    p = tmp_path / "a.h5"
    _write(p, [0])
    prob = ds.read_problem(p)
    assert prob.key() == _sat().key()
    with h5py.File(p, "r") as f:
        assert ds.problem_description(f.attrs) == {"problem": "satellite", "params": _sat().describe()["params"]}
    assert not hasattr(ds, "load_problem")


def _corrupt_chunk(path, name):
    with h5py.File(path, "r") as f:
        info = f[name].id.get_chunk_info(0)
    with open(path, "r+b") as fh:
        fh.seek(info.byte_offset + info.size // 2)
        fh.write(b"\xff\x00\xff\x00" * 4)


def test_info_check_reports_ok_and_the_corrupt_dataset(tmp_path):
    p = tmp_path / "a.h5"
    _write(p, [2, 0, 1])
    r = CliRunner().invoke(factory_app, ["info", "--check", str(p)])
    assert r.exit_code == 0 and r.output.strip().startswith(f"{p}: ok (19 datasets read, 3 rows")
    before = ds.read_dataset(p, fields=["index"])  # metadata and other datasets still read
    _corrupt_chunk(p, "u")
    assert ds.read_dataset(p, fields=["index"])["index"].tolist() == before["index"].tolist()
    r = CliRunner().invoke(factory_app, ["info", "--check", str(p)])
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {p}: dataset 'u' is corrupt")
    with pytest.raises(ValueError, match="dataset 'u' is corrupt"):
        ds.check_file(p)


def test_info_check_in_progress_file(tmp_path):
    p = tmp_path / "a.h5"
    w = ds.TrajectoryWriter(p, attrs=ds.make_attrs(_sat(), {"N": 40}, K, 0), K=K, n=6, m=3)
    w.add_request(np.zeros((4, 6)), np.zeros(4), {"seed": 0, "round": 0})
    w.add_rows({"index": [1, 0], "status": [0, 0]})
    w.flush()
    c = ds.check_file(p)
    assert c.rows == 2 and c.shards == 1
    assert "in progress" in ds.format_summary(ds.summarize(p))
    shard = os.path.join(str(p) + ".parts", os.listdir(str(p) + ".parts")[0])
    w.abort()
    os.unlink(shard)
    r = CliRunner().invoke(factory_app, ["info", "--check", str(p)])
    assert r.exit_code == 2 and "shard" in r.output and "missing" in r.output
    with pytest.raises(ValueError, match="shard .* is missing"):  # never fill values read as data
        ds.read_dataset(p)


def test_merge_cli_refuses_a_device(tmp_path):
    p = tmp_path / "a.h5"
    _write(p, [0])
    r = CliRunner().invoke(factory_app, ["merge", str(p), "--out", "/dev/null", "--overwrite"])
    assert r.exit_code == 2 and r.output.startswith("error: merge output /dev/null exists and is not a regular")
    assert not os.path.isfile("/dev/null")


def test_generate_resumes_a_format_1_file_made_before_verify_open_loop(tmp_path):
    from factory import SolverOptions
    from factory.run.generate import generate

    """A format-1 file's ``solver`` lacks the report-only ``verify_open_loop``: it compares as
    the default (off), so ``generate`` extends the file instead of refusing other settings."""
    out = tmp_path / "old.h5"
    sat = ["-p", "sat", "--points", K, "--out", out, "-q"]
    runner = CliRunner()
    r = runner.invoke(factory_app, [str(a) for a in ["generate", *sat, "--n", 2]])
    assert r.exit_code == 0, r.output
    with h5py.File(out, "a") as f:  # as format 1 wrote it
        solver = json.loads(f.attrs["solver"])
        assert solver.pop("verify_open_loop") is False
        f.attrs["solver"] = ds.canonical_json(solver)
        f.attrs["format_version"] = 1
    r = runner.invoke(factory_app, [str(a) for a in ["generate", *sat, "--n", 3]])
    assert r.exit_code == 0, r.output
    d = ds.read_dataset(out)
    assert d["index"].tolist() == [0, 1, 2] and (d["status"] == 0).all()
    assert d["attrs"]["format_version"] == ds.FORMAT_VERSION
    # the key missing counts as off, not as anything: asking for the open-loop figure is refused
    with pytest.raises(ValueError, match="verify_open_loop: False vs True"):
        generate("sat", out=out, n=3, points=K, options=SolverOptions(verify_open_loop=True), quiet=True)


def test_file_describes_its_problem_without_the_package(tmp_path):
    """Names, units, the box, u_d, bounds, T, the class and a hash of its source are plain root
    attributes (JSON where a list), and ``info`` prints them."""
    import json

    from typer.testing import CliRunner

    from cli import factory_app

    out = tmp_path / "cp.h5"
    r = CliRunner().invoke(factory_app, ["generate", "-p", "examples.cartpole:CartPole", "--n", "2",
                                         "--points", "11", "--out", str(out), "-q"])
    assert r.exit_code == 0, r.output
    with h5py.File(out, "r") as f:
        a = f.attrs
        assert json.loads(a["state_names"]) == ["p", "v", "theta", "omega"]
        assert json.loads(a["state_units"]) == ["m", "m/s", "rad", "rad/s"]
        assert json.loads(a["x0_lb"]) == [-1.0, -1.0, -0.6, -1.0] and json.loads(a["u_d"]) == [0.0]
        assert json.loads(a["u_lb"]) == [-15.0] and json.loads(a["u_ub"]) == [15.0] and float(a["T"]) == 5.0
        assert a["problem_class"] == "examples.cartpole:CartPole" and len(a["problem_source_sha256"]) == 64
    r = CliRunner().invoke(factory_app, ["info", str(out)])
    assert "theta [-0.6, 0.6] rad" in r.output and "examples.cartpole:CartPole" in r.output
