"""factory.statefiles: the one reader of initial-state and per-state value files."""
import h5py
import numpy as np
import pytest

from factory.statefiles import read_states, read_values


def test_formats_give_the_same_states(tmp_path):
    x = np.arange(6.0).reshape(3, 2) / 7
    np.save(tmp_path / "x.npy", x)
    np.savetxt(tmp_path / "x.csv", x, delimiter=",")
    np.savetxt(tmp_path / "h.csv", x, delimiter=",", header="a,b", comments="")
    with h5py.File(tmp_path / "x.h5", "w") as f:
        f["x0"] = x
    for name in ("x.npy", "x.csv", "h.csv", "x.h5"):
        np.testing.assert_array_equal(read_states(tmp_path / name, n=2), x)
    np.savetxt(tmp_path / "one.csv", x[:1], delimiter=",")
    assert read_states(tmp_path / "one.csv", n=2).shape == (1, 2)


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
