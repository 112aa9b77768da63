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

import math
import time
from dataclasses import dataclass, field, replace

import casadi as ca
import numpy as np

from .ddp import DDPOptions, DDPResult, solve_ddp
from .environment import CollisionReport, Environment, check_trajectory, place_footprint
from .kernels import kernel, prepare
from .models import OCP, CallTerm, KnotModel, build_model, build_models, deferred_model, model_cache
from .objective import ObjectiveWeights, goal_cost, one_hot, symbolic_control_cost
from .regions import (RegionSet, RegionTest, obstacle_pieces, patch_regions, segment_regions,
                      segment_separating_regions, workspace_halfspaces)
from .result import StageRecord, StageStatus
from .systems import HybridSystem

__all__ = ["Stage2Options", "Stage2Result", "Stage2Run", "Feasibility", "solve_stage2", "stage2_model", "stage2_ocp"]


@dataclass(frozen=True)
class Stage2Options:
    """Stage-2 settings.

    Attributes:
        ddp: options of each DDP run (one per barrier weight). Its line search starts at or
            below twice the step at which the linearised rollout reaches a region face
            (``fraction_to_boundary`` 2, :class:`~chddp_opt.ddp.DDPOptions`): on the larger
            shipped box problems that skips 60-73 % of the trials, most of which left the
            barrier's domain (stage 2 alone 0.83x the time on box_corridor; README, Known
            limitations).
        barrier_init, barrier_factor, barrier_min: the barrier weight mu starts at barrier_init
            and is multiplied by barrier_factor (in (0, 1)) after each DDP run down to barrier_min.
        max_outer: DDP runs at most (regions rebuilt and mu lowered between runs).
        tol_outer: stop once mu is at barrier_min and a run improves the objective by less than
            this, relative.
        pieces_per_segment: nearest convex obstacle pieces that bound each segment's region.
        clearance: metres the footprint keeps from obstacles and walls (every region is shrunk by
            it; while the current trajectory is closer, by as much as keeps it strictly inside,
            so the runs approach it). 0 gives the contact-hugging optimum, which collides under
            the slightest disturbance; None: ``clearance_fraction`` x the footprint's
            circumradius (5.3 cm for the 0.5 m box; 0 for a point). Measured (README): at 5 cm
            every shipped box plan reaches the goal without collision in 100 of 100 disturbed
            closed-loop rollouts, at 0 m only 0-77 %, for 0.8-3.7 % more cost.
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

    ddp: DDPOptions = field(default_factory=lambda: DDPOptions(max_iter=100, tol_cost=1e-7,
                                                               fraction_to_boundary=2.0))
    barrier_init: float = 1e-2
    barrier_factor: float = 0.1
    barrier_min: float = 1e-6
    max_outer: int = 8
    tol_outer: float = 1e-5
    pieces_per_segment: int = 12
    clearance: float | None = None
    clearance_fraction: float = 0.15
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
        if self.clearance is not None and not (self.clearance >= 0 and np.isfinite(self.clearance)):
            raise ValueError(f"clearance: must be >= 0 metres, got {self.clearance}")
        if not 0 <= self.clearance_fraction < 1:
            raise ValueError(f"clearance_fraction: must be in [0, 1), got {self.clearance_fraction}")
        if self.max_outer < 1 or self.pieces_per_segment < 0 or self.tol_outer < 0:
            raise ValueError("max_outer >= 1, pieces_per_segment >= 0 and tol_outer >= 0 needed")
        if not all(w > 0 for w in self.restoration_weights):
            raise ValueError("restoration_weights: must be positive")
        if self.restoration_margin < 0 or self.restoration_max_iter < 1:
            raise ValueError("restoration_margin >= 0 and restoration_max_iter >= 1 needed")
        if not self.face_buckets or sorted(self.face_buckets) != list(self.face_buckets) or self.face_buckets[0] < 3:
            raise ValueError("face_buckets: an increasing sequence of face counts >= 3")

    def clearance_for(self, system: HybridSystem) -> float:
        """The clearance (m) stage 2 keeps for this system (see ``clearance``)."""
        return self.clearance_fraction * system.circumradius if self.clearance is None else float(self.clearance)


@kernel(cache=True, nogil=True)
def _segment_slack(A, b, verts, out):
    """out[t] = min over the footprint vertices v of knots t and t+1 and the faces of segment
    t's region of b - A v (A (T, F, 2), b (T, F), verts (T+1, k, 2), C-contiguous); NaN where any
    term is NaN. The same products and sums as numpy's ``b - (A0 v0 + A1 v1)``, so the same bits,
    without numpy's (T, k, F) temporaries: 4x faster (0.32 against 1.3 ms at T = 1600, 16 faces)."""
    T, F = b.shape
    k = verts.shape[1]
    for t in range(T):
        best, nan = np.inf, False
        for knot in range(t, t + 2):
            for j in range(k):
                x, y = verts[knot, j, 0], verts[knot, j, 1]
                for f in range(F):
                    s = b[t, f] - (A[t, f, 0] * x + A[t, f, 1] * y)
                    best = min(best, s)
                    nan |= s != s
        out[t] = np.nan if nan else best


