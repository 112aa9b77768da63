"""Problem files: YAML -> validated :class:`Problem` (SPEC section 7).

A problem is a system (by registry name, with parameters), a rectangular workspace, polygon
obstacles, a start and a goal state. :func:`load_problem` reads a YAML file, :func:`parse_problem`
validates a mapping; both raise :class:`ProblemError` whose message is one line that starts with the
offending field, for example ``"start: expected 3 numbers (state of box_pushing), got 2"``.

Design choices (documented here and in the README):

* Positions of start and goal are read with the system's ``config`` (the first two state entries
  for every shipped system). Only the *position* is checked against the workspace and obstacles;
  whether the footprint fits is the planner's business.
* Obstacles are stored counter-clockwise (reversed when given clockwise) and without a repeated
  closing vertex; non-convex simple polygons are allowed.
* Numbers may be written as YAML numbers or as exponent strings such as ``1e-3`` (PyYAML reads
  those as strings under YAML 1.1). Booleans are not numbers. ``horizon`` accepts integral floats.
* Duplicate keys in a YAML mapping are an error (PyYAML would silently keep the last one).
* ``goal_tolerance`` may be one number (used for every state entry) or one per state entry; the
  default is 0.1 for the position entries, 0.2 for angles and 0.1 for everything else.
* Every input is bounded (:data:`LIMITS`): file size, YAML nesting and size after aliases are
  expanded (a "billion laughs" document is rejected before it is expanded), list lengths, vertex
  counts, horizon, number of modes and the magnitude of every number, so that no input that passes
  validation makes the pipeline overflow, recurse without bound or run for hours.
* ``system_params`` are checked against the registered defaults' types: a parameter whose default
  is a number must be a number (``"nan"`` is a string, not a number), a list of numbers a list of
  numbers.
* The footprint at the start and goal poses must lie inside the workspace (the robot is in it);
  overlap with obstacles at the start is left to the planner (restoration).
* The problem path must be a regular file (``/dev/zero``, a folder or a FIFO are rejected before
  they are read).
"""

from __future__ import annotations

import math
import os
import re
import reprlib
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import yaml
from shapely.geometry import Point, Polygon, box
from shapely.ops import unary_union
from shapely.validation import explain_validity

from .files import write_text_atomic

__all__ = ["ProblemError", "Problem", "load_problem", "parse_problem", "save_problem",
           "random_problem", "default_goal_tolerance", "ALLOWED_KEYS", "REQUIRED_KEYS", "LIMITS"]

REQUIRED_KEYS = ("system", "workspace", "start", "goal")
ALLOWED_KEYS = ("name", "system", "system_params", "dt", "horizon", "workspace", "start", "goal",
                "goal_tolerance", "mode_switch_cost", "obstacles")

#: Documented input limits (README "Problem files"). Each bounds work or keeps arithmetic finite:
#: the visibility graph grows about as (total vertices)^2.5 (400 vertices: ~6 s, 1000: minutes);
#: 1e4 m coordinates and 1e6 parameters keep every derived area, speed and cost finite in floats.
LIMITS: dict[str, Any] = {
    "file_bytes": 1_000_000,          # size of a problem file
    "yaml_depth": 32,                 # nesting of lists / mappings in the document
    "yaml_values": 100_000,           # values in the document once aliases are expanded
    "name_chars": 200,                # length of name
    "obstacles": 100,                 # number of polygons
    "obstacle_vertices": 100,         # vertices of one polygon
    "total_vertices": 400,            # vertices of all polygons together
    "coordinate": 1e4,                # |x|, |y| of workspace corners and obstacle vertices (m)
    "workspace_extent": 1e-3,         # smallest width and height of the workspace (m)
    "state": 1e4,                     # |entry| of start and goal
    "goal_tolerance": 1e4,            # largest tolerance entry (>= 0)
    "dt": (1e-4, 10.0),               # step length (s)
    "horizon": 2000,                  # steps T (>= 1)
    "mode_switch_cost": 1e6,          # largest cost per switch (>= 0)
    "modes": 16,                      # discrete modes of the system (also integer parameters)
    "param_list": 16,                 # length of a list in system_params (e.g. gears)
    "param_magnitude": (1e-6, 1e6),   # |v| of every non-zero number in system_params
}

DEFAULT_DT = 0.1
POSITION_TOLERANCE = 0.1
ANGLE_TOLERANCE = 0.2
OTHER_TOLERANCE = 0.1


class ProblemError(ValueError):
    """Bad problem input. ``str(err)`` is one line ``"FIELD: what is wrong"``.

    Attributes:
        field: the offending field, e.g. ``"start"``, ``"obstacles[1]"`` or ``"PATH"`` for file
            errors.
        detail: the message without the field.
    """

    def __init__(self, field: str, detail: str):
        # one line, always: control characters (a key "\n" in a YAML mapping) as their escapes
        self.field = "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(field))
        self.detail = " ".join(str(detail).split())  # one line, always
        super().__init__(f"{self.field}: {self.detail}")

    def __reduce__(self):  # picklable (dask ships exceptions between processes)
        return (type(self), (self.field, self.detail))


