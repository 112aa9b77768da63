"""IRIS convex free-space regions (Drake), coverage and containment checks (SPEC section 5).

Each region is an HPolyhedron ``{x : A x <= b}`` in the plane. Regions are computed for the
obstacles inflated by ``inflation`` (a safety margin; 0 is fine for the vertex test, which is exact
for a convex footprint). Two stage-2 containment tests are offered:

* vertex test (`footprints_in_regions`): a convex footprint lies in a convex region iff all of its
  vertices do -- exact, no conservatism;
* circle test (`circles_in_regions`): the centre lies in the region shrunk by the circumradius
  (``A c <= b - r ||a_j||``) -- conservative, since the whole disk holding the footprint must fit.
  It never accepts a footprint the vertex test rejects, and rejects many that fit.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection
from shapely import Polygon
from shapely.ops import unary_union

from .environment import Environment

__all__ = [
    "Regions",
    "compute_regions",
    "region_polygon",
    "convex_pieces",
    "region_index_vertices",
    "region_indices_vertices",
    "footprints_in_regions",
    "circles_in_regions",
    "separating_region",
    "with_regions",
]

TOL = 1e-9
_MARGIN = 1e-7  # regions keep this distance from the inflated obstacles (IRIS is ~1e-6 accurate)
_CACHE_VERSION = "regions-v1"


@dataclass(frozen=True, eq=False)
class Regions:
    """Convex regions ``{x : A[i] x <= b[i]}``.

    A: tuple of (f_i, 2) arrays; b: tuple of (f_i,) arrays.
    coverage: area(union of regions within the free space) / area(free space), in [0, 1].
    seconds: wall time of the IRIS computation (the original one when loaded from the cache).
    inflation: obstacle inflation the regions were computed for.
    from_cache: True when loaded from the disk cache.
    """

    A: tuple[np.ndarray, ...]
    b: tuple[np.ndarray, ...]
    coverage: float
    seconds: float
    inflation: float
    from_cache: bool = False

    def __len__(self) -> int:
        return len(self.A)

    def polygons(self) -> list[Polygon]:
        """Regions as shapely Polygons (empty Polygon for a degenerate region)."""
        return [region_polygon(a, bb) for a, bb in zip(self.A, self.b)]

    def stacked(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All rows stacked: A (F, 2), b (F,), starts (R,) = first row of each region."""
        sizes = np.array([len(bb) for bb in self.b], dtype=int)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(int)
        return np.vstack(self.A), np.concatenate(self.b), starts


# ---------------------------------------------------------------------------- geometry helpers
def region_polygon(A: np.ndarray, b: np.ndarray) -> Polygon:
    """Polygon of the bounded 2-D polyhedron {x : A x <= b} (empty if it has no interior)."""
    A = np.asarray(A, float)
    b = np.asarray(b, float)
    norms = np.linalg.norm(A, axis=1)
    # Chebyshev centre: an interior point for the half-space intersection
    res = linprog(
        c=[0.0, 0.0, -1.0],
        A_ub=np.hstack([A, norms[:, None]]),
        b_ub=b,
        bounds=[(None, None), (None, None), (0.0, None)],
        method="highs",
    )
    if res.status != 0 or res.x[2] <= 1e-12:
        return Polygon()
    c = res.x[:2]
    hs = HalfspaceIntersection(np.hstack([A, -b[:, None]]), c)
    pts = hs.intersections
    hull = ConvexHull(pts)
    return Polygon(pts[hull.vertices])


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