@kernel(cache=True, nogil=True)
def _implied_free(A, b, free, xs, fp, ix, iy, ith, radius) -> bool:
    """Whether every segment t is ``free[t]`` and keeps, at both of its knots, each footprint
    vertex (fp (k, 2), body frame) at least its rotation sagitta plus 1e-12 inside its region
    (A (T, F, 2), b (T, F)): the line search's test that makes the exact check unnecessary.

    One pass over the states xs (T+1, n) with the pose at (ix, iy, ith; ith < 0: no
    orientation), stopping at the first segment that fails: the same products as
    ``place_footprint``, ``_segment_slack`` and the sagitta in numpy, so the same answer, without
    their (T+1, k, 2) and (T,) temporaries (a NaN anywhere fails, as there)."""
    T, F = b.shape
    k = fp.shape[0]
    for t in range(T):
        if not free[t]:
            return False
        sag = 0.0
        if ith >= 0:
            dth = abs((xs[t + 1, ith] - xs[t, ith] + np.pi) % (2 * np.pi) - np.pi)
            sag = radius * (1 - math.cos(dth / 2))
        need = sag + 1e-12
        for knot in range(t, t + 2):
            th = xs[knot, ith] if ith >= 0 else 0.0
            c, s = math.cos(th), math.sin(th)
            px, py = xs[knot, ix], xs[knot, iy]
            for j in range(k):
                x = c * fp[j, 0] - s * fp[j, 1] + px
                y = s * fp[j, 0] + c * fp[j, 1] + py
                for f in range(F):
                    if not b[t, f] - (A[t, f, 0] * x + A[t, f, 1] * y) >= need:
                        return False
    return True


def warm_up() -> None:
    """Have stage 2's kernels ready (``make install`` runs it; see :mod:`chddp_opt.kernels`)."""
    prepare(_segment_slack, np.zeros((1, 1, 2)), np.zeros((1, 1)), np.zeros((2, 1, 2)), np.zeros(1))
    prepare(_implied_free, np.zeros((1, 1, 2)), np.zeros((1, 1)), np.zeros(1, bool), np.zeros((2, 3)),
            np.zeros((1, 2)), 0, 1, 2, 0.0)
    prepare(_max_step, np.zeros(1, np.int64), np.zeros((1, 2)), np.zeros(1), np.zeros((1, 2)), np.zeros((2, 3)),
            np.zeros((2, 3)), 0, 1, 2, 0.995)


#: region faces per call of the compiled region terms: a call whose faces are all padding is
#: skipped at run time (see models.CallTerm), so a knot pays for its regions' real faces
REGION_CHUNK = 4


def _region_terms(system: HybridSystem, x: ca.SX, rows: ca.SX, faces: int) -> tuple[ca.SX, ca.SX]:
    """(penalty, barrier) of the footprint at x against one padded region ``rows`` (3 faces):
    sum max(0, A v - b)^2 and -sum log(b - A v) over vertices v and faces (padding rows give 0).
    The plain definition: the model computes the same by chunks (``_chunk_functions``)."""
    A = ca.reshape(rows[:2 * faces], 2, faces).T
    b = rows[2 * faces:3 * faces]
    penalty, barrier = 0, 0
    for v in system.footprint_expr(x):
        s = b - ca.mtimes(A, v)
        penalty += ca.sumsqr(ca.fmax(-s, 0))
        barrier -= ca.sum1(ca.log(s))
    return penalty, barrier


