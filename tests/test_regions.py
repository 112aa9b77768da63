"""IRIS regions: convex, inside the workspace, disjoint from the inflated obstacles; coverage;
the vertex and circle containment tests against shapely."""

import numpy as np
import pytest
import shapely

from chddp_opt.environment import Environment, place_footprint
from chddp_opt.regions import RegionSet, RegionTest, compute_regions, convex_pieces, region_polygon, segment_regions

OBST5 = [
    [[2, 2], [3, 2], [3, 5], [2, 5]],
    [[5, 0], [6, 0], [6, 4], [5, 4]],
    [[5, 6], [8, 6], [8, 7], [5, 7]],
    [[1, 7], [3, 7], [2, 9]],
    [[7, 2], [9, 2], [9, 3], [8, 3], [8, 4.5], [7, 4.5]],  # non-convex (L shape)
]


@pytest.fixture(scope="module")
def env():
    return Environment.from_lists([[0, 0], [10, 10]], OBST5)


@pytest.fixture(scope="module")
def regions(env):
    return compute_regions(env, 0.3, coverage_target=0.9, max_regions=30)


def test_regions_are_valid(env, regions):
    assert isinstance(regions, RegionSet) and len(regions) >= 2
    assert regions.inflation == 0.3 and regions.seconds > 0
    inflated = env.inflated_obstacles(0.3)
    ws = env.shrunk_workspace(0.3)
    for A, b, poly in zip(regions.A, regions.b, regions.polygons()):
        assert A.shape[1] == 2 and b.shape == (A.shape[0],)
        assert poly.area > 0
        # convex: it equals its hull, and vertices satisfy A v <= b
        assert poly.area == pytest.approx(poly.convex_hull.area, rel=1e-9)
        v = np.asarray(poly.exterior.coords)
        assert np.all(v @ A.T - b <= 1e-9)
        assert ws.buffer(1e-9).covers(poly)
        for o in inflated:
            assert not poly.intersects(o)


def test_coverage_reaches_target(env, regions):
    assert regions.coverage >= 0.9
    free = env.free_space(0.3)
    union = shapely.union_all(regions.polygons())
    assert regions.coverage == pytest.approx(union.intersection(free).area / free.area, rel=1e-9)


def test_convex_pieces_partition_nonconvex_polygon():
    poly = shapely.Polygon([[0, 0], [3, 0], [3, 1], [1, 1], [1, 3], [0, 3]])  # L
    pieces = convex_pieces(poly)
    assert 2 <= len(pieces) <= 4
    assert sum(p.area for p in pieces) == pytest.approx(poly.area)
    assert shapely.union_all(pieces).symmetric_difference(poly).area < 1e-12
    for p in pieces:
        assert p.area == pytest.approx(p.convex_hull.area)


def test_seed_points_first_and_never_inside_obstacles(env):
    # a seed point inside an obstacle must be skipped, a free one used
    seeds = np.array([[2.5, 3.5], [4.0, 9.0]])
    reg = compute_regions(env, 0.3, seed_points=seeds, coverage_target=0.05, max_regions=3)
    assert len(reg) == 1
    assert region_polygon(reg.A[0], reg.b[0]).covers(shapely.Point(4.0, 9.0))


