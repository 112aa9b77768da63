"""chddp_opt: trajectory optimisation for hybrid systems in clutter (CHDDP).

Layout (SPEC section 2): ``systems`` -> ``models``/``ddp`` -> ``problem``, ``environment``,
``regions``, ``seeds`` -> ``stage1`` -> ``stage2`` -> ``pipeline``; ``baselines`` (KDRRT, MIQP)
sit beside the pipeline; ``plotting``, ``cli`` and ``bench`` on top.
"""

from .systems import HybridSystem, available_systems, make_system, register_system

METHODS = ("chddp", "kdrrt", "kdrrt+chddp", "miqp")


def solve(problem, options=None, method: str = "chddp"):
    """Solve a problem (a :class:`~chddp_opt.problem.Problem` or a path to a YAML file).

    method: one of :data:`METHODS`. Returns a :class:`~chddp_opt.result.Result`; see SPEC 2.
    """
    from .pipeline import SolveOptions
    from .pipeline import solve as _solve
    from .problem import Problem, load_problem

    if method not in METHODS:
        raise ValueError(f"method: unknown {method!r} (choose from {', '.join(METHODS)})")
    if not isinstance(problem, Problem):
        problem = load_problem(problem)
    if method != "chddp":
        raise NotImplementedError(f"method {method!r} is not available in this version")
    return _solve(problem, options or SolveOptions())


__version__ = "0.1.0"
__all__ = ["HybridSystem", "available_systems", "make_system", "register_system", "solve", "METHODS"]