def _chunk_functions(system: HybridSystem, C: int) -> dict[str, tuple[ca.Function, ca.Function]]:
    """Value and hand-derived (value, gradient (n,), Hessian (n*n,)) functions of the two region
    terms over one chunk of C faces, in (x, q = [A (C x 2, row-major) | b (C) | weight], the
    footprint's body-frame vertices (k x 2, row-major; none for a point)):

    * ``barrier``: -weight sum_i log prod_j max(b_i - a_i v_j, 0) (one log per face: the
      product of a face's vertex slacks; a slack <= 0 makes it +inf, so a trial outside the
      region has an infinite cost, as with a log per vertex);
    * ``penalty``: weight sum_ij max(0, a_i v_j - b_i)^2.

    Vertices v_j = p + R(theta) c_j (the pose of ``system.pose``, footprint vertices c_j, or the
    point). With d_j = R c_j, dv/dtheta = perp(d_j) = (-d_jy, d_jx), d2v/dtheta2 = -d_j, so for
    s = b - a.v: ds/dp = -a, ds/dtheta = -a.perp(d), d2s/dtheta2 = a.d, and
    grad(-log s) = (a, a.perp(d)) / s, Hess(-log s) = g g^T / s^2 - (a.d) / s e_theta e_theta^T.
    About 30 operations per (face, vertex) instead of about 90 from automatic differentiation.
    """
    n = system.n
    ix, iy, ith = system.pose
    k = 0 if system.footprint is None else len(system.footprint)
    x, q, fp = ca.SX.sym("x", n), ca.SX.sym("q", 3 * C + 1), ca.SX.sym("footprint", 2 * k)
    A, b, wgt = [(q[2 * i], q[2 * i + 1]) for i in range(C)], [q[2 * C + i] for i in range(C)], q[3 * C]
    body = [(ca.SX(0.0), ca.SX(0.0))] if k == 0 else [(fp[2 * j], fp[2 * j + 1]) for j in range(k)]
    if ith is None:
        ds = body
    else:
        c, sn = ca.cos(x[ith]), ca.sin(x[ith])
        ds = [(c * cx - sn * cy, sn * cx + c * cy) for cx, cy in body]
    px, py = x[ix], x[iy]
    rot = ith is not None

    def place(gp, gth, hpp, hpt, htt):
        """gradient and Hessian in x from the pose blocks (p: 2, theta)."""
        g = ca.SX.zeros(n)
        H = ca.SX.zeros(n, n)
        g[ix], g[iy] = gp[0], gp[1]
        H[ix, ix], H[ix, iy], H[iy, ix], H[iy, iy] = hpp[0], hpp[1], hpp[1], hpp[2]
        if rot:
            g[ith] = gth
            H[ix, ith] = H[ith, ix] = hpt[0]
            H[iy, ith] = H[ith, iy] = hpt[1]
            H[ith, ith] = htt
        return g, ca.vec(H.T)

    bar_v, pen_v = ca.SX(0), ca.SX(0)
    bar_gp, pen_gp = [ca.SX(0), ca.SX(0)], [ca.SX(0), ca.SX(0)]
    bar_gt, pen_gt = ca.SX(0), ca.SX(0)
    bar_pp, pen_pp = [ca.SX(0)] * 3, [ca.SX(0)] * 3
    bar_pt, pen_pt = [ca.SX(0), ca.SX(0)], [ca.SX(0), ca.SX(0)]
    bar_tt, pen_tt = ca.SX(0), ca.SX(0)
    for (ax, ay), bi in zip(A, b):
        prod, inv_sum, inv2_sum, inv2t_sum = ca.SX(1), ca.SX(0), ca.SX(0), ca.SX(0)
        ind_sum, ind_t_sum, e_sum = ca.SX(0), ca.SX(0), ca.SX(0)
        for dx, dy in ds:
            s = bi - (ax * (px + dx) + ay * (py + dy))
            prod *= ca.fmax(s, 0)
            inv = 1 / s
            inv2 = inv * inv
            inv_sum += inv
            inv2_sum += inv2
            e = ca.fmax(-s, 0)
            ind = e > 0
            pen_v += e * e
            e_sum += e
            ind_sum += ind
            if rot:
                t = ay * dx - ax * dy  # a . perp(d)
                u = ax * dx + ay * dy  # a . d
                bar_gt += inv * t
                inv2t_sum += inv2 * t
                bar_tt += inv2 * t * t - inv * u
                pen_gt += 2 * e * t
                ind_t_sum += ind * t
                pen_tt += 2 * ind * t * t - 2 * e * u
        bar_v -= ca.log(prod)
        bar_gp = [bar_gp[0] + inv_sum * ax, bar_gp[1] + inv_sum * ay]
        bar_pp = [bar_pp[0] + inv2_sum * ax * ax, bar_pp[1] + inv2_sum * ax * ay, bar_pp[2] + inv2_sum * ay * ay]
        bar_pt = [bar_pt[0] + inv2t_sum * ax, bar_pt[1] + inv2t_sum * ay]
        pen_gp = [pen_gp[0] + 2 * e_sum * ax, pen_gp[1] + 2 * e_sum * ay]
        pen_pp = [pen_pp[0] + 2 * ind_sum * ax * ax, pen_pp[1] + 2 * ind_sum * ax * ay,
                  pen_pp[2] + 2 * ind_sum * ay * ay]
        pen_pt = [pen_pt[0] + 2 * ind_t_sum * ax, pen_pt[1] + 2 * ind_t_sum * ay]
    out = {}
    for name, v, gp, gt, hpp, hpt, htt in (("barrier", bar_v, bar_gp, bar_gt, bar_pp, bar_pt, bar_tt),
                                           ("penalty", pen_v, pen_gp, pen_gt, pen_pp, pen_pt, pen_tt)):
        g, H = place(gp, gt, hpp, hpt, htt)
        tag = f"{system.name}_{name}{C}"
        out[name] = (ca.Function(tag, [x, q, fp], [wgt * v]),
                     ca.Function(f"{tag}_d", [x, q, fp], [wgt * v, wgt * g, wgt * H]))
    return out


