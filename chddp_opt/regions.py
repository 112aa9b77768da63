"""Free space as convex regions: IRIS (Drake), the region set and its containment tests (SPEC 5).

Each region is an HPolyhedron ``{x : A x <= b}`` in the plane. :class:`RegionSet` is the one
implementation of everything asked of regions: membership of footprints (all vertices, or the
circumradius disc), the region shared by consecutive knots, nearest regions, polygons, the padded
half-space rows that stage 2 compiles, and extension by separating ("patch") regions. Stage 2,
the plots and the MIQP all consume it.

Regions are computed for the obstacles inflated by ``inflation`` (0 is fine for the vertex test,
which is exact for a convex footprint). Two containment tests (:class:`RegionTest`):

* ``VERTICES``: a convex footprint lies in a convex region iff all of its vertices do -- exact;
* ``CIRCLE``: the centre lies in the region shrunk by the circumradius (``A c <= b - r ||a_j||``)
  -- conservative: it never accepts a footprint the vertex test rejects, and rejects many that fit.
"""

from __future__ import annotations

import enum
import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import shapely
from shapely import Polygon
from shapely.ops import unary_union

from .environment import Environment, place_footprint, point_set_hulls
from .files import atomic_path
from .threads import lazy

__all__ = [
    "RegionSet",
    "RegionTest",
    "compute_regions",
    "segment_regions",
    "patch_regions",
    "separating_region",
    "polytope_vertices",
    "region_polygon",
    "convex_pieces",
    "obstacle_pieces",
    "segment_separating_regions",
    "workspace_halfspaces",
]

TOL = 1e-9
_MARGIN = 1e-7  # regions keep this distance from the inflated obstacles (IRIS is ~1e-6 accurate)
_EXTRA_CANDIDATES = 4  # segment_separating_regions: pieces beyond the k nearest given exact distances first
_CACHE_VERSION = "regions-v2"  # v2: nearest pieces first in clutter (LOCAL_PIECES)


class RegionTest(enum.Enum):
    """How a footprint is tested against a convex region (see the module docstring)."""

    VERTICES = "vertices"
    CIRCLE = "circle"


