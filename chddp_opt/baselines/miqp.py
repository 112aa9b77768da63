"""The hybrid problem as a mixed-integer program (SPEC 6, issue 8 item 3): a global-optimum
cross-check for CHDDP.

Transcription (a Drake ``MathematicalProgram``) over T steps, N_a modes, the free-space regions
R_j = {p : A_j p <= b_j} of a :class:`~chddp_opt.regions.RegionSet`:

* mode binaries z_ta (sum_a z_ta = 1) and per-mode control copies u_ta with
  lo_a z_ta <= u_ta <= hi_a z_ta; the control is u_t = sum_a u_ta;
* affine dynamics per mode, x_{t+1} = F_a(x_t, u_t) ~ A_ta x_t + B_ta u_t + c_ta: exact for a
  system that is affine in each mode (``hybrid_integrator``), otherwise linearised about a nominal
  trajectory (a CHDDP solution or the straight line start -> goal) inside a trust region. When
  every mode shares A_t the dynamics are linear in (x, z, u_ta); otherwise per-mode state copies
  (the convex hull of the mode disjunction over the trust box) keep them linear;
* region binaries y_tj: step t lies in region j, i.e. both knots t and t+1 (all footprint
  vertices, exact for a convex footprint) satisfy A_j p <= b_j - margin, so the segment is in
  the convex region and collision free;
* the objective of :mod:`chddp_opt.objective` exactly:
  ``w_u sum_t |(u_t - c)/s|^2 + w_goal sum_i (tau_i - 1)`` with the cones
  ``tau_i >= sqrt(1 + ((x_T - goal)_i / tol_i)^2)`` (the pseudo-Huber term, second-order cone
  representable). The control term is on the aggregate u_t, which for the one-speed integrator
  is also the convex hull of the mode disjunction (the perspective of the per-mode cost, projected).

Formulations of the region choice (:data:`FORMULATIONS`):

``bigm``
    A_j p_t <= b_j + M_tj (1 - y_tj) for both knots of step t, with M per row from the box that
    knot t can reach (workspace, reachability from the start or the trust region); adjacency
    cuts y_{t+1,k} <= sum_{j ~ k} y_tj (consecutive regions must intersect).
``hull``
    The convex hull (perspective) of the per-step disjunction: copies of both knots per region,
    A_j p^j <= b_j y_tj, x_t = sum_j p^j; adjacency cuts as above; optionally (``step_cuts``,
    translation-invariant one-speed systems such as ``hybrid_integrator``) per-copy step cuts:
    the copy's step lies in y_tj conv{0, dt u_max d_a} and u_t >= u_max sum_j gauge(step^j), so
    a relaxation that splits a step between regions on both sides of an obstacle pays the detour.
``gcs``
    Marcucci et al.'s shortest paths in graphs of convex sets on the time-expanded region graph:
    flows e_{t,jk} (step t in j, step t+1 in k, R_j and R_k intersecting) with conservation
    sum_k e_{t,jk} = y_tj, sum_j e_{t,jk} = y_{t+1,k}, and one copy of each shared knot per edge
    in e_{t,jk} (R_j cap R_k); the per-region segment copies are sums of edge copies; the same
    optional step cuts as ``hull``.

Measured (``python -m chddp_opt.baselines.miqp --formulation-study``, SCIP 6.3, 2 shared cores):
all formulations reach a proven 1 % gap within seconds on T = 20; below ~0.7 % the remaining gap
is the discrete-direction (mode) gap, which all formulations share, and ``bigm`` -- the smallest
LP -- closes it fastest, so it is the default. The step cuts tighten the root LP on paper but
slowed both ``hull`` and ``gcs``; they are off by default.

Solvers (:func:`choose_solver`): a licensed Gurobi or Mosek through Drake when one is available
and its licence works (checked by solving; licence failures fall back and are recorded), else SCIP
through :mod:`chddp_opt.baselines.scip` (licence-free). The trajectory is re-simulated and scored
by :func:`chddp_opt.evaluation.score`; the MIQP's own (linearised) plan cost is reported beside it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import casadi as ca
import numpy as np
import shapely
from pydrake.solvers import MathematicalProgram

from ..environment import Environment
from ..evaluation import score, switch_matrix
from ..objective import ObjectiveWeights, control_scale
from ..problem import Problem
from ..regions import RegionSet, segment_regions
from ..result import Result, SolveStatus, StageRecord, StageStatus, scored_result
from ..systems import HybridSystem
from .scip import SCIP_VERSION, solve_with_scip

__all__ = ["DEFAULT_SCIP_PARAMS", "MIQPOptions", "MIQPModel", "MIQPSolution", "FORMULATIONS", "SOLVERS", "build_miqp",
           "solve_miqp", "choose_solver", "available_solvers", "solve"]

FORMULATIONS = ("bigm", "hull", "gcs")
# SCIP settings used unless overridden (measured on the T = 20 one-obstacle integrator problem,
# 2 cores: the MPEC heuristic alone took 233 s of a 235 s gcs solve, the aggregation
# separator 3.5 s of a 7 s bigm root; without both every formulation reaches 1 % in 2-3 s)
DEFAULT_SCIP_PARAMS = {"heuristics/mpec/freq": -1, "separating/aggregation/freq": -1}
SOLVERS = ("auto", "gurobi", "mosek", "scip")
_AUTO_ORDER = ("gurobi", "mosek", "scip")


@dataclass(frozen=True)
class MIQPOptions:
    """Settings of the MIQP baseline.

    Attributes:
        formulation: region choice, one of :data:`FORMULATIONS` (see the module docstring);
            ``bigm`` (default) was the fastest to 1 % and to 1e-5 gaps in the formulation study.
        solver: ``auto`` (a licensed Gurobi, then Mosek, else SCIP) or one of them by name; a
            named licensed solver that fails falls back to SCIP (recorded in the result).
        horizon: T; default the problem's, else chosen as the pipeline does from the seed path.
        regions: the RegionSet to use (e.g. a CHDDP result's ``Result.regions``); default:
            computed as the pipeline does (IRIS seeded along the homotopy seed paths).
        nominal: linearisation trajectory for non-affine systems: ``auto`` (= ``chddp``),
            ``chddp`` (run the pipeline, use its trajectory and its regions when ``regions`` is
            None), ``straight`` (start -> goal line, centre controls) or a tuple (us (T, m),
            modes (T,)) rolled out from the start. Ignored for affine systems (exact dynamics).
        trust_region: non-affine systems: |x_t - xbar_t| <= this per state entry (m; rad for angles).
        time_limit: seconds for the solver when ``solve`` gets no time_limit.
        mip_gap: stop at this relative gap (SCIP limits/gap, Gurobi MIPGap, Mosek MIO gap).
        region_margin: regions are shrunk by this distance (m). Default 0: the MIQP has exactly
            CHDDP's feasible set (CHDDP's optima touch region boundaries; a 1e-6 m margin raised
            the optimum above CHDDP's cost by 8e-6 relative). Safety does not need a margin: the
            incumbent is polished by Clarabel (region rows met to ~1e-9 m), the regions keep 1e-7 m
            from the obstacles, and the result is re-checked by the exact collision check.
        adjacency: add the region adjacency cuts (bigm, hull; gcs has its flows).
        step_cuts: hull and gcs: per-copy step and speed cuts where they are valid (off by
            default: measured, they slowed both formulations; see :data:`FORMULATION_VARIANTS`).
        tangent_cuts: linear tangents per convex cost term (0: none) added to the cones, so that
            the solver's first LP sees the curvature (valid inequalities, not approximations).
        reachability: drop region binaries of steps that cannot reach the region from the start
            (translation-invariant systems) or from the trust box (others), and tighten big-M.
        goal_constraint: additionally require |x_T - goal| <= tolerance (off: the objective alone,
            exactly CHDDP's problem).
        warm_start: (us (T, m), modes (T,)) handed to the solver as a first incumbent (it is used
            when it lies in the regions), e.g. a CHDDP solution.
        seed: solver random seed (None: the SolveOptions seed).
        verbose: print the solver log.
        scip_params: SCIP parameters by name, over :data:`DEFAULT_SCIP_PARAMS` (e.g.
            ``{"heuristics/mpec/freq": 0}`` restores SCIP's own default for one).
    """

    formulation: str = "bigm"
    solver: str = "auto"
    horizon: int | None = None
    regions: RegionSet | None = field(default=None, repr=False)
    nominal: object = "auto"
    trust_region: float = 0.3
    time_limit: float = 300.0
    mip_gap: float = 1e-4
    region_margin: float = 0.0
    adjacency: bool = True
    step_cuts: bool = False
    tangent_cuts: int = 5
    reachability: bool = True
    goal_constraint: bool = False
    warm_start: tuple | None = field(default=None, repr=False)
    seed: int | None = None
    verbose: bool = False
    scip_params: dict = field(default_factory=dict, hash=False)

    def __post_init__(self):
        if self.formulation not in FORMULATIONS:
            raise ValueError(f"formulation: unknown {self.formulation!r} (choose from {', '.join(FORMULATIONS)})")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver: unknown {self.solver!r} (choose from {', '.join(SOLVERS)})")
        if self.horizon is not None and (int(self.horizon) != self.horizon or self.horizon < 1):
            raise ValueError(f"horizon: need an integer >= 1, got {self.horizon}")
        if not (isinstance(self.nominal, tuple) or self.nominal in ("auto", "chddp", "straight")):
            raise ValueError(f"nominal: 'auto', 'chddp', 'straight' or (us, modes), got {self.nominal!r}")
        if not self.trust_region > 0:
            raise ValueError(f"trust_region: must be positive, got {self.trust_region}")
        if not self.time_limit > 0:
            raise ValueError(f"time_limit: must be positive, got {self.time_limit}")
        if not 0 <= self.mip_gap < 1:
            raise ValueError(f"mip_gap: must be in [0, 1), got {self.mip_gap}")
        if int(self.tangent_cuts) != self.tangent_cuts or self.tangent_cuts < 0:
            raise ValueError(f"tangent_cuts: need an integer >= 0, got {self.tangent_cuts}")
        if not 0 <= self.region_margin < 0.1:
            raise ValueError(f"region_margin: must be in [0, 0.1) m, got {self.region_margin}")
        if self.regions is not None and not isinstance(self.regions, RegionSet):
            raise ValueError(f"regions: need a RegionSet, got {type(self.regions).__name__}")
        if self.warm_start is not None and len(self.warm_start) != 2:
            raise ValueError("warm_start: need (us, modes)")


# --------------------------------------------------------------------------- linearisation
@dataclass(frozen=True)
class _Affine:
    """Per-step, per-mode affine dynamics x' = A x + B u + c and per-knot vertex maps.

    A (T, N, n, n), B (T, N, n, m), c (T, N, n); G (T+1, k, 2, n), h (T+1, k, 2): footprint vertex
    k of knot t is G x + h; exact: True when both are exact (affine system, no rotation).
    """

    A: np.ndarray
    B: np.ndarray
    c: np.ndarray
    G: np.ndarray
    h: np.ndarray
    exact: bool
    vertices_exact: bool


def _jac_fns(system: HybridSystem):
    x, u = ca.SX.sym("x", system.n), ca.SX.sym("u", system.m)
    fns, affine = [], True
    for a in range(system.n_modes):
        f = system.discrete(x, u, a)
        Jx, Ju = ca.jacobian(f, x), ca.jacobian(f, u)
        affine &= not ca.depends_on(ca.vertcat(ca.vec(Jx), ca.vec(Ju)), ca.vertcat(x, u))
        fns.append(ca.Function(f"lin{a}", [x, u], [f, Jx, Ju]))
    verts = system.footprint_expr(x)
    V = ca.vertcat(*verts)
    Jv = ca.jacobian(V, x)
    vexact = not ca.depends_on(Jv, x)
    return fns, ca.Function("verts", [x], [V, Jv]), affine, vexact


def is_affine(system: HybridSystem) -> bool:
    """True when every mode's discrete dynamics are affine in (x, u) (the MIQP is then exact)."""
    return _jac_fns(system)[2]


def linearise(system: HybridSystem, xbar: np.ndarray, ubar: np.ndarray) -> _Affine:
    """Affine models about xbar (T+1, n), ubar (T, m): each mode's control is clipped into its box."""
    fns, vfn, affine, vexact = _jac_fns(system)
    T, n, m, N = len(ubar), system.n, system.m, system.n_modes
    A, B, c = np.zeros((T, N, n, n)), np.zeros((T, N, n, m)), np.zeros((T, N, n))
    for t in range(T):
        for a in range(N):
            ua = np.clip(ubar[t], system.lower[a], system.upper[a])
            f, Jx, Ju = (np.asarray(v, float) for v in fns[a](xbar[t], ua))
            A[t, a], B[t, a] = Jx, Ju.reshape(n, m)
            c[t, a] = f.ravel() - Jx @ xbar[t] - B[t, a] @ ua
    k = 1 if system.footprint is None else len(system.footprint)
    G, h = np.zeros((T + 1, k, 2, n)), np.zeros((T + 1, k, 2))
    for t in range(T + 1):
        V, Jv = (np.asarray(v, float) for v in vfn(xbar[t]))
        G[t] = Jv.reshape(k, 2, n)
        h[t] = V.reshape(k, 2) - G[t] @ xbar[t]
    return _Affine(A, B, c, G, h, affine and vexact, vexact)


# --------------------------------------------------------------------------- geometry helpers
def _box_max(a: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """max of a . p over the box [lo, hi]."""
    return float(np.sum(np.maximum(a * lo, a * hi)))


def _step_set(system: HybridSystem, lin: _Affine) -> tuple[np.ndarray, np.ndarray, float] | None:
    """For a translation-invariant one-speed system (x' = x + u b_a, u in [0, hi_a]; the
    hybrid_integrator): facets (F, n), offsets (F,) of S = conv{0, hi_a b_a} and min_a hi_a;
    None otherwise (the step cuts do not apply)."""
    n, m = system.n, system.m
    if not lin.exact or m != 1 or np.any(system.lower != 0) or not np.all(np.isfinite(system.upper)):
        return None
    if not np.allclose(lin.A, np.eye(n)) or not np.allclose(lin.c, 0.0):
        return None
    if not np.allclose(lin.B, lin.B[:1]):
        return None
    pts = np.vstack([np.zeros(n), lin.B[0, :, :, 0] * system.upper[:, :1]])
    try:
        from scipy.spatial import ConvexHull
        hull = ConvexHull(pts)
    except Exception:  # noqa: BLE001 -- a flat step set (collinear directions): no cuts
        return None
    eq = np.unique(np.round(hull.equations, 12), axis=0)
    return eq[:, :n], -eq[:, n], float(np.min(system.upper))


# --------------------------------------------------------------------------- the program
@dataclass(eq=False)
class MIQPModel:
    """A built MIQP: the program and its variables.

    X (T+1, n) states, U (T, m) controls, Z (T, N) mode binaries, Ua (T, N, m) mode copies,
    Y {(t, j): binary} region binaries of the regions step t may use; alive (T, R) bool;
    formulation, affine (exact dynamics), counts and the data it was built from.
    """

    prog: MathematicalProgram
    X: np.ndarray
    U: np.ndarray
    Z: np.ndarray
    Ua: np.ndarray
    Y: dict
    alive: np.ndarray
    formulation: str
    affine: bool
    linearisation: str
    system: HybridSystem
    regions: RegionSet
    x0: np.ndarray
    goal: np.ndarray
    tol: np.ndarray
    weights: ObjectiveWeights
    extra: dict = field(default_factory=dict)  # other variables, for warm starts
    lin: _Affine | None = None  # the affine models the program uses
    region_rows: tuple = ()  # ((A_j, b_j shrunk by the margin), ...)
    box: tuple = ()  # (lo, hi) (T+1, n): the state box of each knot (workspace, reach, trust region)

    @property
    def T(self) -> int:
        return len(self.U)

    def counts(self) -> dict:
        prog = self.prog
        from pydrake.symbolic import Variable
        nbin = sum(v.get_type() == Variable.Type.BINARY for v in prog.decision_variables())
        rows = sum(c.evaluator().num_constraints() for c in prog.GetAllConstraints())
        return dict(variables=int(prog.num_vars()), binaries=int(nbin), constraint_rows=int(rows))


def _fixed_goal(system: HybridSystem, goal: np.ndarray, near: np.ndarray) -> np.ndarray:
    """Goal with angle entries shifted by 2 pi k next to ``near`` (the linearised error is
    theta - goal; the objective wraps it)."""
    g = np.asarray(goal, float).copy()
    for i in system.angle_indices:
        g[i] = near[i] + ((g[i] - near[i] + np.pi) % (2 * np.pi) - np.pi)
    return g


def build_miqp(system: HybridSystem, env: Environment, x0: np.ndarray, goal: np.ndarray, tol: np.ndarray,
               T: int, regions: RegionSet, weights: ObjectiveWeights = ObjectiveWeights(),
               options: MIQPOptions = MIQPOptions(), nominal: tuple | None = None) -> MIQPModel:
    """Build the MIQP (see the module docstring).

    x0, goal, tol: (n,); T: steps; regions: the free-space regions; nominal: (xbar (T+1, n),
    ubar (T, m)) for non-affine systems (ignored for affine ones). Raises ValueError with a
    one-line reason for problems it cannot transcribe (infinite control bounds, a start in no
    region).
    """
    # numpy flags float * symbolic-variable products in object arrays as "invalid": harmless
    with np.errstate(invalid="ignore"):
        return _build(system, env, x0, goal, tol, T, regions, weights, options, nominal)


def _build(system, env, x0, goal, tol, T, regions, weights, options, nominal) -> MIQPModel:
    """:func:`build_miqp` without the numpy error-state guard."""
    n, m, N, R = system.n, system.m, system.n_modes, len(regions)
    x0, goal, tol = (np.asarray(v, float).ravel() for v in (x0, goal, tol))
    if not (np.all(np.isfinite(system.lower)) and np.all(np.isfinite(system.upper))):
        raise ValueError("miqp: every mode needs finite control bounds (the mode-control coupling uses them)")
    if R == 0:
        raise ValueError("miqp: no free-space regions")
    _, _, affine, vexact = _jac_fns(system)
    exact = affine and vexact
    if exact:
        xbar, ubar = np.tile(x0, (T + 1, 1)), np.tile(control_scale(system)[0], (T, 1))
        how = "exact (affine dynamics in every mode)"
    else:
        if nominal is None:
            raise ValueError("miqp: a non-affine system needs a nominal trajectory to linearise about")
        xbar, ubar = (np.asarray(v, float) for v in nominal)
        if xbar.shape != (T + 1, n) or ubar.shape != (T, m):
            raise ValueError(f"miqp: nominal needs shapes ({T + 1}, {n}) and ({T}, {m})")
        how = f"linearised about a nominal trajectory, trust region {options.trust_region}"
    lin = linearise(system, xbar, ubar)
    goal_l = _fixed_goal(system, goal, xbar[-1])
    k_verts = lin.G.shape[1]
    ix, iy, _ = system.pose
    Ab = [(np.asarray(A, float), np.asarray(b, float) - options.region_margin * np.linalg.norm(A, axis=1))
          for A, b in zip(regions.A, regions.b)]
    polys = [shapely.Polygon() if p is None else p for p in regions.polygons()]

    # -- the box each knot's state can be in: trust box (non-affine) or reachability from x0
    (wx0, wy0), (wx1, wy1) = env.workspace
    big = 1e3
    lo = np.full((T + 1, n), -big)
    hi = np.full((T + 1, n), big)
    lo[:, ix], hi[:, ix], lo[:, iy], hi[:, iy] = wx0, wx1, wy0, wy1
    steps = _step_set(system, lin)
    if not exact:
        lo = np.maximum(lo, xbar - options.trust_region)
        hi = np.minimum(hi, xbar + options.trust_region)
        lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)  # a nominal outside the workspace: keep it
    elif options.reachability:
        # max displacement per step and state entry over modes and control boxes
        vmax = np.zeros(n)
        for a in range(N):
            corners = np.array(np.meshgrid(*[[system.lower[a, i], system.upper[a, i]] for i in range(m)])).reshape(m, -1).T
            d = (lin.A[0, a] - np.eye(n)) @ x0 + lin.c[0, a] + corners @ lin.B[0, a].T
            vmax = np.maximum(vmax, np.max(np.abs(d), axis=0))
        if np.allclose(lin.A, np.eye(n)):
            t_ = np.arange(T + 1)[:, None]
            lo = np.maximum(lo, x0 - t_ * vmax)
            hi = np.minimum(hi, x0 + t_ * vmax)
    lo[0], hi[0] = x0, x0
    # boxes of footprint vertices per knot, for big-M and region pruning
    vlo, vhi = np.zeros((T + 1, k_verts, 2)), np.zeros((T + 1, k_verts, 2))
    for t in range(T + 1):
        for k in range(k_verts):
            Gk = lin.G[t, k]
            vlo[t, k] = np.sum(np.minimum(Gk * lo[t], Gk * hi[t]), axis=1) + lin.h[t, k]
            vhi[t, k] = np.sum(np.maximum(Gk * lo[t], Gk * hi[t]), axis=1) + lin.h[t, k]

    # -- which regions each step may use: both knots' vertex boxes must meet the region
    alive = np.ones((T, R), bool)
    if options.reachability or not exact:
        for t in range(T):
            for knot in (t, t + 1):
                bx = shapely.box(*vlo[knot].min(0), *vhi[knot].max(0))
                alive[t] &= np.array([polys[j].intersects(bx) for j in range(R)])
    v0 = np.array([lin.G[0, k] @ x0 + lin.h[0, k] for k in range(k_verts)])
    alive[0] &= np.array([bool(np.all(v0 @ A.T <= b + 1e-9)) for A, b in Ab])
    if not alive[0].any():
        raise ValueError("miqp: the start lies in none of the regions (shrunk by region_margin)")
    if not alive.any(axis=1).all():
        raise ValueError(f"miqp: step {int(np.argmin(alive.any(axis=1)))} can reach no region")
    adjacent = np.eye(R, dtype=bool)
    for j in range(R):
        for k in range(j + 1, R):
            adjacent[j, k] = adjacent[k, j] = polys[j].intersects(polys[k])

    prog = MathematicalProgram()
    X = prog.NewContinuousVariables(T + 1, n, "x")
    U = prog.NewContinuousVariables(T, m, "u")
    Z = prog.NewBinaryVariables(T, N, "z")
    Ua = np.array([prog.NewContinuousVariables(N, m, f"ua{t}") for t in range(T)])  # (T, N, m)
    prog.AddBoundingBoxConstraint(x0, x0, X[0])
    for t in range(1, T + 1):
        prog.AddBoundingBoxConstraint(lo[t], hi[t], X[t])
    extra: dict = {}

    # -- modes, controls, dynamics
    common_A = np.allclose(lin.A, lin.A[:, :1])
    for t in range(T):
        prog.AddLinearEqualityConstraint(np.ones(N), 1.0, Z[t])
        for a in range(N):
            for i in range(m):
                # lo_a z <= u_a <= hi_a z: the control copy of an inactive mode is 0
                prog.AddLinearConstraint(Ua[t, a, i] - system.upper[a, i] * Z[t, a] <= 0)
                prog.AddLinearConstraint(Ua[t, a, i] - system.lower[a, i] * Z[t, a] >= 0)
        for i in range(m):
            prog.AddLinearEqualityConstraint(U[t, i] - sum(Ua[t, a, i] for a in range(N)) == 0)
        lo_u, hi_u = np.min(system.lower, axis=0), np.max(system.upper, axis=0)
        prog.AddBoundingBoxConstraint(lo_u, hi_u, U[t])
        if common_A:
            rhs = lin.A[t, 0] @ X[t] + sum(lin.c[t, a] * Z[t, a] + lin.B[t, a] @ Ua[t, a] for a in range(N))
        else:
            # state copies per mode (hull of the mode disjunction over the knot's box)
            Xi = prog.NewContinuousVariables(N, n, f"xi{t}")
            for i in range(n):
                prog.AddLinearEqualityConstraint(X[t, i] - sum(Xi[a, i] for a in range(N)) == 0)
            for a in range(N):
                for i in range(n):
                    prog.AddLinearConstraint(Xi[a, i] - hi[t, i] * Z[t, a] <= 0)
                    prog.AddLinearConstraint(Xi[a, i] - lo[t, i] * Z[t, a] >= 0)
            rhs = sum(lin.A[t, a] @ Xi[a] + lin.c[t, a] * Z[t, a] + lin.B[t, a] @ Ua[t, a] for a in range(N))
            extra.setdefault("Xi", []).append(Xi)
        for i in range(n):
            prog.AddLinearEqualityConstraint(X[t + 1, i] - rhs[i] == 0)

    # -- regions
    Y = {(t, j): prog.NewBinaryVariables(1, f"y{t}_{j}")[0] for t in range(T) for j in range(R) if alive[t, j]}

    def ys(t):
        return [Y[t, j] for j in range(R) if alive[t, j]]

    for t in range(T):
        prog.AddLinearEqualityConstraint(np.ones(len(ys(t))), 1.0, ys(t))

    def region_rows(j: int, knot: int, P, scale):
        """A_j (G P + h s) <= b_j s for every vertex; P: state (copy), scale: its binary/flow."""
        A, b = Ab[j]
        for k in range(k_verts):
            expr = A @ (lin.G[knot, k] @ P) + (A @ lin.h[knot, k]) * scale - b * scale
            for r in range(len(b)):
                prog.AddLinearConstraint(expr[r] <= 0)

    def box_rows(knot: int, P, scale):
        for i in range(n):
            prog.AddLinearConstraint(P[i] - hi[knot, i] * scale <= 0)
            prog.AddLinearConstraint(P[i] - lo[knot, i] * scale >= 0)

    if options.formulation in ("bigm", "hull") and options.adjacency:
        for t in range(T - 1):
            for k in range(R):
                if alive[t + 1, k]:
                    prev = [Y[t, j] for j in range(R) if alive[t, j] and adjacent[j, k]]
                    prog.AddLinearConstraint(Y[t + 1, k] - sum(prev) <= 0) if prev else \
                        prog.AddBoundingBoxConstraint(0, 0, Y[t + 1, k])

    starts: dict = {}
    ends: dict = {}
    if options.formulation == "bigm":
        for (t, j), y in Y.items():
            A, b = Ab[j]
            for knot in (t, t + 1):
                if knot == 0:
                    continue  # x0 is fixed: alive[0] already holds only regions containing it
                for k in range(k_verts):
                    for r in range(len(b)):
                        a_x = A[r] @ lin.G[knot, k]
                        M = _box_max(a_x, lo[knot], hi[knot]) + A[r] @ lin.h[knot, k] - b[r]
                        if M <= 0:
                            continue  # the row holds on the whole box
                        # a_x x + a h - b <= M (1 - y)
                        prog.AddLinearConstraint(a_x @ X[knot] + M * y <= b[r] - A[r] @ lin.h[knot, k] + M)
    elif options.formulation == "hull":
        for (t, j), y in Y.items():
            S = x0 * y if t == 0 else prog.NewContinuousVariables(n, f"s{t}_{j}")
            E = prog.NewContinuousVariables(n, f"e{t}_{j}")
            if t > 0:
                region_rows(j, t, S, y)
                box_rows(t, S, y)
            region_rows(j, t + 1, E, y)
            box_rows(t + 1, E, y)
            starts[t, j], ends[t, j] = S, E
        for t in range(T):
            for i in range(n):
                if t > 0:
                    prog.AddLinearEqualityConstraint(X[t, i] - sum(starts[t, j][i] for j in range(R) if alive[t, j]) == 0)
                prog.AddLinearEqualityConstraint(X[t + 1, i] - sum(ends[t, j][i] for j in range(R) if alive[t, j]) == 0)
    else:  # gcs
        flows: dict = {}
        copies: dict = {}
        for t in range(T - 1):
            for j in range(R):
                for k in range(R):
                    if alive[t, j] and alive[t + 1, k] and adjacent[j, k]:
                        e = prog.NewContinuousVariables(1, f"f{t}_{j}_{k}")[0]
                        prog.AddBoundingBoxConstraint(0, 1, e)
                        w = prog.NewContinuousVariables(n, f"w{t + 1}_{j}_{k}")
                        region_rows(j, t + 1, w, e)
                        if k != j:
                            region_rows(k, t + 1, w, e)
                        box_rows(t + 1, w, e)
                        flows[t, j, k], copies[t, j, k] = e, w
            for j in range(R):
                if alive[t, j]:
                    out = [flows[t, j, k] for k in range(R) if (t, j, k) in flows]
                    prog.AddLinearEqualityConstraint(Y[t, j] - sum(out) == 0) if out else \
                        prog.AddBoundingBoxConstraint(0, 0, Y[t, j])
            for k in range(R):
                if alive[t + 1, k]:
                    inc = [flows[t, j, k] for j in range(R) if (t, j, k) in flows]
                    prog.AddLinearEqualityConstraint(Y[t + 1, k] - sum(inc) == 0) if inc else \
                        prog.AddBoundingBoxConstraint(0, 0, Y[t + 1, k])
            for i in range(n):
                prog.AddLinearEqualityConstraint(X[t + 1, i] - sum(w[i] for w in
                                                                    (copies[key] for key in copies if key[0] == t)) == 0)
        for j in range(R):
            if alive[T - 1, j]:
                q = prog.NewContinuousVariables(n, f"q_{j}")
                region_rows(j, T, q, Y[T - 1, j])
                box_rows(T, q, Y[T - 1, j])
                ends[T - 1, j] = q
        for i in range(n):
            prog.AddLinearEqualityConstraint(X[T, i] - sum(ends[T - 1, j][i] for j in range(R) if alive[T - 1, j]) == 0)
        for (t, j), y in Y.items():
            if t == 0:
                starts[t, j] = x0 * y
            else:
                starts[t, j] = sum(copies[t - 1, i, j] for i in range(R) if (t - 1, i, j) in copies)
            if t < T - 1:
                ends[t, j] = sum(copies[t, j, k] for k in range(R) if (t, j, k) in copies)
        extra.update(flows=flows, copies=copies)
    extra.update(starts=starts, ends=ends)

    # -- step cuts (hull, gcs; translation-invariant one-speed systems)
    if options.formulation != "bigm" and options.step_cuts and steps is not None:
        F, off, umin = steps
        gs = {}
        for (t, j), y in Y.items():
            d = ends[t, j] - starts[t, j]
            g = prog.NewContinuousVariables(1, f"g{t}_{j}")[0]
            for f, o in zip(F, off):
                if o > 1e-12:
                    prog.AddLinearConstraint(f @ d - o * g <= 0)  # g >= gauge of the copy's step
                prog.AddLinearConstraint(f @ d - o * y <= 0)  # the copy's step in y S
            prog.AddBoundingBoxConstraint(0, 1, g)
            gs[t, j] = g
        for t in range(T):
            prog.AddLinearConstraint(U[t, 0] - umin * sum(gs[t, j] for j in range(R) if alive[t, j]) >= 0)
        extra["gauges"] = gs

    # -- objective (chddp_opt.objective, exactly; the goal error linear in x_T)
    # control: one epigraph C_ti >= ((u_ti - c_i) / s_i)^2 per step and entry (a rotated cone with
    # a constant side, which the SCIP translator turns into a convex quadratic row), plus optional
    # tangent cuts so that the first LP already sees the curvature
    centre, scale = control_scale(system)
    C = prog.NewContinuousVariables(T, m, "c")
    lo_u, hi_u = np.min(system.lower, axis=0), np.max(system.upper, axis=0)
    for t in range(T):
        for i in range(m):
            prog.AddRotatedLorentzConeConstraint(
                np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0 / scale[i]]]), np.array([0.0, 1.0, -centre[i] / scale[i]]),
                [C[t, i], U[t, i]])
            rmin, rmax = (lo_u[i] - centre[i]) / scale[i], (hi_u[i] - centre[i]) / scale[i]
            for r0 in np.linspace(rmin, rmax, options.tangent_cuts) if options.tangent_cuts > 1 else ():
                # r^2 >= 2 r0 r - r0^2 with r = (u - c) / s
                prog.AddLinearConstraint(C[t, i] - 2 * r0 / scale[i] * U[t, i] >= -r0**2 - 2 * r0 * centre[i] / scale[i])
    prog.AddLinearCost(weights.control * np.ones(T * m), 0.0, C.ravel())
    tau = prog.NewContinuousVariables(n, "tau")
    for i in range(n):
        # (tau_i, 1, (x_Ti - g_i) / tol_i) in the Lorentz cone: tau_i >= sqrt(1 + r_i^2)
        A = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0 / tol[i]]])
        prog.AddLorentzConeConstraint(A, np.array([0.0, 1.0, -goal_l[i] / tol[i]]), [tau[i], X[T, i]])
        prog.AddLinearCost(weights.goal * tau[i] - weights.goal)
        if options.tangent_cuts > 1:
            rmax = (hi[T, i] - lo[T, i]) / tol[i]
            for r0 in np.concatenate([[0.0], np.geomspace(0.5, max(rmax, 1.0), options.tangent_cuts - 1)]):
                for sgn in ((1.0,) if r0 == 0 else (1.0, -1.0)):
                    # sqrt(1 + r^2) >= (1 + r0 r) / sqrt(1 + r0^2), r = (x - g) / tol
                    k = sgn * r0 / tol[i] / math.sqrt(1 + (sgn * r0) ** 2)
                    prog.AddLinearConstraint(tau[i] - k * X[T, i] >= 1.0 / math.sqrt(1 + r0**2) - k * goal_l[i])
    extra["C"] = C
    extra["tau"] = tau
    if options.goal_constraint:
        prog.AddBoundingBoxConstraint(goal_l - tol, goal_l + tol, X[T])
        extra["goal_constraint"] = True
    return MIQPModel(prog=prog, X=X, U=U, Z=Z, Ua=Ua, Y=Y, alive=alive, formulation=options.formulation,
                     affine=exact, linearisation=how, system=system, regions=regions, x0=x0, goal=goal_l,
                     tol=tol, weights=weights, extra=extra, lin=lin, region_rows=tuple(Ab),
                     box=(lo, hi))


