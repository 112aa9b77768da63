"""Exact collision check and environment geometry against hand-computed values."""

import math

import numpy as np
import pytest
import shapely

from chddp_opt.environment import (CollisionReport, Environment, check_trajectory, place_footprint,
                                  point_set_hulls)

SQUARE = np.array([[-0.25, -0.25], [0.25, -0.25], [0.25, 0.25], [-0.25, 0.25]])


@pytest.fixture
def env():
    # a thick block and a thin wall (x in [6, 6.05], y in [2, 8])
    return Environment.from_lists(
        [[0, 0], [10, 10]],
        [[[3, 0], [4, 0], [4, 6], [3, 6]], [[6, 2], [6.05, 2], [6.05, 8], [6, 8]]],
    )


def test_from_lists_errors_name_the_obstacle():
    ok = [[0, 0], [1, 0], [0, 1]]
    with pytest.raises(ValueError, match=r"^obstacles\[2\]: polygon is self-intersecting$"):
        Environment.from_lists([[0, 0], [5, 5]], [ok, ok, [[0, 0], [1, 1], [1, 0], [0, 1]]])
    with pytest.raises(ValueError, match=r"obstacles\[1\]: .*degenerate"):
        Environment.from_lists([[0, 0], [5, 5]], [ok, [[0, 0], [1, 1], [2, 2]]])
    with pytest.raises(ValueError, match=r"obstacles\[0\]: .*at least 3"):
        Environment.from_lists([[0, 0], [5, 5]], [[[0, 0], [1, 1]]])
    with pytest.raises(ValueError, match="workspace"):
        Environment.from_lists([[0, 0], [0, 5]], [])


def test_inflation_contains_true_offset(env):
    r = 0.4
    infl = env.inflated_obstacles(r)
    union = shapely.union_all(infl)
    # every point at distance <= r from an obstacle must be inside the inflated polygons
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 10, size=(4000, 2))
    d = shapely.distance(shapely.union_all(env.obstacles), shapely.points(pts))
    near = pts[d <= r]
    assert len(near) > 50
    assert np.all(shapely.covers(union, shapely.points(near)))
    # and not much more than r: distance of inflated vertices to the obstacles <= r * 1.01
    verts = np.vstack([np.asarray(p.exterior.coords) for p in infl])
    dv = shapely.distance(shapely.union_all(env.obstacles), shapely.points(verts))
    assert dv.max() <= r * 1.01


def test_point_queries(env):
    assert env.point_is_free([1, 1])
    assert not env.point_is_free([3.5, 1])          # inside the block
    assert not env.point_is_free([3, 1])            # on its boundary
    assert env.point_is_free([2, 1], radius=0.99)
    assert not env.point_is_free([2, 1], radius=1.01)
    assert not env.point_is_free([0.2, 5], radius=0.3)   # too close to the workspace edge
    assert math.isclose(env.clearance([2, 7]), math.sqrt(2))  # to the block's corner (3, 6)
    assert math.isclose(env.clearance([5, 9]), 1.0)           # to the top edge
    assert math.isclose(env.clearance([3.5, 1]), -0.5)        # inside: minus the depth
    assert math.isclose(env.clearance([3.2, 3]), -0.2)
    assert math.isclose(env.clearance([-1, 5]), -1.0)         # outside the workspace
    assert math.isclose(env.free_space(0.0).area, 100 - 6 - 0.05 * 6)
    fs = env.free_space(0.5)
    assert fs.covers(shapely.Point(1, 1)) and not fs.covers(shapely.Point(2.6, 1))
    assert not fs.covers(shapely.Point(0.4, 5))  # the workspace shrinks too


def test_pose_inside_obstacle_is_flagged(env):
    poses = np.array([[1.0, 1.0, 0.0], [2.0, 1.0, 0.0], [3.5, 1.0, 0.0], [2.0, 1.0, 0.0]])
    rep = check_trajectory(env, SQUARE, poses)
    assert isinstance(rep, CollisionReport)
    assert not rep.collision_free
    assert rep.first_collision == 2  # the sweep 1 -> 2 collides too; it is blamed on pose 2
    assert rep.min_clearance <= 0


def test_sweep_through_thin_wall_is_flagged(env):
    # both end poses are clear of the wall (x = 6..6.05), the straight step crosses it
    poses = np.array([[5.5, 5.0, 0.0], [6.6, 5.0, 0.0]])
    assert check_trajectory(env, SQUARE, poses[:1]).collision_free
    assert check_trajectory(env, SQUARE, poses[1:]).collision_free
    rep = check_trajectory(env, SQUARE, poses)
    assert not rep.collision_free and rep.first_collision == 1
    assert rep.min_clearance <= 0
    # the same for a point robot
    rep = check_trajectory(env, None, poses)
    assert not rep.collision_free and rep.first_collision == 1


