"""Seed paths: homotopy classes over the visibility graph, OMPL RRT, resampling."""

import math

import numpy as np
import pytest
import shapely

from chddp_opt.environment import Environment
from chddp_opt.paths import resample
from chddp_opt.seeds import SeedPath, homotopy_paths, path_is_free, rrt_path, winding_angles

INFL = 0.3


@pytest.fixture(scope="module")
def env():
    # two blocks between start (1, 5) and goal (9, 5)
    return Environment.from_lists(
        [[0, 0], [10, 10]], [[[3, 3], [4, 3], [4, 7], [3, 7]], [[6, 3], [7, 3], [7, 7], [6, 7]]]
    )


def _free_exact(env, pts, r):
    """Independent check: the path keeps distance >= r from every obstacle (exact distance)."""
    line = shapely.LineString(pts)
    return all(line.distance(o) >= r * 0.999 for o in env.obstacles)


def test_homotopy_classes_two_obstacles(env):
    paths = homotopy_paths(env, [1, 5], [9, 5], INFL, k=4)
    assert len(paths) >= 3
    sigs = [p.signature for p in paths]
    assert len(set(sigs)) == len(sigs)
    lengths = [p.length for p in paths]
    assert lengths == sorted(lengths)
    for p in paths:
        assert isinstance(p, SeedPath) and p.source == "visibility"
        assert np.allclose(p.points[0], [1, 5]) and np.allclose(p.points[-1], [9, 5])
        assert path_is_free(env, p.points, INFL)
        assert _free_exact(env, p.points, INFL)
        assert p.length == pytest.approx(np.sum(np.linalg.norm(np.diff(p.points, axis=0), axis=1)))
        assert len(p.signature) == 2
    # the shortest two pass above or below both blocks; the taut path hugs the inflated corners:
    # longer than the polyline through (3, 2.7), (7, 2.7), shorter than through (2.7, 2.7), (7.3, 2.7)
    assert paths[0].length == pytest.approx(paths[1].length, rel=1e-9)
    assert 2 * math.hypot(2.0, 2.3) + 4.0 < paths[0].length < 2 * math.hypot(1.7, 2.3) + 4.6
    # the third class passes between the blocks: it winds opposite ways around them
    w = np.sign(paths[2].signature)
    assert w[0] == -w[1]


def test_signature_is_a_homotopy_invariant(env):
    refs = np.array([[3.5, 5.0], [6.5, 5.0]])
    above1 = np.array([[1, 5], [3, 8], [7, 8], [9, 5]])
    above2 = np.array([[1, 5], [2, 9], [5, 9.5], [8, 9], [9, 5]])
    below = np.array([[1, 5], [3, 2], [7, 2], [9, 5]])
    a1, a2, b = (winding_angles(p, refs) for p in (above1, above2, below))
    assert np.allclose(a1, a2)
    assert np.allclose(np.abs(a1 - b), 2 * np.pi)


def test_straight_line_when_visible(env):
    paths = homotopy_paths(env, [1, 1], [9, 1], INFL, k=3)
    assert len(paths) >= 1
    assert paths[0].points.shape == (2, 2)
    assert paths[0].length == pytest.approx(8.0)


def test_start_in_collision_raises(env):
    with pytest.raises(ValueError, match="start"):
        homotopy_paths(env, [3.5, 5.0], [9, 5], INFL)


def test_rrt_valid_and_reproducible(env):
    a = rrt_path(env, [1, 5], [9, 5], INFL, seed=3, time_limit=2.0)
    b = rrt_path(env, [1, 5], [9, 5], INFL, seed=3, time_limit=2.0)
    assert a is not None and b is not None and a.source == "rrt"
    assert np.array_equal(a.points, b.points)
    assert np.allclose(a.points[0], [1, 5]) and np.allclose(a.points[-1], [9, 5])
    assert path_is_free(env, a.points, INFL) and _free_exact(env, a.points, INFL)
    assert len(a.signature) == 2


def test_rrt_unsolvable_returns_none():
    # a wall across the whole workspace separates start and goal
    env = Environment.from_lists([[0, 0], [10, 10]], [[[4, 0], [5, 0], [5, 10], [4, 10]]])
    assert rrt_path(env, [1, 5], [9, 5], 0.1, seed=0, time_limit=0.2) is None
    assert homotopy_paths(env, [1, 5], [9, 5], 0.1) == []


def test_resample():
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 3.0]])
    r = resample(pts, 5)
    assert r.shape == (5, 2)
    assert np.allclose(r, [[0, 0], [1, 0], [1, 1], [1, 2], [1, 3]])
    assert np.allclose(resample(np.array([[2.0, 2.0], [2.0, 2.0]]), 3), [[2, 2]] * 3)
    assert resample(pts, 1).shape == (1, 2)


# ---------------------------------------------------------------------------------------------
# the reduced (bitangent) visibility graph


def _field(n, seed=0):
    from chddp_opt.bench import obstacle_field

    p = obstacle_field(seed, n)
    return p.environment(), np.asarray(p.start[:2]), np.asarray(p.goal[:2]), p.make_system().circumradius + 0.15


