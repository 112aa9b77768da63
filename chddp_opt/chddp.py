"""Stage 2 (CHDDP) and the whole pipeline: ``solve(problem) -> Result`` (SPEC section 2).

Stage 2 fixes the modes found by stage 1 and minimises the original objective
(:mod:`chddp_opt.objective`) while every accepted iterate stays collision free:

* each knot is assigned the IRIS region that holds its footprint at the start, and a penalty
  ``w sum_vertices sum_faces max(0, A v - b)^2`` (zero at the start) keeps the DDP model aware of
  the region walls;
* the line search shrinks the step until the rollout passes the region test (every footprint
  vertex inside one region; or the circumradius test) and the exact collision check.

Because the penalty is zero at the start and non-negative, and every accepted step decreases
objective + penalty, the original objective never rises above the stage-1 trajectory's.

If the stage-1 trajectory (with its modes fixed) is collision free but some footprints lie in no
single IRIS region (IRIS grows from points, so narrow spots can be missed), separating regions are
built around those footprints (:func:`chddp_opt.regions.separating_region`). If it is not collision
free, a restoration run with a heavy penalty towards regions assigned along the seed path comes
first; its iterates are not stage-2 iterates.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from functools import lru_cache

import casadi as ca
import numpy as np
import shapely

from .ddp import DDPOptions, DDPResult, solve_ddp
from .environment import CollisionReport, Environment, check_trajectory, place_footprint
from .hddp import HDDPOptions, HDDPResult, reference_states, solve_hddp
from .models import OCP, KnotModel, build_model
from .objective import ObjectiveWeights, control_cost, evaluate, goal_cost, one_hot
from .problem import Problem
from .regions import Regions, compute_regions, region_polygon, separating_region, with_regions
from .seeds import SeedPath, homotopy_paths, rrt_path
from .systems import HybridSystem

FACE_BUCKETS = (8, 16, 32, 64)  # compiled stage-2 variants: faces per region passed to the penalty


@dataclass(frozen=True)
class SolveOptions:
    """Pipeline settings.

    Attributes:
        seed: seeds every random component (IRIS seeding order, OMPL).
        homotopy_classes: seed paths tried (k shortest in distinct homotopy classes).
        seed_margin: extra inflation (m) of the obstacles for seed paths, beyond the circumradius.
        coverage_target, max_regions: IRIS stopping rule.
        region_test: ``"vertices"`` (all footprint vertices in one region, exact for convex
            footprints) or ``"circle"`` (centre in a region shrunk by the circumradius).
        region_weight: penalty weight keeping footprints in their regions during stage 2.
        multi_start: when no candidate succeeds, rerun both stages on the shortest seed from each
            single mode (p one-hot), then with a 1.6 times longer horizon (when the problem does
            not fix it), until one succeeds.
        cache_dir: IRIS cache folder (None: no cache).
    """

    seed: int = 0
    homotopy_classes: int = 3
    seed_margin: float = 0.15
    coverage_target: float = 0.9
    max_regions: int = 30
    region_test: str = "vertices"
    region_weight: float = 1e3
    multi_start: bool = True
    weights: ObjectiveWeights = ObjectiveWeights()
    hddp: HDDPOptions = HDDPOptions()
    stage2: DDPOptions = field(default_factory=lambda: DDPOptions(max_iter=150, tol_cost=1e-6))
    cache_dir: str | None = None

    def __post_init__(self):
        if self.region_test not in ("vertices", "circle"):
            raise ValueError(f"region_test: 'vertices' or 'circle', got {self.region_test!r}")
        if self.homotopy_classes < 1:
            raise ValueError("homotopy_classes: must be >= 1")


@dataclass(frozen=True)
class Candidate:
    """One seed path carried through both stages."""

    seed_path: SeedPath
    stage1: HDDPResult
    stage2: DDPResult | None
    xs: np.ndarray
    us: np.ndarray
    modes: np.ndarray
    cost: float
    cost_terms: dict
    collision: CollisionReport
    reached_goal: bool
    goal_error: np.ndarray
    stage2_iterates: tuple = field(repr=False, default=())
    note: str = ""
    origin: str = "stage 2"  # which stage's trajectory this candidate returns

    @property
    def success(self) -> bool:
        return self.collision.collision_free and self.reached_goal


@dataclass(frozen=True)
class Result:
    """Outcome of :func:`solve`; ``to_json()`` gives the ``result.json`` record (SPEC 7).

    xs (T+1, n), us (T, m), modes (T,), K (T, m, n) feedback gains of stage 2 (zero on clamped
    controls): the policy ``u_t = us_t + K_t (x - xs_t)``.
    """

    problem: str
    method: str
    seed: int
    status: str
    success: bool
    cost: float
    cost_terms: dict
    reached_goal: bool
    goal_error: np.ndarray
    collision_free: bool
    min_clearance: float
    mode_switches: int
    horizon: int
    dt: float
    timings: dict
    iterations: dict
    xs: np.ndarray
    us: np.ndarray
    modes: np.ndarray
    K: np.ndarray | None = None
    reason: str = ""
    candidates: tuple[Candidate, ...] = field(repr=False, default=())
    regions: Regions | None = field(repr=False, default=None)
    seed_paths: tuple[SeedPath, ...] = field(repr=False, default=())
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        out = dict(problem=self.problem, method=self.method, seed=self.seed, status=self.status,
                   success=self.success, cost=_num(self.cost),
                   cost_terms={k: _num(v) for k, v in self.cost_terms.items()},
                   reached_goal=self.reached_goal, goal_error=[_num(v) for v in self.goal_error],
                   collision_free=self.collision_free, min_clearance=_num(self.min_clearance),
                   mode_switches=self.mode_switches, horizon=self.horizon, dt=self.dt,
                   timings={k: round(v, 6) for k, v in self.timings.items()}, iterations=self.iterations,
                   trajectory=dict(x=np.round(self.xs, 9).tolist(), u=np.round(self.us, 9).tolist(),
                                   mode=[int(a) for a in self.modes]),
                   reason=self.reason)
        if self.regions is not None:
            out["regions"] = dict(count=len(self.regions), coverage=round(self.regions.coverage, 4))
        if self.candidates:
            out["candidates"] = [dict(signature=list(c.seed_path.signature), source=c.seed_path.source,
                                      seed_length=round(c.seed_path.length, 4), cost=_num(c.cost),
                                      success=c.success, collision_free=c.collision.collision_free,
                                      reached_goal=c.reached_goal, mode_switches=_switches(c.modes),
                                      origin=c.origin, note=c.note)
                                 for c in self.candidates]
        out.update(self.extra)
        return out

    def __str__(self) -> str:
        terms = ", ".join(f"{k} {v:.4g}" for k, v in self.cost_terms.items())
        t = ", ".join(f"{k} {v:.2f}s" for k, v in self.timings.items())
        lines = [f"{self.problem} [{self.method}]: {self.status}" + (f" ({self.reason})" if self.reason else ""),
                 f"  cost {self.cost:.6g} ({terms})",
                 f"  reached goal {self.reached_goal}, goal error {np.round(self.goal_error, 4).tolist()}",
                 f"  collision free {self.collision_free}, min clearance {self.min_clearance:.4f} m",
                 f"  T {self.horizon}, dt {self.dt}, mode switches {self.mode_switches}, "
                 f"{len(self.candidates)} candidate(s)",
                 f"  timings: {t}"]
        return "\n".join(lines)


def _num(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _switches(modes) -> int:
    return int(np.count_nonzero(np.diff(np.asarray(modes))))


# ----------------------------------------------------------------------------------------------
# stage 2 model: original objective + region penalty


def _footprint_vertices(system: HybridSystem, x: ca.SX) -> list[ca.SX]:
    ix, iy, ith = system.pose
    p = ca.vertcat(x[ix], x[iy])
    if system.footprint is None:
        return [p]
    c, s = (1.0, 0.0) if ith is None else (ca.cos(x[ith]), ca.sin(x[ith]))
    return [p + ca.vertcat(c * vx - s * vy, s * vx + c * vy) for vx, vy in system.footprint]


@lru_cache(maxsize=32)
def stage2_model(system: HybridSystem, weights: ObjectiveWeights = ObjectiveWeights(),
                 faces: int = FACE_BUCKETS[0]) -> KnotModel:
    """Original objective plus ``w * sum_v sum_f max(0, A_f v - b_f)^2`` over two regions per knot.

    Knot t must lie in the region of the segment before it and of the segment after it, so that
    consecutive knots share a convex region and the straight sweep between them stays in it.
    Per-knot parameters: one-hot mode (N_a), two regions each as A (faces x 2, row-major) and
    b (faces), padded with inactive rows, and the penalty weight w. The penalty's cost grows with
    ``faces``, so a few sizes are compiled and the smallest that fits is used.
    """
    n, m, na = system.n, system.m, system.n_modes
    x, u = ca.SX.sym("x", n), ca.SX.sym("u", m)
    F = faces
    r = ca.SX.sym("r", na + 6 * F + 1)
    p = r[:na]
    penalty = 0
    for j in range(2):
        o = na + 3 * F * j
        A = ca.reshape(r[o:o + 2 * F], 2, F).T
        b = r[o + 2 * F:o + 3 * F]
        for v in _footprint_vertices(system, x):
            penalty += ca.sumsqr(ca.fmax(ca.mtimes(A, v) - b, 0))
    rT = ca.SX.sym("rT", 2 * n)
    return build_model(f"{system.name}_stage2_f{F}", x, u, r, system.relaxed(x, u, p),
                       {"control": control_cost(system, u, weights.control), "regions": r[-1] * penalty},
                       rT, {"goal": goal_cost(system, x, rT[:n], rT[n:], weights.goal)})


def _region_params(regions: Regions, assign: np.ndarray, faces: int, margin: float = 0.0) -> np.ndarray:
    """(T, 3 faces) rows A (row-major), b per knot, padded with inactive rows ``0 v - 1 <= 0``."""
    rows = np.zeros((len(assign), 3 * faces))
    rows[:, 2 * faces:] = 1.0
    for i in np.unique(assign):
        A, b = regions.A[i], regions.b[i] - margin
        if len(b) > faces:  # only past the largest bucket: keep the faces nearest the centre
            centre = np.asarray(region_polygon(A, b).centroid.coords[0])
            keep = np.argsort((b - A @ centre) / np.linalg.norm(A, axis=1))[:faces]
            A, b = A[keep], b[keep]
        row = np.zeros(3 * faces)
        row[2 * faces:] = 1.0
        row[:2 * len(b)] = A.ravel()
        row[2 * faces:2 * faces + len(b)] = b
        rows[assign == i] = row
    return rows


def _membership(regions: Regions, verts: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """verts (N, k, 2) -> (N, R) bool: all k vertices of row n inside region r."""
    A, b, starts = regions.stacked()
    viol = np.max(verts @ A.T - b, axis=1)  # (N, F): worst vertex per face
    return np.maximum.reduceat(viol, starts, axis=1) <= tol


def _nearest_regions(regions: Regions, points: np.ndarray) -> np.ndarray:
    """Per point (N, 2): index of the region with the smallest worst-face violation."""
    viol = np.stack([np.max((points @ A.T - b) / np.linalg.norm(A, axis=1), axis=1)
                     for A, b in zip(regions.A, regions.b)], axis=1)
    return np.argmin(viol, axis=1)


class _Checker:
    """Region test plus the exact collision check of a trajectory.

    Region test: every pair of consecutive knots has its footprints (all vertices, or the
    circumradius disc) inside one common region, so the sweep between them stays in that region.
    """

    def __init__(self, system: HybridSystem, env: Environment, regions: Regions, test: str):
        self.system, self.env, self.regions, self.test = system, env, regions, test

    def membership(self, xs: np.ndarray) -> np.ndarray:
        """(N, R) bool for states xs (N, n)."""
        poses = self.system.config(xs)
        if self.test == "circle":
            c, rad = poses[:, :2], self.system.circumradius
            return np.stack([np.all(c @ A.T <= b - rad * np.linalg.norm(A, axis=1) + 1e-9, axis=1)
                             for A, b in zip(self.regions.A, self.regions.b)], axis=1)
        return _membership(self.regions, place_footprint(self.system.footprint, poses))

    def segment_regions(self, xs: np.ndarray) -> np.ndarray:
        """(T,) a region shared by knots t and t+1 (the one the next segment also uses where
        possible, to limit transitions), or -1."""
        M = self.membership(xs)
        both = M[:-1] & M[1:]
        out = np.where(both.any(axis=1), np.argmax(both, axis=1), -1)
        for t in range(len(out) - 2, -1, -1):  # prefer keeping the next segment's region
            if out[t + 1] >= 0 and both[t, out[t + 1]]:
                out[t] = out[t + 1]
        return out

    def patch(self, xs: np.ndarray) -> bool:
        """Add separating regions around the footprints of segments that share no region.

        Runs of uncovered segments are covered greedily: one region holds the convex hull of as
        many consecutive footprints as stays collision free. Returns True if every segment of xs
        then shares a region.
        """
        seg = self.segment_regions(xs)
        verts = place_footprint(self.system.footprint, self.system.config(xs))  # (T+1, k, 2)
        new_A, new_b = [], []
        t, T = 0, len(seg)
        while t < T:
            if seg[t] >= 0:
                t += 1
                continue
            # the region must hold knots t .. end: grow the run while the hull is free (cheap
            # shapely test), then build the region once
            hull, end = None, t + 1
            while end <= T:
                h = shapely.MultiPoint(verts[t:end + 1].reshape(-1, 2)).convex_hull
                if h.geom_type != "Polygon" or not self._hull_free(h):
                    break
                hull, end = h, end + 1
            best = None if hull is None else separating_region(self.env, hull)
            if best is None:
                return False
            new_A.append(best[0])
            new_b.append(best[1])
            t = end - 1  # segments t .. end-2 are now covered
        if new_A:
            self.regions = with_regions(self.regions, new_A, new_b)
        return self.in_regions(xs)

    def _hull_free(self, hull) -> bool:
        return self.env.workspace_box.covers(hull) and not self.env.obstacle_union().intersects(hull)

    def in_regions(self, xs: np.ndarray) -> bool:
        return bool(np.all(self.segment_regions(xs) >= 0))

    def exact(self, xs: np.ndarray) -> CollisionReport:
        return check_trajectory(self.env, self.system.footprint, self.system.config(xs))

    def ok(self, xs: np.ndarray) -> bool:
        return self.in_regions(xs) and self.exact(xs).collision_free


def stage2(system: HybridSystem, problem: Problem, checker: _Checker, stage1: HDDPResult,
           ref: np.ndarray, options: SolveOptions) -> tuple[DDPResult | None, tuple, str]:
    """Fixed-mode, collision-constrained DDP from the stage-1 controls.

    Returns (result or None, accepted iterates' xs, note)."""
    modes = stage1.modes
    T = len(modes)
    x0 = np.asarray(problem.start, float)
    goal_params = np.concatenate([problem.goal, problem.goal_tolerance]).astype(float)
    lower, upper = system.lower[modes].copy(), system.upper[modes].copy()
    P = one_hot(modes, system.n_modes)

    def ocp_for(seg, weight, margin=0.0):
        used = max(len(checker.regions.b[i]) for i in np.unique(seg))
        faces = next((f for f in FACE_BUCKETS if f >= used), FACE_BUCKETS[-1])
        before = np.concatenate([seg[:1], seg[:-1]])  # knot t: segments t-1 and t
        params = np.hstack([P, _region_params(checker.regions, before, faces, margin),
                            _region_params(checker.regions, seg, faces, margin), np.full((T, 1), weight)])
        return OCP(stage2_model(system, options.weights, faces), x0, params, goal_params, lower, upper)

    us = stage1.us
    xs = system.rollout(x0, us, modes)
    note = ""
    if checker.exact(xs).collision_free and not checker.in_regions(xs) and checker.patch(xs):
        note = "patched regions"
    if not checker.ok(xs):
        # restoration: pull the footprints into regions assigned along the seed path
        seg = checker.segment_regions(xs)
        missing = seg < 0
        if missing.any():
            ix, iy, _ = system.pose
            seg[missing] = _nearest_regions(checker.regions, ref[1:][missing][:, [ix, iy]])
        for weight in (options.region_weight, options.region_weight * 30):
            res = solve_ddp(ocp_for(seg, weight, margin=0.02), us, replace(options.stage2, max_iter=80))
            us, xs = res.ws, res.xs
            if checker.ok(xs):
                break
        if not checker.ok(xs):
            return None, (), "restoration failed: stage-1 trajectory could not be made collision free"
        note = "restored"
    seg = checker.segment_regions(xs)
    iterates = [xs]

    def accept(xn, wn):
        if checker.ok(xn):
            iterates.append(xn)
            return True
        return False

    res = solve_ddp(ocp_for(seg, options.region_weight), us, options.stage2, accept=accept)
    return res, tuple(iterates), note


# ----------------------------------------------------------------------------------------------
# pipeline


def choose_horizon(system: HybridSystem, path_length: float, x0: np.ndarray, seed: int = 0) -> int:
    """Steps for a path of the given length at ~60 % of the system's fastest sampled speed."""
    rng = np.random.default_rng(seed)
    lo, hi = np.max(system.lower, 0), np.min(system.upper, 0)
    lo, hi = np.where(np.isfinite(lo), lo, -1.0), np.where(np.isfinite(hi), hi, 1.0)
    us = lo + (hi - lo) * rng.uniform(size=(64, system.m))
    xs = np.tile(np.asarray(x0, float), (64, 1))
    nxt = system.next_states(xs, us)  # (64, N_a, n)
    ix, iy, _ = system.pose
    speed = np.max(np.hypot(nxt[..., ix] - xs[:, None, ix], nxt[..., iy] - xs[:, None, iy])) / system.dt
    return int(np.clip(math.ceil(path_length / (0.6 * speed) / system.dt), 20, 2000))


def goal_error(system: HybridSystem, x: np.ndarray, goal: np.ndarray) -> np.ndarray:
    e = np.abs(np.asarray(x, float) - goal)
    for i in system.angle_indices:
        e[i] = abs((x[i] - goal[i] + np.pi) % (2 * np.pi) - np.pi)
    return e


def solve(problem: Problem, options: SolveOptions = SolveOptions(), method: str = "chddp") -> Result:
    """Run the CHDDP pipeline on a problem; see the module docstring and SPEC section 2."""
    if method != "chddp":
        raise ValueError(f"method: only 'chddp' is implemented, got {method!r}")
    t_start = time.perf_counter()
    timings = dict(regions=0.0, seed=0.0, stage1=0.0, stage2=0.0)
    system = problem.make_system()
    env = problem.environment()
    start, goal = np.asarray(problem.start, float), np.asarray(problem.goal, float)
    ix, iy, _ = system.pose

    t = time.perf_counter()
    inflation = system.circumradius + options.seed_margin
    seeds = []
    try:
        seeds = homotopy_paths(env, start[[ix, iy]], goal[[ix, iy]], inflation, k=options.homotopy_classes)
    except ValueError:
        seeds = []  # start or goal too close to an obstacle for this inflation: try RRT below
    if not seeds:
        for infl in (inflation, system.circumradius + 0.02):
            path = rrt_path(env, start[[ix, iy]], goal[[ix, iy]], infl, seed=options.seed)
            if path is not None:
                seeds = [path]
                break
    timings["seed"] = time.perf_counter() - t
    if not seeds:
        return _failure(problem, system, options, timings, t_start,
                        "no collision-free path between start and goal (goal enclosed or unreachable)")

    t = time.perf_counter()
    pts = np.vstack([_densify(s.points, 0.5) for s in seeds])
    regions = compute_regions(env, 0.0, seed_points=pts, coverage_target=options.coverage_target,
                              max_regions=options.max_regions, seed=options.seed, cache_dir=options.cache_dir)
    timings["regions"] = time.perf_counter() - t
    checker = _Checker(system, env, regions, options.region_test)

    def candidate(sp: SeedPath, T: int, p_init: np.ndarray | None) -> Candidate:
        ref = reference_states(system, sp.points, start, goal, T)
        t = time.perf_counter()
        h = solve_hddp(system, start, goal, problem.goal_tolerance, ref, options.hddp,
                       p_init=None if p_init is None else np.tile(p_init, (T, 1)))
        timings["stage1"] += time.perf_counter() - t
        t = time.perf_counter()
        res, iterates, note = stage2(system, problem, checker, h, ref, options)
        timings["stage2"] += time.perf_counter() - t
        trajectories = [(h.us, "stage 1")] + ([] if res is None else [(res.ws, "stage 2")])
        best_here = None
        for us, origin in trajectories:
            xs = system.rollout(start, us, h.modes)  # the true fixed-mode trajectory
            cost, terms = evaluate(system, start, goal, problem.goal_tolerance, us, h.modes, options.weights)
            err = goal_error(system, xs[-1], goal)
            c = Candidate(seed_path=sp, stage1=h, stage2=res, xs=xs, us=us, modes=h.modes, cost=cost,
                          cost_terms=terms, collision=checker.exact(xs),
                          reached_goal=bool(np.all(err <= problem.goal_tolerance + 1e-9)), goal_error=err,
                          stage2_iterates=iterates, note=note, origin=origin)
            # the stage-1 trajectory is kept only when it is a valid solution and cheaper (restoration
            # into the regions can cost more than it saves)
            if best_here is None or (c.success and (not best_here.success or c.cost < best_here.cost)):
                best_here = c
        return best_here

    candidates = []
    for sp in seeds:
        T = problem.horizon or choose_horizon(system, sp.length, start, options.seed)
        candidates.append(candidate(sp, T, None))
    if not any(c.success for c in candidates) and options.multi_start:
        # multi-start on the shortest seed: stage 1 from each single mode (uniform p can average
        # opposite modes away, e.g. forward and reverse gears), then, if the horizon was chosen
        # here, with 1.6 times more steps (slow modes need them)
        T0 = problem.horizon or choose_horizon(system, seeds[0].length, start, options.seed)
        singles = list(range(system.n_modes)) if system.n_modes > 1 else []
        starts = [(T0, a) for a in singles]
        if problem.horizon is None:
            starts += [(int(1.6 * T0), a) for a in [None] + singles]
        for T, a in starts:
            c = candidate(seeds[0], T, None if a is None else np.eye(system.n_modes)[a])
            how = f"multi-start T={T}" + ("" if a is None else f" from mode {a}")
            candidates.append(replace(c, note=f"{how}; {c.note}".rstrip("; ")))
            if c.success:
                break
    ok = [c for c in candidates if c.success]
    best = min(ok or candidates, key=lambda c: (not c.collision.collision_free, not c.reached_goal, c.cost))
    timings["total"] = time.perf_counter() - t_start
    if ok:
        status, reason = "solved", ""
    elif not best.collision.collision_free:
        status, reason = "collision", best.note or "no candidate trajectory is collision free"
    else:
        status, reason = "goal_not_reached", f"goal error {np.round(best.goal_error, 3).tolist()} above tolerance"
    return Result(problem=problem.name, method=method, seed=options.seed, status=status, success=bool(ok),
                  cost=best.cost, cost_terms=best.cost_terms, reached_goal=best.reached_goal,
                  goal_error=best.goal_error, collision_free=best.collision.collision_free,
                  min_clearance=best.collision.min_clearance, mode_switches=_switches(best.modes),
                  horizon=len(best.us), dt=system.dt, timings=timings,
                  iterations=dict(stage1=best.stage1.iterations,
                                  stage2=0 if best.stage2 is None else best.stage2.iterations),
                  xs=best.xs, us=best.us, modes=best.modes,
                  K=None if best.stage2 is None or best.origin != "stage 2" else best.stage2.K, reason=reason,
                  candidates=tuple(candidates), regions=checker.regions, seed_paths=tuple(seeds))


def _failure(problem, system, options, timings, t_start, reason) -> Result:
    timings["total"] = time.perf_counter() - t_start
    n, m = system.n, system.m
    return Result(problem=problem.name, method="chddp", seed=options.seed, status="no_path", success=False,
                  cost=float("nan"), cost_terms={}, reached_goal=False, goal_error=np.full(n, np.nan),
                  collision_free=False, min_clearance=float("nan"), mode_switches=0, horizon=0,
                  dt=system.dt, timings=timings, iterations=dict(stage1=0, stage2=0),
                  xs=np.zeros((0, n)), us=np.zeros((0, m)), modes=np.zeros(0, int), reason=reason)


def _densify(points: np.ndarray, step: float) -> np.ndarray:
    out = [points[:1]]
    for a, b in zip(points[:-1], points[1:]):
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + (b - a) * np.linspace(0, 1, k + 1)[1:, None])
    return np.vstack(out)
