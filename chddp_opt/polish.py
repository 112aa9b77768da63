"""An interior-point cross-check of the fixed-mode problem: CasADi + IPOPT, multiple shooting.

Given a trajectory and its modes, :func:`polish` solves the same problem stage 2 solves -- the
original objective (:mod:`chddp_opt.objective`) with the modes fixed -- with IPOPT from that
trajectory, under one of two collision models:

* ``"regions"``: the footprint vertices of knots t and t+1 lie in the convex region assigned to
  segment t (the region assignment stage 2 works with);
* ``"exact"``: for every segment (knots t, t+1) and every convex obstacle piece near it, a
  separating line with both footprints on one side and all the piece's vertices on the other
  (exact separation of convex polygons: the hull of the two footprints, i.e. the sweep up to the
  arc a rotation adds, is clear of the piece), plus the workspace box. The exact collision
  check judges the result.

The relative improvement IPOPT finds is the optimality gap of the start (``chddp bench quality``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
import shapely

from .environment import Environment, check_trajectory, place_footprint
from .objective import ObjectiveWeights, control_cost, evaluate, goal_cost, one_hot
from .regions import RegionSet, obstacle_pieces
from .systems import HybridSystem

__all__ = ["PolishResult", "polish"]


@dataclass(frozen=True)
class PolishResult:
    """IPOPT's answer: xs (T+1, n), us (T, m), its objective, IPOPT's return status and seconds;
    collision_free: the exact check of (xs) re-simulated from us; converged: IPOPT succeeded."""

    xs: np.ndarray
    us: np.ndarray
    cost: float
    status: str
    converged: bool
    collision_free: bool
    seconds: float


def polish(system: HybridSystem, env: Environment, x0: np.ndarray, goal: np.ndarray, tol: np.ndarray,
           us: np.ndarray, modes: np.ndarray, constraints: str = "regions",
           regions: RegionSet | None = None, segments: np.ndarray | None = None,
           weights: ObjectiveWeights = ObjectiveWeights(), radius: float = 1.5,
           margin: float = 1e-4, max_iter: int = 1000) -> PolishResult:
    """IPOPT on the fixed-mode problem from controls us (T, m) under modes (T,).

    constraints: ``"regions"`` (needs ``regions`` and ``segments`` (T,), the region index of
    each segment) or ``"exact"`` (obstacle pieces within ``radius`` metres of a segment's
    footprints at the start get a separating line for that segment). ``margin`` (m) keeps the footprint that far
    from the obstacles and walls in the exact model (touching counts as a collision).
    """
    if constraints not in ("regions", "exact"):
        raise ValueError(f"constraints: 'regions' or 'exact', got {constraints!r}")
    t0 = time.perf_counter()
    us = np.asarray(us, float)
    modes = np.asarray(modes, int)
    T, n, m = len(modes), system.n, system.m
    xs = system.rollout(x0, us, modes)

    x, u, p = ca.SX.sym("x", n), ca.SX.sym("u", m), ca.SX.sym("p", system.n_modes)
    step = ca.Function("step", [x, u, p], [system.relaxed(x, u, p)]).map(T)
    verts_fn = ca.Function("verts", [x], [ca.horzcat(*system.footprint_expr(x))])  # (2, k)
    X = ca.SX.sym("X", n, T + 1)
    U = ca.SX.sym("U", m, T)
    g = [ca.vec(X[:, 1:] - step(X[:, :-1], U, ca.DM(one_hot(modes, system.n_modes).T)))]
    lbg, ubg = [np.zeros(n * T)], [np.zeros(n * T)]
    J = sum(control_cost(system, U[:, t], weights.control) for t in range(T))
    J += goal_cost(system, X[:, T], ca.DM(goal), ca.DM(tol), weights.goal)
    extra, extra0 = [], []

    def add(expr, lo, hi):
        g.append(ca.vec(expr))
        lbg.append(np.broadcast_to(lo, expr.shape).ravel(order="F"))
        ubg.append(np.broadcast_to(hi, expr.shape).ravel(order="F"))

    if constraints == "regions":
        if regions is None or segments is None:
            raise ValueError("constraints='regions' needs regions and segments")
        segments = np.asarray(segments, int)
        for t in range(T):
            A, b = regions.A[segments[t]], regions.b[segments[t]]
            for k in (t, t + 1):
                if k == 0:
                    continue  # the start is fixed
                V = verts_fn(X[:, k])  # (2, kv)
                add(ca.mtimes(ca.DM(A), V) - ca.repmat(ca.DM(b), 1, V.shape[1]), -np.inf, 0.0)
    else:
        pieces = obstacle_pieces(env)
        verts0 = place_footprint(system.footprint, system.config(xs))  # (T+1, k, 2)
        hulls = [shapely.MultiPoint(verts0[t:t + 2].reshape(-1, 2)).convex_hull for t in range(T)]
        (wx0, wy0), (wx1, wy1) = env.workspace
        for k in range(1, T + 1):
            V = verts_fn(X[:, k])
            add(V[0, :], wx0 + margin, wx1 - margin)
            add(V[1, :], wy0 + margin, wy1 - margin)
        for t in range(T):
            # one line per segment and piece: both footprints of the segment on its near side,
            # so their hull (the sweep, up to the arc of a rotation) is clear of the piece
            V = ca.horzcat(verts_fn(X[:, t]), verts_fn(X[:, t + 1]))
            for piece in pieces:
                if shapely.distance(hulls[t], piece) > radius:
                    continue
                a, c = ca.SX.sym(f"a{t}", 1), ca.SX.sym(f"c{t}", 1)
                nrm = ca.vertcat(ca.cos(a), ca.sin(a))
                P = np.asarray(piece.exterior.coords)[:-1].T  # (2, q)
                add(ca.mtimes(nrm.T, V) - c, -np.inf, -margin)  # footprints on the near side
                add(ca.mtimes(nrm.T, ca.DM(P)) - c, 0.0, np.inf)  # the piece on the far side
                ps, po = np.asarray(shapely.shortest_line(hulls[t], piece).coords)
                d = po - ps
                d = d / max(np.linalg.norm(d), 1e-12)
                extra += [a, c]
                extra0 += [np.arctan2(d[1], d[0]), float(d @ (ps + po) / 2)]

    w = ca.vertcat(ca.vec(X), ca.vec(U), *extra)
    w0 = np.concatenate([xs.T.ravel(order="F"), us.T.ravel(order="F"), np.asarray(extra0, float)])
    lbx = np.full(w.shape[0], -np.inf)
    ubx = np.full(w.shape[0], np.inf)
    lbx[:n], ubx[:n] = x0, x0
    lo, hi = system.lower[modes].T, system.upper[modes].T  # (m, T)
    o = n * (T + 1)
    lbx[o:o + m * T], ubx[o:o + m * T] = lo.ravel(order="F"), hi.ravel(order="F")
    solver = ca.nlpsol("polish", "ipopt", {"x": w, "f": J, "g": ca.vertcat(*g)},
                       {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                        "ipopt.max_iter": int(max_iter), "ipopt.tol": 1e-9})
    sol = solver(x0=w0, lbx=lbx, ubx=ubx, lbg=np.concatenate(lbg), ubg=np.concatenate(ubg))
    stats = solver.stats()
    wv = np.asarray(sol["x"]).ravel()
    us_opt = wv[o:o + m * T].reshape(T, m)
    xs_opt = system.rollout(x0, us_opt, modes)  # re-simulated: the NLP's own states may drift
    cost, _ = evaluate(system, x0, goal, tol, us_opt, modes, weights)
    report = check_trajectory(env, system.footprint, system.config(xs_opt))
    return PolishResult(xs=xs_opt, us=us_opt, cost=cost, status=str(stats["return_status"]),
                        converged=bool(stats["success"]), collision_free=report.collision_free,
                        seconds=time.perf_counter() - t0)
