"""The structure the design page promises (docs/design.md), checked on the source itself.

Read with :mod:`ast`, nothing imported: the layers import in one direction, there are no import
cycles, no private name crosses a module boundary, no project import hides inside a function
(except the CLI's lazy imports, which keep ``--help`` fast, and imports marked ``# lazy: why``
that keep a heavy dependency such as CasADi out of a light path, e.g. deploying a policy), no
function is over 60 lines, and every module says what it holds.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("factory", "learner")
MAX_LINES = 60
# which top-level part may import which (a layer never imports one to its right)
LAYERS = ["factory.version", "factory.problems", "factory.common", "factory.solver", "factory.storage", "factory.run",
          "factory", "learner.model", "learner.simulation", "learner.training", "learner.evaluation",
          "learner.workflows", "learner.rl", "learner", "cli"]
# parts of the same level that must not import each other
INDEPENDENT = {("factory.common", "factory.problems")}


def _modules() -> dict[str, Path]:
    files = [p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))] + [ROOT / "cli.py"]
    out = {}
    for p in files:
        parts = list(p.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


MODULES = _modules()
TREES = {m: ast.parse(p.read_text(), str(p)) for m, p in MODULES.items()}


def _resolve(name: str) -> str | None:
    """The project module that ``import name`` (or ``from name import ...``) executes last."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(mod: str):
    """(target module, imported names, line, enclosing function or None) of every project import."""
    out = []

    def visit(node, func):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                visit(child, child.name)
                continue
            if isinstance(child, ast.ImportFrom) and child.module and child.level == 0:
                for a in child.names:
                    full = f"{child.module}.{a.name}"
                    target = full if full in MODULES else _resolve(child.module)
                    if target:
                        out.append((target, a.name, child.lineno, func))
            elif isinstance(child, ast.Import):
                for a in child.names:
                    if (target := _resolve(a.name)):
                        out.append((target, None, child.lineno, func))
            visit(child, func)

    visit(TREES[mod], None)
    return [o for o in out if o[0] != mod]


def _layer(mod: str) -> int:
    best = max((k for k in LAYERS if mod == k or mod.startswith(k + ".")), key=len)
    return LAYERS.index(best)


def test_every_module_has_a_docstring():
    assert [m for m, t in TREES.items() if not ast.get_docstring(t)] == []


def test_no_import_cycles():
    graph = {m: {t for t, *_ in _imports(m)} for m in MODULES}
    state: dict[str, int] = {}
    cycles = []

    def walk(v, path):
        state[v] = 1
        for w in sorted(graph[v]):
            if state.get(w) == 1:
                cycles.append(path[path.index(w):] + [w])
            elif w not in state:
                walk(w, path + [w])
        state[v] = 2

    for v in sorted(graph):
        if v not in state:
            walk(v, [v])
    assert cycles == []


def test_layers_import_in_one_direction():
    wrong = []
    for m in MODULES:
        for target, _, line, _ in _imports(m):
            a, b = _layer(m), _layer(target)
            same_package = target == m.rpartition(".")[0] or m == target.rpartition(".")[0]
            if b > a and not same_package:
                wrong.append(f"{m}:{line} imports {target}")
            pair = (LAYERS[a], LAYERS[b])
            if pair in INDEPENDENT or pair[::-1] in INDEPENDENT:
                wrong.append(f"{m}:{line} imports {target}")
    assert wrong == []


def test_no_private_name_crosses_a_module():
    private = [f"{m}:{line} {name} from {target}" for m in MODULES for target, name, line, _ in _imports(m)
               if name and name.startswith("_") and not name.startswith("__")]
    assert private == []


def _marked_lazy(mod: str, line: int) -> bool:
    return "# lazy: " in MODULES[mod].read_text().splitlines()[line - 1]


def test_no_project_import_inside_a_function():
    """The CLI imports lazily (``--help`` stays fast); the packages import at module top, except
    where a ``# lazy: why`` comment names the heavy dependency kept out of a light path."""
    hidden = [f"{m}:{line} ({func}) {target}" for m in MODULES if m != "cli"
              for target, _, line, func in _imports(m) if func is not None and not _marked_lazy(m, line)]
    assert hidden == []


@pytest.mark.parametrize("mod", sorted(MODULES))
def test_no_function_over_60_lines(mod):
    long = [f"{n.name} ({n.end_lineno - n.lineno + 1} lines, line {n.lineno})" for n in ast.walk(TREES[mod])
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > MAX_LINES]
    assert long == []