# --------------------------------------------------------------------------------------------
# the problem
# --------------------------------------------------------------------------------------------

def default_goal_tolerance(n: int, angle_indices: Sequence[int] = (),
                           position_indices: Sequence[int] = (0, 1)) -> np.ndarray:
    """Default per-entry goal tolerance (n,): 0.1 positions, 0.2 angles, 0.1 otherwise."""
    tol = np.full(n, OTHER_TOLERANCE)
    for i in position_indices:
        if 0 <= i < n:
            tol[i] = POSITION_TOLERANCE
    for i in angle_indices:
        if 0 <= i < n:
            tol[i] = ANGLE_TOLERANCE
    return tol


def _frozen(a: Any, shape_tail: tuple[int, ...] = ()) -> np.ndarray:
    arr = np.array(a, dtype=float)
    if shape_tail:
        arr = arr.reshape((-1,) + shape_tail)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, kw_only=True, eq=False)
class Problem:
    """A validated planning problem (use :func:`parse_problem` / :func:`load_problem` to build one).

    Attributes:
        name: problem name (default: the file stem).
        system: registered system name (see ``chddp_opt.systems.available_systems()``).
        system_params: keyword parameters for ``make_system``.
        dt: step length in seconds (default 0.1).
        horizon: number of control steps T, or None (the pipeline picks it from the seed path).
        workspace: ``((xmin, ymin), (xmax, ymax))``.
        start, goal: full states, (n,) read-only arrays; angles in radians.
        goal_tolerance: (n,) per state entry; default 0.1 positions, 0.2 angles, 0.1 otherwise.
        mode_switch_cost: cost per mode switch (>= 0), or None for the system's default.
        obstacles: tuple of (k, 2) read-only arrays, simple polygons, counter-clockwise.
        path: the file it was loaded from, or None.
    """

    name: str
    system: str
    system_params: dict = field(default_factory=dict)
    dt: float = DEFAULT_DT
    horizon: int | None = None
    workspace: tuple[tuple[float, float], tuple[float, float]]
    start: np.ndarray
    goal: np.ndarray
    goal_tolerance: np.ndarray | None = None
    mode_switch_cost: float | None = None
    obstacles: tuple[np.ndarray, ...] = ()
    path: str | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        (x0, y0), (x1, y1) = self.workspace
        set_(self, "workspace", ((float(x0), float(y0)), (float(x1), float(y1))))
        set_(self, "dt", float(self.dt))
        if self.mode_switch_cost is not None:
            set_(self, "mode_switch_cost", float(self.mode_switch_cost))
        set_(self, "system_params", dict(self.system_params or {}))
        start, goal = _frozen(self.start).ravel(), _frozen(self.goal).ravel()
        set_(self, "start", start)
        set_(self, "goal", goal)
        if self.goal_tolerance is None:
            tol = default_goal_tolerance(len(start), _angle_indices_guess(self.system, len(start)))
        else:
            tol = np.broadcast_to(np.asarray(self.goal_tolerance, float), start.shape)
        set_(self, "goal_tolerance", _frozen(tol))
        set_(self, "obstacles", tuple(_frozen(o, (2,)) for o in self.obstacles))

    # -- conveniences ------------------------------------------------------------------------
    @property
    def n(self) -> int:
        """State dimension."""
        return len(self.start)

    def make_system(self):
        """The system object, ``chddp_opt.systems.make_system(system, system_params, dt)``."""
        from chddp_opt.systems import make_system
        return make_system(self.system, dict(self.system_params), self.dt)

    def environment(self):
        """The :class:`chddp_opt.environment.Environment` (workspace + obstacles) of this problem."""
        from chddp_opt.environment import Environment
        return Environment.from_lists([list(c) for c in self.workspace],
                                      [o.tolist() for o in self.obstacles])

    def obstacle_polygons(self) -> list[Polygon]:
        """Obstacles as shapely polygons."""
        return [Polygon(o) for o in self.obstacles]

    def to_dict(self) -> dict:
        """Plain-Python mapping in the problem-file schema; ``parse_problem(p.to_dict())`` == p."""
        d: dict[str, Any] = {
            "name": self.name,
            "system": self.system,
            "system_params": _plain(self.system_params),
            "dt": self.dt,
            "horizon": self.horizon,
            "workspace": [list(self.workspace[0]), list(self.workspace[1])],
            "start": self.start.tolist(),
            "goal": self.goal.tolist(),
            "goal_tolerance": self.goal_tolerance.tolist(),
            "mode_switch_cost": self.mode_switch_cost,
            "obstacles": [o.tolist() for o in self.obstacles],
        }
        return d

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Problem):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return (f"Problem({self.name!r}, system={self.system!r}, n={self.n}, dt={self.dt}, "
                f"horizon={self.horizon}, obstacles={len(self.obstacles)})")


def _plain(v: Any) -> Any:
    """numpy scalars/arrays and tuples -> plain Python (for YAML/JSON)."""
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