def set_warm_start(model: MIQPModel, us: np.ndarray, modes: np.ndarray) -> str:
    """Hand the modes (T,) of a trajectory (controls us (T, m), rolled out from the start) and the
    regions its steps lie in to the solver as a partial solution; the solver completes it with the
    best continuous part for those binaries. Returns "" when set, else why not."""
    system, prog, T = model.system, model.prog, model.T
    us, modes = np.asarray(us, float).reshape(T, -1), np.asarray(modes, int).reshape(T)
    if not model.affine:
        return "warm start: only for affine systems"
    xs = system.rollout(model.x0, us, modes)
    verts = np.stack([system.footprint_world(x) for x in xs])
    # the model's regions are shrunk by region_margin: a knot on a region boundary is completed by
    # the solver a margin away, so membership is tested on the regions themselves
    M = model.regions.vertex_membership(verts) & np.vstack([model.alive, model.alive[-1:]])
    seg = segment_regions(M)
    if np.any(seg < 0):
        return "warm start: the trajectory leaves the regions"
    prog.SetInitialGuess(model.Z, np.eye(system.n_modes)[modes])
    for (t, j), y in model.Y.items():
        prog.SetInitialGuess(y, float(seg[t] == j))
    return ""


def polish(model: MIQPModel, modes: np.ndarray, region_sequence: np.ndarray) -> tuple | None:
    """The continuous optimum for fixed modes (T,) and regions (T,): the same dynamics, region
    rows, bounds and objective as the MIQP, solved by Clarabel (an interior-point QP/SOCP solver,
    accurate to ~1e-8, where the MIP solver's outer approximation is ~1e-6 per cone). Returns
    (xs (T+1, n), us (T, m), objective) or None when Clarabel does not solve it."""
    from pydrake.solvers import ClarabelSolver

    system, lin, T = model.system, model.lin, model.T
    n, m = system.n, system.m
    prog = MathematicalProgram()
    X = prog.NewContinuousVariables(T + 1, n, "x")
    U = prog.NewContinuousVariables(T, m, "u")
    prog.AddBoundingBoxConstraint(model.x0, model.x0, X[0])
    for t in range(1, T + 1):
        prog.AddBoundingBoxConstraint(model.box[0][t], model.box[1][t], X[t])
    for t in range(T):
        a, j = int(modes[t]), int(region_sequence[t])
        prog.AddBoundingBoxConstraint(system.lower[a], system.upper[a], U[t])
        prog.AddLinearEqualityConstraint(np.hstack([lin.A[t, a], lin.B[t, a], -np.eye(n)]), -lin.c[t, a],
                                         np.concatenate([X[t], U[t], X[t + 1]]))
        A, b = model.region_rows[j]
        for knot in (t, t + 1):
            for k in range(lin.G.shape[1]):
                prog.AddLinearConstraint(A @ lin.G[knot, k], np.full(len(b), -np.inf), b - A @ lin.h[knot, k], X[knot])
    centre, scale = control_scale(system)
    Q = 2.0 * model.weights.control * np.diag(1.0 / scale**2)
    for t in range(T):
        prog.AddQuadraticCost(Q, -Q @ centre, 0.5 * centre @ Q @ centre, U[t], is_convex=True)
    tau = prog.NewContinuousVariables(n, "tau")
    for i in range(n):
        A = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0 / model.tol[i]]])
        prog.AddLorentzConeConstraint(A, np.array([0.0, 1.0, -model.goal[i] / model.tol[i]]), [tau[i], X[T, i]])
        prog.AddLinearCost(model.weights.goal * tau[i] - model.weights.goal)
    if "goal_constraint" in model.extra:
        prog.AddBoundingBoxConstraint(model.goal - model.tol, model.goal + model.tol, X[T])
    res = ClarabelSolver().Solve(prog)
    if not res.is_success():  # e.g. an incumbent on a region boundary the margin made infeasible
        return None
    us = np.clip(res.GetSolution(U).reshape(T, m), system.lower[modes], system.upper[modes])
    return res.GetSolution(X).reshape(T + 1, n), us, float(res.get_optimal_cost())


