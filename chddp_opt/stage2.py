"""Stage 2, CHDDP: modes fixed, the original objective, every accepted iterate collision free.

Stage 2 fixes the modes found by stage 1 and minimises the original objective
(:mod:`chddp_opt.objective`) over the controls, as an interior-point method on convex free
regions, one per segment (pair of consecutive knots):

* every segment t has a convex free region R_t holding both of its footprints; a log barrier
  ``-mu sum log(b - A v)`` over the footprint vertices v of knots t and t+1 keeps the DDP inside
  R_t, so consecutive knots share a convex free set and the sweep between them stays in it, and
  the DDP model (and the feedback gains) see the walls;
* between DDP runs the regions are rebuilt around the current trajectory
  (:func:`chddp_opt.regions.segment_separating_regions`: the half-plane at each nearby convex
  obstacle piece's nearest point), so a knot is never held by a region chosen at the start, and
  mu shrinks geometrically: the iterates approach a local optimum of the problem with the exact
  obstacle geometry;
* the line search shrinks the step until the rollout is finite (inside its regions), decreases
  the cost (Armijo) and passes the exact collision check.

The trajectory returned is the accepted iterate with the lowest original objective, so stage 2
never raises the objective above its start's. Where the start collides, a restoration run with a
quadratic penalty towards the IRIS regions assigned along the reference path comes first (its
iterates are not stage-2 iterates); where the start is free but IRIS missed a narrow spot,
separating regions are added (:func:`chddp_opt.regions.patch_regions`). Nothing is mutated.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from functools import lru_cache

import casadi as ca
import numpy as np

from .ddp import DDPOptions, DDPResult, solve_ddp
from .environment import CollisionReport, Environment, check_trajectory, place_footprint
from .models import OCP, KnotModel, build_model
from .objective import ObjectiveWeights, control_cost, goal_cost, one_hot
from .regions import (RegionSet, RegionTest, obstacle_pieces, patch_regions, segment_regions,
                      segment_separating_regions, workspace_halfspaces)
from .result import StageRecord, StageStatus
from .systems import HybridSystem

__all__ = ["Stage2Options", "Stage2Result", "Feasibility", "solve_stage2", "stage2_model"]


@dataclass(frozen=True)
class Stage2Options:
    """Stage-2 settings.

    Attributes:
        ddp: options of each DDP run (one per barrier weight).
        barrier_init, barrier_factor, barrier_min: the barrier weight mu starts at barrier_init
            and is multiplied by barrier_factor (in (0, 1)) after each DDP run down to barrier_min.
        max_outer: DDP runs at most (regions rebuilt and mu lowered between runs).
        tol_outer: stop once mu is at barrier_min and a run improves the objective by less than
            this, relative.
        pieces_per_segment: nearest convex obstacle pieces that bound each segment's region.
        regions: ``"around"`` -- each segment's region is grown around it between DDP runs
            (separating half-planes at the nearby obstacle pieces: first-order exact free space,
            so stage 2 reaches a local optimum of the exact-geometry problem); ``"iris"`` -- each
            segment's region is an IRIS region holding both knots (separating regions added where
            none does), re-chosen between runs (the paper's variant; the MIQP uses the same
            regions).
        region_test: :class:`~chddp_opt.regions.RegionTest` used with the IRIS regions (start
            and restoration; vertices: exact for a convex footprint; circle: the circumradius
            disc, more conservative).
        restoration_weights: quadratic-penalty weights tried in turn when the start collides.
        restoration_margin: metres the regions are shrunk by during restoration (>= 0).
        restoration_max_iter: DDP iterations per restoration run.
        face_buckets: faces per region the model is compiled for; the smallest that holds the
            regions is used (a region with more faces keeps those nearest its centre).
    """

    ddp: DDPOptions = field(default_factory=lambda: DDPOptions(max_iter=100, tol_cost=1e-7))
    barrier_init: float = 1e-2
    barrier_factor: float = 0.1
    barrier_min: float = 1e-6
    max_outer: int = 8
    tol_outer: float = 1e-5
    pieces_per_segment: int = 12
    regions: str = "around"
    region_test: RegionTest = RegionTest.VERTICES
    restoration_weights: tuple[float, ...] = (1e3, 3e4)
    restoration_margin: float = 0.02
    restoration_max_iter: int = 80
    face_buckets: tuple[int, ...] = (8, 16, 32, 64)

    def __post_init__(self):
        object.__setattr__(self, "region_test", RegionTest(self.region_test))
        if self.regions not in ("around", "iris"):
            raise ValueError(f"regions: 'around' or 'iris', got {self.regions!r}")
        if not 0 < self.barrier_min <= self.barrier_init or not 0 < self.barrier_factor < 1:
            raise ValueError("barrier: need 0 < barrier_min <= barrier_init and 0 < barrier_factor < 1")
        if self.max_outer < 1 or self.pieces_per_segment < 0 or self.tol_outer < 0:
            raise ValueError("max_outer >= 1, pieces_per_segment >= 0 and tol_outer >= 0 needed")
        if not all(w > 0 for w in self.restoration_weights):
            raise ValueError("restoration_weights: must be positive")
        if self.restoration_margin < 0 or self.restoration_max_iter < 1:
            raise ValueError("restoration_margin >= 0 and restoration_max_iter >= 1 needed")
        if not self.face_buckets or sorted(self.face_buckets) != list(self.face_buckets) or self.face_buckets[0] < 3:
            raise ValueError("face_buckets: an increasing sequence of face counts >= 3")


def _region_terms(system: HybridSystem, x: ca.SX, rows: ca.SX, faces: int) -> tuple[ca.SX, ca.SX]:
    """(penalty, barrier) of the footprint at x against one padded region ``rows`` (3 faces):
    sum max(0, A v - b)^2 and -sum log(b - A v) over vertices v and faces (padding rows give 0)."""
    A = ca.reshape(rows[:2 * faces], 2, faces).T
    b = rows[2 * faces:3 * faces]
    penalty, barrier = 0, 0
    for v in system.footprint_expr(x):
        s = b - ca.mtimes(A, v)
        penalty += ca.sumsqr(ca.fmax(-s, 0))
        barrier -= ca.sum1(ca.log(s))
    return penalty, barrier


@lru_cache(maxsize=32)
def stage2_model(system: HybridSystem, weights: ObjectiveWeights = ObjectiveWeights(), faces: int = 8
                 ) -> KnotModel:
    """Original objective plus region terms over the two segments around each knot.

    Per-knot parameters: one-hot mode (N_a), the regions of the segment before and after the
    knot, each ``[A (faces x 2, row-major) | b (faces)]`` padded with inactive rows
    (:meth:`RegionSet.padded`), a quadratic-penalty weight w (restoration) and a barrier weight
    mu. Terminal parameters: goal, tolerance, the last segment's region and mu. Term names:
    ``control``, ``goal`` (the original objective), ``regions`` (penalty), ``barrier``.
    """
    n, m, na = system.n, system.m, system.n_modes
    x, u = ca.SX.sym("x", n), ca.SX.sym("u", m)
    F = faces
    r = ca.SX.sym("r", na + 6 * F + 2)
    p, w, mu = r[:na], r[na + 6 * F], r[na + 6 * F + 1]
    pen1, bar1 = _region_terms(system, x, r[na:na + 3 * F], F)
    pen2, bar2 = _region_terms(system, x, r[na + 3 * F:na + 6 * F], F)
    # mu = 0 switches the barrier off (restoration starts outside the regions, where log is NaN)
    barrier = ca.if_else(mu > 0, mu * (bar1 + bar2), 0)
    rT = ca.SX.sym("rT", 2 * n + 3 * F + 1)
    penT, barT = _region_terms(system, x, rT[2 * n:2 * n + 3 * F], F)
    muT = rT[-1]
    return build_model(f"{system.name}_stage2b_f{F}", x, u, r, system.relaxed(x, u, p),
                       {"control": control_cost(system, u, weights.control), "regions": w * (pen1 + pen2),
                        "barrier": barrier},
                       rT, {"goal": goal_cost(system, x, rT[:n], rT[n:2 * n], weights.goal),
                            "barrier": ca.if_else(muT > 0, muT * barT, 0)})


@dataclass(frozen=True, eq=False)
class Feasibility:
    """The stage-2 acceptance test of a trajectory: region test plus the exact collision check.

    Region test: every pair of consecutive knots has its footprints (all vertices, or the
    circumradius disc) inside one common region. Immutable; :meth:`patched` returns a new one.
    """

    system: HybridSystem
    env: Environment
    regions: RegionSet
    test: RegionTest = RegionTest.VERTICES

    def segments(self, xs: np.ndarray) -> np.ndarray:
        """(T,) region shared by knots t and t+1 of xs (T+1, n), or -1."""
        M = self.regions.membership(self.system.config(xs), self.system.footprint, self.test)
        return segment_regions(M)

    def in_regions(self, xs: np.ndarray) -> bool:
        return bool(np.all(self.segments(xs) >= 0))

    def exact(self, xs: np.ndarray) -> CollisionReport:
        return check_trajectory(self.env, self.system.footprint, self.system.config(xs))

    def ok(self, xs: np.ndarray) -> bool:
        return self.in_regions(xs) and self.exact(xs).collision_free

    def patched(self, xs: np.ndarray) -> "Feasibility | None":
        """This test with separating regions added so that every segment of xs shares a region,
        or None when that is impossible (some footprint collides)."""
        verts = place_footprint(self.system.footprint, self.system.config(xs))
        regions = patch_regions(self.regions, self.env, verts, self.segments(xs))
        if regions is None:
            return None
        out = replace(self, regions=regions)
        return out if out.in_regions(xs) else None


@dataclass(frozen=True)
class Stage2Result:
    """Stage-2 outcome.

    ddp: the DDP run whose trajectory is returned (its xs, ws; its gains are recomputed about
    that trajectory with the final regions' barrier, so they see the walls), or None when
    restoration failed; iterates: xs of the start and of every accepted iterate (all passed the
    exact check); regions: the IRIS region set (plus separating regions where the start needed
    them); segment_regions: the per-segment regions of the returned run, as the barrier saw
    them (region t belongs to segment t); record: status record; note: what was done to the
    start ("patched regions", "restored"); start_us: (T, m) the controls the barrier runs
    started from (after any restoration; the returned objective is never above theirs).
    """

    ddp: DDPResult | None
    iterates: tuple
    regions: RegionSet
    record: StageRecord
    note: str = ""
    segment_regions: RegionSet | None = None
    start_us: np.ndarray | None = None


def solve_stage2(system: HybridSystem, x0: np.ndarray, goal: np.ndarray, tol: np.ndarray,
                 modes: np.ndarray, us_init: np.ndarray, ref: np.ndarray, feasibility: Feasibility,
                 options: Stage2Options = Stage2Options(),
                 weights: ObjectiveWeights = ObjectiveWeights(), guide: RegionSet | None = None,
                 deadline: float | None = None) -> Stage2Result:
    """Fixed-mode, collision-constrained DDP from the controls us_init (T, m) under modes (T,).

    ref (T+1, n): reference states, used to assign IRIS regions to knots when the start collides.
    guide: per-segment free regions (region t for segment t) to restore a colliding start into
    instead, e.g. the regions around a nearby collision-free trajectory. deadline: a
    ``time.perf_counter()`` value after which no further barrier run starts (status
    ``time_limit``; the best accepted iterate so far is returned).
    """
    t0 = time.perf_counter()
    modes = np.asarray(modes, int)
    T = len(modes)
    x0 = np.asarray(x0, float)
    lower, upper = system.lower[modes].copy(), system.upper[modes].copy()
    P = one_hot(modes, system.n_modes)
    feas = feasibility

    def faces_for(regions: RegionSet, seg: np.ndarray) -> int:
        used = max(len(regions.b[i]) for i in np.unique(seg))
        return next((f for f in options.face_buckets if f >= used), options.face_buckets[-1])

    def ocp_for(regions: RegionSet, seg: np.ndarray, weight: float, mu: float, margin: float = 0.0) -> OCP:
        faces = faces_for(regions, seg)
        before = np.concatenate([seg[:1], seg[:-1]])  # knot t: segments t-1 and t
        params = np.hstack([P, regions.padded(before, faces, margin), regions.padded(seg, faces, margin),
                            np.full((T, 1), weight), np.full((T, 1), mu)])
        terminal = np.concatenate([goal, tol, regions.padded(seg[-1:], faces, margin)[0], [mu]]).astype(float)
        return OCP(stage2_model(system, weights, faces), x0, params, terminal, lower, upper)

    us = np.asarray(us_init, float)
    xs = system.rollout(x0, us, modes)
    note = ""
    restoration_iters = 0
    if not feas.exact(xs).collision_free:
        # restoration: pull the footprints into the guide's regions, or into IRIS regions
        # assigned along the reference path
        if guide is not None:
            pull, seg = guide, np.arange(T)
        else:
            pull, seg = feas.regions, feas.segments(xs)
            missing = seg < 0
            if missing.any():
                ix, iy, _ = system.pose
                seg[missing] = feas.regions.nearest(ref[1:][missing][:, [ix, iy]])
        ddp_opts = replace(options.ddp, max_iter=options.restoration_max_iter)
        for weight in options.restoration_weights:
            res = solve_ddp(ocp_for(pull, seg, weight, 0.0, options.restoration_margin), us, ddp_opts)
            restoration_iters += res.iterations
            us, xs = res.ws, res.xs
            if feas.exact(xs).collision_free:
                break
        if not feas.exact(xs).collision_free:
            record = StageRecord(StageStatus.RESTORATION_FAILED, restoration_iters, time.perf_counter() - t0,
                                 "the stage-1 trajectory collides and the region penalty could not pull it "
                                 "into the free-space regions", dict(restoration_iterations=restoration_iters))
            return Stage2Result(None, (), feas.regions, record, "restoration failed")
        note = "restored"

    iterates = [xs]
    radius = system.circumradius
    ith = system.pose[2]
    state = {}  # the current outer run's per-segment region rows and which of them are free sets

    def segment_slack(A: np.ndarray, b: np.ndarray, xn: np.ndarray) -> np.ndarray:
        """(T,) least slack b - A v over the footprint vertices v of both knots of each segment;
        A (T, F, 2), b (T, F): each segment's region (padded rows have slack 1)."""
        verts = place_footprint(system.footprint, system.config(xn))  # (T+1, k, 2)
        return np.minimum(np.min(b[:, None, :] - np.einsum("tfj,tkj->tkf", A, verts[:-1]), axis=(1, 2)),
                          np.min(b[:, None, :] - np.einsum("tfj,tkj->tkf", A, verts[1:]), axis=(1, 2)))

    def sagitta(xn: np.ndarray) -> np.ndarray:
        """(T,) largest distance a footprint vertex strays from the straight line between its
        positions at knots t and t+1 while the pose turns by dtheta: R (1 - cos(dtheta / 2))."""
        if ith is None:
            return np.zeros(len(xn) - 1)
        dth = np.abs((np.diff(xn[:, ith]) + np.pi) % (2 * np.pi) - np.pi)
        return radius * (1 - np.cos(dth / 2))

    def implied_free(xn: np.ndarray) -> bool:
        """Every segment's footprints lie in a free convex region with slack at least the
        rotation sagitta: then the swept footprint is inside it and the exact check cannot fail
        (numpy only; the exact check runs where this fails)."""
        slack = segment_slack(state["A"], state["b"], xn)
        return bool(np.all(state["free"] & (slack >= sagitta(xn) + 1e-12)))

    def accept(xn, wn):  # the barrier kept xn in its regions (finite cost); the exact check judges
        if implied_free(xn) or feas.exact(xn).collision_free:
            iterates.append(xn)
            return True
        return False

    def objective(res: DDPResult) -> float:
        return res.cost_terms["control"] + res.cost_terms["goal"]

    all_pieces = len(obstacle_pieces(feas.env)) <= options.pieces_per_segment

    def regions_around(xs: np.ndarray) -> tuple[RegionSet, RegionSet, np.ndarray]:
        """Each segment's region for the next DDP run (see ``Stage2Options.regions``): grown
        around it (a free set when every obstacle piece bounds it) or an IRIS region; where the
        segment's straight hull touches a piece (a rotating sweep can clear what the straight
        hull does not) an IRIS region holding it, else the workspace box. Returns the regions,
        the same shrunk by a sagitta margin (what the barrier uses) and the free mask (T,)."""
        nonlocal feas
        walls_A, walls_b = workspace_halfspaces(feas.env)
        if options.regions == "iris":
            seg_iris = feas.segments(xs)
            if np.any(seg_iris < 0):  # IRIS missed a narrow spot: separating regions there
                feas = feas.patched(xs) or feas
                seg_iris = feas.segments(xs)
            ok = seg_iris >= 0
            A = [feas.regions.A[i] if i >= 0 else walls_A for i in seg_iris]
            b = [feas.regions.b[i] if i >= 0 else walls_b for i in seg_iris]
            free = ok.copy()
        else:
            verts = place_footprint(system.footprint, system.config(xs))
            around, ok = segment_separating_regions(feas.env, verts, options.pieces_per_segment)
            free = ok & all_pieces
            A, b = list(around.A), list(around.b)
            if not ok.all():
                iris = feas.segments(xs)
                for t in np.flatnonzero(~ok & (iris >= 0)):
                    A[t], b[t] = feas.regions.A[iris[t]], feas.regions.b[iris[t]]
                    free[t] = True
        # elsewhere the region is the workspace box alone: the exact check in the line search
        # keeps those few segments free
        full = RegionSet(tuple(A), tuple(b), 0.0, 0.0, 0.0, n_iris=0)
        # shrink each region by twice its segment's rotation sagitta (at most half the current
        # slack, so the start stays strictly inside), so that the barrier keeps the swept
        # footprint inside and implied_free holds near walls
        F = faces_for(full, np.arange(T))
        rows = full.padded(np.arange(T), F)
        slack = segment_slack(rows[:, :2 * F].reshape(T, F, 2), rows[:, 2 * F:], xs)
        margin = np.clip(np.minimum(2 * sagitta(xs) + 1e-9, 0.5 * slack), 0.0, None)
        shrunk = replace(full, b=tuple(bt - mt * np.linalg.norm(At, axis=1) for At, bt, mt in zip(A, b, margin)))
        return full, shrunk, free

    seg = np.arange(T)
    mu = options.barrier_init
    start_us = us
    best, best_j, runs, iterations = None, np.inf, [], 0
    j_prev = np.inf
    timed_out = False
    for k in range(options.max_outer):
        if k > 0 and deadline is not None and time.perf_counter() > deadline:
            timed_out = True
            break
        full, regions, free = regions_around(xs)
        ocp = ocp_for(regions, seg, 0.0, mu)
        F = faces_for(full, seg)
        rows = full.padded(seg, F)
        state.update(A=rows[:, :2 * F].reshape(T, F, 2), b=rows[:, 2 * F:], free=free)
        res = solve_ddp(ocp, us, options.ddp, accept=accept)
        iterations += res.iterations
        runs.append(res.status.value)
        us, xs = res.ws, res.xs
        j = objective(res)
        if j < best_j:
            best, best_j, best_regions = res, j, regions
        done = mu <= options.barrier_min * (1 + 1e-12) and j_prev - j <= options.tol_outer * abs(j_prev)
        j_prev = j
        if done:
            break
        mu = max(mu * options.barrier_factor, options.barrier_min)
    status = StageStatus.TIME_LIMIT if timed_out else StageStatus.from_ddp(best.status)
    reason = f"time limit reached after {len(runs)} barrier runs" if timed_out else best.reason
    record = StageRecord(status, iterations, time.perf_counter() - t0, reason,
                         dict(restoration_iterations=restoration_iters, start=note or "stage-1 trajectory",
                              runs=len(runs), run_status=runs, barrier=mu, regions=len(feas.regions),
                              gains=best.K is not None))
    return Stage2Result(best, tuple(iterates), feas.regions, record, note, best_regions, start_us)
