"""Seed paths: homotopy classes over the visibility graph, OMPL RRT, resampling."""

import math

import numpy as np
import pytest
import shapely

from chddp_opt.environment import Environment
from chddp_opt.paths import densify, resample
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