@dataclass(frozen=True)
class MIQPSolution:
    """A solver's answer on a built MIQP.

    solver: name used; status: ``optimal``, ``gap_limit``, ``time_limit``, ``infeasible``, ...;
    objective: incumbent (inf when none), exact when ``polished``; solver_objective: the MIP
    solver's own value of it (within its tolerances); bound: proven lower bound (nan when the solver does not
    report one); gap: relative gap; nodes (-1 when unknown); seconds: solver time; fallbacks:
    solvers tried before and why they were not used; xs (T+1, n), us (T, m), modes (T,), regions
    (T,) of the incumbent (None when none).
    """

    solver: str
    status: str
    objective: float
    solver_objective: float
    bound: float
    gap: float
    nodes: int
    seconds: float
    first_solution_seconds: float | None = None
    root_bound: float = math.nan
    fallbacks: tuple = ()
    xs: np.ndarray | None = None
    us: np.ndarray | None = None
    modes: np.ndarray | None = None
    region_sequence: np.ndarray | None = None
    polished: bool = False

    @property
    def has_solution(self) -> bool:
        return self.us is not None


# --------------------------------------------------------------------------- solvers
def available_solvers() -> dict:
    """{name: "" if usable, else why not} for gurobi, mosek and scip (no solve is attempted:
    an "enabled" licensed solver can still refuse a model, which :func:`solve_miqp` handles)."""
    from pydrake.solvers import GurobiSolver, MosekSolver
    out = {}
    for name, S in (("gurobi", GurobiSolver), ("mosek", MosekSolver)):
        s = S()
        out[name] = ("" if s.enabled() else "no licence found") if s.available() else \
            "not built into this Drake"
    out["scip"] = ""
    return out