def _region_calls(system: HybridSystem, par: ca.SX, blocks: list[int], faces: int, weight: ca.SX,
                  kind: str, on: ca.SX, fns) -> CallTerm:
    """The ``kind`` region term over the padded regions starting at ``par[o]`` for o in blocks
    (3 faces entries each), one call per chunk of REGION_CHUNK faces; a call is on when ``on``
    and its chunk has a real face (padding rows are A = 0, b = 1)."""
    C = REGION_CHUNK
    g, gd = fns[kind]
    qs, active = [], []
    for o in blocks:
        for c0 in range(0, faces, C):
            k = min(C, faces - c0)
            Ac = par[o + 2 * c0:o + 2 * (c0 + k)]
            bc = par[o + 2 * faces + c0:o + 2 * faces + c0 + k]
            # a short last chunk is padded to C faces with inactive rows
            q = ca.vertcat(Ac, ca.SX.zeros(2 * (C - k)), bc, ca.SX.ones(C - k), weight)
            qs.append(q)
            active.append(ca.logic_and(on, ca.sumsqr(Ac) > 0))
    # the footprint's vertices: entries of the system's run-time parameters, passed once per knot
    body = [e for vertex in system.symbolic_footprint() or [] for e in vertex]
    return CallTerm(g, tuple(qs), tuple(active), gd, shared=ca.vertcat(*body) if body else ca.SX(0, 1))


def _kernel_pose(system: HybridSystem) -> tuple[np.ndarray, int, int, int]:
    """How stage 2's kernels take a system's geometry: the footprint's body-frame vertices
    (k, 2; one vertex at the origin for a point) and the pose indices (ix, iy, ith; ith = -1:
    no orientation)."""
    ix, iy, ith = system.pose
    body = np.zeros((1, 2)) if system.footprint is None else np.ascontiguousarray(system.footprint, float)
    return body, ix, iy, -1 if ith is None else ith


@kernel(cache=True, nogil=True)
def _max_step(knot, A, b, fp, xs, dx, ix, iy, ith, tau) -> float:
    """tau times the largest alpha for which every slack b_r - a_r.v_j(xs[knot_r] + alpha
    dx[knot_r]) stays positive to first order, or 1 (the least of the two): face r (A (N, 2),
    b (N,)) of knot knot_r's regions, footprint vertex v_j = p + R(theta) c_j (fp (k, 2), body
    frame; ith < 0: no orientation). The rate of a slack is exact: d v_j / d alpha =
    dp + dtheta perp(R c_j). Slacks already at or below 0 and growing slacks do not bound it."""
    k = fp.shape[0]
    v = np.empty((k, 4))  # the current knot's vertices and their rates (x, y, dx, dy)
    limit, last = np.inf, -1
    for r in range(knot.shape[0]):  # knot is ascending: each knot's vertices are placed once
        t = knot[r]
        if t != last:
            last = t
            th, dth = (xs[t, ith], dx[t, ith]) if ith >= 0 else (0.0, 0.0)
            c, s = math.cos(th), math.sin(th)
            for j in range(k):
                ddx = c * fp[j, 0] - s * fp[j, 1]
                ddy = s * fp[j, 0] + c * fp[j, 1]
                v[j, 0], v[j, 1] = xs[t, ix] + ddx, xs[t, iy] + ddy
                v[j, 2], v[j, 3] = dx[t, ix] - dth * ddy, dx[t, iy] + dth * ddx
        ax, ay, br = A[r, 0], A[r, 1], b[r]
        for j in range(k):
            slack = br - (ax * v[j, 0] + ay * v[j, 1])
            rate = -(ax * v[j, 2] + ay * v[j, 3])
            if slack > 0 and rate < 0 and slack < -rate * limit:
                limit = slack / -rate
    return min(1.0, tau * limit)


