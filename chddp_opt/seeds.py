"""Geometric seed paths: visibility graph, homotopy classes (h-signatures), OMPL RRT fallback.

SPEC section 5. Paths are in the plane (the footprint's reference point); they avoid the obstacles
inflated by ``inflation`` (use the footprint's circumradius plus a margin).

h-signature: for each inflated obstacle component (overlapping inflated obstacles merge into one;
a path cannot pass between them) a reference point inside it is fixed, and the signature of a path
is the vector of its winding angles about those points, ``sum atan2(cross, dot)`` over its
segments. Paths with the same end points are homotopic in the free space iff their signatures are
equal, so the signature (rounded) names the homotopy class.
"""

from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass

import networkx as nx
import numpy as np
import shapely
from shapely import Polygon

from .environment import Environment, buffer_outer
from .paths import polyline_length

__all__ = ["SeedPath", "homotopy_paths", "rrt_path", "winding_angles", "path_is_free", "seed_from_points"]

_SIG_DECIMALS = 3


@dataclass(frozen=True, eq=False)
class SeedPath:
    """A geometric seed path.

    points: (N, 2) way-points from start to goal; length: Euclidean length;
    signature: per-obstacle winding angle (radians, rounded to 3 decimals);
    source: 'visibility' or 'rrt'.
    """

    points: np.ndarray
    length: float
    signature: tuple[float, ...]
    source: str


def _reference_points(env: Environment, inflation: float) -> np.ndarray:
    """(M, 2) one point inside each inflated obstacle component."""
    comps = env.inflated_obstacles(inflation)
    if not comps:
        return np.zeros((0, 2))
    return np.array([np.asarray(c.representative_point().coords)[0] for c in comps])


def winding_angles(points: np.ndarray, refs: np.ndarray) -> np.ndarray:
    """Winding angle (M,) of the polyline points (N, 2) about each reference point refs (M, 2)."""
    points = np.asarray(points, float)
    if len(refs) == 0 or len(points) < 2:
        return np.zeros(len(refs))
    p = points[:-1, None, :] - refs[None]   # (N-1, M, 2)
    q = points[1:, None, :] - refs[None]
    cross = p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0]
    dot = np.sum(p * q, axis=-1)
    return np.sum(np.arctan2(cross, dot), axis=0)


def path_is_free(env: Environment, points: np.ndarray, inflation: float) -> bool:
    """True iff the polyline (N, 2) stays in the workspace shrunk by ``inflation`` and does not
    intersect the obstacles inflated by ``inflation``."""
    points = np.asarray(points, float)
    geom = shapely.Point(points[0]) if len(points) == 1 else shapely.LineString(points)
    ws = env.shrunk_workspace(inflation)
    if ws.is_empty or not ws.covers(geom):
        return False
    obs = env.obstacle_union(inflation)
    return obs.is_empty or not obs.intersects(geom)


def _sig_key(h: np.ndarray) -> tuple[float, ...]:
    return tuple(np.round(h, _SIG_DECIMALS).tolist())


def seed_from_points(env: Environment, points: np.ndarray, inflation: float, source: str) -> SeedPath:
    """A SeedPath (with its h-signature) from any planar polyline (N, 2), e.g. a planner's path."""
    pts = np.asarray(points, float).reshape(-1, 2)
    sig = _sig_key(winding_angles(pts, _reference_points(env, inflation)))
    return SeedPath(pts, polyline_length(pts), sig, source)


