"""PNG figures and GIF animations (the only module that imports matplotlib; Agg backend).

Every writer is atomic: the figure goes to a temporary file in the target's directory, which is then
moved over the target with ``os.replace`` (readers never see a half-written file).

Colours are fixed module constants (``OBSTACLE_COLOR``, ``REGION_COLOR``, ...) so that tests and
users can rely on them; modes use matplotlib's ``tab10`` cycle.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # noqa: E402  (before pyplot)
import numpy as np  # noqa: E402
from matplotlib.animation import PillowWriter  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Polygon as MplPolygon  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

from .files import atomic_path  # noqa: E402
from .regions import polytope_vertices  # noqa: E402

__all__ = ["plot_solution", "animate_solution", "plot_history", "plot_rollouts", "plot_scaling",
           "OBSTACLE_COLOR", "REGION_COLOR", "SEED_COLOR", "START_COLOR", "GOAL_COLOR",
           "BACKGROUND_COLOR", "mode_color"]

OBSTACLE_COLOR = "#4d4d4d"     # solid, opaque
BACKGROUND_COLOR = "#ffffff"   # inside the workspace
OUTSIDE_COLOR = "#e6e6e6"      # figure background outside the workspace
REGION_COLOR = "#4c9be8"       # translucent convex regions
SEED_COLOR = "#8c564b"         # dashed seed paths
START_COLOR = "#2ca02c"
GOAL_COLOR = "#d62728"
PUSHER_COLOR = "#ff7f0e"

Workspace = Any  # ((xmin, ymin), (xmax, ymax)) or an object with .workspace


def mode_color(a: int) -> str:
    """Colour of mode ``a`` (tab10 cycle, skipping the start/goal greens and reds)."""
    cycle = ["#1f77b4", "#9467bd", "#17becf", "#bcbd22", "#e377c2", "#ff7f0e", "#7f7f7f",
             "#8c564b", "#2ca02c", "#d62728"]
    return cycle[int(a) % len(cycle)]


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------

def _bounds(ws: Workspace) -> tuple[float, float, float, float]:
    """(xmin, ymin, xmax, ymax) from ``((xmin, ymin), (xmax, ymax))`` or an object with it."""
    ws = getattr(ws, "workspace", ws)
    (x0, y0), (x1, y1) = np.asarray(ws, float).reshape(2, 2)
    return float(x0), float(y0), float(x1), float(y1)


def _obstacle_rings(obstacles: Sequence[Any] | None) -> list[np.ndarray]:
    """(k, 2) exterior rings from arrays or shapely polygons (multi-polygons are split)."""
    rings: list[np.ndarray] = []
    for o in obstacles or ():
        if hasattr(o, "geoms"):
            rings.extend(_obstacle_rings(list(o.geoms)))
        elif hasattr(o, "exterior"):
            rings.append(np.asarray(o.exterior.coords, float)[:, :2])
        else:
            rings.append(np.asarray(o, float).reshape(-1, 2))
    return rings


def _atomic_save(path: str | os.PathLike, write: Callable[[str], None]) -> str:
    """Call ``write(tmp)`` with a temporary file next to ``path``, then move it over ``path``
    (:func:`chddp_opt.files.atomic_path`)."""
    with atomic_path(path, suffix=Path(path).suffix or ".tmp") as tmp:  # Pillow reads the format from it
        write(str(tmp))
    return str(path)


def _draw_environment(ax, bounds, obstacles) -> None:
    x0, y0, x1, y1 = bounds
    ax.set_facecolor(OUTSIDE_COLOR)
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, facecolor=BACKGROUND_COLOR,
                           edgecolor="black", linewidth=1.5, zorder=0))
    for ring in _obstacle_rings(obstacles):
        ax.add_patch(MplPolygon(ring, closed=True, facecolor=OBSTACLE_COLOR,
                                edgecolor=OBSTACLE_COLOR, linewidth=0.8, alpha=1.0, zorder=3))
    pad = 0.03 * max(x1 - x0, y1 - y0)
    ax.set_xlim(x0 - pad, x1 + pad)
    ax.set_ylim(y0 - pad, y1 + pad)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def _footprint_outline(ax, system, x: np.ndarray, color: str, *, lw: float = 1.0,
                       alpha: float = 0.9, zorder: int = 6, fill: bool = False):
    """Draw the footprint at state x; returns the artist (a polygon or a marker)."""
    verts = np.asarray(system.footprint_world(np.asarray(x, float)), float).reshape(-1, 2)
    if len(verts) >= 3:
        patch = MplPolygon(verts, closed=True, fill=fill, facecolor=color if fill else "none",
                           edgecolor=color, linewidth=lw, alpha=alpha, zorder=zorder)
        ax.add_patch(patch)
        return patch
    (line,) = ax.plot(verts[:, 0], verts[:, 1], "o", color=color, markersize=4, alpha=alpha,
                      zorder=zorder)
    return line


def _mode_label(system, a: int) -> str:
    labels = getattr(system, "mode_labels", None) if system is not None else None
    if labels is not None and 0 <= int(a) < len(labels):
        return str(labels[int(a)])
    return f"mode {int(a)}"


def _positions(xs: np.ndarray, system) -> np.ndarray:
    """(N, 2) positions of states (N, n): ``system.config`` if given, else the first two columns."""
    xs = np.atleast_2d(np.asarray(xs, float))
    if system is not None and hasattr(system, "config"):
        return np.asarray(system.config(xs), float)[:, :2]
    return xs[:, :2]


def _figure(figsize: tuple[float, float], dpi: int) -> tuple[Figure, Any]:
    fig = Figure(figsize=figsize, dpi=dpi)
    ax = fig.add_subplot(1, 1, 1)
    return fig, ax


# --------------------------------------------------------------------------------------------
# solution figure
# --------------------------------------------------------------------------------------------

def _solution_figure(env_workspace: Workspace, obstacles, regions=None, seed_paths=None, xs=None,
                     modes=None, system=None, title: str = "", *, start=None, goal=None,
                     figsize: tuple[float, float] = (7.0, 7.0), dpi: int = 100,
                     footprint_every: int = 10) -> tuple[Figure, Any]:
    bounds = _bounds(env_workspace)
    fig, ax = _figure(figsize, dpi)
    _draw_environment(ax, bounds, obstacles)
    handles: list[Any] = []

    # regions (below obstacles so that obstacle pixels keep their colour)
    n_regions = 0
    if regions is not None and hasattr(regions, "A"):  # a RegionSet
        regions = list(zip(regions.A, regions.b))
    for A, b in regions or ():
        verts = polytope_vertices(A, b, bounds)
        if verts is None:
            continue
        ax.add_patch(MplPolygon(verts, closed=True, facecolor=REGION_COLOR, edgecolor=REGION_COLOR,
                                alpha=0.18, linewidth=0.8, zorder=1))
        n_regions += 1
    if n_regions:
        handles.append(MplPolygon([[0, 0]], facecolor=REGION_COLOR, alpha=0.3,
                                  label=f"regions ({n_regions})"))

    for i, sp in enumerate(seed_paths or ()):
        sp = np.asarray(sp, float).reshape(-1, 2)
        ax.plot(sp[:, 0], sp[:, 1], linestyle="--", color=SEED_COLOR, linewidth=1.2, alpha=0.8,
                zorder=4, label="seed paths" if i == 0 else None)
    if seed_paths:
        handles.append(Line2D([], [], linestyle="--", color=SEED_COLOR, label="seed paths"))

    if xs is not None:
        xs = np.atleast_2d(np.asarray(xs, float))
        P = _positions(xs, system)
        T = len(xs) - 1
        md = np.zeros(max(T, 0), int) if modes is None else np.asarray(modes, int).reshape(-1)
        if T > 0:
            segs = np.stack([P[:-1], P[1:]], axis=1)  # (T, 2, 2)
            for a in np.unique(md[:T]):
                sel = md[:T] == a
                ax.add_collection(LineCollection(segs[sel], colors=mode_color(a), linewidths=2.2,
                                                 zorder=5, capstyle="round"))
                handles.append(Line2D([], [], color=mode_color(a), linewidth=2.2,
                                      label=_mode_label(system, a) if modes is not None
                                      else "trajectory"))
        if system is not None and hasattr(system, "footprint_world"):
            step = max(1, int(footprint_every))
            knots = list(range(0, T + 1, step))
            if knots[-1] != T:
                knots.append(T)
            for k in knots:
                a = md[min(k, T - 1)] if T > 0 else 0
                _footprint_outline(ax, system, xs[k], mode_color(a), lw=0.9, alpha=0.75)
        if start is None:
            start = xs[0]
    if start is None and seed_paths:
        start = np.asarray(seed_paths[0], float).reshape(-1, 2)[0]
    if goal is None and seed_paths:
        goal = np.asarray(seed_paths[0], float).reshape(-1, 2)[-1]
    if goal is None and xs is not None:
        goal = np.atleast_2d(xs)[-1]

    for state, color, marker, label in ((start, START_COLOR, "o", "start"),
                                        (goal, GOAL_COLOR, "*", "goal")):
        if state is None:
            continue
        state = np.asarray(state, float).reshape(-1)
        pos = _positions(state[None, :], system)[0] if len(state) > 2 else state[:2]
        if system is not None and len(state) == getattr(system, "n", -1):
            _footprint_outline(ax, system, state, color, lw=1.8, alpha=1.0, zorder=7)
        ax.plot(pos[0], pos[1], marker, color=color, markersize=11 if marker == "*" else 8,
                markeredgecolor="black", markeredgewidth=0.6, zorder=8)
        handles.append(Line2D([], [], marker=marker, linestyle="none", color=color,
                              markeredgecolor="black", markersize=9, label=label))

    if title:
        ax.set_title(title)
    if handles:
        ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.12),
                  ncol=min(4, len(handles)), fontsize=8, frameon=False)
    fig.subplots_adjust(left=0.1, right=0.97, top=0.93, bottom=0.2)
    return fig, ax


def plot_solution(path: str | os.PathLike, env_workspace: Workspace, obstacles: Sequence[Any],
                  regions: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
                  seed_paths: Sequence[np.ndarray] | None = None, xs: np.ndarray | None = None,
                  modes: np.ndarray | None = None, system: Any = None, title: str = "", *,
                  start: np.ndarray | None = None, goal: np.ndarray | None = None,
                  figsize: tuple[float, float] = (7.0, 7.0), dpi: int = 100,
                  footprint_every: int = 10) -> str:
    """Write a PNG of the environment, regions, seed paths and a trajectory. Returns the path.

    Args:
        path: output PNG (written atomically; parent directories are created).
        env_workspace: ``((xmin, ymin), (xmax, ymax))`` or an object with ``.workspace``.
        obstacles: list of (k, 2) vertex arrays (or shapely polygons), drawn in ``OBSTACLE_COLOR``.
        regions: a :class:`~chddp_opt.regions.RegionSet` or a list of ``(A (r, 2), b (r,))``
            half-space pairs ``A x <= b``, drawn translucent (clipped to the workspace).
        seed_paths: list of (N, 2) polylines, drawn dashed.
        xs: states (T+1, n); positions via ``system.config`` (first two columns without a system).
        modes: (T,) mode of each step; the segment xs[t] -> xs[t+1] gets ``mode_color(modes[t])``
            and the legend reads ``system.mode_labels``.
        system: object with ``config``, ``footprint_world`` and ``mode_labels``
            (docs/INTERFACES.md); footprints are outlined every ``footprint_every`` knots.
        title: figure title.
        start, goal: states (n,) or positions (2,) for the markers; default xs[0] and the last
            point of the first seed path (else xs[-1]).
        figsize, dpi: the PNG is ``figsize * dpi`` pixels (700 x 700 by default).
    """
    fig, _ = _solution_figure(env_workspace, obstacles, regions, seed_paths, xs, modes, system,
                              title, start=start, goal=goal, figsize=figsize, dpi=dpi,
                              footprint_every=footprint_every)
    return _atomic_save(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))


# --------------------------------------------------------------------------------------------
# animation
# --------------------------------------------------------------------------------------------

def animation_frames(T: int, max_frames: int = 80) -> np.ndarray:
    """Knot indices (F,) shown by :func:`animate_solution` for T steps: all T+1 knots, or
    ``max_frames`` evenly spaced ones (always including 0 and T)."""
    if T + 1 <= max_frames:
        return np.arange(T + 1)
    return np.unique(np.round(np.linspace(0, T, max(2, int(max_frames)))).astype(int))


def animate_solution(path: str | os.PathLike, env_workspace: Workspace, obstacles: Sequence[Any],
                     xs: np.ndarray, modes: np.ndarray | None, system: Any, fps: int = 15,
                     max_frames: int = 80, *, title: str = "", goal: np.ndarray | None = None,
                     figsize: tuple[float, float] = (6.0, 6.0), dpi: int = 80) -> str:
    """Write a GIF of the footprint moving along xs (T+1, n) with modes (T,). Returns the path.

    Frames show knots :func:`animation_frames` (T, max_frames) -- at most ``max_frames`` frames.
    Each frame draws the path so far (coloured by mode), the footprint in the current mode's
    colour and, when ``system.contact_point(x, mode)`` is not None, the pusher as a dot with a short
    arrow along the push direction (the contact point's velocity, which equals the pusher's under
    sticking contact; towards the body centre when the box is at rest). A time label makes every
    frame distinct (Pillow merges identical consecutive frames).
    """
    xs = np.atleast_2d(np.asarray(xs, float))
    T = len(xs) - 1
    md = np.zeros(max(T, 1), int) if modes is None else np.asarray(modes, int).reshape(-1)
    if len(md) == 0:
        md = np.zeros(1, int)
    bounds = _bounds(env_workspace)
    P = _positions(xs, system)
    dt = float(getattr(system, "dt", 1.0) or 1.0)
    frames = animation_frames(T, max_frames)
    arrow_len = 0.06 * max(bounds[2] - bounds[0], bounds[3] - bounds[1])

    fig, ax = _figure(figsize, dpi)
    _draw_environment(ax, bounds, obstacles)
    ax.plot(P[:, 0], P[:, 1], color="#bbbbbb", linewidth=1.0, zorder=4)
    if goal is None:
        goal = xs[-1]
    goal = np.asarray(goal, float).reshape(-1)
    if system is not None and len(goal) == getattr(system, "n", -1):
        _footprint_outline(ax, system, goal, GOAL_COLOR, lw=1.5, alpha=0.8, zorder=5)
    gpos = _positions(goal[None, :], system)[0] if len(goal) > 2 else goal[:2]
    ax.plot(gpos[0], gpos[1], "*", color=GOAL_COLOR, markersize=11, markeredgecolor="black",
            markeredgewidth=0.6, zorder=8)
    if title:
        ax.set_title(title)
    fig.subplots_adjust(left=0.12, right=0.97, top=0.92, bottom=0.1)
    dynamic: list[Any] = []

    def contact(k: int, a: int) -> tuple[np.ndarray, np.ndarray] | None:
        fn = getattr(system, "contact_point", None)
        if fn is None:
            return None
        cp = fn(xs[k], int(a))
        if cp is None:
            return None
        cp = np.asarray(cp, float).reshape(2)
        nxt = fn(xs[min(k + 1, T)], int(a))
        d = (np.asarray(nxt, float).reshape(2) - cp) if (nxt is not None and k < T) else np.zeros(2)
        if np.linalg.norm(d) < 1e-9:
            d = P[k] - cp  # at rest: point at the body centre
        nrm = np.linalg.norm(d)
        return cp, (d / nrm if nrm > 1e-12 else np.array([1.0, 0.0]))

    writer = PillowWriter(fps=fps)

    def write(tmp: str) -> None:
        with writer.saving(fig, tmp, dpi):
            for k in frames:
                for art in dynamic:
                    art.remove()
                dynamic.clear()
                a = int(md[min(k, len(md) - 1)])
                if k > 0:
                    segs = np.stack([P[:k], P[1:k + 1]], axis=1)
                    lc = LineCollection(segs, colors=[mode_color(m) for m in md[:k]],
                                        linewidths=2.0, zorder=5)
                    ax.add_collection(lc)
                    dynamic.append(lc)
                if system is not None and hasattr(system, "footprint_world"):
                    dynamic.append(_footprint_outline(ax, system, xs[k], mode_color(a), lw=2.0,
                                                      alpha=0.5, zorder=6, fill=True))
                c = contact(k, a) if system is not None else None
                if c is not None:
                    cp, d = c
                    tail = cp - d * arrow_len
                    dynamic.append(ax.annotate("", xy=cp, xytext=tail, zorder=9,
                                               arrowprops=dict(arrowstyle="->", color=PUSHER_COLOR,
                                                               lw=2.0)))
                    (dot,) = ax.plot(cp[0], cp[1], "o", color=PUSHER_COLOR, markersize=7,
                                     markeredgecolor="black", markeredgewidth=0.5, zorder=10)
                    dynamic.append(dot)
                label = f"t = {k * dt:.1f} s  (knot {k}/{T})  {_mode_label(system, a)}"
                dynamic.append(ax.text(0.02, 0.98, label, transform=ax.transAxes, ha="left",
                                       va="top", fontsize=8, zorder=11,
                                       bbox=dict(facecolor="white", alpha=0.8, edgecolor="none")))
                writer.grab_frame()

    return _atomic_save(path, write)


# --------------------------------------------------------------------------------------------
# optimisation history
# --------------------------------------------------------------------------------------------

def plot_history(path: str | os.PathLike, history: Sequence[dict], *, title: str = "",
                 figsize: tuple[float, float] = (6.0, 4.0), dpi: int = 100) -> str:
    """Line plot of cost against iteration. Returns the path.

    ``history`` is a list of dicts with keys ``'iter'`` and ``'cost'``; an optional ``'stage'``
    (or ``'method'``) key draws one line per stage. Uses a log scale when all costs are positive
    and span more than two decades. An empty history writes an empty, labelled plot.
    """
    fig, ax = _figure(figsize, dpi)
    groups: dict[str, list[tuple[float, float]]] = {}
    for h in history:
        key = str(h.get("stage", h.get("method", "")))
        groups.setdefault(key, []).append((float(h["iter"]), float(h["cost"])))
    costs = [c for g in groups.values() for _, c in g if np.isfinite(c)]
    for i, (key, pts) in enumerate(groups.items()):
        pts_a = np.array(pts)
        ax.plot(pts_a[:, 0], pts_a[:, 1], marker=".", color=mode_color(i),
                label=key if key else None)
    if costs and min(costs) > 0 and max(costs) / min(costs) > 100:
        ax.set_yscale("log")
    if not history:
        ax.text(0.5, 0.5, "no iterations", transform=ax.transAxes, ha="center", va="center")
    if any(k for k in groups):
        ax.legend(fontsize=8)
    ax.set_xlabel("iteration")
    ax.set_ylabel("cost")
    ax.grid(True, alpha=0.3)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return _atomic_save(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))


# --------------------------------------------------------------------------------------------
# method comparison (chddp compare): trajectories side by side, cost bars with error bars
# --------------------------------------------------------------------------------------------

def _draw_mode_path(ax, xs: np.ndarray, modes: np.ndarray | None, system, *,
                    footprint_every: int = 10) -> set[int]:
    """Draw states xs (T+1, n) as segments coloured by modes (T,) and outline the footprint every
    ``footprint_every`` knots (and at the end). Returns the modes drawn."""
    xs = np.atleast_2d(np.asarray(xs, float))
    T = len(xs) - 1
    if T < 0 or len(xs) == 0:
        return set()
    P = _positions(xs, system)
    md = np.zeros(max(T, 0), int) if modes is None else np.asarray(modes, int).reshape(-1)[:T]
    if T > 0:
        segs = np.stack([P[:-1], P[1:]], axis=1)  # (T, 2, 2)
        ax.add_collection(LineCollection(segs, colors=[mode_color(a) for a in md], linewidths=2.0,
                                         zorder=5, capstyle="round"))
    if system is not None and hasattr(system, "footprint_world") and footprint_every > 0:
        knots = list(range(0, T + 1, int(footprint_every)))
        if knots[-1] != T:
            knots.append(T)
        for k in knots:
            a = md[min(k, T - 1)] if T > 0 else 0
            _footprint_outline(ax, system, xs[k], mode_color(a), lw=0.7, alpha=0.6)
    return {int(a) for a in np.unique(md)} if T > 0 else set()


def plot_comparison(path: str | os.PathLike, env_workspace: Workspace, obstacles: Sequence[Any],
                    panels: Sequence[dict], system: Any = None, *, start=None, goal=None,
                    title: str = "", panel_size: float = 4.5, dpi: int = 100,
                    footprint_every: int = 10) -> str:
    """Write a PNG with one panel per method, side by side, on the same environment.

    panels: dicts with ``title`` (str) and ``xs`` ((T+1, n) states, or None / empty for a method
    without a trajectory, drawn as an empty panel saying so) and ``modes`` ((T,) ints: the colour
    of each segment, ``mode_color``). start, goal: states (n,) or positions (2,) drawn in every
    panel. One legend of the modes used, below the panels. Returns the path.
    """
    bounds = _bounds(env_workspace)
    k = max(1, len(panels))
    w, h = bounds[2] - bounds[0], bounds[3] - bounds[1]
    fig = Figure(figsize=(panel_size * k, panel_size * h / max(w, 1e-9) + 1.2), dpi=dpi)
    used: set[int] = set()
    for i, panel in enumerate(panels or [dict(title="", xs=None)]):
        ax = fig.add_subplot(1, k, i + 1)
        _draw_environment(ax, bounds, obstacles)
        xs = panel.get("xs")
        if xs is not None and len(xs):
            used |= _draw_mode_path(ax, xs, panel.get("modes"), system, footprint_every=footprint_every)
        else:
            ax.text(0.5, 0.5, "no trajectory", transform=ax.transAxes, ha="center", va="center",
                    fontsize=10, zorder=9, bbox=dict(facecolor="white", alpha=0.8, edgecolor="none"))
        for state, color, marker in ((start, START_COLOR, "o"), (goal, GOAL_COLOR, "*")):
            if state is None:
                continue
            state = np.asarray(state, float).reshape(-1)
            pos = _positions(state[None, :], system)[0] if len(state) > 2 else state[:2]
            if system is not None and len(state) == getattr(system, "n", -1):
                _footprint_outline(ax, system, state, color, lw=1.4, alpha=1.0, zorder=7)
            ax.plot(pos[0], pos[1], marker, color=color, markersize=10 if marker == "*" else 7,
                    markeredgecolor="black", markeredgewidth=0.6, zorder=8)
        ax.set_title(str(panel.get("title", "")), fontsize=9)
        if i > 0:
            ax.set_ylabel("")
    handles = [Line2D([], [], color=mode_color(a), linewidth=2.2, label=_mode_label(system, a))
               for a in sorted(used)]
    handles += [Line2D([], [], marker="o", linestyle="none", color=START_COLOR, markeredgecolor="black",
                       label="start"),
                Line2D([], [], marker="*", linestyle="none", color=GOAL_COLOR, markeredgecolor="black",
                       markersize=9, label="goal")]
    fig.legend(handles=handles, loc="lower center", ncol=min(6, len(handles)), fontsize=8,
               frameon=False)
    if title:
        fig.suptitle(title)
    fig.subplots_adjust(left=0.06, right=0.98, top=0.88 if title else 0.93, bottom=0.2, wspace=0.25)
    return _atomic_save(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))


def plot_cost_bars(path: str | os.PathLike, groups: Sequence[str], methods: Sequence[str],
                   means: np.ndarray, errors: np.ndarray, *, ylabel: str = "cost",
                   title: str = "", log: bool = False, figsize: tuple[float, float] | None = None,
                   dpi: int = 100) -> str:
    """Grouped bar chart (the CHDDP paper's cost figure): one group per problem, one bar per
    method (colour ``mode_color(j)`` for method j), error bars. Returns the path.

    means, errors: (G, M) for G = len(groups) problems and M = len(methods); NaN means no value
    (no bar, and "n/a" written at its place). errors are drawn as +- error (for example the
    standard error of the mean).
    """
    means = np.asarray(means, float).reshape(len(groups), len(methods))
    errors = np.asarray(errors, float).reshape(len(groups), len(methods))
    G, M = means.shape
    figsize = figsize or (max(5.0, 1.2 + G * (0.5 + 0.45 * M)), 4.2)
    fig, ax = _figure(figsize, dpi)
    width = 0.8 / max(M, 1)
    x = np.arange(G)
    for j, m in enumerate(methods):
        pos = x - 0.4 + width * (j + 0.5)
        ok = np.isfinite(means[:, j])
        err = np.where(np.isfinite(errors[:, j]), errors[:, j], 0.0)
        ax.bar(pos[ok], means[ok, j], width * 0.92, yerr=err[ok], capsize=3, color=mode_color(j),
               edgecolor="black", linewidth=0.5, label=m, zorder=3,
               error_kw=dict(elinewidth=1.0, ecolor="black"))
        for p in pos[~ok]:
            ax.text(p, 0.0, "n/a", rotation=90, ha="center", va="bottom", fontsize=7, zorder=4)
    ax.set_xticks(x)
    ax.set_xticklabels(list(groups), rotation=20 if G > 3 else 0, ha="right" if G > 3 else "center",
                       fontsize=8)
    if log:
        ax.set_yscale("log")
    ax.set_ylabel(ylabel)
    ax.grid(True, axis="y", alpha=0.3, zorder=0)
    ax.legend(fontsize=8, ncol=min(4, M))
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return _atomic_save(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))


# --------------------------------------------------------------------------------------------
# closed-loop rollouts (chddp simulate --plot)
# --------------------------------------------------------------------------------------------

ROLLOUT_OK_COLOR = "#2ca02c"        # goal reached, collision free
ROLLOUT_MISS_COLOR = "#ff7f0e"      # collision free, goal missed
ROLLOUT_COLLISION_COLOR = "#d62728"  # collided (exact check)


def plot_rollouts(path: str | os.PathLike, env_workspace: Workspace, obstacles: Sequence[Any],
                  panels: Sequence[dict], system: Any = None, *, start=None, goal=None,
                  title: str = "", panel_size: float = 4.5, dpi: int = 100, max_paths: int = 200) -> str:
    """Write a PNG with one panel per policy: the rollout spread around the nominal plan.

    panels: dicts with ``title`` (str), ``nominal`` ((T+1, n) planned states, drawn black),
    ``rollouts`` ((N, T'+1, n) simulated states, thin lines; at most ``max_paths`` drawn),
    ``success`` and ``collision`` ((N,) bool): a rollout is green when it succeeded, red when it
    collided (exact check), orange when it missed the goal; its final footprint is outlined in
    the same colour. start, goal: states (n,) drawn in every panel. Returns the path.
    """
    bounds = _bounds(env_workspace)
    k = max(1, len(panels))
    w, h = bounds[2] - bounds[0], bounds[3] - bounds[1]
    fig = Figure(figsize=(panel_size * k, panel_size * h / max(w, 1e-9) + 1.2), dpi=dpi)
    for i, panel in enumerate(panels or [dict(title="")]):
        ax = fig.add_subplot(1, k, i + 1)
        _draw_environment(ax, bounds, obstacles)
        X = np.asarray(panel.get("rollouts", np.zeros((0, 1, 2))), float)
        ok = np.asarray(panel.get("success", np.zeros(len(X), bool)), bool)
        hit = np.asarray(panel.get("collision", np.zeros(len(X), bool)), bool)
        colors = np.where(hit, ROLLOUT_COLLISION_COLOR, np.where(ok, ROLLOUT_OK_COLOR, ROLLOUT_MISS_COLOR))
        for j in range(min(len(X), max_paths)):
            P = _positions(X[j], system)
            ax.plot(P[:, 0], P[:, 1], color=colors[j], linewidth=0.6, alpha=0.35, zorder=4)
            if system is not None and hasattr(system, "footprint_world"):
                _footprint_outline(ax, system, X[j, -1], colors[j], lw=0.5, alpha=0.35, zorder=4)
        nominal = panel.get("nominal")
        if nominal is not None and len(nominal):
            P = _positions(np.asarray(nominal, float), system)
            ax.plot(P[:, 0], P[:, 1], color="black", linewidth=1.4, zorder=6)
        for state, color, marker in ((start, START_COLOR, "o"), (goal, GOAL_COLOR, "*")):
            if state is None:
                continue
            state = np.asarray(state, float).reshape(-1)
            pos = _positions(state[None, :], system)[0] if len(state) > 2 else state[:2]
            ax.plot(pos[0], pos[1], marker, color=color, markersize=10 if marker == "*" else 7,
                    markeredgecolor="black", markeredgewidth=0.6, zorder=8)
        ax.set_title(str(panel.get("title", "")), fontsize=9)
        if i > 0:
            ax.set_ylabel("")
    handles = [Line2D([], [], color="black", linewidth=1.4, label="plan"),
               Line2D([], [], color=ROLLOUT_OK_COLOR, linewidth=1.2, label="success"),
               Line2D([], [], color=ROLLOUT_MISS_COLOR, linewidth=1.2, label="goal missed"),
               Line2D([], [], color=ROLLOUT_COLLISION_COLOR, linewidth=1.2, label="collision")]
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=8, frameon=False)
    if title:
        fig.suptitle(title)
    fig.subplots_adjust(left=0.06, right=0.98, top=0.88 if title else 0.93, bottom=0.2, wspace=0.25)
    return _atomic_save(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))


# --------------------------------------------------------------------------------------------
# scaling study (chddp reproduce): quantities against a size on log-log axes, fitted power laws
# --------------------------------------------------------------------------------------------

def plot_scaling(path: str | os.PathLike, panels: Sequence[dict], *, title: str = "",
                 panel_size: tuple[float, float] = (4.4, 3.6), dpi: int = 100) -> str:
    """Write a PNG with one axes per panel, side by side: series against a size, with fitted
    power laws. Returns the path.

    panels: dicts with ``sizes`` ((K,) positive numbers), ``series`` ({label: (K,) values}; NaN or
    non-positive values are left out on log axes), ``xlabel``, ``ylabel``, ``title`` (str),
    ``log`` (bool, default True: log-log axes) and ``fit`` ({label: exponent p} for series to draw
    a dashed least-squares line ``c size^p`` through, in log space; the legend shows p).
    """
    k = max(1, len(panels))
    fig = Figure(figsize=(panel_size[0] * k, panel_size[1]), dpi=dpi)
    for i, panel in enumerate(panels or [dict(sizes=[], series={})]):
        ax = fig.add_subplot(1, k, i + 1)
        sizes = np.asarray(panel.get("sizes", []), float)
        log = bool(panel.get("log", True))
        fits = panel.get("fit", {}) or {}
        for j, (label, values) in enumerate((panel.get("series") or {}).items()):
            v = np.asarray(values, float)
            ok = np.isfinite(v) & np.isfinite(sizes) & ((v > 0) & (sizes > 0) if log else True)
            color = mode_color(j)
            p = fits.get(label)
            shown = f"{label} (p = {p:.2f})" if p is not None else label
            ax.plot(sizes[ok], v[ok], "o-", color=color, linewidth=1.4, markersize=4, label=shown, zorder=3)
            if p is not None and ok.sum() >= 2:
                x, y = np.log(sizes[ok]), np.log(v[ok])
                c = float(np.mean(y - p * x))  # the intercept of the fixed-slope least-squares line
                xx = np.linspace(x.min(), x.max(), 20)
                ax.plot(np.exp(xx), np.exp(c + p * xx), "--", color=color, linewidth=1.0, alpha=0.8, zorder=2)
        if log:
            from matplotlib.ticker import NullFormatter, ScalarFormatter

            ax.set_xscale("log")
            ax.set_yscale("log")
            if len(sizes):  # label the measured sizes themselves, not powers of ten
                ax.set_xticks(sizes[np.isfinite(sizes) & (sizes > 0)])
                ax.xaxis.set_major_formatter(ScalarFormatter())
                ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel(str(panel.get("xlabel", "")))
        ax.set_ylabel(str(panel.get("ylabel", "")))
        ax.set_title(str(panel.get("title", "")), fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        if panel.get("series"):
            ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _atomic_save(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))