def choose_solver(preference: str = "auto") -> tuple[list, list]:
    """Solvers to try in order, and the reasons others were skipped: (names, [reason, ...])."""
    if preference not in SOLVERS:
        raise ValueError(f"solver: unknown {preference!r} (choose from {', '.join(SOLVERS)})")
    avail = available_solvers()
    order = _AUTO_ORDER if preference == "auto" else (preference, "scip")
    names, skipped = [], []
    for name in dict.fromkeys(order):
        if avail[name]:
            skipped.append(f"{name}: {avail[name]}")
        else:
            names.append(name)
    return names, skipped


def _drake_solve(model: MIQPModel, name: str, time_limit: float, gap: float, seed: int, verbose: bool) -> dict:
    """Gurobi or Mosek through Drake; raises RuntimeError when the solver refuses (licence, size)."""
    from pydrake.solvers import CommonSolverOption, GurobiSolver, MosekSolver, SolverOptions
    solver = GurobiSolver() if name == "gurobi" else MosekSolver()
    so = SolverOptions()
    if verbose:
        so.SetOption(CommonSolverOption.kPrintToConsole, 1)
    if name == "gurobi":
        so.SetOption(solver.id(), "TimeLimit", float(time_limit))
        so.SetOption(solver.id(), "MIPGap", float(gap))
        so.SetOption(solver.id(), "Seed", int(seed))
        so.SetOption(solver.id(), "Threads", 1)
    else:
        so.SetOption(solver.id(), "MSK_DPAR_OPTIMIZER_MAX_TIME", float(time_limit))
        so.SetOption(solver.id(), "MSK_DPAR_MIO_TOL_REL_GAP", float(gap))
        so.SetOption(solver.id(), "MSK_IPAR_NUM_THREADS", 1)
    t0 = time.perf_counter()
    res = solver.Solve(model.prog, None, so)
    seconds = time.perf_counter() - t0
    details = res.get_solver_details()
    sr = res.get_solution_result().name
    x = res.get_x_val() if res.is_success() or np.all(np.isfinite(res.get_x_val())) else None
    if name == "gurobi":
        gstat = int(details.optimization_status)
        if gstat not in (2, 9, 13) or x is None or not np.all(np.isfinite(x)):  # optimal, time limit, suboptimal
            raise RuntimeError(f"gurobi refused or failed ({sr}, status {gstat}, error {details.error_code})")
        bound = float(details.objective_bound)
        status = "optimal" if gstat == 2 else "time_limit"
    else:
        if x is None or not np.all(np.isfinite(x)):
            raise RuntimeError(f"mosek refused or failed ({sr}, rescode {details.rescode})")
        bound, status = math.nan, "optimal" if res.is_success() else "time_limit"
    obj = float(res.get_optimal_cost())
    g = abs(obj - bound) / max(min(abs(obj), abs(bound)), 1e-12) if math.isfinite(bound) else math.nan
    return dict(status=status, x=x, objective=obj, bound=bound, gap=g, nodes=-1, seconds=seconds, first=None,
                root=math.nan)


