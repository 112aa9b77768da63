"""Scoring a trajectory the same way for every method (CHDDP, KDRRT, MIQP): SPEC 4 and 5.

A method hands over controls and modes; :func:`score` re-simulates them with the system's own
dynamics from the problem's start, evaluates the original objective (:mod:`chddp_opt.objective`),
the goal error and the exact collision check. Nothing a method says about its own trajectory is
taken on trust.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .environment import CollisionReport, Environment, check_trajectory
from .objective import ObjectiveWeights, evaluate
from .systems import HybridSystem

__all__ = ["Score", "score", "goal_error", "reaches_goal", "mode_switches", "shortest_segment", "switch_matrix", "switching"]


def goal_error(system: HybridSystem, x: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """|x - goal| (n,) with angle entries wrapped to [0, pi]."""
    e = np.abs(np.asarray(x, float) - goal)
    for i in system.angle_indices:
        e[i] = abs((x[i] - goal[i] + np.pi) % (2 * np.pi) - np.pi)
    return e


def reaches_goal(system: HybridSystem, x: np.ndarray, goal: np.ndarray, tol: np.ndarray) -> bool:
    """Every entry of :func:`goal_error` within the tolerance (1e-9 to spare)."""
    return bool(np.all(goal_error(system, x, np.asarray(goal, float)) <= np.asarray(tol, float) + 1e-9))


def mode_switches(modes: np.ndarray) -> int:
    """Number of knots t with modes[t] != modes[t-1]."""
    return int(np.count_nonzero(np.diff(np.asarray(modes, int))))


def switch_matrix(system: HybridSystem, override: float | None = None) -> np.ndarray:
    """(N_a, N_a) cost of switching from mode a to mode b: the problem's one number
    (``mode_switch_cost``) where given, else the system's default (:attr:`HybridSystem.switch_costs`)."""
    if override is None:
        return system.switch_costs
    C = np.full((system.n_modes, system.n_modes), float(override))
    np.fill_diagonal(C, 0.0)
    return C


def switching(C: np.ndarray | float, modes: np.ndarray) -> float:
    """Switching cost of a mode sequence (T,): sum of C[modes[t-1], modes[t]] (C a matrix, or one
    number per switch)."""
    modes = np.asarray(modes, int)
    if np.ndim(C) == 0:
        return float(C) * mode_switches(modes)
    return float(np.sum(np.asarray(C)[modes[:-1], modes[1:]])) if len(modes) > 1 else 0.0


def shortest_segment(modes: np.ndarray) -> int:
    """Length (knots) of the shortest run of one constant mode; 0 for an empty sequence."""
    modes = np.asarray(modes, int)
    if len(modes) == 0:
        return 0
    edges = np.flatnonzero(np.r_[True, np.diff(modes) != 0, True])
    return int(np.min(np.diff(edges)))


@dataclass(frozen=True)
class Score:
    """The independent verdict on controls us (T, m) under modes (T,).

    xs: (T+1, n) re-simulated states; cost: original objective; cost_terms: its named terms
    plus ``switching`` (switch cost x mode switches: reported, not part of ``cost``, so that
    costs compare with today's and across methods); goal_error (n,); reached_goal: every entry
    within tolerance; collision: exact check.
    """

    xs: np.ndarray
    cost: float
    cost_terms: dict
    goal_error: np.ndarray
    reached_goal: bool
    collision: CollisionReport

    @property
    def success(self) -> bool:
        return self.reached_goal and self.collision.collision_free


def score(system: HybridSystem, env: Environment, x0: np.ndarray, goal: np.ndarray, tol: np.ndarray,
          us: np.ndarray, modes: np.ndarray, weights: ObjectiveWeights = ObjectiveWeights(),
          switch_cost: float | np.ndarray = 0.0) -> Score:
    """Re-simulate, evaluate the objective, the goal error and the exact collision check;
    switch_cost: cost per mode switch, one number or an (N_a, N_a) matrix (:func:`switch_matrix`);
    its term is reported beside the cost, not in it."""
    us = np.asarray(us, float).reshape(-1, system.m)
    modes = np.asarray(modes, int)
    xs = system.rollout(x0, us, modes)
    cost, terms = evaluate(system, x0, goal, tol, us, modes, weights)
    terms = dict(terms, switching=switching(switch_cost, modes))
    err = goal_error(system, xs[-1], goal)
    report = check_trajectory(env, system.footprint, system.config(xs))
    return Score(xs=xs, cost=cost, cost_terms=terms, goal_error=err,
                 reached_goal=reaches_goal(system, xs[-1], goal, tol), collision=report)