def test_deterministic_and_cached(env, tmp_path):
    a = compute_regions(env, 0.2, coverage_target=0.7, cache_dir=tmp_path)
    assert not a.from_cache
    assert len(list(tmp_path.glob("*.npz"))) == 1
    b = compute_regions(env, 0.2, coverage_target=0.7, cache_dir=tmp_path)
    assert b.from_cache and len(a) == len(b) and b.coverage == a.coverage
    c = compute_regions(env, 0.2, coverage_target=0.7)
    assert len(c) == len(a)
    for x, y, z in zip(a.A, b.A, c.A):
        assert np.array_equal(x, y) and np.allclose(x, z)
    # a different input is a different key
    compute_regions(env, 0.2, coverage_target=0.6, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 2


def _random_footprints(rng, n):
    """n random convex pentagons (points on a random ellipse) and poses inside the workspace."""
    fps, poses = [], []
    for _ in range(n):
        ang = np.sort(rng.uniform(0, 2 * np.pi, 5))
        ax = rng.uniform(0.05, 0.45, 2)
        fps.append(np.column_stack([ax[0] * np.cos(ang), ax[1] * np.sin(ang)]))
        poses.append([rng.uniform(0.3, 9.7), rng.uniform(0.3, 9.7), rng.uniform(-np.pi, np.pi)])
    return fps, np.array(poses)


def test_vertex_test_agrees_with_shapely(regions):
    rng = np.random.default_rng(0)
    polys = regions.polygons()
    fps, poses = _random_footprints(rng, 400)
    verts = np.stack([place_footprint(fp, p[None])[0] for fp, p in zip(fps, poses)])  # (N, 5, 2)
    M = regions.vertex_membership(verts)
    idx = regions.first_containing(verts)
    truth = np.array([[P.covers(shapely.Polygon(v)) for P in polys] for v in verts])
    assert 0 < truth.any(axis=1).sum() < len(truth)
    assert np.array_equal(M, truth)  # every (footprint, region) pair, not only "in some region"
    for v, i in zip(verts[:50], idx[:50]):
        assert regions.first_containing(v[None])[0] == i
        if i >= 0:
            assert polys[i].covers(shapely.Polygon(v))


def test_circle_test_is_more_conservative(regions):
    rng = np.random.default_rng(1)
    fps, poses = _random_footprints(rng, 400)
    verts = np.stack([place_footprint(fp, p[None])[0] for fp, p in zip(fps, poses)])
    radii = np.array([np.max(np.linalg.norm(fp, axis=1)) for fp in fps])  # circumradius
    vert_ok = regions.vertex_membership(verts).any(axis=1)
    circ_ok = np.array([regions.disc_membership(p[None, :2], r)[0].any() for p, r in zip(poses, radii)])
    # membership() dispatches to the same two tests
    for fp, p in list(zip(fps, poses))[:40]:
        np.testing.assert_array_equal(regions.membership(p[None], fp, RegionTest.VERTICES),
                                      regions.vertex_membership(place_footprint(fp, p[None])))
        np.testing.assert_array_equal(regions.membership(p[None], fp, RegionTest.CIRCLE),
                                      regions.disc_membership(p[None, :2], np.max(np.linalg.norm(fp, axis=1))))
    assert not np.any(circ_ok & ~vert_ok)       # never inside when the vertex test says outside
    assert np.sum(vert_ok & ~circ_ok) > 0       # and strictly more conservative somewhere
    # exact check of the circle test on one region: disk inside its polygon
    polys = regions.polygons()
    for p, r, ok in zip(poses[:60], radii[:60], circ_ok[:60]):
        disk_in = any(P.covers(shapely.Point(p[:2]).buffer(r * 0.999, quad_segs=16)) for P in polys)
        if ok:
            assert disk_in


def test_circle_test_exact_on_a_box():
    reg = RegionSet(A=(np.array([[1.0, 0], [-1, 0], [0, 1], [0, -1]]),),
                    b=(np.array([1.0, 1, 1, 1]),), coverage=1.0, seconds=0.0, inflation=0.0)
    c = np.array([[0.0, 0.0], [0.5, 0.0], [0.5 + 1e-6, 0.0], [0.5 + 1e-10, 0.0]])
    assert reg.disc_membership(c, 0.5)[:, 0].tolist() == [True, True, False, True]
    sq = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
    assert reg.vertex_membership((sq + [0.5, 0.0])[None])[:, 0].tolist() == [True]
    assert reg.vertex_membership((sq + [0.5 + 1e-6, 0.0])[None])[:, 0].tolist() == [False]
    assert reg.first_containing((sq * 10)[None])[0] == -1


def test_separating_region_holds_the_shape_and_no_obstacle():
    """Patch regions (stage 2 uses them where no IRIS region holds a footprint): exact geometry."""
    from chddp_opt.regions import region_polygon, separating_region

    env = Environment.from_lists([[0, 0], [10, 10]], [
        [[2, 2], [6, 2], [6, 3], [3, 3], [3, 6], [2, 6]],  # L shape (non-convex)
        [[7, 6], [9, 6], [9, 8], [7, 8]],
    ])
    rng = np.random.default_rng(0)
    made = 0
    for _ in range(60):
        c, th = rng.uniform(0.5, 9.5, 2), rng.uniform(-np.pi, np.pi)
        box = place_footprint(np.array([[0.3, 0.2], [-0.3, 0.2], [-0.3, -0.2], [0.3, -0.2]]),
                              np.array([[c[0], c[1], th]]))[0]
        shape = shapely.Polygon(box)
        region = separating_region(env, shape)
        collides = any(shape.intersects(o) for o in env.obstacles) or not env.workspace_box.covers(shape)
        assert (region is None) == collides
        if region is None:
            continue
        made += 1
        poly = region_polygon(*region)
        assert poly.buffer(1e-9).covers(shape)
        assert all(poly.intersection(o).area < 1e-12 for o in env.obstacles)
        assert env.workspace_box.buffer(1e-9).covers(poly)
    assert made >= 20


def _two_boxes() -> RegionSet:
    """[0, 2] x [0, 1] and [1, 3] x [0, 1]: they overlap on [1, 2] x [0, 1]."""
    box = lambda x0, x1: (np.array([[1.0, 0], [-1, 0], [0, 1], [0, -1]]), np.array([x1, -x0, 1.0, 0.0]))
    (A1, b1), (A2, b2) = box(0.0, 2.0), box(1.0, 3.0)
    return RegionSet(A=(A1, A2), b=(b1, b2), coverage=1.0, seconds=0.0, inflation=0.0)


def test_segment_regions_by_hand():
    reg = _two_boxes()
    pts = np.array([[0.5, 0.5], [1.5, 0.5], [2.5, 0.5], [3.5, 0.5]])  # last one outside both
    M = reg.vertex_membership(pts[:, None, :])
    assert M.tolist() == [[True, False], [True, True], [False, True], [False, False]]
    # segment 0: only region 0 holds both ends; 1: only region 1; 2: none
    assert segment_regions(M).tolist() == [0, 1, -1]
    # both regions hold both knots of the first segment: the next segment's region is kept
    M2 = reg.vertex_membership(np.array([[1.2, 0.5], [1.8, 0.5], [2.5, 0.5]])[:, None, :])
    assert segment_regions(M2).tolist() == [1, 1]


def test_nearest_padded_and_extended():
    reg = _two_boxes()
    assert reg.nearest(np.array([[-0.5, 0.5], [3.4, 0.5], [1.5, 5.0]])).tolist()[:2] == [0, 1]
    rows = reg.padded(np.array([0, 1, 0]), faces=6, margin=0.1)
    assert rows.shape == (3, 18)
    A = rows[0, :12].reshape(6, 2)
    b = rows[0, 12:]
    np.testing.assert_allclose(A[:4], reg.A[0])
    np.testing.assert_allclose(b[:4], reg.b[0] - 0.1)
    np.testing.assert_allclose(A[4:], 0.0)
    np.testing.assert_allclose(b[4:], 1.0)  # padding rows 0 v - 1 <= 0 hold for every v
    np.testing.assert_array_equal(rows[0], rows[2])
    np.testing.assert_allclose(rows[1, :8].reshape(4, 2), reg.A[1])  # each index its own region's rows
    np.testing.assert_allclose(rows[1, 12:16], reg.b[1] - 0.1)
    big = reg.extended([np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])], [np.array([5.0, -4.0, 1.0, 0.0])])
    assert len(big) == 3 and big.n_iris == 2 and len(reg) == 2
    assert big.vertex_membership(np.array([[[4.5, 0.5]]])).tolist() == [[False, False, True]]