def solve_miqp(model: MIQPModel, *, solver: str = "auto", time_limit: float = 300.0, gap: float = 1e-4,
               seed: int = 0, verbose: bool = False, scip_params: dict | None = None,
               polish_incumbent: bool = True) -> MIQPSolution:
    """Solve a built MIQP with the chosen solver (see :func:`choose_solver`); SCIP is the last
    resort and never refuses. Returns the incumbent (if any) with bound, gap, nodes and time.

    polish_incumbent: re-solve the continuous part for the incumbent's modes and regions with
    Clarabel (:func:`polish`): the reported objective is then exact to ~1e-8 instead of the MIP
    solver's cone tolerance, and the gap is taken against it."""
    names, fallbacks = choose_solver(solver)
    out = None
    for name in names:
        if name == "scip":
            s = solve_with_scip(model.prog, time_limit=time_limit, gap=gap, seed=seed, verbose=verbose,
                                params={**DEFAULT_SCIP_PARAMS, **(scip_params or {})})
            out = dict(status=s.status, x=s.x, objective=s.objective, bound=s.bound, gap=s.gap, nodes=s.nodes,
                       seconds=s.seconds, first=s.first_solution_seconds, root=s.root_bound)
            break
        try:
            out = _drake_solve(model, name, time_limit, gap, seed, verbose)
            break
        except Exception as exc:  # noqa: BLE001 -- licence or size refusals: fall back, say why
            fallbacks.append(f"{name}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}")
    assert out is not None  # scip is always in the list
    out["solver_objective"] = out["objective"]
    kw = {}
    if out["x"] is not None:
        x = np.asarray(out["x"], float)

        def val(v):
            arr = np.asarray(v, dtype=object)
            return x[np.asarray(model.prog.FindDecisionVariableIndices(arr.ravel().tolist()), int)].reshape(arr.shape)

        modes = np.argmax(val(model.Z), axis=1).astype(int)
        us = np.clip(val(model.U), model.system.lower[modes], model.system.upper[modes])
        R = len(model.regions)
        yv = np.full((model.T, R), -1.0)
        for (t, j), y in model.Y.items():
            yv[t, j] = val(y)
        seq = np.argmax(yv, axis=1).astype(int)
        kw = dict(xs=val(model.X), us=us, modes=modes, region_sequence=seq)
        if polish_incumbent:
            pol = polish(model, modes, seq)
            if pol is not None:
                kw.update(xs=pol[0], us=pol[1], polished=True)
                out["objective"] = pol[2]
                if math.isfinite(out["bound"]):
                    out["gap"] = max(pol[2] - out["bound"], 0.0) / max(min(abs(pol[2]), abs(out["bound"])), 1e-12)
    return MIQPSolution(solver=name, status=out["status"], objective=float(out["objective"]),
                        solver_objective=float(out["solver_objective"]),
                        bound=float(out["bound"]), gap=float(out["gap"]), nodes=int(out["nodes"]),
                        seconds=float(out["seconds"]), first_solution_seconds=out["first"],
                        root_bound=float(out["root"]), fallbacks=tuple(fallbacks), **kw)