class RegionSlack:
    """What stage 2's barrier keeps positive (``OCP.slack``, for the line search's
    fraction-to-boundary rule): b - A v of every footprint vertex v at knot t against the real
    (not padding) faces of its two barrier regions (rows (T+1, 3 faces) each, the knot's model
    parameters). Calling it gives the slacks (N, k); :meth:`max_step` the rule's step bound in
    one compiled pass (:func:`_max_step`; ``knot`` ascending)."""

    def __init__(self, system: HybridSystem, rows1: np.ndarray, rows2: np.ndarray, faces: int):
        F = faces
        A = np.concatenate([rows1[:, :2 * F].reshape(-1, F, 2), rows2[:, :2 * F].reshape(-1, F, 2)], axis=1)
        b = np.concatenate([rows1[:, 2 * F:], rows2[:, 2 * F:]], axis=1)  # (T+1, 2F)
        real = np.any(A != 0, axis=2)  # padding rows are A = 0, b = 1
        self.system = system
        self.knot = np.nonzero(real)[0].astype(np.int64)
        self.A, self.b = np.ascontiguousarray(A[real], float), np.ascontiguousarray(b[real], float)
        self.pose = _kernel_pose(system)

    def __call__(self, xs: np.ndarray) -> np.ndarray:
        verts = place_footprint(self.system.footprint, self.system.config(xs))[self.knot]  # (N, k, 2)
        return self.b[:, None] - self.A[:, 0:1] * verts[:, :, 0] - self.A[:, 1:2] * verts[:, :, 1]

    def max_step(self, xs: np.ndarray, dx: np.ndarray, tau: float) -> float:
        """tau times the largest step along dx (T+1, n) that keeps every slack positive to first
        order, at most 1."""
        body, ix, iy, ith = self.pose
        return float(_max_step(self.knot, self.A, self.b, body, np.ascontiguousarray(xs, float),
                               np.ascontiguousarray(dx, float), ix, iy, ith, float(tau)))


@model_cache
def stage2_model(system: HybridSystem, weights: ObjectiveWeights = ObjectiveWeights(), faces: int = 8,
                 mode: int | None = None) -> KnotModel:
    """Original objective plus region terms over the two segments around each knot.

    Per-knot parameters: one-hot mode (N_a), the regions of the segment before and after the
    knot, each ``[A (faces x 2, row-major) | b (faces)]`` padded with inactive rows
    (:meth:`RegionSet.padded`), a quadratic-penalty weight w (restoration) and a barrier weight
    mu. Terminal parameters: goal, tolerance, the last segment's region and mu. Term names:
    ``control``, ``goal`` (the original objective), ``regions`` (penalty), ``barrier``.

    ``mode=None``: the dynamics of every mode weighted by the one-hot parameter (built when
    first evaluated: :func:`~chddp_opt.models.deferred_model`); ``mode=a``: mode
    a's dynamics alone (the one-hot is then ignored), one model of a family sharing one
    library; an OCP picks the model per knot (``OCP(models=..., model_index=modes)``), so that
    a knot evaluates only its own mode. Same layout and, under a knot's own one-hot, the same
    numbers. The region terms are calls per chunk of faces (``REGION_CHUNK``) with
    hand-written derivatives, skipped where the chunk is padding (see ``_chunk_functions``).
    """
    if mode is not None and not 0 <= mode < system.n_modes:
        raise ValueError(f"mode: must be in [0, {system.n_modes}), got {mode}")
    family = _stage2_family(system, weights, faces)
    if mode is not None:
        return family[mode]
    # the all-modes model fixes stage 2's layout and serves CasADi's mapped fallback; the knots
    # call the family natively, so it is built only if something evaluates it
    return deferred_model(family[0], f"{system.name}_stage2c_f{faces}",
                          lambda: _stage2_models(system, weights, faces, None)[0])


@model_cache
def _stage2_family(system: HybridSystem, weights: ObjectiveWeights, faces: int) -> tuple[KnotModel, ...]:
    return _stage2_models(system, weights, faces, tuple(range(system.n_modes)))


