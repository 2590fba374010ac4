"""A user's own problem, as a new user writes it: a class with class attributes and the three
methods (no constructor), or three functions through ``Problem.from_functions``.  It goes through
every command; every missing or inconsistent piece is one line naming it (exit 2, no file)."""
from __future__ import annotations

import itertools
import os
import re
import sys
import textwrap

import numpy as np
import pytest
from typer.testing import CliRunner

from cli import factory_app, learn_app
from factory.problems import Problem, from_description, get_problem

runner = CliRunner()
_SERIAL = itertools.count()

HEADER = """\
import numpy as np
from factory.problems import Problem
"""

# the shortest definition Python allows: class attributes and the three methods
SIMPLE = """\
class Simple(Problem):
    name, n, m, T = "simple", 2, 1, 2.0
    x0_lb, x0_ub = -np.ones(2), np.ones(2)
    def _f(self, x, u, ops): return [x[1], u[0]]
    def _L(self, x, u, ops): return x[0] * x[0] + x[1] * x[1] + u[0] * u[0]
    def _M(self, x, ops): return x[0] * x[0] + x[1] * x[1]

class SimpleUd(Simple):
    name = "simple_ud"
    u_d = np.zeros(1)
"""

FUNCTIONS = """\
def f(x, u, ops): return [x[1], u[0]]
def L(x, u): return x[0] * x[0] + x[1] * x[1] + u[0] * u[0]
def M(x): return x[0] * x[0] + x[1] * x[1]

simple_fn = Problem.from_functions(f, L, M, n=2, m=1, T=2.0, x0_box=(-np.ones(2), np.ones(2)), name="simple_fn")

def make_simple():
    return Problem.from_functions(f, L, M, n=2, m=1, T=2.0, x0_box=([-1, -1], [1, 1]), u_d=[0.0], name="made")
"""


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    """write(source) -> the name of a new importable module holding ``source`` (on sys.path and
    on PYTHONPATH, for the workers)."""
    from factory.run.generate import shutdown_workers

    shutdown_workers()  # workers of earlier tests know another PYTHONPATH
    folder = tmp_path / "user_code"
    folder.mkdir()
    monkeypatch.syspath_prepend(str(folder))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(folder), os.environ.get("PYTHONPATH", "")]))
    made = []

    def write(source: str) -> str:
        name = f"user_problem_{os.getpid()}_{next(_SERIAL)}"
        (folder / f"{name}.py").write_text(HEADER + textwrap.dedent(source))
        made.append(name)
        return name

    yield write
    for name in made:
        sys.modules.pop(name, None)


def _ok(app, *args):
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exit_code == 0, r.output
    return r.output


@pytest.mark.parametrize("attr", ["Simple", "SimpleUd", "simple_fn"])
def test_a_user_problem_goes_through_every_command(user_module, tmp_path, attr):
    """solve, generate --jobs 2 (workers rebuild the problem), pretrain and finetune (from the
    file and the checkpoint), evaluate (and export, once); sizes kept small, every other option
    at its default."""
    mod = user_module(SIMPLE + FUNCTIONS)
    ref = f"{mod}:{attr}"
    out = _ok(factory_app, "solve", "-p", ref, "--x0", "0.5,0")
    assert "status ok" in out
    assert ("u_d is not set; using u_d = 0" in out) == (attr != "SimpleUd")
    data, pre, ft = tmp_path / "d.h5", tmp_path / "pre.pt", tmp_path / "ft.pt"
    _ok(factory_app, "generate", "-p", ref, "--n", 4, "--jobs", 2, "--out", data)
    _ok(learn_app, "pretrain", "--data", data, "--out", pre, "--epochs", 20)
    _ok(learn_app, "finetune", "--policy", pre, "--out", ft, "--iters", 2, "--batch", 32, "--n-val", 8)
    out = _ok(learn_app, "evaluate", "--policy", ft, "--data", data, "--out", tmp_path / "report")
    assert "report written" in out
    if attr == "Simple":
        _ok(learn_app, "export", "--policy", ft)
        assert (tmp_path / "ft.onnx").is_file()
    from factory.storage.dataset import read_problem

    got, want = read_problem(str(data)), get_problem(ref)
    assert got.key() == want.key() and np.array_equal(got.u_d, want.u_d)