# --------------------------------------------------------------------------- the method
def _regions_and_horizon(problem: Problem, system: HybridSystem, env: Environment, options, T: int | None):
    """Regions exactly as the pipeline computes them (seed paths -> IRIS); the horizon, when the
    problem gives none, is the pipeline's speed-based T0 (:func:`choose_horizon`), not the result
    of its horizon search (which needs stage-1 solves): set the problem's ``horizon`` to compare
    at one T."""
    from ..pipeline import choose_horizon, free_space_regions, seed_paths

    seeds = seed_paths(problem, system, env, options)
    if not seeds:
        return None, None
    regions = free_space_regions(env, seeds, options)
    if T is None:
        T = choose_horizon(system, seeds[0].length, np.asarray(problem.start, float), options.horizon, options.seed)
    return regions, T


def _straight(system: HybridSystem, x0: np.ndarray, goal: np.ndarray, T: int) -> tuple[np.ndarray, np.ndarray]:
    g = _fixed_goal(system, goal, x0)
    s = np.linspace(0.0, 1.0, T + 1)[:, None]
    return x0 + s * (g - x0), np.tile(control_scale(system)[0], (T, 1))


def solve(problem: Problem, options=None, time_limit: float | None = None, *,
          miqp_options: MIQPOptions | None = None) -> Result:
    """The MIQP baseline on a problem (``chddp_opt.solve(..., method="miqp")``).

    options: the pipeline's SolveOptions (seed, weights, region settings, cache); time_limit:
    solver seconds (default ``miqp_options.time_limit``). Returns a Result whose cost is
    :func:`chddp_opt.evaluation.score` of the re-simulated controls and modes; stage ``miqp``
    records solver, formulation, incumbent, bound, gap, nodes and times.
    """
    from ..pipeline import SolveOptions, failure_result
    from ..pipeline import solve as chddp_solve

    t_start = time.perf_counter()
    options = options or SolveOptions()
    mo = miqp_options or MIQPOptions()
    if not isinstance(mo, MIQPOptions):
        raise ValueError(f"miqp_options: need MIQPOptions, got {type(mo).__name__}")
    if time_limit is not None and not time_limit > 0:
        raise ValueError(f"time_limit: must be positive, got {time_limit}")
    limit = float(time_limit if time_limit is not None else mo.time_limit)
    seed = int(options.seed if mo.seed is None else mo.seed)
    system, env = problem.make_system(), problem.environment()
    x0, goal = np.asarray(problem.start, float), np.asarray(problem.goal, float)
    tol = np.asarray(problem.goal_tolerance, float)
    timings = dict(regions=0.0, nominal=0.0, build=0.0, solve=0.0)
    T = mo.horizon or problem.horizon
    regions = mo.regions
    affine = is_affine(system) and _jac_fns(system)[3]

    nominal, nominal_note = None, "none needed (exact affine dynamics)"
    if not affine:
        how = "chddp" if mo.nominal == "auto" else mo.nominal
        t = time.perf_counter()
        if isinstance(how, tuple):
            us_n, modes_n = (np.asarray(v) for v in how)
            nominal = (system.rollout(x0, us_n.reshape(-1, system.m), modes_n.astype(int)), us_n.reshape(-1, system.m))
            nominal_note = "given trajectory"
            T = T or len(modes_n)
        elif how == "chddp":
            res = chddp_solve(problem, options)
            if len(res.us):
                nominal = (res.xs, res.us)
                T = len(res.us)
                regions = regions if regions is not None else res.regions
                nominal_note = f"CHDDP trajectory (status {res.status.value}, cost {res.cost:.6g})"
        timings["nominal"] = time.perf_counter() - t
    t = time.perf_counter()
    if regions is None or T is None:
        got, T2 = _regions_and_horizon(problem, system, env, options, T)
        regions = regions if regions is not None else got
        T = T or T2
    timings["regions"] = time.perf_counter() - t
    if regions is None or T is None:
        timings["total"] = time.perf_counter() - t_start
        rec = StageRecord(StageStatus.SKIPPED, reason="no seed path")
        return failure_result(problem, system, "miqp", seed, timings, SolveStatus.NO_PATH,
                              "no collision-free path between start and goal (goal enclosed or unreachable)",
                              dict(miqp=rec))
    if not affine and nominal is None:
        nominal = _straight(system, x0, goal, T)
        nominal_note = "straight line start -> goal" + ("" if mo.nominal == "straight" else " (CHDDP gave none)")

    t = time.perf_counter()
    model = build_miqp(system, env, x0, goal, tol, int(T), regions, options.weights, mo, nominal)
    warm = ""
    if mo.warm_start is not None:
        warm = set_warm_start(model, *mo.warm_start) or "used"
    timings["build"] = time.perf_counter() - t
    sol = solve_miqp(model, solver=mo.solver, time_limit=limit, gap=mo.mip_gap, seed=seed, verbose=mo.verbose,
                     scip_params=mo.scip_params)
    timings["solve"] = sol.seconds
    details = dict(solver=sol.solver, solver_version=SCIP_VERSION if sol.solver == "scip" else "",
                   solver_fallbacks=list(sol.fallbacks), formulation=mo.formulation, solver_status=sol.status,
                   incumbent=sol.objective, solver_incumbent=sol.solver_objective, polished=sol.polished,
                   bound=sol.bound, gap=sol.gap, nodes=sol.nodes,
                   solve_seconds=sol.seconds, first_solution_seconds=sol.first_solution_seconds,
                   root_bound=sol.root_bound,
                   time_limit=limit, mip_gap=mo.mip_gap, horizon=int(T), regions=len(regions),
                   regions_used=int(model.alive.any(axis=0).sum()), dynamics=model.linearisation,
                   nominal=nominal_note, warm_start=warm or "none", **model.counts())
    if not sol.has_solution:
        timings["total"] = time.perf_counter() - t_start
        status = StageStatus.TIME_LIMIT if sol.status == "time_limit" else StageStatus.FAILED
        reason = (f"{sol.solver}: no feasible point within {limit:g} s" if sol.status == "time_limit"
                  else f"{sol.solver}: MIQP {sol.status} (regions may not connect start and goal in {T} steps)")
        rec = StageRecord(status, iterations=max(sol.nodes, 0), seconds=sol.seconds, reason=reason, details=details)
        r = failure_result(problem, system, "miqp", seed, timings, SolveStatus.NOT_FOUND, reason, dict(miqp=rec))
        return replace(r, regions=regions)

    # the switching term is reported beside the cost (SPEC 4); the MIQP minimises the cost alone
    sc = score(system, env, x0, goal, tol, sol.us, sol.modes, options.weights,
               switch_cost=switch_matrix(system, problem.mode_switch_cost))
    details.update(plan_cost=sol.objective, scored_cost=sc.cost,
                   plan_resim_max_error=float(np.max(np.abs(sc.xs - sol.xs))),
                   region_sequence=sol.region_sequence.tolist())
    optimal = sol.status in ("optimal", "gap_limit")
    st = StageStatus.SOLVED if optimal else (StageStatus.TIME_LIMIT if sol.status == "time_limit" else StageStatus.FAILED)
    if sc.success:
        status, reason = SolveStatus.SOLVED, ""
    elif not sc.collision.collision_free:
        status, reason = SolveStatus.COLLISION, "the re-simulated MIQP trajectory collides" + \
            ("" if affine else " (linearisation error)")
    else:
        status, reason = SolveStatus.GOAL_NOT_REACHED, f"goal error {np.round(sc.goal_error, 3).tolist()} above tolerance"
    rec = StageRecord(st, iterations=max(sol.nodes, 0), seconds=sol.seconds,
                      reason="" if optimal else f"{sol.solver} stopped: {sol.status}, gap {sol.gap:.3g}", details=details)
    timings["total"] = time.perf_counter() - t_start
    return scored_result(problem.name, "miqp", seed, sc, sol.us, sol.modes, system.dt, status, reason,
                         timings=timings, stages=dict(miqp=rec), regions=regions)