def _angle_indices_guess(system: str, n: int) -> tuple[int, ...]:
    """Angle entries of ``system`` from the registry; (2,) for 3-state systems if unavailable."""
    try:
        from chddp_opt.systems import make_system
        return tuple(make_system(system, {}, DEFAULT_DT).angle_indices)
    except Exception:  # registry missing or parameters required: plain heuristic
        return (2,) if n == 3 else ()


# --------------------------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------------------------

_EXP_FLOAT = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)$")


_REPR = reprlib.Repr()
_REPR.maxlist = _REPR.maxdict = _REPR.maxtuple = 4
_REPR.maxstring = _REPR.maxother = 40
_REPR.maxlevel = 3


def _short(v: Any, limit: int = 60) -> str:
    """A short repr: bounded in time and length whatever ``v`` holds (e.g. a huge nested list)."""
    s = _REPR.repr(v)
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _number(v: Any, fld: str, lo: float | None = None, hi: float | None = None) -> float:
    """A finite float from a YAML value, else ProblemError naming ``fld``.

    lo, hi: optional inclusive bounds on the value after conversion."""
    if isinstance(v, bool) or v is None:
        raise ProblemError(fld, f"expected a number, got {_short(v)}")
    if isinstance(v, str):
        if len(v) > 100 or not _EXP_FLOAT.match(v.strip()):
            raise ProblemError(fld, f"expected a number, got {_short(v)}")
    elif not isinstance(v, (int, float, np.integer, np.floating)):
        raise ProblemError(fld, f"expected a number, got {_short(v)}")
    try:
        x = float(v)
    except OverflowError:  # an integer with hundreds of digits
        raise ProblemError(fld, "number too large (beyond 1e308)") from None
    if not math.isfinite(x):
        raise ProblemError(fld, f"must be finite, got {x}")
    if lo is not None and x < lo:
        raise ProblemError(fld, f"must be at least {lo:g}, got {x:g}")
    if hi is not None and x > hi:
        raise ProblemError(fld, f"must be at most {hi:g}, got {x:g}")
    return x


def _is_seq(v: Any) -> bool:
    return isinstance(v, (list, tuple, np.ndarray))


def _vector(v: Any, fld: str, n: int | None = None, what: str = "", bound: float | None = None) -> np.ndarray:
    """A (n,) finite float vector (n = None: any length >= 1); bound: largest |entry|."""
    if not _is_seq(v):
        exp = f"a list of {n} numbers" if n is not None else "a list of numbers"
        raise ProblemError(fld, f"expected {exp}{what}, got {_short(v)}")
    v = list(v)
    if n is not None and len(v) != n:
        raise ProblemError(fld, f"expected {n} numbers{what}, got {len(v)}")
    lo = None if bound is None else -bound
    return np.array([_number(x, f"{fld}[{i}]", lo, bound) for i, x in enumerate(v)], dtype=float)


def _parse_workspace(v: Any) -> tuple[tuple[float, float], tuple[float, float]]:
    fld = "workspace"
    form = "expected [[xmin, ymin], [xmax, ymax]]"
    if not _is_seq(v) or len(v) != 2 or not all(_is_seq(c) and len(c) == 2 for c in v):
        raise ProblemError(fld, f"{form}, got {_short(v)}")
    big = LIMITS["coordinate"]
    (x0, y0), (x1, y1) = [[_number(c, f"{fld}[{i}][{j}]", -big, big) for j, c in enumerate(corner)]
                          for i, corner in enumerate(v)]
    if not x0 < x1:
        raise ProblemError(fld, f"xmin must be < xmax, got xmin={x0:g}, xmax={x1:g}")
    if not y0 < y1:
        raise ProblemError(fld, f"ymin must be < ymax, got ymin={y0:g}, ymax={y1:g}")
    small = LIMITS["workspace_extent"]
    if x1 - x0 < small or y1 - y0 < small:
        raise ProblemError(fld, f"must be at least {small:g} m wide and high, got "
                                f"{x1 - x0:g} x {y1 - y0:g} m")
    return (x0, y0), (x1, y1)


def _parse_polygon(v: Any, fld: str) -> np.ndarray:
    """(k, 2) counter-clockwise simple polygon (k >= 3)."""
    if not _is_seq(v):
        raise ProblemError(fld, f"expected a list of [x, y] vertices, got {_short(v)}")
    if len(v) > LIMITS["obstacle_vertices"] + 1:  # + 1: an explicit closing vertex
        raise ProblemError(fld, f"at most {LIMITS['obstacle_vertices']} vertices per polygon, got {len(v)}")
    big = LIMITS["coordinate"]
    pts = []
    for i, p in enumerate(v):
        if not _is_seq(p) or len(p) != 2:
            raise ProblemError(f"{fld}[{i}]", f"expected a vertex [x, y], got {_short(p)}")
        pts.append([_number(c, f"{fld}[{i}][{j}]", -big, big) for j, c in enumerate(p)])
    arr = np.array(pts, dtype=float).reshape(-1, 2)
    if len(arr) >= 2 and np.array_equal(arr[0], arr[-1]):
        arr = arr[:-1]  # explicit closing vertex
    if len(arr) < 3:
        raise ProblemError(fld, f"a polygon needs at least 3 distinct vertices, got {len(arr)}")
    poly = Polygon(arr)
    if not poly.exterior.is_simple:
        raise ProblemError(fld, f"polygon is self-intersecting{_where(poly)}")
    if poly.area <= 1e-12:
        raise ProblemError(fld, "polygon has zero area (collinear vertices)")
    if not poly.is_valid:
        reason = explain_validity(poly)
        if "self-intersection" in reason.lower():
            raise ProblemError(fld, f"polygon is self-intersecting{_where(poly)}")
        raise ProblemError(fld, f"polygon is not valid: {reason}")
    if not poly.exterior.is_ccw:
        arr = arr[::-1].copy()
    return arr