@pytest.mark.parametrize("n, seed", [(8, 0), (15, 1), (15, 2)])
def test_bitangent_graph_keeps_every_homotopy_class(n, seed):
    """The reduced graph finds the same k shortest classes as the full visibility graph (same
    signatures; lengths equal up to the 1 % node shell the full graph may cut through)."""
    env, s, g, infl = _field(n, seed)
    fast = homotopy_paths(env, s, g, infl, k=4)
    full = homotopy_paths(env, s, g, infl, k=4, bitangent=False)
    assert len(fast) == len(full) == 4
    assert [p.signature for p in fast] == [p.signature for p in full]
    for a, b in zip(fast, full):
        assert a.length == pytest.approx(b.length, rel=1e-4)
        assert a.length >= b.length - 1e-12  # the full graph is a superset
        assert _free_exact(env, a.points, infl)


def test_bitangent_pairs_match_a_direct_tangency_check():
    """The angle-residue test equals the definition: both ring neighbours of each corner end on
    one side of the segment's line (random convex corners in both orientations)."""
    from chddp_opt.seeds import _bitangent_pairs

    rng = np.random.default_rng(5)
    V = 60
    nodes = rng.uniform(0, 10, (V, 2))
    ang = rng.uniform(0, 2 * np.pi, V - 2)
    turn = rng.uniform(0.05, 2.5, V - 2) * rng.choice([-1, 1], V - 2)
    e1 = np.column_stack([np.cos(ang), np.sin(ang)])
    e2 = np.column_stack([np.cos(ang + turn), np.sin(ang + turn)])
    prv, nxt = nodes[2:] - 0.3 * e1, nodes[2:] + 0.3 * e2
    ii, jj = _bitangent_pairs(nodes, prv, nxt)
    got = set(zip(ii.tolist(), jj.tolist()))

    def tangent(a, b):
        if a < 2:
            return True
        d, u, v = nodes[b] - nodes[a], prv[a - 2] - nodes[a], nxt[a - 2] - nodes[a]
        c1 = d[0] * u[1] - d[1] * u[0]
        c2 = d[0] * v[1] - d[1] * v[0]
        return c1 * c2 >= 0

    want = {(i, j) for i in range(V) for j in range(i + 1, V) if tangent(i, j) and tangent(j, i)}
    assert got == want
    assert 0 < len(want) < V * (V - 1) // 2 // 2  # the test prunes, and keeps some


def _all_pairs_angle_test(nodes, prv, nxt):
    """The angle-residue test on all V x V pairs at once (how _bitangent_pairs ran before its
    prefilter): the reference its pairs must equal, to the pair."""
    V = len(nodes)
    a, t = np.zeros(V), np.full(V, np.pi)
    e1, e2 = nodes[2:] - prv, nxt - nodes[2:]
    turn = np.arctan2(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0], np.sum(e1 * e2, axis=1))
    a[2:], t[2:] = np.arctan2(e1[:, 1], e1[:, 0]) + np.minimum(turn, 0.0), np.abs(turn)
    theta = np.arctan2(nodes[None, :, 1] - nodes[:, None, 1], nodes[None, :, 0] - nodes[:, None, 0])
    ok = np.mod(theta - a[:, None] + 1e-9, np.pi) <= t[:, None] + 2e-9
    ok &= np.mod(theta - a[None, :] + 1e-9, np.pi) <= t[None, :] + 2e-9
    return np.nonzero(np.triu(ok, 1))


@pytest.mark.parametrize("n", [5, 30])
def test_the_prefilter_drops_no_bitangent_pair(n):
    """On real obstacle corners (buffered squares: collinear neighbours, the tolerance's cases)
    the prefiltered test keeps exactly the pairs of the all-pairs angle test, in its order; and
    the prefilter's count past a full buffer is the count a large buffer gets."""
    from chddp_opt.seeds import _bitangent_pairs, _maybe_tangent, _ring_nodes

    env, s, g, infl = _field(n)
    xy, prv, nxt, _ = _ring_nodes(env, infl * 1.01)
    nodes = np.vstack([s, g, xy])
    ii, jj = _bitangent_pairs(nodes, prv, nxt)
    ri, rj = _all_pairs_angle_test(nodes, prv, nxt)
    assert np.array_equal(ii, ri) and np.array_equal(jj, rj)
    big_i, big_j = np.zeros(len(nodes) ** 2, np.int64), np.zeros(len(nodes) ** 2, np.int64)
    scratch = (np.empty((len(nodes), 4)), np.empty(len(nodes)))
    total = _maybe_tangent(nodes, prv, nxt, big_i, big_j, *scratch)
    small_i, small_j = np.zeros(7, np.int64), np.zeros(7, np.int64)
    assert _maybe_tangent(nodes, prv, nxt, small_i, small_j, *scratch) == total >= len(ii) > 7
    assert np.array_equal(small_i, big_i[:7]) and np.array_equal(small_j, big_j[:7])


def test_seeds_in_a_50_obstacle_field():
    """50 squares: three distinct classes, shortest first, exactly clear of the inflated
    obstacles, through a graph with far fewer edges than node pairs."""
    from chddp_opt.seeds import visibility_graph

    env, s, g, infl = _field(50)
    paths = homotopy_paths(env, s, g, infl, k=3)
    assert len(paths) == 3 and len({p.signature for p in paths}) == 3
    assert [p.length for p in paths] == sorted(p.length for p in paths)
    for p in paths:
        assert _free_exact(env, p.points, infl) and path_is_free(env, p.points, infl)
        assert p.length >= np.linalg.norm(g - s)
    nodes, edges, _ = visibility_graph(env, s, g, infl)
    assert len(edges) < 0.01 * len(nodes) ** 2
