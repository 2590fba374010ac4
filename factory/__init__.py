"""ocfactory: open-loop optimal control solutions at scale (CasADi collocation + IPOPT)."""
from factory.problems import Problem, get_problem
from factory.solver.options import GenerateOptions, SolverOptions
from factory.solver.collocation import Guess, Solution, solve

from factory.version import __version__
__all__ = ["Problem", "get_problem", "solve", "Solution", "Guess", "SolverOptions", "GenerateOptions",
           "__version__"]