def _where(poly: Polygon) -> str:
    """' near (x, y)' for the first self-intersection shapely reports, else ''."""
    at = re.search(r"\[([^\]]*)\]", explain_validity(poly))
    if not at:
        return ""
    try:
        return " near (" + ", ".join(f"{float(c):g}" for c in at.group(1).split()) + ")"
    except ValueError:
        return ""


def _position(system_obj: Any, x: np.ndarray) -> np.ndarray:
    """Position (2,) of state x: ``system.config`` when available, else the first two entries."""
    cfg = getattr(system_obj, "config", None)
    if cfg is not None:
        try:
            return np.asarray(cfg(np.asarray(x, float)[None, :]), float)[0, :2]
        except Exception:
            pass
    return np.asarray(x[:2], float)


def _check_free(fld: str, pos: np.ndarray, ws, obstacles: Sequence[np.ndarray]) -> None:
    (x0, y0), (x1, y1) = ws
    if not (x0 <= pos[0] <= x1 and y0 <= pos[1] <= y1):
        raise ProblemError(fld, f"position ({pos[0]:g}, {pos[1]:g}) is outside the workspace "
                                f"[[{x0:g}, {y0:g}], [{x1:g}, {y1:g}]]")
    pt = Point(float(pos[0]), float(pos[1]))
    for i, o in enumerate(obstacles):
        if Polygon(o).intersects(pt):  # boundary counts as inside
            raise ProblemError(fld, f"inside obstacles[{i}]")


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that rejects duplicate mapping keys."""


def _construct_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode, deep: bool = False):
    loader.flatten_mapping(node)
    seen: dict = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        try:
            hash(key)
        except TypeError:
            continue
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark)
        seen[key] = True
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


class _YAMLLimit(yaml.YAMLError):
    """A document beyond LIMITS (too deep, too large once aliases are expanded, recursive)."""


class _LimitedLoader(_UniqueKeyLoader):
    """The safe loader with bounded nesting and bounded size after alias expansion.

    Composition recurses once per nesting level (500 levels exceeded Python's recursion limit),
    so depth is counted there; aliases share nodes, so a 757-byte "billion laughs" document
    composes to a small graph whose *expansion* is huge: its expanded size is computed on the
    graph (memoised, without expanding) before anything is constructed or traversed.
    """

    def __init__(self, stream: str):
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent, index):
        self._depth += 1
        try:
            if self._depth > LIMITS["yaml_depth"]:
                mark = self.peek_event().start_mark
                raise _YAMLLimit(f"nested deeper than {LIMITS['yaml_depth']} levels "
                                 f"(line {mark.line + 1}, column {mark.column + 1})")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def get_single_data(self):
        node = self.get_single_node()
        if node is None:
            return None
        _check_expanded(node)
        return self.construct_document(node)


def _check_expanded(root: yaml.Node) -> None:
    """Raise _YAMLLimit when the document, aliases expanded, exceeds the size or depth limits or
    refers to itself. Iterative and memoised: linear in the number of distinct nodes."""
    size: dict[int, int] = {}
    depth: dict[int, int] = {}
    state: dict[int, int] = {}  # 1: on the current path, 2: done

    def children(n: yaml.Node) -> list:
        if isinstance(n, yaml.SequenceNode):
            return list(n.value)
        if isinstance(n, yaml.MappingNode):
            return [x for pair in n.value for x in pair]
        return []

    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        n, finished = stack.pop()
        k = id(n)
        if finished:
            kids = children(n)
            size[k] = 1 + sum(size[id(c)] for c in kids)
            depth[k] = 1 + max((depth[id(c)] for c in kids), default=0)
            state[k] = 2
            if size[k] > LIMITS["yaml_values"]:
                raise _YAMLLimit(f"more than {LIMITS['yaml_values']} values once aliases are expanded "
                                 f"(line {n.start_mark.line + 1})")
            if depth[k] > LIMITS["yaml_depth"]:
                raise _YAMLLimit(f"nested deeper than {LIMITS['yaml_depth']} levels once aliases are "
                                 f"expanded (line {n.start_mark.line + 1})")
            continue
        if state.get(k) == 2:
            continue
        if state.get(k) == 1:  # an ancestor: the document contains itself
            raise _YAMLLimit(f"recursive alias (line {n.start_mark.line + 1})")
        state[k] = 1
        stack.append((n, True))
        stack.extend((c, False) for c in children(n))


_FILE_KINDS = ((stat.S_ISDIR, "a folder"), (stat.S_ISCHR, "a character device"),
               (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"))


def _read_text(path: str | os.PathLike) -> str:
    """The file's text: a regular file of at most LIMITS["file_bytes"], UTF-8."""
    limit = LIMITS["file_bytes"]
    try:
        # O_NONBLOCK: opening a FIFO must not wait for a writer; fstat then rejects it
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as e:
        raise ProblemError(str(path), f"cannot read: {e.strerror or e}") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = next((name for test, name in _FILE_KINDS if test(mode)), "not a file")
            raise ProblemError(str(path), f"not a regular file ({kind})")
        with os.fdopen(fd, "rb", closefd=False) as fh:
            data = fh.read(limit + 1)  # bounded even if the file grows while read
    except OSError as e:
        raise ProblemError(str(path), f"cannot read: {e.strerror or e}") from None
    finally:
        os.close(fd)
    if len(data) > limit:
        raise ProblemError(str(path), f"file larger than {limit} bytes")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ProblemError(str(path), f"cannot read: not UTF-8 text ({e.reason} at byte {e.start})") from None


# --------------------------------------------------------------------------------------------
# public entry points
# --------------------------------------------------------------------------------------------

def load_problem(path: str | os.PathLike) -> Problem:
    """Read and validate a problem file (SPEC section 7).

    Raises:
        ProblemError: one line; ``"PATH: not valid YAML: ..."`` / ``"PATH: cannot read: ..."`` /
            ``"PATH: not a regular file ..."`` / ``"PATH: not accepted: ..."`` (beyond
            :data:`LIMITS`) for file errors (PATH is the given path), ``"FIELD: ..."`` for
            content errors.
    """
    p = Path(path)
    text = _read_text(path)
    try:
        data = yaml.load(text, Loader=_LimitedLoader)  # noqa: S506 (safe loader subclass)
    except _YAMLLimit as e:
        raise ProblemError(str(path), f"not accepted: {e}") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        problem = getattr(e, "problem", None) or str(e)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        raise ProblemError(str(path), f"not valid YAML: {problem}{where}") from None
    except ValueError as e:  # e.g. an integer beyond Python's 4300-digit conversion limit
        raise ProblemError(str(path), f"not valid YAML: {str(e).splitlines()[0][:100] if str(e) else type(e).__name__}") from None
    except (RecursionError, MemoryError):  # defence in depth: the limits above should prevent it
        raise ProblemError(str(path), "not accepted: document too deep or too large") from None
    return parse_problem(data, name=p.stem, path=str(path))


def parse_problem(mapping: Any, name: str | None = None, path: str | None = None) -> Problem:
    """Validate a problem mapping (as read from YAML) and build a :class:`Problem`.

    Args:
        mapping: the top-level mapping (keys of SPEC section 7).
        name: default name when the mapping has no ``name`` (load_problem passes the file stem).
        path: recorded in ``Problem.path``.

    Raises:
        ProblemError: one line naming the offending field.
    """
    if not isinstance(mapping, Mapping):
        kind = "empty document" if mapping is None else type(mapping).__name__
        raise ProblemError("problem", f"top level must be a mapping, got {kind}")
    unknown = [k for k in mapping if k not in ALLOWED_KEYS]
    if unknown:
        names = ", ".join(k[:30] if isinstance(k, str) else _short(k, 30) for k in unknown[:5])
        names += ", ..." if len(unknown) > 5 else ""
        plural = "s" if len(unknown) > 1 else ""
        raise ProblemError(names, f"unknown key{plural} (allowed: {', '.join(ALLOWED_KEYS)})")
    for k in REQUIRED_KEYS:
        if k not in mapping or mapping[k] is None:
            raise ProblemError(k, "missing")

    # name
    pname = mapping.get("name", None)
    if pname is None:
        pname = name if name is not None else "problem"
    elif not isinstance(pname, (str, int, float)) or isinstance(pname, bool) or str(pname).strip() == "":
        raise ProblemError("name", f"expected a non-empty string, got {_short(pname)}")
    pname = str(pname)
    if len(pname) > LIMITS["name_chars"]:
        raise ProblemError("name", f"at most {LIMITS['name_chars']} characters, got {len(pname)}")
    if any(not c.isprintable() for c in pname):
        raise ProblemError("name", "must not contain control characters or line breaks")

    # system
    sysname = mapping["system"]
    if not isinstance(sysname, str):
        raise ProblemError("system", f"expected a system name, got {_short(sysname)}")
    try:
        from chddp_opt.systems import available_systems, make_system, system_defaults
    except ImportError as e:  # pragma: no cover - only while the registry is being written
        raise ProblemError("system", f"system registry unavailable ({e})") from None
    avail = list(available_systems())
    if sysname not in avail:
        raise ProblemError("system", f"unknown system {_short(sysname, 40)} (available: {', '.join(avail)})")

    params = mapping.get("system_params", None)
    if params is None:
        params = {}
    if not isinstance(params, Mapping):
        raise ProblemError("system_params", f"expected a mapping, got {_short(params)}")
    defaults = system_defaults(sysname)
    checked = {}
    for k, v in params.items():
        if not isinstance(k, str):
            raise ProblemError("system_params", f"keys must be strings, got {_short(k)}")
        name = f"system_params.{k}" if k.isidentifier() else f"system_params[{_short(k, 40)}]"
        checked[k] = _param(v, defaults.get(k, _NO_DEFAULT), name)
    params = checked

    # dt
    dt = mapping.get("dt", None)
    dt = DEFAULT_DT if dt is None else _number(dt, "dt")
    if dt <= 0:
        raise ProblemError("dt", f"must be positive, got {dt:g}")
    lo, hi = LIMITS["dt"]
    if not lo <= dt <= hi:
        raise ProblemError("dt", f"must be in [{lo:g}, {hi:g}] s, got {dt:g}")

    # horizon
    horizon = mapping.get("horizon", None)
    if horizon is not None:
        h = _number(horizon, "horizon")
        if not float(h).is_integer():
            raise ProblemError("horizon", f"must be an integer, got {h:g}")
        if h <= 0:
            raise ProblemError("horizon", f"must be positive, got {h:g}")
        if h > LIMITS["horizon"]:
            raise ProblemError("horizon", f"at most {LIMITS['horizon']} steps, got {h:g}")
        horizon = int(h)

    # mode_switch_cost (SPEC 7: optional, non-negative; None = the system's default)
    switch = mapping.get("mode_switch_cost", None)
    if switch is not None:
        switch = _number(switch, "mode_switch_cost")
        if switch < 0:
            raise ProblemError("mode_switch_cost", f"must be non-negative, got {switch:g}")
        if switch > LIMITS["mode_switch_cost"]:
            raise ProblemError("mode_switch_cost", f"at most {LIMITS['mode_switch_cost']:g}, got {switch:g}")

    try:
        system_obj = make_system(sysname, dict(params), dt)
    except ProblemError:
        raise
    except (ValueError, TypeError, KeyError, ZeroDivisionError, OverflowError) as e:
        msg = str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e)
        raise ProblemError("system_params", msg or type(e).__name__) from None
    n = int(system_obj.n)
    if system_obj.n_modes > LIMITS["modes"]:
        raise ProblemError("system_params", f"{sysname} with these parameters has {system_obj.n_modes} modes; "
                                            f"at most {LIMITS['modes']} are supported")

    ws = _parse_workspace(mapping["workspace"])

    # obstacles
    obs_in = mapping.get("obstacles", None)
    if obs_in is None:
        obs_in = []
    if not _is_seq(obs_in):
        raise ProblemError("obstacles", f"expected a list of polygons, got {_short(obs_in)}")
    if len(obs_in) > LIMITS["obstacles"]:
        raise ProblemError("obstacles", f"at most {LIMITS['obstacles']} polygons, got {len(obs_in)}")
    obstacles = tuple(_parse_polygon(o, f"obstacles[{i}]") for i, o in enumerate(obs_in))
    total = sum(len(o) for o in obstacles)
    if total > LIMITS["total_vertices"]:
        raise ProblemError("obstacles", f"at most {LIMITS['total_vertices']} vertices in all, got {total}")

    what = f" (state of {sysname})"
    start = _vector(mapping["start"], "start", n, what, LIMITS["state"])
    goal = _vector(mapping["goal"], "goal", n, what, LIMITS["state"])
    for fld, x in (("start", start), ("goal", goal)):
        _check_free(fld, _position(system_obj, x), ws, obstacles)
        _check_footprint_inside(fld, system_obj, x, ws)

    tol_in = mapping.get("goal_tolerance", None)
    if tol_in is None:
        tol = default_goal_tolerance(n, tuple(getattr(system_obj, "angle_indices", ())),
                                     _position_indices(system_obj))
    elif _is_seq(tol_in):
        tol = _vector(tol_in, "goal_tolerance", n, what)
    else:
        tol = np.full(n, _number(tol_in, "goal_tolerance"))
    for i, t in enumerate(tol):
        fld = f"goal_tolerance[{i}]" if _is_seq(tol_in) else "goal_tolerance"
        if t < 0:
            raise ProblemError(fld, f"must be non-negative, got {t:g}")
        if t > LIMITS["goal_tolerance"]:
            raise ProblemError(fld, f"at most {LIMITS['goal_tolerance']:g}, got {t:g}")

    return Problem(name=pname, system=sysname, system_params=params, dt=dt, horizon=horizon,
                   workspace=ws, start=start, goal=goal, goal_tolerance=tol,
                   mode_switch_cost=switch, obstacles=obstacles, path=path)