def test_rotation_sweep_is_subdivided():
    # a long thin bar rotating by 90 degrees about its centre; a small obstacle sits where the bar
    # passes only mid-rotation (at 45 degrees), so the end placements and their hull miss it
    env = Environment.from_lists([[-5, -5], [5, 5]],
                                 [[[1.30, 1.30], [1.45, 1.30], [1.45, 1.45], [1.30, 1.45]]])
    bar = np.array([[-2.0, -0.05], [2.0, -0.05], [2.0, 0.05], [-2.0, 0.05]])
    a, b = np.array([[0, 0, 0.0]]), np.array([[0, 0, np.pi / 2]])
    assert check_trajectory(env, bar, a).collision_free
    assert check_trajectory(env, bar, b).collision_free
    hull = shapely.convex_hull(shapely.MultiPoint(np.vstack([place_footprint(bar, a)[0],
                                                             place_footprint(bar, b)[0]])))
    assert not hull.intersects(env.obstacles[0])  # one hull per step would miss it
    rep = check_trajectory(env, bar, np.vstack([a, b]))
    assert not rep.collision_free and rep.first_collision == 1


def test_min_clearance_hand_computed(env):
    # square centred at (2.5, 7.6), no rotation: its corner (2.75, 7.35) vs the block's corner
    # (3, 6) -> hypot(0.25, 1.35); workspace edges are 2.25 (left) and 2.15 (top) away
    rep = check_trajectory(env, SQUARE, np.array([[2.5, 7.6, 0.0]]))
    assert rep.collision_free
    assert math.isclose(rep.min_clearance, math.hypot(0.25, 1.35), rel_tol=1e-12)
    # centred at x = 1.6 (two poses): block edge x = 3 is 3 - 1.85 = 1.15 away, edge x = 0 is 1.35
    poses = np.array([[1.6, 2.0, 0.0], [1.6, 2.5, 0.0]])
    rep = check_trajectory(env, SQUARE, poses)
    assert math.isclose(rep.min_clearance, 3 - 1.85, rel_tol=1e-12)
    # rotated by 45 degrees the half-diagonal sqrt(2)/4 faces the workspace edge at x = 0
    rep = check_trajectory(env, SQUARE, np.array([[1.0, 2.0, np.pi / 4]]))
    assert math.isclose(rep.min_clearance, 1.0 - math.sqrt(2) / 4, rel_tol=1e-12)


def test_leaving_workspace_is_flagged(env):
    rep = check_trajectory(env, SQUARE, np.array([[1.0, 1.0, 0.0], [0.2, 1.0, 0.0]]))
    assert not rep.collision_free and rep.first_collision == 1
    assert math.isclose(rep.min_clearance, -0.05, abs_tol=1e-12)
    # touching the workspace boundary is allowed
    rep = check_trajectory(env, SQUARE, np.array([[0.25, 1.0, 0.0]]))
    assert rep.collision_free and rep.min_clearance == 0.0


def test_random_poses_agree_with_shapely(env):
    rng = np.random.default_rng(1)
    poses = np.column_stack([rng.uniform(0, 10, 300), rng.uniform(0, 10, 300), rng.uniform(-3, 3, 300)])
    ws = env.workspace_box
    for p in poses[:120]:
        poly = shapely.Polygon(place_footprint(SQUARE, p[None])[0])
        truth = ws.covers(poly) and not any(poly.intersects(o) for o in env.obstacles)
        rep = check_trajectory(env, SQUARE, p[None])
        assert rep.collision_free == truth
        assert rep.min_clearance >= 0 if truth else rep.min_clearance <= 0


@pytest.mark.parametrize("footprint", [SQUARE, None], ids=["square", "point"])
def test_verdict_without_clearance_is_the_full_checks(env, footprint):
    """clearance=False (stage 2's line search) gives the full check's verdict on random walks
    that collide at a pose, only in a sweep, leave the workspace or stay free, with no distances."""
    rng = np.random.default_rng(3)
    verdicts = set()
    for _ in range(60):
        start = np.array([rng.uniform(0.5, 9.5), rng.uniform(0.5, 9.5), rng.uniform(-3, 3)])
        steps = rng.normal(scale=[0.15, 0.15, 0.3], size=(rng.integers(2, 40), 3))
        poses = start + np.cumsum(steps, axis=0)
        full = check_trajectory(env, footprint, poses)
        quick = check_trajectory(env, footprint, poses, clearance=False)
        assert quick.collision_free == full.collision_free
        assert math.isnan(quick.min_clearance)
        verdicts.add(full.collision_free)
    assert verdicts == {True, False}
    across = np.array([[5.5, 5.0, 0.0], [6.5, 5.0, 0.0]])  # both poses free, the sweep hits the thin wall
    assert not check_trajectory(env, footprint, across).collision_free
    assert not check_trajectory(env, footprint, across, clearance=False).collision_free