@dataclass(frozen=True, eq=False)
class RegionSet:
    """Convex regions ``{x : A[i] x <= b[i]}``.

    A: tuple of (f_i, 2) arrays; b: tuple of (f_i,) arrays.
    coverage: area(union of the IRIS regions within the free space) / area(free space), in [0, 1].
    seconds: wall time of the IRIS computation (the original one when loaded from the cache).
    inflation: obstacle inflation the regions were computed for.
    from_cache: True when loaded from the disk cache.
    n_iris: how many of the regions come from IRIS; the rest are separating regions added by
        :func:`patch_regions`.
    """

    A: tuple[np.ndarray, ...]
    b: tuple[np.ndarray, ...]
    coverage: float
    seconds: float
    inflation: float
    from_cache: bool = False
    n_iris: int = -1

    def __post_init__(self):
        if self.n_iris < 0:
            object.__setattr__(self, "n_iris", len(self.A))

    def __len__(self) -> int:
        return len(self.A)

    def polygon(self, i: int) -> Polygon:
        """Region i as a shapely Polygon (empty for a degenerate region)."""
        return region_polygon(self.A[i], self.b[i])

    def polygons(self) -> list[Polygon]:
        return [self.polygon(i) for i in range(len(self))]

    @lazy
    def _stacked(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        sizes = np.array([len(bb) for bb in self.b], dtype=int)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(int)
        A = np.vstack(self.A) if len(self) else np.zeros((0, 2))
        b = np.concatenate(self.b) if len(self) else np.zeros(0)
        return A, b, starts, np.linalg.norm(A, axis=1)

    def stacked(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All rows stacked: A (F, 2), b (F,), starts (R,) = first row of each region."""
        return self._stacked[:3]

    # -- membership ----------------------------------------------------------------------------
    def vertex_membership(self, verts: np.ndarray, tol: float = TOL) -> np.ndarray:
        """verts (N, k, 2) -> (N, R) bool: all k vertices of row n inside region r."""
        verts = np.asarray(verts, float)
        if verts.ndim == 2:
            verts = verts[None]
        if len(self) == 0:
            return np.zeros((len(verts), 0), bool)
        A, b, starts, _ = self._stacked
        viol = np.max(verts @ A.T - b, axis=1)  # (N, F): worst vertex per face
        return np.maximum.reduceat(viol, starts, axis=1) <= tol

    def disc_membership(self, centres: np.ndarray, radius: float, tol: float = TOL) -> np.ndarray:
        """centres (N, 2) -> (N, R) bool: the disc of ``radius`` about the centre lies in region r,
        i.e. ``A c <= b - radius ||A_row||`` (the circumradius-inflation test)."""
        c = np.asarray(centres, float).reshape(-1, 2)
        if len(self) == 0:
            return np.zeros((len(c), 0), bool)
        A, b, starts, norms = self._stacked
        viol = c @ A.T - (b - radius * norms)
        return np.maximum.reduceat(viol, starts, axis=1) <= tol

    def membership(self, poses: np.ndarray, footprint: np.ndarray | None,
                   test: RegionTest = RegionTest.VERTICES) -> np.ndarray:
        """(N, R) bool for poses (N, 3) of a footprint (k, 2), or of a point (None)."""
        poses = np.asarray(poses, float).reshape(-1, 3)
        if RegionTest(test) is RegionTest.CIRCLE:
            radius = 0.0 if footprint is None else float(np.max(np.linalg.norm(footprint, axis=1)))
            return self.disc_membership(poses[:, :2], radius)
        return self.vertex_membership(place_footprint(footprint, poses))

    def first_containing(self, verts: np.ndarray, tol: float = TOL) -> np.ndarray:
        """For verts (N, k, 2): index (N,) of the first region holding all k vertices, or -1."""
        M = self.vertex_membership(verts, tol)
        return np.where(M.any(axis=1), np.argmax(M, axis=1), -1) if M.size else np.full(len(M), -1)

    def nearest(self, points: np.ndarray) -> np.ndarray:
        """Per point (N, 2): index of the region with the smallest worst-face distance outside."""
        A, b, starts, norms = self._stacked
        dist = (np.asarray(points, float).reshape(-1, 2) @ A.T - b) / norms
        return np.argmin(np.maximum.reduceat(dist, starts, axis=1), axis=1)

    # -- data for stage 2 and the MIQP --------------------------------------------------------
    def padded(self, index: np.ndarray, faces: int, margin: float = 0.0) -> np.ndarray:
        """Rows (N, 3 faces) ``[A (faces x 2, row-major) | b (faces)]`` of region index[n], padded
        with inactive rows ``0 v - 1 <= 0``; b is lowered by ``margin``. A region with more than
        ``faces`` faces keeps the ones nearest its centroid."""
        index = np.asarray(index, int)
        regions, inverse = np.unique(index, return_inverse=True)
        rows = np.zeros((len(regions), 3 * faces))  # one row per region used, then one per index
        rows[:, 2 * faces:] = 1.0
        counts = np.array([len(self.b[i]) for i in regions], int)
        for c in sorted(set(counts.tolist())):  # regions with c faces together (stage 2: one per segment)
            at = np.flatnonzero(counts == c)
            if c <= faces:
                rows[at, :2 * c] = np.array([self.A[i] for i in regions[at]]).reshape(len(at), 2 * c)
                rows[at, 2 * faces:2 * faces + c] = np.array([self.b[i] for i in regions[at]]) - margin
                continue
            for r in at:
                A, b = self.A[regions[r]], self.b[regions[r]] - margin
                centre = np.asarray(region_polygon(A, b).centroid.coords[0])
                keep = np.argsort((b - A @ centre) / np.linalg.norm(A, axis=1))[:faces]
                rows[r, :2 * faces] = A[keep].ravel()
                rows[r, 2 * faces:] = b[keep]
        return rows[inverse.reshape(-1)]

    def extended(self, A_new, b_new) -> "RegionSet":
        """This set plus extra (A, b) regions (coverage stays the IRIS one)."""
        return replace(self, A=self.A + tuple(A_new), b=self.b + tuple(b_new), n_iris=self.n_iris)


def segment_regions(M: np.ndarray) -> np.ndarray:
    """From knot membership M (T+1, R): (T,) a region holding both knots t and t+1, or -1.

    Where several do, the one the next segment uses is kept (fewer region changes).
    """
    both = M[:-1] & M[1:]
    out = np.where(both.any(axis=1), np.argmax(both, axis=1), -1) if both.size else np.full(len(both), -1)
    for t in range(len(out) - 2, -1, -1):
        if out[t + 1] >= 0 and both[t, out[t + 1]]:
            out[t] = out[t + 1]
    return out


# ---------------------------------------------------------------------------- geometry helpers
def polytope_vertices(A: np.ndarray, b: np.ndarray,
                      bounds: tuple[float, float, float, float] | None = None) -> np.ndarray | None:
    """Vertices (k, 2), counter-clockwise, of the 2-D polytope ``{x : A x <= b}``, or None when
    it is empty or has no interior. ``bounds`` = (xmin, ymin, xmax, ymax) clips it (so unbounded
    polyhedra still give vertices). Interior point: the Chebyshev centre (an LP)."""
    from scipy.optimize import linprog
    from scipy.spatial import ConvexHull, HalfspaceIntersection

    A = np.asarray(A, float).reshape(-1, 2)
    b = np.asarray(b, float).reshape(-1)
    if bounds is not None:
        x0, y0, x1, y1 = bounds
        A = np.vstack([A, [[-1, 0], [1, 0], [0, -1], [0, 1]]])
        b = np.concatenate([b, [-x0, x1, -y0, y1]])
    norms = np.linalg.norm(A, axis=1)
    keep = norms > 1e-12
    if np.any(~keep & (b < 0)):
        return None  # 0 <= b violated: empty
    A, b, norms = A[keep], b[keep], norms[keep]
    res = linprog(c=[0, 0, -1], A_ub=np.column_stack([A, norms]), b_ub=b,
                  bounds=[(None, None), (None, None), (0, None)], method="highs")
    if res.status != 0 or res.x[2] <= 1e-12:
        return None
    try:
        hs = HalfspaceIntersection(np.column_stack([A, -b]), res.x[:2])
        pts = hs.intersections
        hull = ConvexHull(pts)
    except Exception:  # degenerate (qhull)
        return None
    return pts[hull.vertices]  # ConvexHull in 2-D lists vertices counter-clockwise


def region_polygon(A: np.ndarray, b: np.ndarray) -> Polygon:
    """Polygon of the bounded 2-D polyhedron {x : A x <= b} (empty if it has no interior)."""
    v = polytope_vertices(A, b)
    return Polygon() if v is None else Polygon(v)


def _is_convex(p: Polygon) -> bool:
    return p.area >= p.convex_hull.area * (1.0 - 1e-9)


def convex_pieces(poly: Polygon) -> list[Polygon]:
    """Split a (possibly non-convex, possibly holed) polygon into convex pieces.

    Constrained Delaunay triangulation, then greedy merging of neighbouring pieces while their
    union stays convex (Hertel-Mehlhorn style; few pieces keep IRIS fast).
    """
    if _is_convex(poly) and not poly.interiors:
        return [poly]
    tris = list(shapely.constrained_delaunay_triangles(poly).geoms)
    pieces = [t for t in tris if t.area > 1e-14]
    merged = True
    while merged:
        merged = False
        i = 0
        while i < len(pieces):
            j = i + 1
            while j < len(pieces):
                shared = pieces[i].intersection(pieces[j])
                if shared.length > 1e-12:
                    u = shapely.union(pieces[i], pieces[j])
                    if isinstance(u, Polygon) and not u.interiors and _is_convex(u):
                        pieces[i] = shapely.convex_hull(u)
                        pieces.pop(j)
                        merged = True
                        continue
                j += 1
            i += 1
    return pieces


def _clip_box(A: np.ndarray, b: np.ndarray, box: tuple[float, float, float, float]) -> Polygon:
    """Polygon of {x : A x <= b} within box = (xmin, ymin, xmax, ymax), by clipping the box with
    each half-plane in turn (Sutherland-Hodgman; exact up to rounding, no LP). Empty when
    nothing with area is left. For compute_regions, whose regions always lie in the domain box."""
    x0, y0, x1, y1 = box
    P = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)
    for a, c in zip(np.asarray(A, float).reshape(-1, 2), np.asarray(b, float).reshape(-1)):
        if len(P) < 3:
            break
        s = P @ a - c  # > 0: outside
        inside = s <= 0
        if inside.all():
            continue
        if not inside.any():
            P = P[:0]
            break
        out = []
        for i in range(len(P)):
            j = (i + 1) % len(P)
            if inside[i]:
                out.append(P[i])
            if inside[i] != inside[j]:  # the edge crosses the line: add the crossing
                t = s[i] / (s[i] - s[j])
                out.append(P[i] + t * (P[j] - P[i]))
        P = np.array(out)
    if len(P) < 3:
        return Polygon()
    poly = Polygon(P)
    return poly if poly.is_valid and poly.area > 0 else Polygon()


def _separate(A: np.ndarray, b: np.ndarray, pieces: list[Polygon], piece_vertices: list[np.ndarray],
              margin: float, box: tuple[float, float, float, float]) -> np.ndarray:
    """Make every convex obstacle piece lie at least ``margin`` outside {A x <= b} (in box).

    IRIS's separating hyperplanes are only accurate to its solver tolerance (obstacle vertices end
    up ~1e-6 inside the region). For each piece closer than ``margin`` to the region, the face
    that separates it best is shifted inward by the deficit (a tiny shift). Returns b (f,).
    """
    b = b.copy()
    norms = np.linalg.norm(A, axis=1)
    poly = _clip_box(A, b, box)
    for piece, V in zip(pieces, piece_vertices):            # V: (k, 2)
        if poly.is_empty or shapely.distance(poly, piece) >= margin:
            continue
        sep = np.min(V @ A.T - b, axis=0) / norms          # (f,): signed separation per face
        j = int(np.argmax(sep))
        b[j] -= (margin - sep[j]) * norms[j]
        poly = _clip_box(A, b, box)
    return b


def _best_uncovered_point(uncovered) -> tuple[np.ndarray, float] | None:
    """Max-clearance point of the uncovered free space: (point (2,), radius) or None if empty."""
    if uncovered.is_empty:
        return None
    parts = [g for g in getattr(uncovered, "geoms", [uncovered]) if isinstance(g, Polygon)]
    parts = sorted(parts, key=lambda g: -g.area)[:12]  # the biggest inscribed disk is in a big part
    best = None
    for g in parts:
        if g.area <= 1e-12:
            continue
        tol = max(1e-4, 1e-3 * math.sqrt(g.area))
        line = shapely.maximum_inscribed_circle(g, tolerance=tol)
        coords = np.asarray(line.coords)
        r = float(line.length)
        if best is None or r > best[1]:
            best = (coords[0], r)
    return best


# ---------------------------------------------------------------------------- IRIS
def _cache_key(env: Environment, inflation, seed_points, coverage_target, max_regions, seed) -> str:
    h = hashlib.sha256()
    h.update(_CACHE_VERSION.encode())
    h.update(json.dumps([env.workspace, float(inflation), float(coverage_target),
                         int(max_regions), int(seed)]).encode())
    for o in env.obstacles:
        h.update(shapely.to_wkb(shapely.normalize(o), output_dimension=2))
    if seed_points is not None:
        h.update(np.ascontiguousarray(np.asarray(seed_points, dtype=np.float64)).tobytes())
    return h.hexdigest()


def _load(path: Path) -> RegionSet | None:
    try:
        with np.load(path) as z:
            n = int(z["n"])
            return RegionSet(
                A=tuple(np.array(z[f"A{i}"]) for i in range(n)),
                b=tuple(np.array(z[f"b{i}"]) for i in range(n)),
                coverage=float(z["coverage"]),
                seconds=float(z["seconds"]),
                inflation=float(z["inflation"]),
                from_cache=True,
            )
    except Exception:  # a corrupt or foreign file: recompute
        return None


def _save(path: Path, reg: RegionSet) -> None:
    arrays = {f"A{i}": a for i, a in enumerate(reg.A)}
    arrays.update({f"b{i}": bb for i, bb in enumerate(reg.b)})
    with atomic_path(path) as tmp, open(tmp, "wb") as f:  # concurrent runs never read half a file
        np.savez(f, n=len(reg.A), coverage=reg.coverage, seconds=reg.seconds, inflation=reg.inflation,
                 **arrays)


#: IRIS is given all obstacle pieces up to this many; beyond it (clutter) the nearest ones first,
#: then any the region reaches (see compute_regions)
LOCAL_PIECES = 16


def compute_regions(
    env: Environment,
    inflation: float,
    seed_points: np.ndarray | None = None,
    coverage_target: float = 0.9,
    max_regions: int = 30,
    seed: int = 0,
    cache_dir: str | os.PathLike | None = None,
) -> RegionSet:
    """Cover the free space of the obstacles inflated by ``inflation`` with IRIS regions.

    env: environment; inflation: obstacle inflation (>= 0).
    seed_points: (N, 2) points along seed paths, tried first in order (skipped when already
        covered or not free).
    Then seeds greedily at the max-clearance point of the uncovered free space until
    ``coverage >= coverage_target`` or ``max_regions`` regions exist. Deterministic.
    cache_dir: if given, results are stored there as ``<sha256 of the inputs>.npz`` and reused.

    Scaling: IRIS's cost per region grows with the number of obstacles it is given (45 ms for
    50 pieces, 17 ms for 16). With more than ``LOCAL_PIECES`` convex obstacle pieces, each IRIS
    call gets the LOCAL_PIECES pieces nearest its seed; a region that then meets a piece it was
    not given (tested exactly, with an STRtree) is grown again with those pieces added, until
    it meets none. So every region is collision free against all pieces, in clutter a region
    is bounded by its near obstacles anyway (the regions hardly change), and the time per
    region no longer grows with the number of obstacles. With at most LOCAL_PIECES pieces IRIS
    gets every piece, as before.
    """
    if inflation < 0:
        raise ValueError(f"inflation: must be >= 0, got {inflation}")
    path = None
    if cache_dir is not None:
        key = _cache_key(env, inflation, seed_points, coverage_target, max_regions, seed)
        path = Path(cache_dir) / f"{key}.npz"
        if path.exists():
            got = _load(path)
            if got is not None:
                return got

    from pydrake.geometry.optimization import HPolyhedron, Iris, IrisOptions, VPolytope  # ~0.1 s: cache misses only

    t0 = time.perf_counter()
    free = env.free_space(inflation)
    free_area = free.area
    if free.is_empty or free_area <= 0:
        raise ValueError("free space is empty for this inflation")
    (x0, y0), (x1, y1) = env.workspace
    full_box = (x0 + inflation, y0 + inflation, x1 - inflation, y1 - inflation)
    inflated = env.inflated_obstacles(inflation)
    obstacles = []
    piece_vertices: list[np.ndarray] = []
    pieces: list[Polygon] = []
    for poly in inflated:
        for piece in convex_pieces(poly):
            v = np.asarray(piece.exterior.coords)[:-1]  # (k, 2)
            pieces.append(piece)
            piece_vertices.append(v)
            obstacles.append(HPolyhedron(VPolytope(v.T)))
    domain = HPolyhedron.MakeBox([full_box[0], full_box[1]], [full_box[2], full_box[3]])
    piece_arr = np.array(pieces, dtype=object)
    tree = shapely.STRtree(pieces) if pieces else None
    local = len(pieces) > LOCAL_PIECES
    inflated_union = unary_union(inflated) if inflated else Polygon()
    shapely.prepare(free)

    opts = IrisOptions()
    opts.random_seed = int(seed)
    opts.require_sample_point_is_contained = True

    A_list: list[np.ndarray] = []
    b_list: list[np.ndarray] = []
    polys: list[Polygon] = []
    covered = Polygon()
    cov = [0.0]  # coverage of the regions so far, updated when one is added

    def iris(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, Polygon] | None:
        """IRIS from p against every piece: (A, b, polygon), or None if IRIS failed."""
        if local:  # the nearest pieces first; more only where the region reaches them
            d = shapely.distance(piece_arr, shapely.Point(float(p[0]), float(p[1])))
            idx = set(np.argsort(d, kind="stable")[:LOCAL_PIECES].tolist())
        else:
            idx = set(range(len(pieces)))
        while True:
            use = sorted(idx)
            try:
                hp = Iris([obstacles[i] for i in use], np.asarray(p, float), domain, opts)
            except Exception:  # IRIS can fail on a sample right at an obstacle: skip that seed
                return None
            A, b = np.array(hp.A()), np.array(hp.b())
            keep = np.linalg.norm(A, axis=1) > 1e-12
            A, b = A[keep], b[keep]
            b = _separate(A, b, [pieces[i] for i in use], [piece_vertices[i] for i in use], _MARGIN, full_box)
            poly = _clip_box(A, b, full_box)
            if not local or poly.is_empty:
                return A, b, poly
            hit = set(tree.query(poly, predicate="dwithin", distance=_MARGIN).tolist()) - idx
            if not hit:
                return A, b, poly
            idx |= hit

    def grow(p: np.ndarray) -> bool:
        """Run IRIS from p; keep the region if it is non-degenerate. Returns True if kept."""
        nonlocal covered
        got = iris(p)
        if got is None:
            return False
        A, b, poly = got
        if poly.is_empty or poly.area <= 1e-9 * free_area:
            return False
        if polys and shapely.difference(poly, covered).area <= 1e-9 * free_area:
            return False  # adds nothing: count it as a failed seed
        A_list.append(A)
        b_list.append(b)
        polys.append(poly)
        covered = shapely.union(covered, poly)
        cov[0] = float(shapely.intersection(covered, free).area / free_area)
        return True

    def usable(p: np.ndarray) -> bool:
        # Iris does not check its seed: it must be strictly in the free space, outside regions
        pt = shapely.Point(float(p[0]), float(p[1]))
        if not free.contains(pt):
            return False
        if not inflated_union.is_empty and inflated_union.distance(pt) <= 1e-9:
            return False
        return not (polys and covered.covers(pt))

    if seed_points is not None:
        for p in np.asarray(seed_points, dtype=float).reshape(-1, 2):
            if len(polys) >= max_regions or cov[0] >= coverage_target:
                break
            if usable(p):
                grow(p)

    failures = 0
    blocked = Polygon()  # small disks around seeds that failed, so they are not picked again
    while len(polys) < max_regions and cov[0] < coverage_target and failures < 5:
        taken = shapely.union(covered, blocked)
        uncovered = shapely.difference(free, taken) if not taken.is_empty else free
        best = _best_uncovered_point(uncovered)
        if best is None or best[1] < 1e-6:
            break  # only slivers are left
        p = best[0]
        if not usable(p) or not grow(p):
            failures += 1
            blocked = shapely.union(blocked, shapely.Point(p).buffer(max(best[1], 1e-3), quad_segs=4))

    # coverage from the regions only (the failure markers are not regions)
    union = unary_union(polys) if polys else Polygon()
    cov_final = float(shapely.intersection(union, free).area / free_area) if polys else 0.0
    reg = RegionSet(tuple(A_list), tuple(b_list), cov_final, time.perf_counter() - t0, float(inflation))
    if path is not None:
        _save(path, reg)
    return reg


# ---------------------------------------------------------------------------- patch regions
def obstacle_pieces(env: Environment) -> list[Polygon]:
    """The environment's obstacles split into convex pieces (cached on the environment)."""
    key = ("convex_pieces",)
    if key not in env._cache:
        env._cache[key] = [piece for o in env.obstacles for piece in convex_pieces(o)]
    return env._cache[key]