# --------------------------------------------------------------------------- cross-check study
def benchmark_problems() -> dict:
    """Small ``hybrid_integrator`` problems (8 modes, T <= 25) for the CHDDP-vs-MIQP study:
    hand-made one- and two-obstacle problems and random ones (``random_problem`` on a 5 m
    workspace, dt 0.25, 2 or 4 obstacles)."""
    from ..problem import parse_problem, random_problem

    base = dict(system="hybrid_integrator", system_params=dict(modes=8, max_speed=1.0), dt=0.1)
    out = {
        "small_T15": parse_problem(dict(base, name="small_T15", horizon=15, workspace=[[0, 0], [1.6, 1.6]],
                                        start=[0.2, 0.8], goal=[1.4, 0.85],
                                        obstacles=[[[0.6, 0.55], [1.0, 0.55], [1.0, 1.05], [0.6, 1.05]]])),
        "one_obstacle_T20": parse_problem(dict(base, name="one_obstacle_T20", horizon=20, workspace=[[0, 0], [2, 2]],
                                               start=[0.2, 1.0], goal=[1.8, 1.0],
                                               obstacles=[[[0.8, 0.7], [1.2, 0.7], [1.2, 1.3], [0.8, 1.3]]])),
        "two_obstacles_T25": parse_problem(dict(base, name="two_obstacles_T25", horizon=25, dt=0.12,
                                                workspace=[[0, 0], [2.2, 2.0]], start=[0.2, 0.3], goal=[2.0, 1.7],
                                                obstacles=[[[0.5, 0.6], [0.9, 0.6], [0.9, 1.0], [0.5, 1.0]],
                                                           [[1.2, 0.9], [1.6, 0.9], [1.6, 1.4], [1.2, 1.4]]])),
    }
    for seed, k in ((0, 2), (1, 2), (2, 2), (10, 4), (11, 4)):
        p = random_problem(seed, "hybrid_integrator", n_obstacles=k, size=5.0, dt=0.25, horizon=25)
        out[f"{p.name}_{k}obs"] = replace(p, name=f"{p.name}_{k}obs")
    return out


def chddp_in_regions(result: Result, system: HybridSystem, regions: RegionSet | None = None) -> bool:
    """True when every step of a CHDDP result has both knots (all footprint vertices) in one of
    ``regions`` (default ``result.regions``), i.e. the trajectory is feasible for the MIQP on them."""
    regions = result.regions if regions is None else regions
    verts = np.stack([system.footprint_world(x) for x in result.xs])
    return bool(np.all(segment_regions(regions.vertex_membership(verts)) >= 0))


