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

import numpy as np
import shapely
from shapely import Polygon

from .environment import Environment, buffer_outer
from .kernels import kernel, prepare
from .models import KERNEL
from .paths import polyline_length

__all__ = ["SeedPath", "homotopy_paths", "visibility_graph", "rrt_path", "winding_angles", "path_is_free",
           "seed_from_points"]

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


def _ring_nodes(env: Environment, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Candidate way-points: the vertices of each obstacle's outer buffer of ``radius`` that are
    convex corners of the obstacle (a locally shortest path bends only there).

    Returns xy (V, 2) and, per vertex, its ring neighbours prev (V, 2), next (V, 2), and the ring
    id (V,) (obstacle rings in order).
    """
    xy, prv, nxt, ring_id = [], [], [], []
    rid = 0
    for o in env.obstacles:
        bigger = buffer_outer(o, radius, quad_segs=4)
        polys = [bigger] if isinstance(bigger, Polygon) else list(bigger.geoms)
        for poly in polys:
            for hole, ring in [(False, poly.exterior)] + [(True, r) for r in poly.interiors]:
                c = np.asarray(ring.coords)[:-1]
                if len(c) < 3:
                    continue
                p, q = np.roll(c, 1, axis=0), np.roll(c, -1, axis=0)
                turn = (c[:, 0] - p[:, 0]) * (q[:, 1] - c[:, 1]) - (c[:, 1] - p[:, 1]) * (q[:, 0] - c[:, 0])
                x, y = c[:, 0], c[:, 1]
                orient = np.sign(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))  # +1: ccw
                # the obstacle is left of a ccw exterior ring and outside a hole: convex corners
                # turn with the ring's orientation on the exterior, against it on a hole
                convex = orient * turn > 0 if not hole else orient * turn < 0
                xy.append(c[convex])
                prv.append(p[convex])
                nxt.append(q[convex])
                ring_id.append(np.full(int(convex.sum()), rid))
                rid += 1
    if not xy:
        z = np.zeros((0, 2))
        return z, z, z, np.zeros(0, int)
    return np.vstack(xy), np.vstack(prv), np.vstack(nxt), np.concatenate(ring_id)


@kernel(**KERNEL)
def _maybe_tangent(nodes, prv, nxt, ii, jj, pq, sn):
    """The pairs i < j (in row-major order, into ii, jj; returns how many there are, which may
    exceed their length: then only that many were written) whose segment does not clearly
    separate a corner's ring neighbours: at corner k >= 2 the cross products of the direction
    with the vectors to prev and next have the same sign when the line is tangent there; a
    product below -1e-7 (normalised: the angle test's tolerance is 1e-9 rad, rounding 1e-15)
    rejects. Start and goal (0, 1) have no condition. No trigonometry: a prefilter for the exact
    test of :func:`_bitangent_pairs`. pq (V, 4), sn (V,): scratch for each corner's vectors to
    prev and next and the product of their lengths, computed once per node (not per pair)."""
    V = nodes.shape[0]
    for k in range(2, V):
        xk, yk = nodes[k, 0], nodes[k, 1]
        pq[k, 0], pq[k, 1] = prv[k - 2, 0] - xk, prv[k - 2, 1] - yk
        pq[k, 2], pq[k, 3] = nxt[k - 2, 0] - xk, nxt[k - 2, 1] - yk
        sn[k] = np.hypot(pq[k, 0], pq[k, 1]) * np.hypot(pq[k, 2], pq[k, 3])
    n = 0
    for i in range(V):
        xi, yi = nodes[i, 0], nodes[i, 1]
        for j in range(i + 1, V):
            dx, dy = nodes[j, 0] - xi, nodes[j, 1] - yi
            d2 = dx * dx + dy * dy
            if i >= 2 and (dx * pq[i, 1] - dy * pq[i, 0]) * (dx * pq[i, 3] - dy * pq[i, 2]) < -1e-7 * d2 * sn[i]:
                continue
            if j >= 2 and (dx * pq[j, 1] - dy * pq[j, 0]) * (dx * pq[j, 3] - dy * pq[j, 2]) < -1e-7 * d2 * sn[j]:
                continue
            if n < ii.shape[0]:
                ii[n], jj[n] = i, j
            n += 1
    return n


def _bitangent_pairs(nodes: np.ndarray, prv: np.ndarray, nxt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (i < j) of nodes (V, 2) whose segment is tangent at both ends.

    Nodes 0 and 1 (start, goal) have no condition; node k >= 2 is a convex obstacle corner with
    ring neighbours prv[k - 2], nxt[k - 2]. A line through the corner leaves both neighbours on
    one side iff its direction lies between the directions of e1 = corner - prev and
    e2 = next - corner (the corner's turn), or opposite: with a the angle of the cone's first
    edge (e1 for a left turn, e2 for a right one) and t the turn angle (< pi at a convex corner),
    iff (theta - a) mod pi <= t. The direction from j to i is theta + pi,
    which has the same residue mod pi, so one angle per pair serves both ends. That test runs
    on the pairs :func:`_maybe_tangent` keeps (about 1 % of the V (V - 1) / 2: four per pair
    of obstacles and their near ties), which it never rejects where the test accepts.
    """
    V = len(nodes)
    a = np.zeros(V)
    t = np.full(V, np.pi)  # start and goal: every direction
    e1, e2 = nodes[2:] - prv, nxt - nodes[2:]
    turn = np.arctan2(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0], np.sum(e1 * e2, axis=1))  # signed
    a[2:] = np.arctan2(e1[:, 1], e1[:, 0]) + np.minimum(turn, 0.0)  # the cone's first edge
    t[2:] = np.abs(turn)
    tol = 1e-9  # radians: collinear neighbours count as tangent
    prv, nxt = prv.reshape(-1, 2), nxt.reshape(-1, 2)
    cap = 8 * V + V * V // 100 + 64  # four per pair of obstacles and a margin; more runs it twice
    pq, sn = np.empty((V, 4)), np.empty(V)
    while True:
        ii, jj = np.empty(cap, np.int64), np.empty(cap, np.int64)
        n = _maybe_tangent(nodes, prv, nxt, ii, jj, pq, sn)
        if n <= cap:
            break
        cap = n
    ii, jj = ii[:n], jj[:n]
    d = nodes[jj] - nodes[ii]
    theta = np.arctan2(d[:, 1], d[:, 0])  # direction i -> j
    ok = np.mod(theta - a[ii] + tol, np.pi) <= t[ii] + 2 * tol
    ok &= np.mod(theta - a[jj] + tol, np.pi) <= t[jj] + 2 * tol
    return ii[ok], jj[ok]


def warm_up() -> None:
    """Have the seeds' kernel ready (``make install`` runs it; see :mod:`chddp_opt.kernels`)."""
    prepare(_maybe_tangent, np.zeros((3, 2)), np.zeros((1, 2)), np.zeros((1, 2)), np.zeros(3, np.int64),
            np.zeros(3, np.int64), np.zeros((3, 4)), np.zeros(3))


def visibility_graph(env: Environment, start_xy, goal_xy, inflation: float, bitangent: bool = True
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Visibility graph for shortest paths around the obstacles inflated by ``inflation``.

    Nodes: 0 = start, 1 = goal, then the convex corners of each obstacle's outer buffer by
    slightly more than ``inflation`` (4 segments per quarter circle; edges along that buffer
    clear the inflated obstacle) that lie in free space. Edges: pairs of mutually visible nodes
    whose segment misses every inflated obstacle. With ``bitangent`` only the edges a locally
    shortest path can use are kept (the reduced visibility graph): at each obstacle corner the
    segment is tangent to the buffer (does not cut into it), which is tested first, cheaply and
    vectorised, so the exact intersection test runs on a few thousand segments instead of all
    V (V - 1) / 2 (500,000 at 50 obstacles). Every homotopy class's shortest path is taut, so it
    bends only at corners it wraps with tangent segments: the reduced graph keeps it.

    Returns nodes (V, 2), edges (E, 2) int (i < j), lengths (E,).
    """
    s = np.asarray(start_xy, float).reshape(2)
    g = np.asarray(goal_xy, float).reshape(2)
    (x0, y0), (x1, y1) = env.workspace
    diag = math.hypot(x1 - x0, y1 - y0)
    r_nodes = inflation * 1.01 + 1e-5 * diag
    xy, prv, nxt, _ = _ring_nodes(env, r_nodes)
    obs = env.obstacle_union(inflation)
    ws = env.shrunk_workspace(inflation)
    if len(xy):
        pts = shapely.points(xy)
        ok = shapely.covers(ws, pts)
        if not obs.is_empty:
            ok &= ~shapely.intersects(obs, pts)
        xy, prv, nxt = xy[ok], prv[ok], nxt[ok]
    nodes = np.vstack([s[None], g[None], xy])
    n = len(nodes)
    ii, jj = _bitangent_pairs(nodes, prv, nxt) if bitangent else np.triu_indices(n, 1)
    # the box is convex, so end points in it suffice; the obstacles: their union, prepared
    # (indexed edges: 5x faster than a spatial query of the segments over the components)
    if not obs.is_empty and len(ii):
        segs = shapely.linestrings(np.stack([nodes[ii], nodes[jj]], axis=1))
        blocked = shapely.intersects(env.prepared_union(inflation), segs)
        ii, jj = ii[~blocked], jj[~blocked]
    return nodes, np.stack([ii, jj], axis=1), np.linalg.norm(nodes[ii] - nodes[jj], axis=1)


def homotopy_paths(env: Environment, start_xy, goal_xy, inflation: float, k: int = 3,
                   max_pops: int = 200_000, bitangent: bool = True) -> list[SeedPath]:
    """Up to k shortest paths from start_xy (2,) to goal_xy (2,) in distinct homotopy classes.

    :func:`visibility_graph` (reduced to bitangent edges unless ``bitangent`` is False: the full
    graph gives the same paths, slower), then A* over (vertex, h-signature) states, which
    reaches the goal once per homotopy class in order of length. Returned shortest first, each
    collision free against the obstacles inflated by ``inflation``. ``max_pops`` bounds the
    search (states expanded), so a problem with very many classes still ends. Raises ValueError
    if start or goal is not free.
    """
    s = np.asarray(start_xy, float).reshape(2)
    g = np.asarray(goal_xy, float).reshape(2)
    for name, p in (("start", s), ("goal", g)):
        if not path_is_free(env, p[None], inflation):
            raise ValueError(f"{name} {tuple(p.tolist())} is not in free space (inflation {inflation})")
    refs = _reference_points(env, inflation)
    if k <= 0:
        return []
    nodes, edges, lengths = visibility_graph(env, s, g, inflation, bitangent)
    n = len(nodes)

    # adjacency (CSR over both directions) with each directed edge's winding increment about
    # every reference point, computed once for all edges
    src = np.concatenate([edges[:, 0], edges[:, 1]])
    dst = np.concatenate([edges[:, 1], edges[:, 0]])
    wgt = np.concatenate([lengths, lengths])
    dh_fwd = np.zeros((len(edges), len(refs)))
    if len(refs) and len(edges):
        a, b = nodes[edges[:, 0]], nodes[edges[:, 1]]  # (E, M) components, no (E, M, 2) arrays
        px, py = a[:, 0, None] - refs[:, 0], a[:, 1, None] - refs[:, 1]
        qx, qy = b[:, 0, None] - refs[:, 0], b[:, 1, None] - refs[:, 1]
        dh_fwd = np.arctan2(px * qy - py * qx, px * qx + py * qy)
    dhs = np.concatenate([dh_fwd, -dh_fwd])
    order = np.argsort(src, kind="stable")
    src, dst, wgt, dhs = src[order], dst[order], wgt[order], dhs[order]
    start_of = np.searchsorted(src, np.arange(n + 1))
    nbrs = [(dst[start_of[v]:start_of[v + 1]].tolist(), wgt[start_of[v]:start_of[v + 1]].tolist(),
             dhs[start_of[v]:start_of[v + 1]]) for v in range(n)]

    def key_of(h: np.ndarray) -> bytes:  # the signature rounded as _sig_key rounds it
        return np.round(h, _SIG_DECIMALS).tobytes()

    # -- A* over (node, h-signature); heuristic = straight-line distance to the goal (admissible)
    heur = np.linalg.norm(nodes - g, axis=1).tolist()
    counter = itertools.count()
    h0 = np.zeros(len(refs))
    open_heap = [(heur[0], 0.0, next(counter), 0, h0, (0,))]
    best_cost: dict[tuple, float] = {(0, key_of(h0)): 0.0}
    closed: set[tuple] = set()
    found: list[SeedPath] = []
    found_keys: set[bytes] = set()
    pops = 0
    while open_heap and len(found) < k and pops < max_pops:
        f, cost, _, v, h, path = heapq.heappop(open_heap)
        hk = key_of(h)
        key = (v, hk)
        if key in closed:
            continue
        closed.add(key)
        pops += 1
        if v == 1:
            if hk not in found_keys:
                pts = nodes[list(path)]
                if path_is_free(env, pts, inflation):
                    found_keys.add(hk)
                    found.append(SeedPath(pts.copy(), polyline_length(pts), _sig_key(h), "visibility"))
            continue  # paths through the goal are never shorter in another class
        us, ws_, dh = nbrs[v]
        if not us:
            continue
        hn = h[None, :] + dh  # (deg, M) signatures after each edge
        kn = np.round(hn, _SIG_DECIMALS)  # their keys, as key_of rounds them, all at once
        for i, u in enumerate(us):
            if u in path:  # simple paths only in the graph; a class that needs loops is long
                continue
            hu = hn[i]
            ku = (u, kn[i].tobytes())
            cu = cost + ws_[i]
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
    ou.RNG.setSeed(int(seed) + 1)  # OMPL ignores seed 0 (it then keeps its current state)
    ou.setLogLevel(ou.LogLevel.LOG_WARN)
    try:
        return _rrt(env, start_xy, goal_xy, inflation, time_limit, ob, og)
    finally:
        ou.setLogLevel(level)


def _rrt(env, start_xy, goal_xy, inflation, time_limit, ob, og) -> SeedPath | None:
    s = np.asarray(start_xy, float).reshape(2)
    g = np.asarray(goal_xy, float).reshape(2)
    (x0, y0), (x1, y1) = env.workspace
    if x1 - x0 <= 2 * inflation or y1 - y0 <= 2 * inflation:
        return None  # the inflated footprint does not fit: OMPL would get empty bounds
    space = ob.RealVectorStateSpace(2)
    bounds = ob.RealVectorBounds(2)
    bounds.setLow(0, x0 + inflation)
    bounds.setHigh(0, x1 - inflation)
    bounds.setLow(1, y0 + inflation)
    bounds.setHigh(1, y1 - inflation)
    space.setBounds(bounds)
    space.setLongestValidSegmentFraction(1.0 / 500.0)
    obs = env.prepared_union(inflation)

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