def _check_footprint_inside(fld: str, system_obj: Any, x: np.ndarray, ws) -> None:
    """The footprint at state x lies inside the workspace (boundary allowed)."""
    try:
        fp = np.asarray(system_obj.footprint_world(x), float)
    except Exception:  # noqa: BLE001 - a user system without footprint helpers: position only
        return
    (x0, y0), (x1, y1) = ws
    eps = 1e-9 * max(1.0, abs(x0), abs(x1), abs(y0), abs(y1))
    if fp.size and (fp[:, 0].min() < x0 - eps or fp[:, 0].max() > x1 + eps
                    or fp[:, 1].min() < y0 - eps or fp[:, 1].max() > y1 + eps):
        raise ProblemError(fld, f"the footprint of {system_obj.name} at this pose leaves the workspace "
                                f"[[{x0:g}, {y0:g}], [{x1:g}, {y1:g}]]")


_NO_DEFAULT = object()


def _param(v: Any, default: Any, fld: str, depth: int = 0) -> Any:
    """A system parameter checked against the type of its registered default.

    Numbers (default int/float): a finite number (exponent strings accepted, other strings not)
    of magnitude 0 or within LIMITS["param_magnitude"]; integers (counts such as ``modes``) at
    most LIMITS["modes"]. Lists: at most LIMITS["param_list"] entries, each checked against the
    default's first entry. Strings and booleans must match a string / boolean default. Unknown
    names are left to ``make_system`` (which rejects them), values still checked generically.
    """
    if depth > 4:
        raise ProblemError(fld, "nested too deeply")
    if isinstance(default, bool) or isinstance(v, bool):
        if isinstance(default, bool) and isinstance(v, bool):
            return v
        if default is _NO_DEFAULT and isinstance(v, bool):
            return v
        raise ProblemError(fld, f"expected {'true or false' if isinstance(default, bool) else 'a number'}, "
                                f"got {_short(v)}")
    if isinstance(default, str):
        if not isinstance(v, str) or len(v) > 100:
            raise ProblemError(fld, f"expected a short string, got {_short(v)}")
        return v
    if isinstance(default, (int, float)) and (_is_seq(v) or isinstance(v, Mapping)):
        raise ProblemError(fld, f"expected a number, got {_short(v)}")
    if _is_seq(v) or _is_seq(default):
        if not _is_seq(v):
            raise ProblemError(fld, f"expected a list, got {_short(v)}")
        if len(v) > LIMITS["param_list"]:
            raise ProblemError(fld, f"at most {LIMITS['param_list']} entries, got {len(v)}")
        item = default[0] if _is_seq(default) and len(default) else _NO_DEFAULT
        return [_param(x, item, f"{fld}[{i}]", depth + 1) for i, x in enumerate(v)]
    if isinstance(v, Mapping):
        if len(v) > LIMITS["param_list"]:
            raise ProblemError(fld, f"at most {LIMITS['param_list']} entries, got {len(v)}")
        return {str(k): _param(x, _NO_DEFAULT, f"{fld}.{k}", depth + 1) for k, x in v.items()}
    if isinstance(v, str) and default is _NO_DEFAULT and not _EXP_FLOAT.match(v.strip()):
        if len(v) > 100:
            raise ProblemError(fld, f"expected a short string, got {_short(v)}")
        return v
    x = _number(v, fld)
    lo, hi = LIMITS["param_magnitude"]
    if x != 0 and not lo <= abs(x) <= hi:
        raise ProblemError(fld, f"magnitude must be 0 or in [{lo:g}, {hi:g}], got {x:g}")
    if isinstance(default, int) and float(x).is_integer():
        if abs(x) > LIMITS["modes"]:  # integer parameters are counts (modes): bounded work
            raise ProblemError(fld, f"at most {LIMITS['modes']}, got {x:g}")
        return int(x)
    return int(v) if isinstance(v, (int, np.integer)) and not isinstance(default, float) else x


