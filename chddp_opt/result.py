"""Result records shared by every method: per-stage status records and the solve result (SPEC 7).

A :class:`Result` is a frozen record; ``Result.to_json()`` is the ``result.json`` document.
Statuses are enums; every stage of a method reports a :class:`StageRecord` (status, reason,
iterations, seconds and stage-specific details), so an iteration limit or a failed restoration
is visible in the result instead of hidden.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .ddp import Status as DDPStatus
from .evaluation import mode_switches, shortest_segment
from .files import jsonable, number

__all__ = ["SolveStatus", "StageStatus", "StageRecord", "Result", "scored_result"]


class SolveStatus(enum.Enum):
    """Outcome of a whole solve."""

    SOLVED = "solved"  # goal within tolerance and collision free by the exact check
    NO_PATH = "no_path"  # no collision-free geometric path between start and goal
    COLLISION = "collision"  # the best trajectory found collides
    GOAL_NOT_REACHED = "goal_not_reached"  # collision free, goal outside the tolerance
    NOT_FOUND = "not_found"  # a sampling method found no trajectory in its budget
    TIME_LIMIT = "time_limit"  # the time limit came before any valid trajectory

    @property
    def ok(self) -> bool:
        return self is SolveStatus.SOLVED


class StageStatus(enum.Enum):
    """How one stage of a method ended."""

    CONVERGED = "converged"
    MAX_ITERATIONS = "max_iterations"
    NO_PROGRESS = "no_progress"
    REGULARISATION_LIMIT = "regularisation_limit"
    NOT_ONE_HOT = "not_one_hot"  # stage 1: relaxed modes still mixed when the schedule ended
    RESTORATION_FAILED = "restoration_failed"  # stage 2: start could not be made collision free
    PRUNED = "pruned"  # stage 2: ended early, far costlier than another plan at the same point
    SKIPPED = "skipped"  # the stage did not run
    SOLVED = "solved"  # a planner (KDRRT) or MIQP solver finished with a solution
    TIME_LIMIT = "time_limit"
    FAILED = "failed"

    @classmethod
    def from_ddp(cls, status: DDPStatus) -> "StageStatus":
        return cls(status.value)


@dataclass(frozen=True)
class StageRecord:
    """What one stage did. details: stage-specific numbers (JSON-serialisable)."""

    status: StageStatus
    iterations: int = 0
    seconds: float = 0.0
    reason: str = ""
    details: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        out = dict(status=self.status.value, iterations=int(self.iterations),
                   seconds=round(float(self.seconds), 6), reason=self.reason)
        out.update({k: jsonable(v) for k, v in self.details.items()})
        return out


@dataclass(frozen=True)
class Result:
    """Outcome of a solve by any method; ``to_json()`` gives ``result.json`` (SPEC 7).

    xs (T+1, n), us (T, m), modes (T,); K (T, m, n) feedback gains about (xs, us) (zero on
    clamped controls), or None when the method has no policy: ``u_t = us_t + K_t (x - xs_t)``.
    stages: one :class:`StageRecord` per stage of the method, in order.
    """

    problem: str
    method: str
    seed: int
    status: SolveStatus
    cost: float
    cost_terms: dict
    reached_goal: bool
    goal_error: np.ndarray
    collision_free: bool
    min_clearance: float
    horizon: int
    dt: float
    timings: dict
    xs: np.ndarray
    us: np.ndarray
    modes: np.ndarray
    stages: dict = field(default_factory=dict)
    K: np.ndarray | None = None
    reason: str = ""
    candidates: tuple = field(repr=False, default=())
    regions: Any = field(repr=False, default=None)
    seed_paths: tuple = field(repr=False, default=())
    extra: dict = field(default_factory=dict)

    @property
    def success(self) -> bool:
        return self.status.ok

    @property
    def mode_switches(self) -> int:
        return mode_switches(self.modes)

    @property
    def shortest_segment(self) -> int:
        return shortest_segment(self.modes)

    @property
    def iterations(self) -> dict:
        return {name: rec.iterations for name, rec in self.stages.items()}

    def to_json(self) -> dict:
        out = dict(problem=self.problem, method=self.method, seed=self.seed, status=self.status.value,
                   success=self.success, cost=number(self.cost),
                   cost_terms={k: number(v) for k, v in self.cost_terms.items()},
                   reached_goal=self.reached_goal, goal_error=[number(v) for v in self.goal_error],
                   collision_free=self.collision_free, min_clearance=number(self.min_clearance),
                   mode_switches=self.mode_switches, shortest_segment=self.shortest_segment,
                   horizon=self.horizon, dt=self.dt,
                   stages={k: r.to_json() for k, r in self.stages.items()},
                   timings={k: round(v, 6) for k, v in self.timings.items()}, iterations=self.iterations,
                   trajectory=dict(x=np.round(self.xs, 9).tolist(), u=np.round(self.us, 9).tolist(),
                                   mode=[int(a) for a in self.modes]),
                   reason=self.reason)
        if self.K is not None:
            out["policy"] = dict(K=np.round(self.K, 9).tolist(),
                                 law="u_t = clip(u_t_nominal + K_t (x - x_t_nominal), bounds of mode_t)")
        if self.regions is not None:
            out["regions"] = dict(count=len(self.regions), iris=self.regions.n_iris,
                                  coverage=round(self.regions.coverage, 4))
        if self.candidates:
            out["candidates"] = [c.to_json() for c in self.candidates]
        out.update({k: jsonable(v) for k, v in self.extra.items()})
        return out

    def __str__(self) -> str:
        terms = ", ".join(f"{k} {v:.4g}" for k, v in self.cost_terms.items())
        t = ", ".join(f"{k} {v:.2f}s" for k, v in self.timings.items())
        st = ", ".join(f"{k} {r.status.value} ({r.iterations} it)" for k, r in self.stages.items())
        lines = [f"{self.problem} [{self.method}]: {self.status.value}" + (f" ({self.reason})" if self.reason else ""),
                 f"  cost {self.cost:.6g} ({terms})",
                 f"  reached goal {self.reached_goal}, goal error {np.round(self.goal_error, 4).tolist()}",
                 f"  collision free {self.collision_free}, min clearance {self.min_clearance:.4f} m",
                 f"  T {self.horizon}, dt {self.dt}, mode switches {self.mode_switches} "
                 f"(shortest segment {self.shortest_segment} knots), {len(self.candidates)} candidate(s)",
                 f"  stages: {st}",
                 f"  timings: {t}"]
        return "\n".join(lines)


def scored_result(problem: str, method: str, seed: int, verdict, us: np.ndarray, modes: np.ndarray, dt: float,
                  status: SolveStatus, reason: str, **rest) -> Result:
    """A Result whose cost, goal error and collision verdict are ``verdict``'s: an
    :class:`~chddp_opt.evaluation.Score` (or a pipeline candidate, which carries the same fields),
    with its re-simulated states; the horizon is ``len(us)``. rest: the other Result fields."""
    return Result(problem=problem, method=method, seed=seed, status=status, cost=verdict.cost,
                  cost_terms=verdict.cost_terms, reached_goal=verdict.reached_goal, goal_error=verdict.goal_error,
                  collision_free=verdict.collision.collision_free, min_clearance=verdict.collision.min_clearance,
                  horizon=len(us), dt=dt, xs=verdict.xs, us=us, modes=modes, reason=reason, **rest)
