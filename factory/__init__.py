"""ocfactory: open-loop optimal control solutions at scale (CasADi collocation + IPOPT)."""
from .problems import Problem, get_problem
from .collocation import Solution, SolverOptions, solve

__version__ = "0.1.0"
__all__ = ["Problem", "get_problem", "solve", "Solution", "SolverOptions", "__version__"]