def _position_indices(system_obj: Any) -> tuple[int, ...]:
    pose = getattr(system_obj, "pose", None)
    if pose is not None and len(pose) >= 2:
        return tuple(int(i) for i in pose[:2] if i is not None)
    return (0, 1)


def save_problem(problem: Problem, path: str | os.PathLike) -> None:
    """Write ``problem`` as a YAML problem file, atomically (temp file + os.replace)."""
    path = Path(path)
    d = problem.to_dict()
    for key in ("horizon", "mode_switch_cost"):  # absent = chosen by the pipeline / system
        if d[key] is None:
            del d[key]
    text = yaml.safe_dump(d, sort_keys=False, default_flow_style=None)
    write_text_atomic(path, text, mode=0o600)  # the permissions it has always had


# --------------------------------------------------------------------------------------------
# random problems
# --------------------------------------------------------------------------------------------

RANDOM_CLEARANCE = 0.8   # m: obstacle-free disc around start and goal positions
RANDOM_CORRIDOR = 1.2    # m: start and goal stay connected through corridors at least this wide


def random_problem(seed: int, system: str = "box_pushing", n_obstacles: int = 6,
                   size: float = 10.0, *, system_params: Mapping | None = None,
                   dt: float = DEFAULT_DT, horizon: int | None = None) -> Problem:
    """A reproducible random cluttered problem on the workspace ``[[0, 0], [size, size]]``.

    Start lies near a corner (chosen by the seed) and the goal near the opposite corner (about 12%
    of ``size`` in from the walls, jittered). Obstacles are randomly rotated rectangles and convex
    polygons (edge ~0.06-0.2 ``size``), 70% of them centred near the start-goal diagonal, rejected
    until

    * every obstacle keeps at least ``RANDOM_CLEARANCE`` (0.8 m) from the start and goal positions,
    * obstacles are at least 0.3 m thick and at least ``RANDOM_CORRIDOR`` (1.2 m) apart,
    * start and goal stay connected through the free space eroded by ``RANDOM_CORRIDOR / 2``
      (i.e. a disc of diameter 1.2 m can travel from start to goal).

    Angle entries of start/goal (``system.angle_indices``) are uniform in [-pi, pi); other
    non-position entries are 0. Uses ``numpy.random.default_rng(seed)`` only, so the same seed
    gives the same problem. Fewer than ``n_obstacles`` are placed if the clutter cannot be met
    after many tries (never happens with the defaults for seeds 0-299).
    """
    from chddp_opt.systems import make_system

    rng = np.random.default_rng(seed)
    size = float(size)
    params = dict(system_params or {})
    sysobj = make_system(system, dict(params), dt)
    n = int(sysobj.n)
    pos_idx = _position_indices(sysobj)
    angles = tuple(getattr(sysobj, "angle_indices", ()))

    margin = 0.12 * size
    corner = int(rng.integers(4))
    cx, cy = corner & 1, corner >> 1
    s_xy = np.array([margin if cx == 0 else size - margin, margin if cy == 0 else size - margin])
    g_xy = size - s_xy
    wall = min(RANDOM_CLEARANCE, 0.25 * size)  # start/goal keep this far from the walls
    s_xy = np.round(np.clip(s_xy + rng.uniform(-0.3, 0.3, 2) * margin, wall, size - wall), 3)
    g_xy = np.round(np.clip(g_xy + rng.uniform(-0.3, 0.3, 2) * margin, wall, size - wall), 3)

    def state(xy: np.ndarray) -> np.ndarray:
        x = np.zeros(n)
        x[pos_idx[0]], x[pos_idx[1]] = xy
        for i in angles:
            x[i] = round(float(rng.uniform(-np.pi, np.pi)), 4)
        return x

    start, goal = state(s_xy), state(g_xy)
    ws = box(0.0, 0.0, size, size)
    s_pt, g_pt = Point(*s_xy), Point(*g_xy)
    half = RANDOM_CORRIDOR / 2

    def connected(polys: list[Polygon]) -> bool:
        free = ws.buffer(-half, join_style=2)
        if polys:
            free = free.difference(unary_union([p.buffer(half) for p in polys]))
        parts = getattr(free, "geoms", [free])
        return any(part.covers(s_pt) and part.covers(g_pt) for part in parts)

    polys: list[Polygon] = []
    tries = 0
    while len(polys) < n_obstacles and tries < 200 * max(1, n_obstacles):
        tries += 1
        if rng.random() < 0.7:  # near the start-goal diagonal, where clutter matters
            t = rng.uniform(0.15, 0.85)
            perp = np.array([-(g_xy - s_xy)[1], (g_xy - s_xy)[0]]) / np.linalg.norm(g_xy - s_xy)
            c = s_xy + t * (g_xy - s_xy) + rng.normal(0.0, 0.18 * size) * perp
        else:
            c = rng.uniform(0.1 * size, 0.9 * size, 2)
        if rng.random() < 0.6:  # rotated rectangle
            w, h = rng.uniform(0.06, 0.2, 2) * size
            ang = rng.uniform(0, np.pi)
            corners = np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) / 2
            R = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
            verts = corners @ R.T + c
        else:  # convex polygon: vertices on a jittered circle
            k = int(rng.integers(3, 8))
            r = rng.uniform(0.04, 0.1) * size
            th = np.sort(rng.uniform(0, 2 * np.pi, k))
            rad = r * rng.uniform(0.7, 1.0, k)
            verts = c + np.column_stack([rad * np.cos(th), rad * np.sin(th)])
            hull = Polygon(verts).convex_hull
            if not isinstance(hull, Polygon) or hull.area < 0.2 * r * r:
                continue
            verts = np.asarray(hull.exterior.coords)[:-1]
        poly = Polygon(np.round(verts, 3))
        if not poly.is_valid or not ws.contains(poly) or poly.buffer(-0.15).is_empty:
            continue  # outside, or a sliver thinner than 0.3 m
        if any(poly.distance(q) < RANDOM_CORRIDOR for q in polys):
            continue  # obstacles keep corridors >= 1.2 m between each other
        if poly.distance(s_pt) < RANDOM_CLEARANCE or poly.distance(g_pt) < RANDOM_CLEARANCE:
            continue
        if not connected(polys + [poly]):
            continue
        polys.append(poly)

    obstacles = []
    for p in polys:
        p = p if p.exterior.is_ccw else Polygon(list(p.exterior.coords)[::-1])
        obstacles.append(np.asarray(p.exterior.coords)[:-1])
    tol = default_goal_tolerance(n, angles, pos_idx)
    prob = Problem(name=f"random_{system}_{seed}", system=system, system_params=params, dt=dt,
                   horizon=horizon, workspace=((0.0, 0.0), (size, size)), start=start,
                   goal=goal, goal_tolerance=tol, obstacles=tuple(obstacles), path=None)
    return parse_problem(prob.to_dict())  # same checks as a file