def test_cluttered_walks_agree_with_every_hull_against_every_obstacle():
    """Among 40 obstacles (the check queries only geometries whose box meets an obstacle's box),
    translating walks get the verdict and first collision of testing each step's swept hull
    against each obstacle directly; a footprint touching an obstacle edge to edge collides."""
    rng = np.random.default_rng(5)
    corners = rng.uniform(0.5, 19, size=(40, 2))
    env = Environment.from_lists([[0, 0], [20, 20]], [[c, c + [0.6, 0], c + [0.6, 0.6], c + [0, 0.6]]
                                                      for c in corners])
    seen = set()
    for _ in range(80):
        start = np.array([rng.uniform(1, 19), rng.uniform(1, 19), rng.uniform(-3, 3)])
        steps = rng.normal(scale=0.2, size=(rng.integers(2, 30), 2))
        poses = np.column_stack([start[:2] + np.cumsum(steps, axis=0), np.full(len(steps), start[2])])
        v = place_footprint(SQUARE, poses)
        bad = [not env.workspace_box.covers(shapely.Polygon(v[0]))
               or any(shapely.Polygon(v[0]).intersects(o) for o in env.obstacles)]
        for a, b in zip(v[:-1], v[1:]):
            hull = shapely.MultiPoint(np.vstack([a, b])).convex_hull
            bad.append(not env.workspace_box.covers(hull) or any(hull.intersects(o) for o in env.obstacles))
        rep = check_trajectory(env, SQUARE, poses)
        assert rep.collision_free == (not any(bad))
        assert rep.first_collision == (int(np.argmax(bad)) if any(bad) else None)
        assert check_trajectory(env, SQUARE, poses, clearance=False).collision_free == (not any(bad))
        seen.add(rep.collision_free)
    assert seen == {True, False}
    c = corners[0]
    touching = np.array([[c[0] - 0.25, c[1] + 0.3, 0.0]])  # the square's right edge on the obstacle's left edge
    for clearance in (True, False):
        assert not check_trajectory(env, SQUARE, touching, clearance=clearance).collision_free
        assert not check_trajectory(env, SQUARE, np.vstack([touching - [1, 0, 0], touching]),
                                    clearance=clearance).collision_free


def test_rotating_200_poses_agree_with_dense_shapely(env):
    """A fast rotation needs sub-steps: the sweep check agrees with a dense shapely sampling."""
    t = np.linspace(0, 1, 200)
    poses = np.column_stack([1 + 1.5 * t, 1 + 7 * t, 6 * t])
    rep = check_trajectory(env, SQUARE, poses)
    dense = np.column_stack([np.interp(np.linspace(0, 1, 4000), t, poses[:, i]) for i in range(3)])
    truth = not any(shapely.Polygon(v).intersects(o) for v in place_footprint(SQUARE, dense)
                    for o in env.obstacles)
    assert rep.collision_free == truth


def test_point_set_hulls_are_the_multipoint_hulls_to_the_bit():
    """The hulls from line strings (what the exact sweep check and the separating regions use)
    are GEOS's hulls of the same points as a multipoint, coordinate for coordinate, on random
    sets and on degenerate ones (a knot repeated, collinear points, one point repeated)."""
    rng = np.random.default_rng(3)
    for k in (1, 2, 4):
        pts = rng.normal(size=(400, 2 * k, 2))
        pts[:100, k:] = pts[:100, :k]
        pts[100:200, :, 1] = 2 * pts[100:200, :, 0] + 1
        pts[200:250] = pts[200:250, :1]
        pts[250:300] = np.round(pts[250:300], 1)
        ours, ref = point_set_hulls(pts), shapely.convex_hull(shapely.multipoints(pts))
        assert np.array_equal(shapely.get_type_id(ours), shapely.get_type_id(ref))
        for a, b in zip(ours, ref):
            assert np.array_equal(shapely.get_coordinates(a), shapely.get_coordinates(b))


def test_prepared_union_is_each_threads_own_exact_copy():
    """GEOS's prepared geometries are not safe to share between threads: each thread gets its
    own prepared copy of the union (the same coordinates, the same answers on random segments),
    and the shared union itself stays unprepared."""
    import threading

    env = Environment(((0, 0), (10, 10)), (shapely.box(2, 2, 4, 4), shapely.box(6, 5, 8, 9),
                                           shapely.Polygon([(1, 6), (3, 9), (4, 6.5)])))
    got = {}

    def grab(name):
        got[name] = env.prepared_union(0.25)

    threads = [threading.Thread(target=grab, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    grab("main")
    assert len({id(g) for g in got.values()}) == 3 and env.prepared_union(0.25) is got["main"]
    copies = [k for k in env._cache if isinstance(k, tuple) and k[0] == "prepared union"]
    assert copies == [("prepared union", 0.25, threading.get_ident())]  # the ended threads' went
    union = env.obstacle_union(0.25)
    assert not shapely.is_prepared(union) and all(shapely.is_prepared(g) for g in got.values())
    assert all(shapely.to_wkb(g) == shapely.to_wkb(union) for g in got.values())
    rng = np.random.default_rng(0)
    segs = shapely.linestrings(rng.uniform(0, 10, (500, 2, 2)))
    assert np.array_equal(shapely.intersects(got["main"], segs), shapely.intersects(union, segs))
    assert 50 < shapely.intersects(union, segs).sum() < 450