def test_padded_rows_are_each_regions_own_rows_to_the_bit():
    """Regions grouped by face count (how padded builds its rows) give each index exactly the
    rows of its own region, as one region at a time: faces, offsets lowered by the margin,
    padding; a region with more faces than the rows keeps the ones nearest its centroid."""
    rng = np.random.default_rng(5)
    A, b = [], []
    for k in (3, 4, 6, 4, 9, 3, 6, 4):  # regular polygons about random centres: bounded regions
        ang = np.sort(rng.uniform(0, 2 * np.pi, k)) if k > 4 else np.arange(k) * 2 * np.pi / k
        n = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        A.append(n)
        b.append(n @ rng.normal(size=2) + rng.uniform(0.5, 2.0, k))
    reg = RegionSet(A=tuple(A), b=tuple(b), coverage=1.0, seconds=0.0, inflation=0.0)
    index = rng.integers(0, len(A), 40)
    faces, margin = 6, 0.05
    rows = reg.padded(index, faces, margin)
    for n, i in enumerate(index):
        Ai, bi = A[i], b[i] - margin
        if len(bi) > faces:
            centre = np.asarray(region_polygon(Ai, bi).centroid.coords[0])
            keep = np.argsort((bi - Ai @ centre) / np.linalg.norm(Ai, axis=1))[:faces]
            Ai, bi = Ai[keep], bi[keep]
        ref = np.zeros(3 * faces)
        ref[2 * faces:] = 1.0
        ref[:2 * len(bi)] = Ai.ravel()
        ref[2 * faces:2 * faces + len(bi)] = bi
        np.testing.assert_array_equal(rows[n], ref)