def _stage2_models(system: HybridSystem, weights: ObjectiveWeights, faces: int,
                   modes: tuple[int, ...] | None) -> tuple[KnotModel, ...]:
    n, m, na = system.n, system.m, system.n_modes
    x, u = ca.SX.sym("x", n), ca.SX.sym("u", m)
    F = faces
    theta = system.theta
    r = ca.SX.sym("r", na + 6 * F + 2)
    p, w, mu = r[:na], r[na + 6 * F], r[na + 6 * F + 1]
    fns = _chunk_functions(system, REGION_CHUNK)
    blocks = [na, na + 3 * F]
    # mu = 0 switches the barrier off (restoration starts outside the regions, where log is NaN)
    penalty = _region_calls(system, r, blocks, F, w, "penalty", w != 0, fns)
    barrier = _region_calls(system, r, blocks, F, mu, "barrier", mu > 0, fns)
    rT = ca.SX.sym("rT", 2 * n + 3 * F + 1)
    muT = rT[-1]
    barrier_T = _region_calls(system, rT, [2 * n], F, muT, "barrier", muT > 0, fns)
    running = {"control": symbolic_control_cost(system, u, weights.control), "regions": penalty, "barrier": barrier}
    terminal = {"goal": goal_cost(system, x, rT[:n], rT[n:2 * n], weights.goal), "barrier": barrier_T}
    if modes is None:
        return (build_model(f"{system.name}_stage2c_f{F}", x, u, r, system.symbolic_relaxed(x, u, p), running,
                            rT, terminal, theta=theta),)
    return build_models(f"{system.name}_stage2c_f{F}_modes", x, u, r,
                        [system.symbolic_discrete(x, u, a) for a in modes], running, rT, terminal, theta=theta)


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

    def collision_free(self, xs: np.ndarray) -> bool:
        """The exact check's verdict alone (no clearance queries)."""
        return check_trajectory(self.env, self.system.footprint, self.system.config(xs), clearance=False).collision_free

    def ok(self, xs: np.ndarray) -> bool:
        return self.in_regions(xs) and self.collision_free(xs)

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


def face_count(regions: RegionSet, seg: np.ndarray, buckets: tuple) -> int:
    """The smallest face bucket (compiled model size) that holds the regions regions[seg]."""
    used = max(len(regions.b[i]) for i in set(seg.tolist()))
    return next((f for f in buckets if f >= used), buckets[-1])


def stage2_ocp(system: HybridSystem, weights: ObjectiveWeights, x0: np.ndarray, goal: np.ndarray, tol: np.ndarray,
               modes: np.ndarray, regions: RegionSet, seg: np.ndarray, weight: float, mu: float, buckets: tuple,
               margin: float = 0.0, slack: bool = True) -> OCP:
    """Stage 2's problem under modes (T,): knot t constrained to the regions of segments t-1 and
    t (segment t in region regions[seg[t]], shrunk by margin), the region-violation penalty at
    ``weight`` and the log barrier at ``mu`` (0: none); the terminal state in the last segment's
    region. One model per mode (each knot evaluates only its own mode's dynamics); the all-modes
    model fixes the layout and serves CasADi's mapped fallback. slack: the line search's
    vectorised region test (with mu > 0)."""
    T = len(modes)
    faces = face_count(regions, seg, buckets)
    rows_after = regions.padded(seg, faces, margin)
    rows_before = np.concatenate([rows_after[:1], rows_after[:-1]])  # the same rows, one knot later
    params = np.hstack([one_hot(modes, system.n_modes), rows_before, rows_after, np.full((T, 1), weight),
                        np.full((T, 1), mu)])
    last = rows_after[-1:]
    terminal = np.concatenate([goal, tol, last[0], [mu]]).astype(float)
    per_mode = tuple(stage2_model(system, weights, faces, a) for a in range(system.n_modes))
    slack_fn = RegionSlack(system, np.concatenate([rows_before, last]), np.concatenate([rows_after, last]),
                             faces) if slack and mu > 0 else None
    return OCP(stage2_model(system, weights, faces), np.asarray(x0, float), params, terminal,
               system.lower[modes].copy(), system.upper[modes].copy(), models=per_mode, model_index=modes,
               slack=slack_fn)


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
    return Stage2Run(system, x0, goal, tol, modes, us_init, ref, feasibility, options, weights, guide,
                     deadline).result()


class Stage2Run:
    """One stage-2 solve advanced a barrier run at a time (:meth:`advance`), so that the
    pipeline can compare candidates after their first runs and end the ones far costlier than
    another (:meth:`stop`); :func:`solve_stage2` runs one to its end, with the same bits.
    Arguments as :func:`solve_stage2`; nothing runs before the first :meth:`advance`.

    runs: barrier runs done; objective: the last run's objective (control + goal; None before
    the first); xs: its trajectory; seconds: the time spent in the run (pauses not counted).
    """

    def __init__(self, *args, **kwargs):
        self._steps = _stage2_steps(*args, **kwargs)
        self._result: Stage2Result | None = None
        self.runs, self.objective, self.xs, self.seconds = 0, None, None, 0.0

    def _send(self, message: str | None) -> None:
        t = time.perf_counter()
        try:
            self.runs, self.objective, self.xs = self._steps.send(message)
        except StopIteration as end:
            self._result = end.value
        self.seconds += time.perf_counter() - t

    @property
    def finished(self) -> bool:
        return self._result is not None

    def advance(self, runs: int | None = None) -> "Stage2Run":
        """Up to ``runs`` more barrier runs (None: to the end; the first call also restores a
        colliding start)."""
        while not self.finished and (runs is None or runs > 0):
            self._send(None)
            runs = None if runs is None else runs - 1
        return self

    def stop(self, reason: str) -> None:
        """End after the runs done so far (status ``pruned``, ``reason``), keeping their best."""
        if not self.finished:
            self._send(reason)

    def result(self) -> Stage2Result:
        self.advance()
        r = self._result
        return replace(r, record=replace(r.record, seconds=self.seconds))