def homotopy_paths(env: Environment, start_xy, goal_xy, inflation: float, k: int = 3,
                   max_pops: int = 200_000) -> list[SeedPath]:
    """Up to k shortest paths from start_xy (2,) to goal_xy (2,) in distinct homotopy classes.

    Visibility graph (networkx) over the vertices of the obstacles inflated slightly more than
    ``inflation`` (so that edges along an inflated boundary clear it), edges between mutually
    visible nodes; then A* over (vertex, h-signature) states, which reaches the goal once per
    homotopy class in order of length. Returned shortest first, each collision free against the
    obstacles inflated by ``inflation``. ``max_pops`` bounds the search (states expanded), so a
    problem with very many classes still ends. Raises ValueError if start or goal is not free.
    """
    s = np.asarray(start_xy, float).reshape(2)
    g = np.asarray(goal_xy, float).reshape(2)
    for name, p in (("start", s), ("goal", g)):
        if not path_is_free(env, p[None], inflation):
            raise ValueError(f"{name} {tuple(p.tolist())} is not in free space (inflation {inflation})")
    refs = _reference_points(env, inflation)
    if k <= 0:
        return []

    # -- nodes: vertices of a slightly larger inflation (a coarser buffer is enough for nodes)
    (x0, y0), (x1, y1) = env.workspace
    diag = math.hypot(x1 - x0, y1 - y0)
    r_nodes = inflation * 1.01 + 1e-5 * diag
    cand = []
    for o in env.obstacles:
        bigger = buffer_outer(o, r_nodes, quad_segs=4)
        rings = [bigger.exterior, *bigger.interiors] if isinstance(bigger, Polygon) else \
            [r for gg in bigger.geoms for r in (gg.exterior, *gg.interiors)]
        for ring in rings:
            cand.append(np.asarray(ring.coords)[:-1])
    cand_xy = np.vstack(cand) if cand else np.zeros((0, 2))
    obs = env.obstacle_union(inflation)
    ws = env.shrunk_workspace(inflation)
    if len(cand_xy):
        pts = shapely.points(cand_xy)
        ok = shapely.covers(ws, pts)
        if not obs.is_empty:
            ok &= ~shapely.intersects(obs, pts)
        cand_xy = cand_xy[ok]
    nodes = np.vstack([s[None], g[None], cand_xy])  # node 0 = start, node 1 = goal
    n = len(nodes)

    # -- edges between mutually visible nodes; the box is convex, so end points in it suffice
    ii, jj = np.triu_indices(n, 1)
    segs = shapely.linestrings(np.stack([nodes[ii], nodes[jj]], axis=1))
    blocked = np.zeros(len(ii), dtype=bool)
    comps = env.inflated_obstacles(inflation)
    if comps:
        tree = shapely.STRtree(comps)
        hit = tree.query(segs, predicate="intersects")
        blocked[hit[0]] = True
    G = nx.Graph()
    G.add_nodes_from(range(n))
    w = np.linalg.norm(nodes[ii] - nodes[jj], axis=1)
    for a, b, ww, bad in zip(ii.tolist(), jj.tolist(), w.tolist(), blocked.tolist()):
        if not bad:
            G.add_edge(a, b, weight=ww)

    # winding-angle increment of each directed edge about each reference point
    def dh(a: int, b: int) -> np.ndarray:
        return winding_angles(nodes[[a, b]], refs)

    # -- A* over (node, h-signature); heuristic = straight-line distance to the goal (admissible)
    heur = np.linalg.norm(nodes - g, axis=1)
    counter = itertools.count()
    h0 = np.zeros(len(refs))
    open_heap = [(heur[0], 0.0, next(counter), 0, h0, (0,))]
    best_cost: dict[tuple, float] = {(0, _sig_key(h0)): 0.0}
    closed: set[tuple] = set()
    found: list[SeedPath] = []
    found_keys: set[tuple] = set()
    pops = 0
    while open_heap and len(found) < k and pops < max_pops:
        f, cost, _, v, h, path = heapq.heappop(open_heap)
        key = (v, _sig_key(h))
        if key in closed:
            continue
        closed.add(key)
        pops += 1
        if v == 1:
            sig = _sig_key(h)
            if sig not in found_keys:
                pts = nodes[list(path)]
                if path_is_free(env, pts, inflation):
                    found_keys.add(sig)
                    found.append(SeedPath(pts.copy(), polyline_length(pts), sig, "visibility"))
            continue  # paths through the goal are never shorter in another class
        for u in G.neighbors(v):
            if u in path:  # simple paths only in the graph; a class that needs loops is long
                continue
            hu = h + dh(v, u)
            ku = (u, _sig_key(hu))
            cu = cost + G[v][u]["weight"]
            if ku in closed or cu >= best_cost.get(ku, math.inf):
                continue
            best_cost[ku] = cu
            heapq.heappush(open_heap, (cu + heur[u], cu, next(counter), u, hu, path + (u,)))
    found.sort(key=lambda sp: sp.length)
    return found