def separating_region(env: Environment, shape: Polygon, margin: float = _MARGIN
                      ) -> tuple[np.ndarray, np.ndarray] | None:
    """A convex free region that contains the convex polygon ``shape``, or None if it collides.

    One half-plane per convex obstacle piece, through the piece's point nearest to ``shape`` and
    normal to the nearest-point segment (the piece lies beyond it, ``shape`` before it), plus the
    workspace box; redundant half-planes are dropped. IRIS grows regions from a point, so a
    footprint can lie in the free space yet in no single region at a narrow spot; this region
    holds it by construction. Returns (A (f, 2), b (f,)).
    """
    if not env.workspace_box.covers(shape):
        return None
    Aw, bw = workspace_halfspaces(env)
    A, b = list(Aw), list(bw)
    for piece in obstacle_pieces(env):
        if shape.intersects(piece):
            return None
        p_shape, p_obst = np.asarray(shapely.shortest_line(shape, piece).coords)
        nrm = p_obst - p_shape
        nrm /= np.linalg.norm(nrm)
        A.append(nrm)
        b.append(float(nrm @ p_obst) - margin)
    A, b = np.array(A), np.array(b)
    poly = region_polygon(A, b)
    if poly.is_empty:
        return None
    # keep the half-planes that touch the region's boundary
    V = np.asarray(poly.exterior.coords)[:-1]
    active = np.min(np.abs(V @ A.T - b), axis=0) <= 1e-7 * (1 + np.abs(b))
    return A[active], b[active]


