"""chddp_opt: trajectory optimisation for hybrid systems in clutter (CHDDP)."""

from .systems import HybridSystem, available_systems, make_system, register_system


def solve(problem, options=None, method: str = "chddp"):
    """Solve a problem (a :class:`~chddp_opt.problem.Problem` or a path to a YAML file).

    Returns a :class:`~chddp_opt.chddp.Result`; see SPEC section 2 for the pipeline.
    """
    from .chddp import SolveOptions
    from .chddp import solve as _solve
    from .problem import Problem, load_problem

    if not isinstance(problem, Problem):
        problem = load_problem(problem)
    return _solve(problem, options or SolveOptions(), method=method)


__version__ = "0.1.0"
__all__ = ["HybridSystem", "available_systems", "make_system", "register_system", "solve"]
