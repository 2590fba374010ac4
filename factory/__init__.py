"""ocfactory: open-loop optimal control solutions at scale (CasADi collocation + IPOPT -> HDF5).

The public API::

    from factory import Problem, get_problem, solve, generate, read_dataset
    sol = solve(get_problem("satellite"), x0)          # one verified open-loop optimum
    generate(problem, x0s, "data.h5", jobs=2)           # many, written to HDF5

Everything else lives in the subpackages (``problems``, ``common``, ``solver``, ``storage``,
``run``; docs/design.md) and is private to the package.  The names are bound on first use
(PEP 562), so that ``import factory.problems`` -- all a deployed policy needs -- loads neither
CasADi nor h5py.
"""
from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from factory.version import __version__

#: public name -> the module that defines it
_EXPORTS = {
    "Problem": "factory.problems", "get_problem": "factory.problems",
    "solve": "factory.solver.collocation", "Solution": "factory.solver.collocation",
    "Guess": "factory.solver.collocation",
    "SolverOptions": "factory.solver.options", "GenerateOptions": "factory.solver.options",
    "generate": "factory.run.generate",
    "read_dataset": "factory.storage.dataset", "read_problem": "factory.storage.dataset",
    "check_file": "factory.storage.dataset", "merge": "factory.storage.dataset",
}
__all__ = [*_EXPORTS, "__version__"]

if TYPE_CHECKING:  # for type checkers and IDEs; at run time the names load on first use
    from factory.problems import Problem, get_problem
    from factory.run.generate import generate
    from factory.solver.collocation import Guess, Solution, solve
    from factory.solver.options import GenerateOptions, SolverOptions
    from factory.storage.dataset import check_file, merge, read_dataset, read_problem


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'factory' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