def rrt_path(env: Environment, start_xy, goal_xy, inflation: float, seed: int = 0,
             time_limit: float = 1.0) -> SeedPath | None:
    """OMPL geometric RRTConnect from start_xy (2,) to goal_xy (2,), then simplified.

    Validity: the point is free of the obstacles inflated by ``inflation`` (and inside the
    workspace shrunk by it); motions are checked by OMPL's discrete motion validator at 1/500 of
    the workspace extent, and the returned path is re-checked exactly with shapely (None if that
    fails). Reproducible for a given seed (``ompl.util.RNG.setSeed``), given that the planner
    solves well within ``time_limit``. Returns None if unsolved.
    """
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    level = ou.getLogLevel()
    # OMPL logs an (unfounded, here) error when the seed is set again in one process: the
    # planner's samplers are created afterwards, so runs with the same seed do repeat.
    # Its info lines are noise for callers; the previous level is restored on return.
    ou.setLogLevel(ou.LogLevel.LOG_NONE)
    ou.RNG.setSeed(int(seed))
    ou.setLogLevel(ou.LogLevel.LOG_WARN)
    try:
        return _rrt(env, start_xy, goal_xy, inflation, time_limit, ob, og)
    finally:
        ou.setLogLevel(level)


def _rrt(env, start_xy, goal_xy, inflation, time_limit, ob, og) -> SeedPath | None:
    s = np.asarray(start_xy, float).reshape(2)
    g = np.asarray(goal_xy, float).reshape(2)
    (x0, y0), (x1, y1) = env.workspace
    space = ob.RealVectorStateSpace(2)
    bounds = ob.RealVectorBounds(2)
    bounds.setLow(0, x0 + inflation)
    bounds.setHigh(0, x1 - inflation)
    bounds.setLow(1, y0 + inflation)
    bounds.setHigh(1, y1 - inflation)
    space.setBounds(bounds)
    space.setLongestValidSegmentFraction(1.0 / 500.0)
    obs = env.obstacle_union(inflation)
    shapely.prepare(obs)

    def valid(state) -> bool:
        x, y = state[0], state[1]
        if not (x0 + inflation <= x <= x1 - inflation and y0 + inflation <= y <= y1 - inflation):
            return False
        return obs.is_empty or not shapely.intersects_xy(obs, x, y)

    ss = og.SimpleSetup(space)
    ss.setStateValidityChecker(valid)
    st = space.allocState()
    st[0], st[1] = float(s[0]), float(s[1])
    gl = space.allocState()
    gl[0], gl[1] = float(g[0]), float(g[1])
    if not (valid(st) and valid(gl)):
        return None
    ss.setStartAndGoalStates(st, gl)
    ss.setPlanner(og.RRTConnect(ss.getSpaceInformation()))
    status = ss.solve(float(time_limit))
    if not status or not ss.haveExactSolutionPath():
        return None
    path = ss.getSolutionPath()
    # iteration-bounded simplification (a time-bounded one would not be reproducible)
    simp = og.PathSimplifier(ss.getSpaceInformation())
    def coords() -> np.ndarray:
        return np.array([[path.getState(i)[0], path.getState(i)[1]]
                         for i in range(path.getStateCount())])

    raw = coords()
    simp.simplifyMax(path)
    pts = coords()
    # OMPL checks motions at a finite resolution; keep only what the exact check accepts
    if not path_is_free(env, pts, inflation):
        pts = raw
        if not path_is_free(env, pts, inflation):
            return None
    return seed_from_points(env, pts, inflation, "rrt")