def test_dask_workers_rebuild_a_user_problem(user_module, tmp_path):
    distributed = pytest.importorskip("distributed")
    mod = user_module(SIMPLE + FUNCTIONS)
    with distributed.LocalCluster(n_workers=1, processes=True, host="127.0.0.1", threads_per_worker=1,
                                  dashboard_address=None) as cluster:
        for attr in ("Simple", "make_simple"):
            out = tmp_path / f"{attr}.h5"
            _ok(factory_app, "generate", "-p", f"{mod}:{attr}", "--n", 3, "--jobs", 2, "--backend", "dask",
                "--scheduler", cluster.scheduler_address, "--out", out)
            info = _ok(factory_app, "info", out)
            assert f"{mod}:{attr}" in info and "ok         3 (100.00%)" in info


def test_problems_are_rebuilt_from_their_descriptions(user_module):
    mod = user_module(SIMPLE + FUNCTIONS)
    for attr, expect in [("Simple", f"{mod}:Simple"), ("simple_fn", f"{mod}:simple_fn"),
                         ("make_simple", f"{mod}:make_simple")]:
        p = get_problem(f"{mod}:{attr}", T=3.0)
        assert p.describe() == {"problem": expect, "params": {"T": 3.0}} and p.T == 3.0
        q = from_description(p.describe())
        assert q.key() == p.key() and q.T == 3.0 and np.array_equal(q.u_d, np.zeros(1))
    # the module's own instance is left as it was
    assert get_problem(f"{mod}:simple_fn").T == 2.0
    # an old description of a class without a constructor ({"T": ...}) loads too
    assert from_description({"problem": f"{mod}:Simple", "params": {"T": 5.0}}).T == 5.0
    with pytest.raises(ValueError, match="has no parameter 'k'"):
        get_problem(f"{mod}:Simple", k=1.0)


def test_from_functions_finds_its_module_level_name_and_refuses_a_placeholder_elsewhere(user_module, tmp_path):
    mod = user_module(FUNCTIONS)
    module = __import__(mod)
    assert module.simple_fn.describe()["problem"] == f"{mod}:simple_fn"  # found without --problem
    local = Problem.from_functions(module.f, module.L, module.M, n=2, m=1, T=1.0, x0_box=([-1, -1], [1, 1]))
    desc = local.describe()
    assert desc["problem"].startswith("<from_functions")
    assert from_description(desc) is local  # this process still knows it
    from factory.run.generate import generate

    out = tmp_path / "x.h5"
    with pytest.raises(ValueError, match="no module-level name holds it, so the workers cannot rebuild it"):
        generate(local, n=2, out=str(out), jobs=2, quiet=True)
    assert not out.exists() and not list(tmp_path.glob("x.h5*"))
    del local
    import gc

    gc.collect()
    with pytest.raises(ValueError, match="no module-level name holds it"):
        from_description(desc)


def test_old_descriptions_and_keys_of_the_built_in_problems_are_unchanged():
    sat = from_description({"problem": "satellite", "params": {"T": 20.0}})
    assert sat.key() == ('{"params":{"T":20.0,"u_max":null,"weights":[0.5,5.0,0.25,0.5,0.5]},'
                         '"problem":"satellite"}')
    quad = from_description({"problem": "quad", "params": {"domain": "small", "T": 8.0}})
    assert quad.domain == "small" and quad.T == 8.0
    lq = from_description({"problem": "lq", "params": {"T": 3.0}})
    assert lq.params()["A"] == [[0.0, 1.0], [-1.0, -0.2]]