def patch_regions(regions: RegionSet, env: Environment, verts: np.ndarray, seg: np.ndarray
                  ) -> RegionSet | None:
    """``regions`` plus separating regions that cover every segment with ``seg[t] < 0``.

    verts: (T+1, k, 2) footprint vertices at the knots; seg: (T,) from :func:`segment_regions`.
    Runs of uncovered segments are covered greedily: one region holds the convex hull of as many
    consecutive footprints as stays collision free (a cheap shapely test), then is built once.
    Returns None when some footprints cannot be covered (they collide).
    """
    new_A, new_b = [], []
    t, T = 0, len(seg)
    box, obstacles = env.workspace_box, env.obstacle_union()
    while t < T:
        if seg[t] >= 0:
            t += 1
            continue
        hull, end = None, t + 1
        while end <= T:
            h = shapely.MultiPoint(verts[t:end + 1].reshape(-1, 2)).convex_hull  # a line for a point robot
            if h.is_empty or not box.covers(h) or obstacles.intersects(h):
                break
            hull, end = h, end + 1
        region = None if hull is None else separating_region(env, hull)
        if region is None:
            return None
        new_A.append(region[0])
        new_b.append(region[1])
        t = end - 1  # segments t .. end-2 are now covered
    return regions.extended(new_A, new_b) if new_A else regions