def _separate(A: np.ndarray, b: np.ndarray, pieces: list[Polygon], piece_vertices: list[np.ndarray],
              margin: float) -> np.ndarray:
    """Make every convex obstacle piece lie at least ``margin`` outside {A x <= b}.

    IRIS's separating hyperplanes are only accurate to its solver tolerance (obstacle vertices end
    up ~1e-6 inside the region). For each piece closer than ``margin`` to the region, the face
    that separates it best is shifted inward by the deficit (a tiny shift). Returns b (f,).
    """
    b = b.copy()
    norms = np.linalg.norm(A, axis=1)
    poly = region_polygon(A, b)
    for piece, V in zip(pieces, piece_vertices):            # V: (k, 2)
        if poly.is_empty or shapely.distance(poly, piece) >= margin:
            continue
        sep = np.min(V @ A.T - b, axis=0) / norms          # (f,): signed separation per face
        j = int(np.argmax(sep))
        b[j] -= (margin - sep[j]) * norms[j]
        poly = region_polygon(A, b)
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


def _load(path: Path) -> Regions | None:
    try:
        with np.load(path) as z:
            n = int(z["n"])
            return Regions(
                A=tuple(np.array(z[f"A{i}"]) for i in range(n)),
                b=tuple(np.array(z[f"b{i}"]) for i in range(n)),
                coverage=float(z["coverage"]),
                seconds=float(z["seconds"]),
                inflation=float(z["inflation"]),
                from_cache=True,
            )
    except Exception:  # a corrupt or foreign file: recompute
        return None


def _save(path: Path, reg: Regions) -> None:
    arrays = {f"A{i}": a for i, a in enumerate(reg.A)}
    arrays.update({f"b{i}": bb for i, bb in enumerate(reg.b)})
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
    os.close(fd)
    try:
        with open(tmp, "wb") as f:
            np.savez(f, n=len(reg.A), coverage=reg.coverage, seconds=reg.seconds,
                     inflation=reg.inflation, **arrays)
        os.replace(tmp, path)  # atomic: concurrent runs never read a half-written file
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def compute_regions(
    env: Environment,
    inflation: float,
    seed_points: np.ndarray | None = None,
    coverage_target: float = 0.9,
    max_regions: int = 30,
    seed: int = 0,
    cache_dir: str | os.PathLike | None = None,
) -> Regions:
    """Cover the free space of the obstacles inflated by ``inflation`` with IRIS regions.

    env: environment; inflation: obstacle inflation (>= 0).
    seed_points: (N, 2) points along seed paths, tried first in order (skipped when already
        covered or not free).
    Then seeds greedily at the max-clearance point of the uncovered free space until
    ``coverage >= coverage_target`` or ``max_regions`` regions exist. Deterministic.
    cache_dir: if given, results are stored there as ``<sha256 of the inputs>.npz`` and reused.
    """
    from pydrake.geometry.optimization import HPolyhedron, Iris, IrisOptions, VPolytope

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

    t0 = time.perf_counter()
    free = env.free_space(inflation)
    free_area = free.area
    if free.is_empty or free_area <= 0:
        raise ValueError("free space is empty for this inflation")
    (x0, y0), (x1, y1) = env.workspace
    domain = HPolyhedron.MakeBox([x0 + inflation, y0 + inflation], [x1 - inflation, y1 - inflation])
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
    inflated_union = unary_union(inflated) if inflated else Polygon()
    shapely.prepare(free)

    opts = IrisOptions()
    opts.random_seed = int(seed)
    opts.require_sample_point_is_contained = True

    A_list: list[np.ndarray] = []
    b_list: list[np.ndarray] = []
    polys: list[Polygon] = []
    covered = Polygon()

    def coverage() -> float:
        return float(shapely.intersection(covered, free).area / free_area) if polys else 0.0

    def grow(p: np.ndarray) -> bool:
        """Run IRIS from p; keep the region if it is non-degenerate. Returns True if kept."""
        nonlocal covered
        try:
            hp = Iris(obstacles, np.asarray(p, float), domain, opts)
        except Exception:  # IRIS can fail on a sample right at an obstacle: skip that seed
            return False
        A, b = np.array(hp.A()), np.array(hp.b())
        keep = np.linalg.norm(A, axis=1) > 1e-12
        A, b = A[keep], b[keep]
        b = _separate(A, b, pieces, piece_vertices, _MARGIN)
        poly = region_polygon(A, b)
        if poly.is_empty or poly.area <= 1e-9 * free_area:
            return False
        if polys and shapely.difference(poly, covered).area <= 1e-9 * free_area:
            return False  # adds nothing: count it as a failed seed
        A_list.append(A)
        b_list.append(b)
        polys.append(poly)
        covered = shapely.union(covered, poly)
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
            if len(polys) >= max_regions or coverage() >= coverage_target:
                break
            if usable(p):
                grow(p)

    failures = 0
    blocked = Polygon()  # small disks around seeds that failed, so they are not picked again
    while len(polys) < max_regions and coverage() < coverage_target and failures < 5:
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
    cov = float(shapely.intersection(union, free).area / free_area) if polys else 0.0
    reg = Regions(tuple(A_list), tuple(b_list), cov, time.perf_counter() - t0, float(inflation))
    if path is not None:
        _save(path, reg)
    return reg