# ------------------------------------------------------------------------------------------ defaults
def test_u_d_is_solved_from_the_dynamics_and_noted_once(user_module, capsys):
    mod = user_module("""\
    class Hover(Problem):
        n, m, T = 2, 2, 1.0
        x0_lb, x0_ub = -np.ones(2), np.ones(2)
        def _f(self, x, u, ops): return [x[1], u[0] + 0.5 * u[1] - 9.81]
        def _L(self, x, u, ops): return x[0] * x[0] + (u[0] - 9.81) * (u[0] - 9.81) + u[1] * u[1]
        def _M(self, x, ops): return x[0] * x[0]
    """)
    p = get_problem(f"{mod}:Hover")
    assert p.name == "hover"  # the class name, when the class sets none
    np.testing.assert_allclose(p.f(p.x_target[None], p.u_d[None]), 0.0, atol=1e-12)
    get_problem(f"{mod}:Hover")
    err = capsys.readouterr().err
    assert err.count("note: problem hover (Hover): u_d is not set; using u_d = [") == 1, err
    assert "solves f(x_target, u) = 0" in err and p.definition_notes


def test_a_class_with_constructor_parameters_is_rebuilt_from_them(user_module):
    mod = user_module("""\
    class Spring(Problem):
        n, m, T = 2, 1, 1.0
        def __init__(self, k=1.0, T=1.0):
            self.k, self.T = k, T
            self.x0_lb, self.x0_ub = -np.ones(2), np.ones(2)
        def _f(self, x, u, ops): return [x[1], -self.k * x[0] + u[0]]
        def _L(self, x, u, ops): return x[0] * x[0] + u[0] * u[0]
        def _M(self, x, ops): return x[0] * x[0]

    class Hidden(Spring):  # stores k under another name: params() cannot find it
        def __init__(self, k=1.0):
            super().__init__()
            del self.k
            self.stiffness = k
        def _f(self, x, u, ops): return [x[1], -self.stiffness * x[0] + u[0]]

    class Changed(Spring):  # keeps k but not what the dynamics use
        def __init__(self, k=1.0):
            super().__init__(k=k)
            self.k = 2 * k
    """)
    p = get_problem(f"{mod}:Spring", k=3.0, T=2.0)
    assert p.params() == {"k": 3.0, "T": 2.0}
    assert from_description(p.describe()).k == 3.0
    with pytest.raises(ValueError, match=r"constructor parameter 'k' of Hidden is not stored as self\.k"):
        get_problem(f"{mod}:Hidden", k=3.0)
    with pytest.raises(ValueError, match="rebuilt from its class and params.* another f"):
        get_problem(f"{mod}:Changed", k=3.0)


# ------------------------------------------------------------------------------------------ refusals
MEMBERS = {
    "name": 'name = "broken"', "n": "n = 2", "m": "m = 1", "T": "T = 2.0", "x0_lb": "x0_lb = -np.ones(2)",
    "x0_ub": "x0_ub = np.ones(2)", "_f": "def _f(self, x, u, ops): return [x[1], u[0]]",
    "_L": "def _L(self, x, u, ops): return x[0] * x[0] + u[0] * u[0]",
    "_M": "def _M(self, x, ops): return x[0] * x[0] + x[1] * x[1]",
}
# class -> (member left out, lines added, what the one error line says)
BROKEN = {
    "NoN": ("n", [], "n is not set: the state dimension"),
    "NoM": ("m", [], "m is not set: the control dimension"),
    "NoT": ("T", [], "T is not set: the final time"),
    "NoLb": ("x0_lb", [], "x0_lb is not set: the lower corner of the box of initial states"),
    "NoUb": ("x0_ub", [], "x0_ub is not set: the upper corner"),
    "NoF": ("_f", [], r"_f is not defined: def _f\(self, x, u, ops\)"),
    "NoL": ("_L", [], r"_L is not defined: def _L\(self, x, u, ops\)"),
    "NoM_": ("_M", [], r"_M is not defined: def _M\(self, x, ops\)"),
    "PublicF": ("_f", ["def f(self, x, u, ops): return [x[1], u[0]]"], "the class defines f: rename it _f"),
    "LongLb": (None, ["x0_lb = -np.ones(3)"], r"x0_lb has 3 components, expected 2 \(n = 2\)"),
    "LongUd": (None, ["u_d = np.zeros(2)"], r"u_d has 2 components, expected 1 \(m = 1\)"),
    "Names": (None, ["state_names = ('p', 'v', 'a')"], "state_names has 3 entries, n = 2"),
    "Unheld": ("_f", ["def _f(self, x, u, ops): return [x[1] + 1.0, u[0]]"],
               r"u_d is not set: .*no control holds x_target = 0 .*\|f\(x_target, u\)\| = 1"),
}


