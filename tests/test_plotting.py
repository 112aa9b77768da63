"""Plots and animations: files are written atomically, have the expected size/frames and show
what they should (checked on pixels)."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgb
from PIL import Image

from chddp_opt import plotting
from chddp_opt.plotting import (animate_solution, animation_frames, plot_history, plot_solution,
)


class FakeSystem:
    """A box-like system with the attributes of docs/INTERFACES.md (no CasADi)."""

    name = "fake"
    n, m = 3, 2
    n_modes = 2
    mode_labels = ("push left face", "push right face")
    state_labels = ("x", "y", "theta")
    angle_indices = (2,)
    dt = 0.1
    lower = np.zeros((2, 2))
    upper = np.ones((2, 2))
    footprint = np.array([[0.25, 0.25], [-0.25, 0.25], [-0.25, -0.25], [0.25, -0.25]])
    circumradius = float(np.hypot(0.25, 0.25))

    def config(self, xs):
        xs = np.atleast_2d(xs)
        return xs[:, :3].copy()

    def footprint_world(self, x):
        c, s = np.cos(x[2]), np.sin(x[2])
        return self.footprint @ np.array([[c, s], [-s, c]]) + x[:2]

    def contact_point(self, x, mode):
        side = -1.0 if mode == 0 else 1.0
        c, s = np.cos(x[2]), np.sin(x[2])
        return x[:2] + side * 0.25 * np.array([c, s])


class PointSystem(FakeSystem):
    n = 2
    footprint = None
    circumradius = 0.0
    angle_indices = ()

    def config(self, xs):
        xs = np.atleast_2d(xs)
        return np.column_stack([xs[:, 0], xs[:, 1], np.zeros(len(xs))])

    def footprint_world(self, x):
        return np.asarray(x[:2], float).reshape(1, 2)

    def contact_point(self, x, mode):
        return None


WS = ((0.0, 0.0), (10.0, 10.0))
OBSTACLE = np.array([[4.0, 4.0], [6.0, 4.0], [6.0, 6.0], [4.0, 6.0]])
REGION = (np.array([[1.0, 0], [-1, 0], [0, 1], [0, -1]]), np.array([3.0, -1.0, 9.0, -7.0]))  # [1,3]x[7,9]


def _trajectory(T=40):
    t = np.linspace(0, 1, T + 1)
    xs = np.column_stack([1 + 8 * t, 1 + 1.5 * np.sin(3 * t), 0.5 * t])  # stays below the obstacle
    modes = (np.arange(T) >= T // 2).astype(int)
    return xs, modes


def _pixel(fig, ax, x, y):
    """PNG (row, col) of data point (x, y) in a figure laid out as plot_solution lays it out."""
    FigureCanvasAgg(fig)
    fig.canvas.draw()
    px, py = ax.transData.transform((x, y))
    h = fig.bbox.height
    return int(round(h - py)), int(round(px))


def _rgb(img, rc):
    return np.asarray(img.convert("RGB"), float)[rc] / 255.0


def test_plot_solution_writes_valid_png_with_obstacle_and_region_colours(tmp_path):
    xs, modes = _trajectory()
    seeds = [np.array([[1.0, 1.0], [3.0, 2.5], [9.0, 1.5]])]
    kw = dict(regions=[REGION], seed_paths=seeds, xs=xs, modes=modes, system=FakeSystem(),
              title="test")
    out = tmp_path / "sub" / "solution.png"
    assert plot_solution(out, WS, [OBSTACLE], **kw) == str(out)
    assert sorted(p.name for p in out.parent.iterdir()) == ["solution.png"]  # no temp files
    with Image.open(out) as img:
        img.verify()
    img = Image.open(out)
    assert img.format == "PNG" and img.size == (700, 700)

    fig, ax = plotting._solution_figure(WS, [OBSTACLE], **kw)
    obstacle_px = _pixel(fig, ax, 5.0, 5.0)
    region_px = _pixel(fig, ax, 2.0, 8.0)
    free_px = _pixel(fig, ax, 8.0, 8.0)
    np.testing.assert_allclose(_rgb(img, obstacle_px), to_rgb(plotting.OBSTACLE_COLOR), atol=0.02)
    np.testing.assert_allclose(_rgb(img, free_px), to_rgb(plotting.BACKGROUND_COLOR), atol=0.02)
    region = _rgb(img, region_px)
    assert np.abs(region - to_rgb(plotting.BACKGROUND_COLOR)).max() > 0.05  # tinted ...
    assert region[2] > region[0]                                           # ... blue


def test_plot_solution_without_obstacle_is_background_there(tmp_path):
    """The pixel test above can fail: without the obstacle the same pixel is background."""
    out = tmp_path / "empty.png"
    plot_solution(out, WS, [])
    fig, ax = plotting._solution_figure(WS, [])
    img = Image.open(out)
    np.testing.assert_allclose(_rgb(img, _pixel(fig, ax, 5.0, 5.0)),
                               to_rgb(plotting.BACKGROUND_COLOR), atol=0.02)


def test_plot_solution_size_options_and_point_system(tmp_path):
    xs = np.column_stack([np.linspace(1, 9, 11), np.linspace(1, 2, 11)])
    out = plot_solution(tmp_path / "p.png", WS, [OBSTACLE], xs=xs, modes=np.arange(10) % 3,
                        system=PointSystem(), figsize=(4, 3), dpi=50)
    assert Image.open(out).size == (200, 150)


def test_plot_solution_accepts_shapely_obstacles_and_nonconvex(tmp_path):
    from shapely.geometry import Polygon
    u = Polygon([(4, 3), (6, 3), (6, 7), (4, 7), (4, 6), (5, 6), (5, 4), (4, 4)])
    out = plot_solution(tmp_path / "u.png", WS, [u])
    fig, ax = plotting._solution_figure(WS, [u])
    img = Image.open(out)
    np.testing.assert_allclose(_rgb(img, _pixel(fig, ax, 5.5, 5.0)), to_rgb(plotting.OBSTACLE_COLOR),
                               atol=0.02)  # in the U's base
    np.testing.assert_allclose(_rgb(img, _pixel(fig, ax, 4.5, 5.0)),
                               to_rgb(plotting.BACKGROUND_COLOR), atol=0.02)  # in its pocket


def test_region_vertices():
    from chddp_opt.regions import polytope_vertices as region_vertices

    A, b = REGION
    v = region_vertices(A, b)
    assert v.shape == (4, 2)
    assert sorted(map(tuple, np.round(v, 9))) == [(1, 7), (1, 9), (3, 7), (3, 9)]
    # unbounded half-plane x <= 2, clipped to the workspace
    v = region_vertices(np.array([[1.0, 0.0]]), np.array([2.0]), (0, 0, 10, 10))
    assert sorted(map(tuple, np.round(v, 9))) == [(0, 0), (0, 10), (2, 0), (2, 10)]
    # empty: x <= 0 and x >= 1
    assert region_vertices(np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([0.0, -1.0]),
                           (0, 0, 10, 10)) is None


@pytest.mark.parametrize("T,max_frames,expected", [(30, 80, 31), (200, 25, 25), (200, 80, 80)])
def test_animation_frame_count(tmp_path, T, max_frames, expected):
    assert len(animation_frames(T, max_frames)) == expected
    xs, modes = _trajectory(T)
    out = tmp_path / "anim.gif"
    assert animate_solution(out, WS, [OBSTACLE], xs, modes, FakeSystem(), fps=10,
                            max_frames=max_frames) == str(out)
    img = Image.open(out)
    assert img.format == "GIF"
    assert img.n_frames == expected
    assert sorted(p.name for p in tmp_path.iterdir()) == ["anim.gif"]


def test_animation_draws_pusher(tmp_path):
    """The first frame has pusher-coloured pixels next to the box; a point system has none."""
    xs, modes = _trajectory(20)
    pusher = np.array(to_rgb(plotting.PUSHER_COLOR))
    counts = []
    for system in (FakeSystem(), PointSystem()):
        out = tmp_path / f"{type(system).__name__}.gif"
        x = xs if system.n == 3 else xs[:, :2]
        animate_solution(out, WS, [OBSTACLE], x, modes, system, max_frames=5)
        img = Image.open(out)
        assert img.n_frames == 5
        rgb = np.asarray(img.convert("RGB"), float) / 255.0
        counts.append(int(np.sum(np.abs(rgb - pusher).max(axis=2) < 0.08)))
    assert counts[0] > 10 and counts[1] == 0


def test_plot_history(tmp_path):
    hist = [{"iter": i, "cost": 100.0 / (i + 1), "stage": "stage1" if i < 5 else "stage2"}
            for i in range(10)]
    out = plot_history(tmp_path / "h.png", hist, dpi=50)
    img = Image.open(out)
    assert img.format == "PNG" and img.size == (300, 200)
    plot_history(tmp_path / "empty.png", [])
    assert Image.open(tmp_path / "empty.png").size == (600, 400)


def test_failed_write_leaves_no_temp_file(tmp_path, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr("matplotlib.figure.Figure.savefig", boom)
    with pytest.raises(RuntimeError):
        plot_solution(tmp_path / "x.png", WS, [OBSTACLE])
    assert list(tmp_path.iterdir()) == []