def _stage2_steps(system: HybridSystem, x0: np.ndarray, goal: np.ndarray, tol: np.ndarray,
                  modes: np.ndarray, us_init: np.ndarray, ref: np.ndarray, feasibility: Feasibility,
                  options: Stage2Options = Stage2Options(),
                  weights: ObjectiveWeights = ObjectiveWeights(), guide: RegionSet | None = None,
                  deadline: float | None = None):
    """:class:`Stage2Run`'s generator: yields (runs, objective, xs) after each barrier run
    (sent a reason, it ends there as pruned) and returns the :class:`Stage2Result`."""
    t0 = time.perf_counter()
    modes = np.asarray(modes, int)
    T = len(modes)
    x0 = np.asarray(x0, float)
    feas = feasibility

    def ocp_for(regions: RegionSet, seg: np.ndarray, weight: float, mu: float, margin: float = 0.0) -> OCP:
        return stage2_ocp(system, weights, x0, goal, tol, modes, regions, seg, weight, mu, options.face_buckets,
                          margin)

    us = np.asarray(us_init, float)
    xs = system.rollout(x0, us, modes)
    note = ""
    restoration_iters = 0
    if not feas.collision_free(xs):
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
            if feas.collision_free(xs):
                break
        if not feas.collision_free(xs):
            record = StageRecord(StageStatus.RESTORATION_FAILED, restoration_iters, time.perf_counter() - t0,
                                 "the stage-1 trajectory collides and the region penalty could not pull it "
                                 "into the free-space regions", dict(restoration_iterations=restoration_iters))
            return Stage2Result(None, (), feas.regions, record, "restoration failed")
        note = "restored"

    iterates = [xs]
    radius = system.circumradius
    clearance = options.clearance_for(system)
    ith = system.pose[2]
    state = {}  # the current outer run's per-segment region rows and which of them are free sets

    def segment_slack(A: np.ndarray, b: np.ndarray, xn: np.ndarray) -> np.ndarray:
        """(T,) least slack b - A v over the footprint vertices v of both knots of each segment;
        A (T, F, 2), b (T, F): each segment's region (padded rows have slack 1)."""
        verts = place_footprint(system.footprint, system.config(xn))  # (T+1, k, 2)
        out = np.empty(len(b))
        _segment_slack(np.ascontiguousarray(A, float), np.ascontiguousarray(b, float),
                       np.ascontiguousarray(verts, float), out)
        return out

    def sagitta(xn: np.ndarray) -> np.ndarray:
        """(T,) largest distance a footprint vertex strays from the straight line between its
        positions at knots t and t+1 while the pose turns by dtheta: R (1 - cos(dtheta / 2))."""
        if ith is None:
            return np.zeros(len(xn) - 1)
        dth = np.abs((np.diff(xn[:, ith]) + np.pi) % (2 * np.pi) - np.pi)
        return radius * (1 - np.cos(dth / 2))

    body, ix, iy, k_ith = _kernel_pose(system)

    def implied_free(xn: np.ndarray) -> bool:
        """Every segment's footprints lie in a free convex region with slack at least the
        rotation sagitta: then the swept footprint is inside it and the exact check cannot fail
        (the exact check runs where this fails)."""
        return bool(_implied_free(state["A"], state["b"], state["free"], np.ascontiguousarray(xn, float), body,
                                  ix, iy, k_ith, radius))

    def accept(xn, wn):  # the barrier kept xn in its regions (finite cost); the exact check judges
        if implied_free(xn) or feas.collision_free(xn):
            iterates.append(xn)
            return True
        return False

    def objective(res: DDPResult) -> float:
        return res.cost_terms["control"] + res.cost_terms["goal"]

    all_pieces = len(obstacle_pieces(feas.env)) <= options.pieces_per_segment

    def regions_around(xs: np.ndarray) -> tuple[np.ndarray, int, RegionSet, np.ndarray, bool]:
        """Each segment's region for the next DDP run (see ``Stage2Options.regions``): grown
        around it (a free set when every obstacle piece bounds it) or an IRIS region; where the
        segment's straight hull touches a piece (a rotating sweep can clear what the straight
        hull does not) an IRIS region holding it, else the workspace box. Returns the regions'
        rows (T, 3 F; ``RegionSet.padded``) and F, the regions shrunk by the clearance and a
        sagitta margin (what the barrier uses), the free mask (T,) and whether the full clearance
        could be applied everywhere."""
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
        # shrink each region by the clearance plus twice its segment's rotation sagitta (so that
        # the barrier keeps the swept footprint inside and implied_free holds near walls), but
        # never so far that the current trajectory leaves it: the barrier needs a strictly
        # feasible start, and the next run can take the rest
        F = face_count(full, np.arange(T), options.face_buckets)
        rows = full.padded(np.arange(T), F)
        slack = segment_slack(rows[:, :2 * F].reshape(T, F, 2), rows[:, 2 * F:], xs)
        want = clearance + 2 * sagitta(xs) + 1e-9
        room = slack - np.minimum(1e-3, 0.5 * slack)
        # a segment that keeps the clearance but not the comfortable 1 mm more keeps the full
        # clearance as its margin (it stays strictly inside); with `room` alone it lost up to
        # 1 mm of it per run, so the runs crept towards the walls and lost the clearance after
        # 1-3 runs. A segment short of the clearance gets the 1 mm, which the barrier pushes out of.
        tight = slack - np.minimum(1e-7, 0.5 * slack)
        keeps = np.maximum(room, np.minimum(clearance, tight))
        margin = np.clip(np.minimum(want, np.where(slack >= clearance, keeps, room)), 0.0, None)
        # b - margin |a| per face, for all segments at once (np.linalg.norm's own arithmetic, so
        # the same bits as a call per segment: T calls of it were 3 % of stage 2 at T = 1600)
        faces = [len(bt) for bt in b]
        rows_A = np.concatenate(A)
        norms = np.sqrt(np.add.reduce(rows_A * rows_A, axis=1))
        b_shrunk = np.concatenate(b) - np.repeat(margin, faces) * norms
        ends = np.cumsum(faces).tolist()  # slices, as np.split makes them (at a fifth of its cost)
        shrunk = replace(full, b=tuple(b_shrunk[e - f:e] for e, f in zip(ends, faces)))
        return rows, F, shrunk, free, bool(np.all(margin >= clearance * (1 - 1e-9)))

    seg = np.arange(T)
    mu = options.barrier_init
    start_us = us
    best, best_j, runs, iterations, best_clear = None, np.inf, [], 0, False
    j_prev = np.inf
    timed_out, done, pruned = False, False, None
    for k in range(options.max_outer):
        if k > 0 and deadline is not None and time.perf_counter() > deadline:
            timed_out = True
            break
        rows, F, regions, free, clear = regions_around(xs)
        ocp = ocp_for(regions, seg, 0.0, mu)
        state.update(A=np.ascontiguousarray(rows[:, :2 * F]).reshape(T, F, 2),  # copied once per run
                     b=np.ascontiguousarray(rows[:, 2 * F:]), free=np.ascontiguousarray(free, bool))
        res = solve_ddp(ocp, us, options.ddp, accept=accept)
        iterations += res.iterations
        runs.append(res.status.value)
        us, xs = res.ws, res.xs
        j = objective(res)
        # the best run among those that keep the full clearance (any run until one does)
        if (clear and not best_clear) or (clear == best_clear and j < best_j):
            best, best_j, best_regions, best_clear, best_mu = res, j, regions, clear, mu
        done = mu <= options.barrier_min * (1 + 1e-12) and j_prev - j <= options.tol_outer * abs(j_prev)
        j_prev = j
        if done:
            break
        pruned = yield len(runs), j, xs
        if pruned:
            break
        mu = max(mu * options.barrier_factor, options.barrier_min)
    status = StageStatus.TIME_LIMIT if timed_out else StageStatus.from_ddp(best.status)
    reason = f"time limit reached after {len(runs)} barrier runs" if timed_out else best.reason
    if pruned:
        status, reason = StageStatus.PRUNED, pruned
    elif not timed_out and not done and status is StageStatus.CONVERGED:  # the runs ran out, not the progress
        status = StageStatus.MAX_ITERATIONS
        reason = (f"{options.max_outer} barrier runs (max_outer) ended with the objective still falling "
                  f"(mu {mu:.0e})")
    record = StageRecord(status, iterations, time.perf_counter() - t0, reason,
                         dict(restoration_iterations=restoration_iters, start=note or "stage-1 trajectory",
                              runs=len(runs), run_status=runs, barrier=mu, best_barrier=best_mu,
                              clearance_kept=best_clear, regions=len(feas.regions),
                              gains=best.K is not None))
    return Stage2Result(best, tuple(iterates), feas.regions, record, note, best_regions, start_us)