def workspace_halfspaces(env: Environment) -> tuple[np.ndarray, np.ndarray]:
    """The workspace box as A (4, 2), b (4,): {x : A x <= b}."""
    (x0, y0), (x1, y1) = env.workspace
    return np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]), np.array([x1, -x0, y1, -y0])


def segment_separating_regions(env: Environment, verts: np.ndarray, pieces_per_segment: int = 12,
                               margin: float = _MARGIN) -> tuple[RegionSet, np.ndarray]:
    """One convex free region per segment of a trajectory, grown around it.

    verts: (T+1, k, 2) footprint vertices at the knots. Region t holds the convex hull of the
    footprints at knots t and t+1: the workspace box and, for each of the ``pieces_per_segment``
    convex obstacle pieces nearest that hull, the half-plane through the piece's point nearest
    the hull, normal to the nearest-point segment (the piece beyond it, the hull before it) --
    a first-order exact description of the free space around the segment. Returns the regions
    (region t belongs to segment t) and ok (T,) bool: False where the hull touches a piece (that
    segment's region is then the workspace box alone and must not be used).
    """
    verts = np.asarray(verts, float)
    T = len(verts) - 1
    walls_A, walls_b = workspace_halfspaces(env)
    pieces = np.array(obstacle_pieces(env), dtype=object)
    ok = np.ones(T, bool)
    if T == 0:
        return RegionSet((), (), 0.0, 0.0, 0.0, n_iris=0), ok
    if len(pieces) == 0:
        A = tuple(walls_A.copy() for _ in range(T))
        return RegionSet(A, tuple(walls_b.copy() for _ in range(T)), 0.0, 0.0, 0.0, n_iris=0), ok
    pairs = np.concatenate([verts[:-1], verts[1:]], axis=1)  # (T, 2k, 2)
    hulls = point_set_hulls(pairs)
    k = pieces_per_segment
    nrm, off = np.zeros((T, k, 2)), np.zeros((T, k))
    full = np.ones(T, bool)  # rows that need every piece's distance
    if len(pieces) > k + _EXTRA_CANDIDATES:
        # the nearest pieces by bounding-box distance (a lower bound on the distance) first; a row
        # is settled when its k + 1 nearest of those are distinct and nearer than every other
        # piece's bound: then its k nearest pieces, in order, are what sorting all gives
        bounds = shapely.bounds(pieces)
        scale = 1.0 + max(float(np.max(np.abs(pairs))), float(np.max(np.abs(bounds))))
        lb = _box_distances(pairs, bounds) - 1e-9 * scale  # below shapely's distance by far more than its rounding
        cand = np.argpartition(lb, k + _EXTRA_CANDIDATES - 1, axis=1)[:, :k + _EXTRA_CANDIDATES]
        rest = np.ones_like(lb, bool)
        np.put_along_axis(rest, cand, False, axis=1)
        bound = np.min(np.where(rest, lb, np.inf), axis=1)
        d_c, nrm_c, off_c = _nearest_lines(hulls[:, None], pieces[cand], margin)
        order = np.argsort(d_c, axis=1)
        ds = np.take_along_axis(d_c, order, axis=1)[:, :k + 1]
        full = ~(np.all(np.diff(ds, axis=1) > 0, axis=1) & (ds[:, -1] < bound) & (bound > 1e-12))
        j = order[:, :k]
        nrm, off = np.take_along_axis(nrm_c, j[..., None], axis=1), np.take_along_axis(off_c, j, axis=1)
        ok = ds[:, 0] > 1e-12
    rows = np.flatnonzero(full)
    if len(rows):
        dist, n_f, o_f = _nearest_lines(hulls[rows, None], pieces[None, :], margin)  # (R, P)
        ok[rows] = ~(dist <= 1e-12).any(axis=1)
        keep = np.argsort(dist, axis=1)[:, :k]
        if keep.shape[1] < k:  # fewer pieces than k: every piece
            nrm, off = np.zeros((T, keep.shape[1], 2)), np.zeros((T, keep.shape[1]))
        nrm[rows] = np.take_along_axis(n_f, keep[..., None], axis=1)
        off[rows] = np.take_along_axis(o_f, keep, axis=1)
    # rows of two read-only stacks; where the hull touches a piece the walls alone
    A_all = np.concatenate([np.broadcast_to(walls_A, (T, 4, 2)), nrm], axis=1)
    b_all = np.concatenate([np.broadcast_to(walls_b, (T, 4)), off], axis=1)
    A_all.setflags(write=False)
    b_all.setflags(write=False)
    A_out = tuple(A_all[t] if ok[t] else A_all[t, :4] for t in range(T))
    b_out = tuple(b_all[t] if ok[t] else b_all[t, :4] for t in range(T))
    return RegionSet(A_out, b_out, 0.0, 0.0, 0.0, n_iris=0), ok