@pytest.mark.parametrize("layout", ["random", "grid", "bars"])
def test_segment_regions_use_the_nearest_pieces_in_order(layout):
    """segment_separating_regions among 64 squares (it measures exact distances only to the pieces
    nearest by bounding box, and to all where that cannot settle the k nearest): each region is the
    walls plus the half-planes of the k pieces nearest the segment's hull, nearest first, each
    through that piece's nearest point, normal to the nearest-point segment (exact geometry, one
    shapely query per piece); on a symmetric grid, with equal distances, the k distances held are
    the k smallest."""
    from chddp_opt.regions import segment_separating_regions, workspace_halfspaces

    rng = np.random.default_rng(2)
    if layout == "grid":
        corners = np.array([[x, y] for x in np.arange(1.0, 17, 2) for y in np.arange(1.0, 17, 2)])
        poses = np.column_stack([np.arange(120) / 8 + 1.5, np.full(120, 2.25), np.zeros(120)])  # between rows
    else:
        corners = rng.uniform(0.5, 16, size=(64, 2))
        poses = np.array([8.0, 8.0, 0.0]) + np.cumsum(rng.normal(scale=[0.1, 0.1, 0.05], size=(120, 3)), axis=0)
    shape = np.array([[0, 0], [0.5, 0], [0.5, 0.5], [0, 0.5]])
    polys = [c + shape for c in corners]
    if layout == "bars":  # thin diagonal bars above and below a corridor: boxes reach nearer than the bars
        bar = np.array([[0, 0], [0.1, 0], [1.6, 1.5], [1.5, 1.5]])
        x, y = rng.uniform(0.5, 15, 64), rng.uniform(0.25, 4, 64)
        polys = [[cx, 8.5 + cy] + bar if i % 2 else [cx, 8.5 - cy] + bar * [1, -1]
                 for i, (cx, cy) in enumerate(zip(x, y))]
        poses = np.column_stack([np.linspace(1.5, 15.5, 120), np.full(120, 8.5), np.zeros(120)])
    env = Environment.from_lists([[0, 0], [17, 17]], polys)
    pieces = [shapely.Polygon(np.asarray(o.exterior.coords)) for o in env.obstacles]
    # (dyadic sizes: between two grid rows the distances up and down are exactly equal)
    verts = place_footprint(np.array([[-0.25, -0.125], [0.25, -0.125], [0.25, 0.125], [-0.25, 0.125]]), poses)
    k = 6
    regions, ok = segment_separating_regions(env, verts, k)
    walls_A, walls_b = workspace_halfspaces(env)
    held = 0
    for t in range(len(verts) - 1):
        hull = shapely.MultiPoint(np.vstack([verts[t], verts[t + 1]])).convex_hull
        lines = shapely.get_coordinates(shapely.shortest_line(hull, pieces)).reshape(-1, 2, 2)
        dist = np.linalg.norm(lines[:, 1] - lines[:, 0], axis=-1)
        assert ok[t] == (dist.min() > 1e-12)
        if not ok[t]:
            continue
        A, b = regions.A[t], regions.b[t]
        assert len(A) == 4 + k
        np.testing.assert_array_equal(A[:4], walls_A)
        np.testing.assert_array_equal(b[:4], walls_b)
        planes = [((q - p) / d, (q - p) @ q / d - 1e-7) for (p, q), d in zip(lines, dist)]
        got = []  # the distance of the piece each row is the half-plane of
        for a_r, b_r in zip(A[4:], b[4:]):
            match = [j for j, (nj, oj) in enumerate(planes) if np.allclose(a_r, nj, atol=1e-12)
                     and abs(b_r - oj) <= 1e-9]
            assert match, f"segment {t}: a row that is no piece's half-plane"
            got.append(dist[match[0]])
        assert got == pytest.approx(np.sort(dist)[:k], abs=1e-12)  # the k nearest, nearest first
        # equal distances in the order sorting all of them gives
        np.testing.assert_array_equal(A[4:], [planes[j][0] for j in np.argsort(dist)[:k]])
        assert np.all(np.asarray(hull.exterior.coords) @ A.T <= b + 1e-9)
        held += 1
    assert held >= 40
