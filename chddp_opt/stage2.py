"""Stage 2, CHDDP: modes fixed, the original objective, every accepted iterate collision free.

Stage 2 fixes the modes found by stage 1 and minimises the original objective
(:mod:`chddp_opt.objective`) while every accepted iterate stays collision free:

* each segment (pair of consecutive knots) is assigned a convex region holding both footprints at
  the start, and a penalty ``w sum_vertices sum_faces max(0, A v - b)^2`` (zero at the start) on
  the regions before and after each knot keeps the DDP model aware of the region walls;
* the line search shrinks the step until the rollout passes the region test (consecutive knots
  share a region, so the sweep between them stays in a convex free set) and the exact check.

Because the penalty is zero at the start and non-negative, and every accepted step decreases
objective + penalty, the original objective never rises above the start's.

Where the start is collision free but some footprints lie in no single region (IRIS grows from
points, so narrow spots can be missed), separating regions are added
(:func:`chddp_opt.regions.patch_regions`). Where it collides, a restoration run with a heavy
penalty towards regions assigned along the reference path comes first; its iterates are not
stage-2 iterates. Nothing is mutated: the stage returns the regions it used.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from functools import lru_cache

import casadi as ca
import numpy as np

from .ddp import DDPOptions, DDPResult, solve_ddp
from .environment import CollisionReport, Environment, check_trajectory
from .models import OCP, KnotModel, build_model
from .objective import ObjectiveWeights, control_cost, goal_cost, one_hot
from .regions import RegionSet, RegionTest, patch_regions, segment_regions
from .result import StageRecord, StageStatus
from .systems import HybridSystem

__all__ = ["Stage2Options", "Stage2Result", "Feasibility", "solve_stage2", "stage2_model"]


@dataclass(frozen=True)
class Stage2Options:
    """Stage-2 settings.

    Attributes:
        ddp: options of the stage-2 DDP solve.
        region_test: :class:`~chddp_opt.regions.RegionTest` (vertices: exact for a convex
            footprint; circle: the circumradius disc, more conservative).
        region_weight: weight w of the region penalty (> 0; 1e3 keeps footprints well inside).
        restoration_weights: penalty weights tried in turn when the start collides.
        restoration_margin: metres the regions are shrunk by during restoration (>= 0).
        restoration_max_iter: DDP iterations per restoration run.
        face_buckets: faces per region the penalty is compiled for; the smallest that holds the
            assigned regions is used (a region with more faces keeps those nearest its centre).
    """

    ddp: DDPOptions = field(default_factory=lambda: DDPOptions(max_iter=150, tol_cost=1e-6))
    region_test: RegionTest = RegionTest.VERTICES
    region_weight: float = 1e3
    restoration_weights: tuple[float, ...] = (1e3, 3e4)
    restoration_margin: float = 0.02
    restoration_max_iter: int = 80
    face_buckets: tuple[int, ...] = (8, 16, 32, 64)

    def __post_init__(self):
        object.__setattr__(self, "region_test", RegionTest(self.region_test))
        if not self.region_weight > 0 or not all(w > 0 for w in self.restoration_weights):
            raise ValueError("region_weight and restoration_weights: must be positive")
        if self.restoration_margin < 0 or self.restoration_max_iter < 1:
            raise ValueError("restoration_margin >= 0 and restoration_max_iter >= 1 needed")
        if not self.face_buckets or sorted(self.face_buckets) != list(self.face_buckets) or self.face_buckets[0] < 3:
            raise ValueError("face_buckets: an increasing sequence of face counts >= 3")


@lru_cache(maxsize=32)
def stage2_model(system: HybridSystem, weights: ObjectiveWeights = ObjectiveWeights(), faces: int = 8
                 ) -> KnotModel:
    """Original objective plus ``w * sum_v sum_f max(0, A_f v - b_f)^2`` over two regions per knot.

    Knot t must lie in the region of the segment before it and of the segment after it, so that
    consecutive knots share a convex region and the straight sweep between them stays in it.
    Per-knot parameters: one-hot mode (N_a), two regions each as A (faces x 2, row-major) and
    b (faces), padded with inactive rows (:meth:`RegionSet.padded`), and the penalty weight w.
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
        for v in system.footprint_expr(x):
            penalty += ca.sumsqr(ca.fmax(ca.mtimes(A, v) - b, 0))
    rT = ca.SX.sym("rT", 2 * n)
    return build_model(f"{system.name}_stage2_f{F}", x, u, r, system.relaxed(x, u, p),
                       {"control": control_cost(system, u, weights.control), "regions": r[-1] * penalty},
                       rT, {"goal": goal_cost(system, x, rT[:n], rT[n:], weights.goal)})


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
        from .environment import place_footprint

        verts = place_footprint(self.system.footprint, self.system.config(xs))
        regions = patch_regions(self.regions, self.env, verts, self.segments(xs))
        if regions is None:
            return None
        out = replace(self, regions=regions)
        return out if out.in_regions(xs) else None