def regions_holding(result: Result, system: HybridSystem, env: Environment) -> tuple[RegionSet | None, str]:
    """The regions to compare a CHDDP result against: ``result.regions`` when its trajectory lies
    in them (a stage-2 result), else those regions plus separating regions around the steps that
    leave them (a stage-1 result, which is not constrained to the regions), so that CHDDP's
    trajectory is feasible for the MIQP. Returns (regions or None when CHDDP's trajectory
    collides, a note)."""
    from ..regions import separating_region

    if chddp_in_regions(result, system):
        return result.regions, "CHDDP's regions"
    verts = np.stack([system.footprint_world(x) for x in result.xs])
    seg = segment_regions(result.regions.vertex_membership(verts))
    # one separating region per uncovered step (regions.patch_regions needs polygon hulls, which a
    # point robot's two knots do not make)
    new_A, new_b = [], []
    for t in np.flatnonzero(seg < 0):
        reg = separating_region(env, shapely.MultiPoint(verts[t:t + 2].reshape(-1, 2)).convex_hull)
        if reg is None:
            return None, "CHDDP's trajectory lies in no set of free regions"
        new_A.append(reg[0])
        new_b.append(reg[1])
    patched = result.regions.extended(new_A, new_b)
    if not chddp_in_regions(result, system, patched):
        return None, "CHDDP's trajectory lies in no set of free regions"
    return patched, f"CHDDP's regions + {len(new_A)} separating region(s) around its steps"


def compare_with_chddp(problem: Problem, formulations=("bigm",), gap: float = 1e-4, time_limit: float = 120.0,
                       options=None) -> list[dict]:
    """Run CHDDP, then the MIQP on regions that CHDDP's trajectory lies in (:func:`regions_holding`),
    per formulation; one row each: MIQP incumbent / bound / gap / seconds, CHDDP cost / seconds,
    the regions used, and CHDDP cost over the MIQP bound and incumbent."""
    from ..pipeline import SolveOptions
    from ..pipeline import solve as chddp_solve

    options = options or SolveOptions()
    system, env = problem.make_system(), problem.environment()
    t = time.perf_counter()
    r = chddp_solve(problem, options)
    t_chddp = time.perf_counter() - t
    regions, note = regions_holding(r, system, env) if len(r.us) else (None, "CHDDP returned no trajectory")
    rows = []
    for f in formulations:
        row = dict(problem=problem.name, T=len(r.us) or problem.horizon, formulation=f, chddp_cost=r.cost,
                   chddp_status=r.status.value, chddp_seconds=t_chddp, regions_note=note,
                   regions=0 if regions is None else len(regions))
        if regions is not None:
            m = solve(problem, options, time_limit, miqp_options=MIQPOptions(formulation=f, regions=regions, mip_gap=gap))
            d = m.stages["miqp"].details
            row.update(miqp_cost=m.cost, incumbent=d.get("incumbent", math.nan), bound=d.get("bound", math.nan),
                       gap=d.get("gap", math.nan), miqp_seconds=d.get("solve_seconds", math.nan),
                       miqp_status=d.get("solver_status"), nodes=d.get("nodes"))
            row["ratio_bound"] = r.cost / row["bound"] if row["bound"] else math.nan
            row["ratio_incumbent"] = r.cost / row["incumbent"] if row["incumbent"] else math.nan
        rows.append(row)
    return rows


def formulation_study(problem: Problem, variants: dict, gap: float = 0.01, seeds=(0, 1, 2),
                      time_limit: float = 300.0, options=None) -> list[dict]:
    """Time to a proven ``gap`` per formulation variant ({label: MIQPOptions overrides}) on the
    regions CHDDP's trajectory lies in, for several SCIP seeds (SCIP's run time varies a lot with
    its seed). Rows: label, seed, seconds, nodes, incumbent, bound, gap, status."""
    from ..pipeline import SolveOptions
    from ..pipeline import solve as chddp_solve

    options = options or SolveOptions()
    r = chddp_solve(problem, options)
    regions, _ = regions_holding(r, problem.make_system(), problem.environment())
    rows = []
    for label, kw in variants.items():
        for sd in seeds:
            mo = MIQPOptions(**{**dict(regions=regions, mip_gap=gap, seed=sd), **kw})
            d = solve(problem, options, time_limit, miqp_options=mo).stages["miqp"].details
            rows.append(dict(label=label, seed=sd, seconds=d["solve_seconds"], nodes=d["nodes"], incumbent=d["incumbent"],
                             bound=d["bound"], root_bound=d["root_bound"], gap=d["gap"], status=d["solver_status"],
                             variables=d["variables"], binaries=d["binaries"], rows=d["constraint_rows"]))
    return rows


FORMULATION_VARIANTS = {
    "bigm": dict(formulation="bigm"),
    "bigm-noadjacency": dict(formulation="bigm", adjacency=False),
    "bigm-notangents": dict(formulation="bigm", tangent_cuts=0),
    "bigm-scipdefaults": dict(formulation="bigm", scip_params={  # SCIP's own mpec and aggregation
        "heuristics/mpec/freq": 50, "separating/aggregation/freq": 10}),
    "hull": dict(formulation="hull"),
    "hull-stepcuts": dict(formulation="hull", step_cuts=True),
    "gcs": dict(formulation="gcs"),
    "gcs-stepcuts": dict(formulation="gcs", step_cuts=True),
}


def _main(argv=None) -> int:
    """``python -m chddp_opt.baselines.miqp [--gap G] [--time-limit S] [--formulations a,b] [PROBLEM ...]``:
    the CHDDP-vs-MIQP table on :func:`benchmark_problems` (or the named ones)."""
    import argparse

    from ..pipeline import SolveOptions

    ap = argparse.ArgumentParser(prog="python -m chddp_opt.baselines.miqp")
    ap.add_argument("problems", nargs="*")
    ap.add_argument("--gap", type=float, default=1e-4)
    ap.add_argument("--time-limit", type=float, default=120.0)
    ap.add_argument("--formulations", default="bigm")
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--formulation-study", action="store_true",
                    help="time to --gap per formulation variant (SCIP seeds --seeds) on each problem")
    ap.add_argument("--variants", default=",".join(FORMULATION_VARIANTS),
                    help=f"formulation variants for --formulation-study, from {', '.join(FORMULATION_VARIANTS)}")
    ap.add_argument("--seeds", type=int, default=3, help="SCIP seeds per variant in --formulation-study")
    args = ap.parse_args(argv)
    probs = benchmark_problems()
    names = args.problems or list(probs)
    unknown = [n for n in names if n not in probs]
    if unknown:
        print(f"unknown problem(s) {unknown}; choose from {list(probs)}")
        return 2
    opts = SolveOptions(cache_dir=args.cache_dir)
    if args.formulation_study:
        print("problem | formulation | SCIP seed | seconds | nodes | root bound | bound | incumbent | gap | status | "
              "variables / binaries / rows")
        bad = [v for v in args.variants.split(",") if v not in FORMULATION_VARIANTS]
        if bad:
            print(f"unknown variant(s) {bad}; choose from {list(FORMULATION_VARIANTS)}")
            return 2
        variants = {v: FORMULATION_VARIANTS[v] for v in args.variants.split(",")}
        for name in names:
            for row in formulation_study(probs[name], variants, args.gap, seeds=tuple(range(args.seeds)),
                                         time_limit=args.time_limit, options=opts):
                print(f"{name} | {row['label']} | {row['seed']} | {row['seconds']:.1f} | {row['nodes']} | "
                      f"{row['root_bound']:.4f} | {row['bound']:.4f} | {row['incumbent']:.4f} | {row['gap']:.2e} | "
                      f"{row['status']} | {row['variables']} / {row['binaries']} / {row['rows']}", flush=True)
        return 0
    print("problem | T | formulation | regions | MIQP incumbent | bound | gap | MIQP s | CHDDP cost | CHDDP s | "
          "CHDDP / bound | CHDDP / incumbent | regions used")
    for name in names:
        for row in compare_with_chddp(probs[name], tuple(args.formulations.split(",")), args.gap, args.time_limit, opts):
            if "bound" not in row:
                print(f"{row['problem']} | {row['T']} | {row['formulation']} | - | - | - | - | - | {row['chddp_cost']:.6f} | "
                      f"{row['chddp_seconds']:.1f} | - | - | {row['regions_note']}", flush=True)
                continue
            print(f"{row['problem']} | {row['T']} | {row['formulation']} | {row['regions']} | {row['incumbent']:.6f} | "
                  f"{row['bound']:.6f} | {row['gap']:.2e} | {row['miqp_seconds']:.1f} | {row['chddp_cost']:.6f} | "
                  f"{row['chddp_seconds']:.1f} | {row['ratio_bound']:.4f} | {row['ratio_incumbent']:.4f} | "
                  f"{row['regions_note']}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
