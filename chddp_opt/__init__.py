"""chddp_opt: trajectory optimisation for hybrid systems in clutter (CHDDP).

Layout (SPEC section 2): ``systems`` -> ``models``/``ddp`` -> ``problem``, ``environment``,
``regions``, ``seeds`` -> ``stage1`` -> ``stage2`` -> ``pipeline``; ``baselines`` (KDRRT, MIQP)
sit beside the pipeline; ``plotting``, ``cli`` and ``bench`` on top.
"""

from .systems import HybridSystem, available_systems, make_system, register_system

METHODS = ("chddp", "kdrrt", "kdrrt+chddp", "miqp")


def solve(problem, options=None, method: str = "chddp", *, seed: int | None = None,
          time_limit: float | None = None):
    """Solve a problem (a :class:`~chddp_opt.problem.Problem` or a path to a YAML file).

    method: one of :data:`METHODS` -- ``chddp`` (the pipeline), ``kdrrt`` (OMPL kinodynamic RRT),
    ``kdrrt+chddp`` (KDRRT's plan refined by CHDDP), ``miqp`` (mixed-integer transcription).
    options: the pipeline's :class:`~chddp_opt.pipeline.SolveOptions` (also used by the CHDDP
    part of ``kdrrt+chddp``); seed overrides ``options.seed``; time_limit: seconds (methods with a
    budget). Returns a :class:`~chddp_opt.result.Result`; see SPEC 2 and 6.
    """
    import dataclasses

    from .pipeline import SolveOptions
    from .problem import Problem, load_problem

    if method not in METHODS:
        raise ValueError(f"method: unknown {method!r} (choose from {', '.join(METHODS)})")
    if not isinstance(problem, Problem):
        problem = load_problem(problem)
    options = options or SolveOptions()
    if seed is not None:
        options = dataclasses.replace(options, seed=int(seed))
    if method == "chddp":
        from .pipeline import solve as run
    elif method == "kdrrt":
        from .baselines.kdrrt import solve as run
    elif method == "kdrrt+chddp":
        from .baselines.kdrrt import solve_then_chddp as run
    else:
        from .baselines.miqp import solve as run
    if method == "chddp":
        if time_limit is not None:
            options = dataclasses.replace(options, time_limit=float(time_limit))
        return run(problem, options)
    return run(problem, options, time_limit=time_limit)


__version__ = "0.1.0"
__all__ = ["HybridSystem", "available_systems", "make_system", "register_system", "solve", "METHODS"]