@dataclass(frozen=True)
class Stage2Result:
    """Stage-2 outcome.

    ddp: the stage-2 DDP solve (None when restoration failed); iterates: xs of the start and of
    every accepted iterate (all passed the region test and the exact check); regions: the region
    set used (IRIS plus any separating regions); record: status record; note: what was done
    to the start ("patched regions", "restored").
    """

    ddp: DDPResult | None
    iterates: tuple
    regions: RegionSet
    record: StageRecord
    note: str = ""


def solve_stage2(system: HybridSystem, x0: np.ndarray, goal: np.ndarray, tol: np.ndarray,
                 modes: np.ndarray, us_init: np.ndarray, ref: np.ndarray, feasibility: Feasibility,
                 options: Stage2Options = Stage2Options(),
                 weights: ObjectiveWeights = ObjectiveWeights()) -> Stage2Result:
    """Fixed-mode, collision-constrained DDP from the controls us_init (T, m) under modes (T,).

    ref (T+1, n): reference states, used to assign regions to knots when the start collides.
    """
    t0 = time.perf_counter()
    modes = np.asarray(modes, int)
    T = len(modes)
    x0 = np.asarray(x0, float)
    goal_params = np.concatenate([goal, tol]).astype(float)
    lower, upper = system.lower[modes].copy(), system.upper[modes].copy()
    P = one_hot(modes, system.n_modes)
    feas = feasibility

    def ocp_for(regions: RegionSet, seg: np.ndarray, weight: float, margin: float = 0.0) -> OCP:
        used = max(len(regions.b[i]) for i in np.unique(seg))
        buckets = options.face_buckets
        faces = next((f for f in buckets if f >= used), buckets[-1])
        before = np.concatenate([seg[:1], seg[:-1]])  # knot t: segments t-1 and t
        params = np.hstack([P, regions.padded(before, faces, margin), regions.padded(seg, faces, margin),
                            np.full((T, 1), weight)])
        return OCP(stage2_model(system, weights, faces), x0, params, goal_params, lower, upper)

    us = np.asarray(us_init, float)
    xs = system.rollout(x0, us, modes)
    note = ""
    restoration_iters = 0
    if feas.exact(xs).collision_free and not feas.in_regions(xs):
        patched = feas.patched(xs)
        if patched is not None:
            feas, note = patched, "patched regions"
    if not feas.ok(xs):
        # restoration: pull the footprints into regions assigned along the reference path
        seg = feas.segments(xs)
        missing = seg < 0
        if missing.any():
            ix, iy, _ = system.pose
            seg[missing] = feas.regions.nearest(ref[1:][missing][:, [ix, iy]])
        ddp_opts = replace(options.ddp, max_iter=options.restoration_max_iter)
        for weight in options.restoration_weights:
            res = solve_ddp(ocp_for(feas.regions, seg, weight, options.restoration_margin), us, ddp_opts)
            restoration_iters += res.iterations
            us, xs = res.ws, res.xs
            if feas.ok(xs):
                break
        if not feas.ok(xs):
            record = StageRecord(StageStatus.RESTORATION_FAILED, restoration_iters, time.perf_counter() - t0,
                                 "the stage-1 trajectory collides and the region penalty could not pull it "
                                 "into the free-space regions", dict(restoration_iterations=restoration_iters))
            return Stage2Result(None, (), feas.regions, record, "restoration failed")
        note = "restored"
    seg = feas.segments(xs)
    iterates = [xs]

    def accept(xn, wn):
        if feas.ok(xn):
            iterates.append(xn)
            return True
        return False

    res = solve_ddp(ocp_for(feas.regions, seg, options.region_weight), us, options.ddp, accept=accept)
    record = StageRecord(StageStatus.from_ddp(res.status), res.iterations, time.perf_counter() - t0, res.reason,
                         dict(restoration_iterations=restoration_iters, start=note or "stage-1 trajectory",
                              regions=len(feas.regions), gains=res.K is not None))
    return Stage2Result(res, tuple(iterates), feas.regions, record, note)
