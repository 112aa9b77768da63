"""Workspace + polygon obstacles, inflation and the exact collision check (SPEC section 5).

The exact check (`check_trajectory`) is the truth the pipeline reports: it is independent of the
IRIS regions. Geometry is done with shapely 2 (vectorised functions and an STRtree).

Design choices (documented here because other modules rely on them):

* Inflation uses a round buffer whose radius is enlarged by ``1 / cos(pi / (4 * quad_segs))`` so
  that the buffered polygon *contains* the true Minkowski sum with a disk (a plain shapely buffer
  is inscribed in it and would be slightly optimistic).
* Rotation between two consecutive poses takes the shortest way round (wrapped difference).
* ``first_collision`` is the smallest pose index ``i`` such that the footprint at pose ``i``
  collides, or the sweep from pose ``i - 1`` to pose ``i`` does.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import shapely
from shapely import Polygon
from shapely.ops import unary_union

__all__ = [
    "Environment",
    "CollisionReport",
    "check_trajectory",
    "place_footprint",
    "point_set_hulls",
    "buffer_outer",
    "SWEEP_MAX_ROTATION",
]

#: largest rotation (radians) of one sub-step of the swept-footprint check (about 3 degrees)
SWEEP_MAX_ROTATION = math.radians(3.0)

_QUAD_SEGS = 8


def buffer_outer(geom, radius: float, quad_segs: int = _QUAD_SEGS):
    """Round buffer of ``geom`` that contains the exact Minkowski sum with a disk of ``radius``.

    shapely's buffer places its vertices on the circle, so its chords cut inside the true offset
    curve by ``r (1 - cos(pi / (4 quad_segs)))``; scaling the radius up removes that.
    """
    if radius <= 0.0:
        return geom
    r = radius / math.cos(math.pi / (4 * quad_segs))
    return shapely.buffer(geom, r, quad_segs=quad_segs)


@dataclass(frozen=True)
class Environment:
    """Rectangular workspace with polygon obstacles (simple polygons, non-convex allowed).

    workspace: ((xmin, ymin), (xmax, ymax)).
    obstacles: shapely Polygons (valid, non-empty).
    """

    workspace: tuple[tuple[float, float], tuple[float, float]]
    obstacles: tuple[Polygon, ...] = ()
    # memo of derived geometry (inflated obstacles, free space); not part of equality or hash
    _cache: dict = field(default_factory=dict, compare=False, hash=False, repr=False)

    def __post_init__(self) -> None:
        # normalise (frozen, hence object.__setattr__): plain lists are accepted too
        (x0, y0), (x1, y1) = self.workspace
        object.__setattr__(self, "workspace", ((float(x0), float(y0)), (float(x1), float(y1))))
        object.__setattr__(self, "obstacles", tuple(
            o if isinstance(o, Polygon) else Polygon(o) for o in self.obstacles))
        (x0, y0), (x1, y1) = self.workspace
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"workspace: need xmin < xmax and ymin < ymax, got {self.workspace}")

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_lists(
        cls,
        workspace: Sequence[Sequence[float]],
        obstacles: Sequence[Sequence[Sequence[float]]] = (),
    ) -> "Environment":
        """Build from plain lists: workspace [[xmin, ymin], [xmax, ymax]], obstacles as vertex lists.

        Raises ValueError naming the bad obstacle index (fewer than 3 vertices, zero area,
        self-intersecting, non-finite coordinates).
        """
        try:
            (x0, y0), (x1, y1) = workspace
            ws = ((float(x0), float(y0)), (float(x1), float(y1)))
        except (TypeError, ValueError):
            raise ValueError("workspace: expected [[xmin, ymin], [xmax, ymax]]") from None
        polys: list[Polygon] = []
        for i, verts in enumerate(obstacles):
            try:
                v = np.asarray(verts, dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"obstacles[{i}]: expected a list of [x, y] vertices") from None
            if v.ndim != 2 or v.shape[1] != 2:
                raise ValueError(f"obstacles[{i}]: expected a list of [x, y] vertices")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"obstacles[{i}]: non-finite coordinate")
            if len(v) >= 2 and np.allclose(v[0], v[-1]):
                v = v[:-1]  # tolerate an explicitly closed ring
            if len(v) < 3:
                raise ValueError(f"obstacles[{i}]: polygon needs at least 3 vertices, got {len(v)}")
            if np.linalg.matrix_rank(v - v.mean(axis=0), tol=1e-12) < 2:
                raise ValueError(f"obstacles[{i}]: polygon is degenerate (collinear vertices)")
            poly = Polygon(v)
            if not poly.is_valid:
                raise ValueError(f"obstacles[{i}]: polygon is self-intersecting")
            if poly.area <= 1e-12:
                raise ValueError(f"obstacles[{i}]: polygon is degenerate (zero area)")
            polys.append(poly)
        return cls(ws, tuple(polys))

    # ------------------------------------------------------------------ derived geometry
    @property
    def workspace_box(self) -> Polygon:
        (x0, y0), (x1, y1) = self.workspace
        return shapely.box(x0, y0, x1, y1)

    def shrunk_workspace(self, radius: float = 0.0) -> Polygon:
        """Workspace box shrunk by ``radius`` on every side (empty if nothing is left)."""
        (x0, y0), (x1, y1) = self.workspace
        if x1 - x0 <= 2 * radius or y1 - y0 <= 2 * radius:
            return Polygon()
        return shapely.box(x0 + radius, y0 + radius, x1 - radius, y1 - radius)

    def inflated_obstacles(self, radius: float) -> list[Polygon]:
        """Obstacles grown by ``radius`` (outer round buffer), overlapping ones merged.

        Returns a list of Polygons (copies of the originals for radius 0, still merged).
        """
        key = ("inflated", float(radius))
        if key not in self._cache:
            if not self.obstacles:
                out: list[Polygon] = []
            else:
                grown = [buffer_outer(o, radius) for o in self.obstacles]
                merged = unary_union(grown)
                out = list(getattr(merged, "geoms", [merged]))
                out = [g for g in out if isinstance(g, Polygon) and not g.is_empty]
            self._cache[key] = out
        return list(self._cache[key])

    def obstacle_union(self, radius: float = 0.0):
        """Union of the inflated obstacles as one shapely geometry (may be empty)."""
        key = ("union", float(radius))
        if key not in self._cache:
            self._cache[key] = unary_union(self.inflated_obstacles(radius))
        return self._cache[key]

    def prepared_union(self, radius: float = 0.0):
        """:meth:`obstacle_union`, prepared (indexed edges: much faster predicates, the same
        answers), as this thread's own copy: GEOS's prepared geometries change inside while
        they answer (its issue 825), and shapely releases the GIL, so threads must not share one."""
        key = ("prepared union", float(radius), threading.get_ident())
        if key not in self._cache:
            # the copies of threads that have ended go (every solve starts new worker threads)
            live = {t.ident for t in threading.enumerate()}
            for k in list(self._cache):
                if isinstance(k, tuple) and k[0] == "prepared union" and k[2] not in live:
                    self._cache.pop(k, None)
            union = shapely.from_wkb(shapely.to_wkb(self.obstacle_union(radius)))  # an exact copy
            shapely.prepare(union)
            self._cache[key] = union
        return self._cache[key]

    def free_space(self, radius: float = 0.0):
        """Workspace shrunk by ``radius`` minus obstacles inflated by ``radius`` (shapely geometry)."""
        key = ("free", float(radius))
        if key not in self._cache:
            ws = self.shrunk_workspace(radius)
            obs = self.obstacle_union(radius)
            self._cache[key] = ws if obs.is_empty else shapely.difference(ws, obs)
        return self._cache[key]

    def _tree(self) -> shapely.STRtree:
        if "tree" not in self._cache:
            self._cache["tree"] = shapely.STRtree(list(self.obstacles))
        return self._cache["tree"]

    def _bounds(self) -> np.ndarray:
        """(N, 4) bounding boxes (xmin, ymin, xmax, ymax) of the obstacles."""
        if "bounds" not in self._cache:
            self._cache["bounds"] = shapely.bounds(np.array(self.obstacles, dtype=object)).reshape(-1, 4)
        return self._cache["bounds"]

    def _prepared_obstacles(self) -> np.ndarray:
        if "prep" not in self._cache:
            arr = np.array(self.obstacles, dtype=object)
            shapely.prepare(arr)
            self._cache["prep"] = arr
        return self._cache["prep"]

    # ------------------------------------------------------------------ point queries
    def point_is_free(self, p: Sequence[float], radius: float = 0.0) -> bool:
        """True iff the disk of ``radius`` about p (2,) is in the workspace and clear of obstacles.

        Uses exact distances to the original obstacles (not the buffered polygons). A disk that
        only touches an obstacle or the boundary counts as free for radius > 0; for radius 0 a
        point on an obstacle's boundary is not free.
        """
        x, y = float(p[0]), float(p[1])
        (x0, y0), (x1, y1) = self.workspace
        if min(x - x0, x1 - x, y - y0, y1 - y) < radius:
            return False
        if not self.obstacles:
            return True
        d = shapely.distance(self._prepared_obstacles(), shapely.Point(x, y))
        return bool(np.all(d > radius) if radius <= 0.0 else np.all(d >= radius))

    def clearance(self, p: Sequence[float]) -> float:
        """Signed distance from p (2,) to the nearest obstacle or workspace boundary.

        Positive in free space, 0 on a boundary, negative inside an obstacle or outside the
        workspace (minus the distance to get out).
        """
        x, y = float(p[0]), float(p[1])
        (x0, y0), (x1, y1) = self.workspace
        c = min(x - x0, x1 - x, y - y0, y1 - y)
        if c < 0:  # outside the box: the signed distance to the box
            c = -math.hypot(max(x0 - x, 0.0, x - x1), max(y0 - y, 0.0, y - y1))
        if self.obstacles:
            pt = shapely.Point(x, y)
            obs = self._prepared_obstacles()
            inside = shapely.contains_xy(obs, x, y) | shapely.touches(obs, pt)
            if np.any(inside):
                depth = max(shapely.distance(o.exterior, pt) for o in obs[inside])
                c = min(c, -float(depth))
            else:
                c = min(c, float(np.min(shapely.distance(obs, pt))))
        return float(c)


@dataclass(frozen=True)
class CollisionReport:
    """Result of the exact collision check.

    collision_free: no placement or sweep touches an obstacle or leaves the workspace.
    min_clearance: min over poses of the distance from the placed footprint to the obstacles and
        the workspace boundary; <= 0 whenever the trajectory collides (negative: a penetration
        depth estimate from the vertices; 0 when only a sweep collides).
    first_collision: smallest colliding pose index (see the module docstring), or None.
    """

    collision_free: bool
    min_clearance: float
    first_collision: int | None


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def place_footprint(footprint: np.ndarray | None, poses: np.ndarray) -> np.ndarray:
    """World vertices of the footprint (k, 2) at poses (N, 3) -> (N, k, 2); (N, 1, 2) for a point."""
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    if footprint is None:
        return poses[:, None, :2].copy()
    fp = np.asarray(footprint, dtype=float)
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    x = c[:, None] * fp[None, :, 0] - s[:, None] * fp[None, :, 1] + poses[:, 0:1]
    y = s[:, None] * fp[None, :, 0] + c[:, None] * fp[None, :, 1] + poses[:, 1:2]
    return np.stack([x, y], axis=-1)


def point_set_hulls(pts: np.ndarray) -> np.ndarray:
    """Convex hulls (M,) of the point sets pts (M, k, 2), k >= 2, as shapely geometries.

    Built from line strings through the points rather than from multipoints: GEOS hulls the same
    coordinates in the same order, so the hulls are the same to the bit (checked on 40,000 random
    and degenerate sets: duplicate, collinear, coincident points), without a point geometry per
    vertex (3x faster: 2 against 6 ms for 1600 segments)."""
    return shapely.convex_hull(shapely.linestrings(pts))


def _depths(env: Environment, verts: np.ndarray, placed: np.ndarray) -> np.ndarray:
    """Penetration-depth estimates (M,) >= 0 of colliding placements verts (M, k, 2), placed (M,):
    the deepest footprint vertex inside an obstacle or outside the workspace, or the deepest
    obstacle vertex inside the footprint."""
    (x0, y0), (x1, y1) = env.workspace
    best = np.max(np.maximum.reduce([x0 - verts[..., 0], verts[..., 0] - x1,
                                     y0 - verts[..., 1], verts[..., 1] - y1]), axis=1)
    best = np.maximum(best, 0.0)
    pts = shapely.points(verts)                                     # (M, k)
    is_poly = shapely.get_type_id(placed) == 3
    bnd = shapely.boundary(placed[is_poly])[:, None]
    for o in env.obstacles:
        inside = shapely.contains_xy(o, verts[..., 0], verts[..., 1])
        if np.any(inside):
            d = np.where(inside, shapely.distance(o.exterior, pts), 0.0)
            best = np.maximum(best, d.max(axis=1))
        if np.any(is_poly):
            ov = shapely.points(np.asarray(o.exterior.coords)[:-1])[None, :]   # (1, q)
            inside = shapely.contains(placed[is_poly][:, None], ov)           # (M', q)
            if np.any(inside):
                d = np.where(inside, shapely.distance(bnd, ov), 0.0)
                best[is_poly] = np.maximum(best[is_poly], d.max(axis=1))
    return best


def _near_obstacles(env: Environment, pts: np.ndarray) -> np.ndarray:
    """(M,) bool: the point sets pts (M, k, 2) whose bounding box meets (or touches) an obstacle's.

    Only those can intersect an obstacle, and the spatial tree's query tests the same boxes
    first, so querying just these gives the same hits without building the other geometries."""
    lo, hi = pts.min(axis=1), pts.max(axis=1)
    ob = env._bounds()
    out = ~np.isfinite(pts).all(axis=(1, 2))  # NaN or inf: built and queried, as always (shapely refuses them)
    step = max(1, 2_000_000 // max(1, len(ob)))  # bounded (M, N) temporaries
    for a in range(0, len(pts), step):
        l, h = lo[a:a + step, None], hi[a:a + step, None]
        out[a:a + step] |= np.any((l[..., 0] <= ob[:, 2]) & (h[..., 0] >= ob[:, 0])
                                 & (l[..., 1] <= ob[:, 3]) & (h[..., 1] >= ob[:, 1]), axis=1)
    return out


def check_trajectory(env: Environment, footprint: np.ndarray | None, poses: np.ndarray,
                     clearance: bool = True) -> CollisionReport:
    """Exact collision check of a trajectory.

    env: the environment.
    footprint: (k, 2) convex polygon in the body frame, or None for a point robot.
    poses: (N, 3) rows (x, y, theta).
    clearance: also the minimum clearance (and the depth of a collision); False: the verdict
    alone (min_clearance NaN, first_collision None), which needs no distance queries and skips
    the sweeps when a placement collides: what a line search asks.

    The footprint placed at each pose and swept between consecutive poses (convex hull of
    consecutive placements, with the step subdivided so that each sub-step rotates by at most
    SWEEP_MAX_ROTATION) must not intersect any obstacle and must stay inside the workspace
    (touching the workspace boundary is allowed, touching an obstacle is not).
    """
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    n = len(poses)
    if n == 0:
        return CollisionReport(True, math.inf if clearance else math.nan, None)
    (x0, y0), (x1, y1) = env.workspace
    tree = env._tree()
    has_obs = len(env.obstacles) > 0

    # -- placements at the poses
    verts = place_footprint(footprint, poses)                      # (N, k, 2)

    def shapes(v: np.ndarray) -> np.ndarray:
        return shapely.points(v[:, 0, :]) if footprint is None else shapely.polygons(v)

    # workspace clearance of a (convex or not) polygon inside a box is attained at a vertex
    ws_clear = np.min(np.minimum.reduce([verts[..., 0] - x0, x1 - verts[..., 0],
                                         verts[..., 1] - y0, y1 - verts[..., 1]]), axis=1)  # (N,)
    pose_bad = ws_clear < 0.0
    obs_clear = np.full(n, math.inf)
    if has_obs:
        if clearance:
            placed = shapes(verts)
            idx, dist = tree.query_nearest(placed, return_distance=True, all_matches=False)
            np.minimum.at(obs_clear, idx[0], dist)
            hit = tree.query(placed, predicate="intersects")[0]
        else:
            near = np.flatnonzero(_near_obstacles(env, verts))
            hit = near[tree.query(shapes(verts[near]), predicate="intersects")[0]]
        pose_bad[hit] = True
    if not clearance and np.any(pose_bad):
        return CollisionReport(False, math.nan, None)

    # -- sweeps between consecutive poses
    sweep_bad = np.zeros(n, dtype=bool)   # sweep_bad[i]: the sweep from pose i-1 to i collides
    if n >= 2:
        dth = _wrap(np.diff(poses[:, 2]))
        nsub = np.maximum(1, np.ceil(np.abs(dth) / SWEEP_MAX_ROTATION - 1e-12).astype(int))
        step_of = np.repeat(np.arange(n - 1), nsub)                 # step index of each sub-step
        start_sub = np.cumsum(nsub) - nsub
        j = np.arange(len(step_of)) - start_sub[step_of]            # sub-step number in its step
        s0 = j / nsub[step_of]
        s1 = (j + 1) / nsub[step_of]
        d = np.diff(poses, axis=0)
        d[:, 2] = dth
        p0 = poses[step_of] + s0[:, None] * d[step_of]
        p1 = poses[step_of] + s1[:, None] * d[step_of]
        vv = np.concatenate([place_footprint(footprint, p0), place_footprint(footprint, p1)], axis=1)
        # the sweep stays in the (convex) box iff all the hull's points do
        bad_sub = np.min(np.minimum.reduce([vv[..., 0] - x0, x1 - vv[..., 0],
                                            vv[..., 1] - y0, y1 - vv[..., 1]]), axis=1) < 0.0
        if has_obs:
            near = np.flatnonzero(_near_obstacles(env, vv))  # a hull's box is its points' box
            swept = shapely.linestrings(vv[near]) if footprint is None else point_set_hulls(vv[near])
            bad_sub[near[tree.query(swept, predicate="intersects")[0]]] = True
        sweep_bad[step_of[bad_sub] + 1] = True

    bad = pose_bad | sweep_bad
    if not clearance:
        return CollisionReport(not np.any(bad), math.nan, None)
    clear = np.minimum(ws_clear, obs_clear)
    if not np.any(bad):
        return CollisionReport(True, float(np.min(clear)), None)
    first = int(np.argmax(bad))
    bi = np.flatnonzero(pose_bad)
    if len(bi):
        clear[bi] = np.minimum(clear[bi], -_depths(env, verts[bi], shapes(verts[bi])))
    return CollisionReport(False, float(min(np.min(clear), 0.0)), first)