def _broken_source() -> str:
    out = []
    for cls, (left_out, added, _) in BROKEN.items():
        lines = [v for k, v in MEMBERS.items() if k != left_out] + added
        out.append(f"class {cls}(Problem):\n" + "".join(f"    {ln}\n" for ln in lines))
    return "\n".join(out)


@pytest.mark.parametrize("cls", sorted(BROKEN))
def test_a_missing_or_inconsistent_member_is_one_line_naming_it(user_module, tmp_path, cls):
    mod = user_module(_broken_source())
    out = tmp_path / "x.h5"
    r = runner.invoke(factory_app, ["generate", "-p", f"{mod}:{cls}", "--n", "2", "--out", str(out)])
    assert r.exit_code == 2, r.output
    errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in r.output, r.output
    assert re.search(BROKEN[cls][2], errors[0]), errors[0]
    assert not out.exists()


def test_from_functions_checks_the_same(user_module):
    def f(x, u, ops):
        return [x[1], u[0]]

    def L(x, u, ops):
        return x[0] * x[0] + u[0] * u[0]

    def M(x, ops):
        return x[0] * x[0]

    box = ([-1, -1], [1, 1])
    with pytest.raises(ValueError, match="x0_lb has 3 components, expected 2"):
        Problem.from_functions(f, L, M, n=2, m=1, T=1.0, x0_box=([-1, -1, -1], [1, 1]))
    with pytest.raises(ValueError, match="T is not set"):
        Problem.from_functions(f, L, M, n=2, m=1, T=None, x0_box=box)
    with pytest.raises(ValueError, match="L must be a function"):
        Problem.from_functions(f, 3.0, M, n=2, m=1, T=1.0, x0_box=box)
    with pytest.raises(ValueError, match="x0_box must be a pair"):
        Problem.from_functions(f, L, M, n=2, m=1, T=1.0, x0_box=[1, 2, 3])
    with pytest.raises(ValueError, match="f returns 1 components per state, expected n = 2"):
        Problem.from_functions(lambda x, u: [x[1]], L, M, n=2, m=1, T=1.0, x0_box=box)
    p = Problem.from_functions(f, L, M, n=2, m=1, T=1.0, x0_box=box, u_bounds=([-2.0], [2.0]),
                               defaults={"solver": {"h": 0.1}}, state_names=("p", "v"))
    assert p.defaults("solver") == {"h": 0.1} and p.defaults("sl") == {} and list(p.u_ub) == [2.0]
    for v, size in ((p.x0_lb, 2), (p.x0_ub, 2), (p.u_d, 1), (p.u_lb, 1)):  # lists given, float arrays kept
        assert isinstance(v, np.ndarray) and v.dtype == np.float64 and v.shape == (size,)
    with pytest.raises(ValueError, match="has no domain option"):
        get_problem(p, domain="small")
    with pytest.raises(ValueError, match="only T can be given"):
        get_problem(p, weights=[1.0])