def _nearest_lines(hulls: np.ndarray, pieces: np.ndarray, margin: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distance (R, C), unit normal (R, C, 2) from hull to piece and offset (R, C) of the
    half-plane through the piece's nearest point, for hulls and pieces broadcast to (R, C)."""
    lines = shapely.shortest_line(hulls, pieces)
    R, C = lines.shape
    xy = shapely.get_coordinates(lines.ravel()).reshape(R, C, 2, 2)
    d = xy[:, :, 1] - xy[:, :, 0]
    dist = np.linalg.norm(d, axis=-1)
    nrm = d / np.where(dist > 0, dist, 1.0)[..., None]
    return dist, nrm, np.sum(nrm * xy[:, :, 1], axis=-1) - margin


def _box_distances(pts: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """(M, P) distance between the bounding box of each point set pts (M, k, 2) and each box
    bounds (P, 4) = (xmin, ymin, xmax, ymax): at most the distance between what they hold."""
    lo, hi = pts.min(axis=1)[:, None], pts.max(axis=1)[:, None]
    dx = np.maximum(0.0, np.maximum(bounds[:, 0] - hi[..., 0], lo[..., 0] - bounds[:, 2]))
    dy = np.maximum(0.0, np.maximum(bounds[:, 1] - hi[..., 1], lo[..., 1] - bounds[:, 3]))
    return np.hypot(dx, dy)
