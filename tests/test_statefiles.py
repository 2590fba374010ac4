"""factory.storage.statefiles: the one reader of initial-state and per-state value files."""
import shutil

import h5py
import numpy as np
import pytest

from factory.storage import dataset as ds
from factory.problems import get_problem
from factory.storage.statefiles import read_states, read_values


def _trajectory_file(path, x0s, order, finish):
    """A satellite (n=6) ocfactory file of the states ``x0s`` (R, 6) whose rows were committed in ``order``,
    each row's J = its index + 0.5; ``finish=False`` leaves it in progress (rows in commit order)."""
    R = len(x0s)
    prob = get_problem("sat")
    w = ds.TrajectoryWriter(path, attrs=ds.make_attrs(prob, {"N": 4}, 3, 0), K=3, n=6, m=3)
    w.add_request(x0s, np.zeros(R), {"seed": 0, "round": 0})
    for i in order:
        w.add_rows({"index": [i], "x0": x0s[i:i + 1], "J": [i + 0.5], "status": [0]})
        w.flush()
    w.close(finish=finish)


def test_formats_give_the_same_states(tmp_path):
    x = np.arange(18.0).reshape(3, 6) / 7
    np.save(tmp_path / "x.npy", x)
    np.savetxt(tmp_path / "x.csv", x, delimiter=",")
    np.savetxt(tmp_path / "h.csv", x, delimiter=",", header="a,b,c,d,e,f", comments="")
    _trajectory_file(tmp_path / "x.h5", x, order=[0, 1, 2], finish=True)
    for name in ("x.npy", "x.csv", "h.csv", "x.h5"):
        np.testing.assert_array_equal(read_states(tmp_path / name, n=6), x)
    np.savetxt(tmp_path / "one.csv", x[:1], delimiter=",")
    assert read_states(tmp_path / "one.csv", n=6).shape == (1, 6)


def test_values_as_column_row_or_flat(tmp_path):
    J = np.array([1.5, 2.0, 3.0])
    np.savetxt(tmp_path / "col.csv", J, delimiter=",")
    np.savetxt(tmp_path / "row.csv", J[None], delimiter=",")
    np.save(tmp_path / "J.npy", J)
    for name in ("col.csv", "row.csv", "J.npy"):
        np.testing.assert_array_equal(read_values(tmp_path / name), J)


@pytest.mark.parametrize("content,kw,match", [
    (None, {}, "no such file"), ("1,2\n3,x\n", {}, "cannot read"), ("1,2,3\n", {"n": 2}, "components"),
])
def test_bad_files_are_one_line_value_errors(tmp_path, content, kw, match):
    p = tmp_path / "s.csv"
    if content is not None:
        p.write_text(content)
    with pytest.raises(ValueError, match=match) as e:
        read_states(p, **kw)
    assert "\n" not in str(e.value)
    (tmp_path / "s.txt.gz").write_text("x")
    with pytest.raises(ValueError, match="extension"):
        read_states(tmp_path / "s.txt.gz")
    np.save(tmp_path / "m.npy", np.ones((2, 2)))
    with pytest.raises(ValueError, match="one number per state"):
        read_values(tmp_path / "m.npy")


def test_h5_goes_through_the_dataset_reader(tmp_path):
    x = np.arange(18.0).reshape(3, 6) / 7
    p = tmp_path / "run.h5"
    _trajectory_file(p, x, order=[2, 0, 1], finish=False)
    with h5py.File(p, "r") as f:  # in progress: rows on disk in commit order
        assert f["index"][()].tolist() == [2, 0, 1]
    np.testing.assert_array_equal(read_states(p, n=6), x)
    np.testing.assert_array_equal(read_values(p), [0.5, 1.5, 2.5])
    shutil.rmtree(tmp_path / "run.h5.parts")  # a moved run in progress: refused, not fill values
    with pytest.raises(ValueError, match="missing") as e:
        read_states(p, n=6)
    assert "\n" not in str(e.value)
    with h5py.File(tmp_path / "plain.h5", "w") as f:  # not an ocfactory file
        f["x0"] = x
    with pytest.raises(ValueError, match="not an ocfactory trajectory file"):
        read_states(tmp_path / "plain.h5", n=6)