# ---------------------------------------------------------------------------- patch regions
def _obstacle_pieces(env: Environment) -> list[Polygon]:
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
    (x0, y0), (x1, y1) = env.workspace
    if not env.workspace_box.covers(shape):
        return None
    A = [np.array([1.0, 0.0]), np.array([-1.0, 0.0]), np.array([0.0, 1.0]), np.array([0.0, -1.0])]
    b = [x1, -x0, y1, -y0]
    for piece in _obstacle_pieces(env):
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


def with_regions(regions: Regions, A_new, b_new) -> Regions:
    """``regions`` plus extra (A, b) regions (coverage is left as computed by IRIS)."""
    return Regions(regions.A + tuple(A_new), regions.b + tuple(b_new), regions.coverage, regions.seconds,
                   regions.inflation, regions.from_cache)


# ---------------------------------------------------------------------------- containment tests
def region_indices_vertices(regions: Regions, verts: np.ndarray, tol: float = TOL) -> np.ndarray:
    """For verts (N, k, 2): index (N,) of the first region holding all k vertices of row n, or -1."""
    verts = np.asarray(verts, dtype=float)
    if verts.ndim == 2:
        verts = verts[None]
    n = verts.shape[0]
    if len(regions) == 0:
        return np.full(n, -1, dtype=int)
    A, b, starts = regions.stacked()
    viol = np.max(verts @ A.T - b, axis=1)                  # (N, F): worst vertex per face
    worst = np.maximum.reduceat(viol, starts, axis=1)       # (N, R): worst face per region
    inside = worst <= tol
    return np.where(inside.any(axis=1), np.argmax(inside, axis=1), -1)


def region_index_vertices(regions: Regions, vertices: np.ndarray, tol: float = TOL) -> int:
    """Index of a region containing all the (k, 2) vertices (the exact test for a convex
    footprint), or -1."""
    return int(region_indices_vertices(regions, np.asarray(vertices, float)[None], tol)[0])


def footprints_in_regions(regions: Regions, verts: np.ndarray, tol: float = TOL) -> np.ndarray:
    """verts (N, k, 2) -> (N,) bool: footprint n lies entirely in some region (vertex test)."""
    return region_indices_vertices(regions, verts, tol) >= 0


def circles_in_regions(regions: Regions, centres: np.ndarray, radius: float,
                       tol: float = TOL) -> np.ndarray:
    """centres (N, 2) -> (N,) bool: the disk of ``radius`` about the centre lies in some region,
    i.e. ``A c <= b - radius * ||A_row||`` for one region (the circumradius-inflation test)."""
    c = np.asarray(centres, dtype=float).reshape(-1, 2)
    if len(regions) == 0:
        return np.zeros(len(c), dtype=bool)
    A, b, starts = regions.stacked()
    viol = c @ A.T - (b - radius * np.linalg.norm(A, axis=1))   # (N, F)
    worst = np.maximum.reduceat(viol, starts, axis=1)            # (N, R)
    return (worst <= tol).any(axis=1)
