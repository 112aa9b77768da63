"""The original objective of a problem and the fixed-mode OCP built on it.

One objective serves every method (CHDDP, KDRRT, MIQP) so that their costs compare:

    J = sum_t w_u |(u_t - c) / s|^2  +  w_goal sum_i phi_1((x_T - x_goal)_i / tol_i)

``c`` is the least-effort control of the box (the point of [lo, hi] nearest 0) and ``s`` the
largest distance from ``c`` to a bound (``c = 0``, ``s = 1`` where a bound is infinite): for a
symmetric box [-a, a] that is |u / a|^2, for [0, v_max] |u / v_max|^2, and it moves continuously
with the bounds. ``tol`` is the goal tolerance, ``phi_1`` the pseudo-Huber function, and angle
errors are wrapped. Term names: ``control`` and ``goal``.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .costs import pseudo_huber, state_error
from .models import OCP, KnotModel, build_model, model_cache
from .systems import HybridSystem


@dataclass(frozen=True)
class ObjectiveWeights:
    """Weights of the original objective (see the module docstring)."""

    control: float = 1.0
    goal: float = 100.0


def control_scale(system: HybridSystem) -> tuple[np.ndarray, np.ndarray]:
    """Centre c and scale s (m,) of the control cost (see the module docstring).

    Bounds are the box shared by all modes; c = clip(0, lo, hi) and s = max(hi - c, c - lo), both
    continuous in the bounds; c = 0 and s = 1 on a dimension with an infinite (or empty) box
    (:attr:`HybridSystem.control_scale`, computed with the system).
    """
    centre, scale = system.control_scale
    return centre.copy(), scale.copy()


def control_cost(system: HybridSystem, u: ca.SX, weight: float) -> ca.SX:
    c, s = control_scale(system)
    return weight * ca.sumsqr((u - ca.DM(c)) / ca.DM(s))


def symbolic_control_cost(system: HybridSystem, u: ca.SX, weight: float) -> ca.SX:
    """:func:`control_cost` with the centre and scale of the bounded entries taken from the
    system's run-time parameters (``HybridSystem.symbolic_control_scale``): for the model
    builders, so that one compiled model serves every control box."""
    c_s, s_s = system.symbolic_control_scale()
    centre = [c_s[i] if system.bounded[i] else ca.SX(0.0) for i in range(system.m)]  # bounded: structure
    scale = [s_s[i] if system.bounded[i] else ca.SX(1.0) for i in range(system.m)]
    return weight * ca.sumsqr((u - ca.vertcat(*centre)) / ca.vertcat(*scale))


def goal_cost(system: HybridSystem, x: ca.SX, goal: ca.SX, tol: ca.SX, weight: float) -> ca.SX:
    e = state_error(x, goal, system.angle_indices) / tol
    return weight * ca.sum1(pseudo_huber(e, 1.0))


@model_cache
def fixed_mode_model(system: HybridSystem, weights: ObjectiveWeights = ObjectiveWeights()) -> KnotModel:
    """Knot model of the original objective with the mode given per knot as a one-hot parameter."""
    n, m, na = system.n, system.m, system.n_modes
    x, u, p = ca.SX.sym("x", n), ca.SX.sym("u", m), ca.SX.sym("p", na)
    rT = ca.SX.sym("rT", 2 * n)  # goal, tolerance
    f = system.symbolic_relaxed(x, u, p)
    return build_model(f"{system.name}_fixed", x, u, p, f,
                       {"control": symbolic_control_cost(system, u, weights.control)},
                       rT, {"goal": goal_cost(system, x, rT[:n], rT[n:], weights.goal)}, theta=system.theta)


def one_hot(modes: np.ndarray, n_modes: int) -> np.ndarray:
    """(T,) ints -> (T, n_modes) one-hot rows."""
    P = np.zeros((len(modes), n_modes))
    P[np.arange(len(modes)), np.asarray(modes, int)] = 1.0
    return P


def fixed_mode_ocp(system: HybridSystem, x0: np.ndarray, goal: np.ndarray, tol: np.ndarray,
                   modes: np.ndarray, weights: ObjectiveWeights = ObjectiveWeights()) -> OCP:
    """The original objective over controls u with the mode sequence ``modes`` (T,) fixed."""
    modes = np.asarray(modes, int)
    return OCP(fixed_mode_model(system, weights), np.asarray(x0, float), one_hot(modes, system.n_modes),
               np.concatenate([goal, tol]).astype(float), system.lower[modes].copy(),
               system.upper[modes].copy())


def evaluate(system: HybridSystem, x0: np.ndarray, goal: np.ndarray, tol: np.ndarray, us: np.ndarray,
             modes: np.ndarray, weights: ObjectiveWeights = ObjectiveWeights()) -> tuple[float, dict]:
    """Cost and named terms of controls us (T, m) under modes (T,), for any method's output."""
    ocp = fixed_mode_ocp(system, x0, goal, tol, modes, weights)
    xs = system.rollout(x0, us, modes)
    terms = ocp.cost_terms(xs, np.asarray(us, float))
    return float(sum(terms.values())), terms
