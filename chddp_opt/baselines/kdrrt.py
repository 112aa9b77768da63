"""Kinodynamic RRT baseline (SPEC 6): OMPL's control-based RRT over the hybrid system.

Each extension of the tree samples one random *mode* and random bounded controls, held for a
random number of dt steps, and propagates the system's own discrete dynamics
(:meth:`HybridSystem.rollout`), so the plan is a per-step sequence of controls and modes on the dt
grid that :func:`chddp_opt.evaluation.score` reproduces exactly.

Design (where SPEC leaves a choice):

* **Control encoding.** OMPL's Python bindings have no discrete control space, so the control is
  ``(a, s_1, ..., s_m)`` in ``[0, N_a] x [0, 1]^m``: the mode is ``floor(a)`` (clipped to
  ``N_a - 1``) and ``u_j = lo_j + s_j (hi_j - lo_j)`` with the *mode's* bounds, so per-mode bounds
  are respected by construction.
* **State space.** A compound space: the non-angle state entries as a real vector (the pose's x, y
  bounded by the workspace) plus one SO(2) per angle entry (``angle_weight`` in the distance), so
  nearest neighbours and the goal wrap angles.
* **Propagation and validity.** OMPL calls the propagator once per dt step. On the first step of a
  new (state, control) pair the whole ``max_control_steps`` motion is rolled out in one CasADi call
  and checked with the exact collision check (:func:`chddp_opt.environment.check_trajectory`:
  footprint at every state and swept between states, workspace included); the following steps are
  answered from that rollout (a small cache keyed by state and control values). A step whose
  state or sweep collides yields a NaN state that the validity checker rejects, so OMPL keeps only
  the valid prefix of a motion. The returned plan is re-simulated from the start and re-checked by
  :func:`~chddp_opt.evaluation.score` (the truth; a plan that fails it is reported, not returned
  as a success).
* **Goal.** The problem's per-entry tolerance box (angles wrapped), as an OMPL goal region whose
  distance is ``max_i |x_i - goal_i| / tol_i``; goal-biased samples are the goal state itself.
  Intermediate states of every motion are tree nodes and goal candidates.
* **Budget and determinism.** The run ends at the first state in the goal region, after
  ``max_iterations`` RRT iterations, or at the wall-clock ``time_limit``. Seeded through
  ``ompl.util.RNG.setSeed`` (OMPL ignores seed 0, so seed ``s`` is passed as ``s + 1``), a run that
  ends by a solution or by the iteration budget is reproducible; only the time limit depends on
  the machine's speed, and the stage record says which one ended the run (``terminated_by``).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np
import shapely

from ..environment import Environment, check_trajectory
from ..evaluation import Score, mode_switches, score, switch_matrix
from ..pipeline import SolveOptions, failure_result, solve_from_trajectory
from ..problem import Problem
from ..result import Result, SolveStatus, StageRecord, StageStatus, scored_result
from ..systems import HybridSystem

__all__ = ["KDRRTOptions", "Plan", "plan", "solve", "solve_then_chddp", "DEFAULT_HOW"]

#: how KDRRT + CHDDP starts the pipeline from the KDRRT plan (see :func:`solve_then_chddp`)
DEFAULT_HOW = "stage1"


@dataclass(frozen=True)
class KDRRTOptions:
    """Settings of the kinodynamic RRT.

    Attributes:
        min_control_steps, max_control_steps: a sampled control is held for a uniformly drawn
            number of dt steps in this range (OMPL's control duration), 1 <= min <= max.
        goal_bias: probability that an iteration extends the node nearest a goal sample, in [0, 1).
        goal_spread: goal samples are drawn uniformly from the tolerance box scaled by
            ``goal_spread`` about the goal (0: the goal state itself), >= 0.
        angle_weight: weight of each SO(2) angle in OMPL's state distance (metres per radian).
        max_iterations: RRT iterations before giving up (the reproducible budget).
        time_limit: wall-clock seconds before giving up when the caller gives none (a safety
            net: a run that stops here depends on the machine's speed).
        intermediate_states: every dt step of a motion is a tree node (and a goal candidate);
            False keeps only motion end points (OMPL's default).
        cache_size: (state, control) entries of the propagation cache before it is cleared.
    """

    min_control_steps: int = 1
    max_control_steps: int = 10
    goal_bias: float = 0.05
    goal_spread: float = 3.0
    angle_weight: float = 0.5
    max_iterations: int = 100_000
    time_limit: float = 120.0
    intermediate_states: bool = True
    cache_size: int = 50_000

    def __post_init__(self):
        if not 1 <= self.min_control_steps <= self.max_control_steps:
            raise ValueError("min_control_steps, max_control_steps: need 1 <= min <= max, got "
                             f"{self.min_control_steps}, {self.max_control_steps}")
        if not 0 <= self.goal_bias < 1:
            raise ValueError(f"goal_bias: must be in [0, 1), got {self.goal_bias}")
        if not self.goal_spread >= 0:
            raise ValueError(f"goal_spread: must be >= 0, got {self.goal_spread}")
        if not self.angle_weight > 0:
            raise ValueError(f"angle_weight: must be positive, got {self.angle_weight}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations: must be >= 1, got {self.max_iterations}")
        if not self.time_limit > 0:
            raise ValueError(f"time_limit: must be positive, got {self.time_limit}")
        if self.cache_size < 1:
            raise ValueError(f"cache_size: must be >= 1, got {self.cache_size}")


@dataclass(frozen=True)
class Plan:
    """What one KDRRT run produced.

    found: OMPL reached the goal region; us (T, m) and modes (T,) are then the per-step plan
    (empty otherwise). iterations: RRT iterations; extensions: motions rolled out and checked;
    seconds: planning time; terminated_by: "solution", "iterations" or "time"; seed: the seed given
    (OMPL got ``seed + 1``).
    """

    found: bool
    us: np.ndarray
    modes: np.ndarray
    iterations: int
    extensions: int
    seconds: float
    terminated_by: str
    seed: int
    details: dict = field(default_factory=dict)

    @property
    def horizon(self) -> int:
        return len(self.modes)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class _Space:
    """The OMPL state and control spaces of a system, and conversions to numpy."""

    def __init__(self, system: HybridSystem, env: Environment, options: KDRRTOptions, ob, oc):
        n, m = system.n, system.m
        self.system, self.n, self.m, self.na = system, n, m, system.n_modes
        self.ang = list(system.angle_indices)
        self.lin = [i for i in range(n) if i not in self.ang]
        (x0, y0), (x1, y1) = env.workspace
        ix, iy, _ = system.pose
        reals = ob.RealVectorStateSpace(len(self.lin))
        b = ob.RealVectorBounds(len(self.lin))
        for k, i in enumerate(self.lin):
            # positions live in the workspace; other entries have no natural box (sampled wide)
            lo, hi = (x0, x1) if i == ix else (y0, y1) if i == iy else (-100.0, 100.0)
            b.setLow(k, lo)
            b.setHigh(k, hi)
        reals.setBounds(b)
        self.space = ob.CompoundStateSpace()
        self.space.addSubspace(reals, 1.0)
        for _ in self.ang:
            self.space.addSubspace(ob.SO2StateSpace(), float(options.angle_weight))
        self.cspace = oc.RealVectorControlSpace(self.space, m + 1)
        cb = ob.RealVectorBounds(m + 1)
        cb.setLow(0, 0.0)
        cb.setHigh(0, float(self.na))
        for j in range(m):
            cb.setLow(j + 1, 0.0)
            cb.setHigh(j + 1, 1.0)
        self.cspace.setBounds(cb)

    def read(self, st) -> np.ndarray:
        """OMPL state -> (n,) array (angles as stored, in [-pi, pi))."""
        x = np.empty(self.n)
        r = st[0]
        for k, i in enumerate(self.lin):
            x[i] = r[k]
        for k, i in enumerate(self.ang):
            x[i] = st[1 + k].value
        return x

    def write(self, st, x: np.ndarray) -> None:
        """(n,) array -> OMPL state (angles wrapped to [-pi, pi))."""
        r = st[0]
        for k, i in enumerate(self.lin):
            r[k] = float(x[i])
        for k, i in enumerate(self.ang):
            st[1 + k].value = _wrap(float(x[i]))

    def key(self, x: np.ndarray) -> tuple:
        """The values OMPL will hand back for state x (angles wrapped), as a hashable key."""
        v = [float(a) for a in x]
        for i in self.ang:
            v[i] = _wrap(v[i])
        return tuple(v)

    def control_values(self, c) -> tuple:
        return tuple(float(c[j]) for j in range(self.m + 1))

    def decode(self, c: tuple) -> tuple[int, np.ndarray]:
        """Encoded control (m + 1,) -> (mode, u (m,)) with u inside the mode's bounds."""
        a = min(max(int(math.floor(c[0])), 0), self.na - 1)
        s = np.clip(np.asarray(c[1:], float), 0.0, 1.0)
        lo, hi = self.system.lower[a], self.system.upper[a]
        return a, lo + s * (hi - lo)


class _Propagator:
    """OMPL state propagator (one dt step per call) with whole-motion rollouts and exact checks.

    ``table[(state key, control)]`` is the next state (n,) or False when that step collides.
    """

    def __init__(self, space: _Space, env: Environment, steps: int, cache_size: int):
        self.space, self.env, self.steps, self.cache_size = space, env, steps, cache_size
        self.table: dict = {}
        self.extensions = 0
        self.exact_checks = 0
        self.obstacles = env.prepared_union(0.0)
        self.radius = space.system.circumradius

    def _safe_steps(self, P: np.ndarray) -> int:
        """Sound quick test along the centres P (K+1, 2): the number j of leading steps proven
        free (placements at P[0..j] and the sweeps between them). Step i is free when the disc about
        P[i] of radius circumradius + |P[i+1] - P[i]| is clear of the obstacles and inside the
        workspace: it is convex and holds both centres, so both footprints and their convex hull."""
        (x0, y0), (x1, y1) = self.env.workspace
        r = self.radius + np.hypot(*(P[1:] - P[:-1]).T)                       # (K,)
        c = P[:-1]
        margin = np.minimum.reduce([c[:, 0] - x0, x1 - c[:, 0], c[:, 1] - y0, y1 - c[:, 1]])
        ok = margin >= r
        if not self.obstacles.is_empty:
            ok &= shapely.distance(self.obstacles, shapely.points(c)) > r
        bad = np.flatnonzero(~ok)
        return len(ok) if len(bad) == 0 else int(bad[0])

    def _extend(self, x: np.ndarray, c: tuple, key: tuple) -> None:
        """Roll out `steps` steps of control c from x and record every step up to a collision."""
        system = self.space.system
        self.extensions += 1
        if len(self.table) > self.cache_size:
            self.table.clear()
        a, u = self.space.decode(c)
        K = self.steps
        xs = system.rollout(x, np.tile(u, (K, 1)), np.full(K, a))          # (K+1, n)
        poses = system.config(xs)
        first = K + 1
        j = self._safe_steps(poses[:, :2])
        if j < K:  # the exact check from pose j on (poses 0..j and the sweeps before j are free)
            self.exact_checks += 1
            rep = check_trajectory(self.env, system.footprint, poses[j:])
            # first_collision i: pose i or the sweep (i-1 -> i) collides; steps 1..i-1 are valid
            if rep.first_collision is not None:
                first = j + rep.first_collision
        k = key
        for i in range(K):
            if i + 1 >= first:
                self.table[k] = False
                break
            self.table[k] = xs[i + 1]
            k = self.space.key(xs[i + 1]) + c

    def __call__(self, state, control, duration, result) -> None:
        sp = self.space
        x = sp.read(state)
        c = sp.control_values(control)
        key = tuple(x.tolist()) + c
        nxt = self.table.get(key)
        if nxt is None:
            self._extend(x, c, key)
            nxt = self.table[key]
        if nxt is False:
            result[0][0] = math.nan  # rejected by the validity checker
        else:
            sp.write(result, nxt)


def _valid(state) -> bool:
    return not math.isnan(state[0][0])


def plan(problem: Problem, seed: int = 0, options: KDRRTOptions = KDRRTOptions(),
         time_limit: float | None = None) -> Plan:
    """Run OMPL's control RRT on a problem; see the module docstring.

    seed: any integer >= 0 (OMPL is seeded with seed + 1); time_limit: wall-clock seconds
    (default ``options.time_limit``). Raises ValueError on a negative seed or time limit, or when
    the start state collides.
    """
    from ompl import base as ob
    from ompl import control as oc
    from ompl import util as ou

    seed = int(seed)
    if seed < 0:
        raise ValueError(f"seed: must be >= 0, got {seed}")
    limit = float(options.time_limit if time_limit is None else time_limit)
    if not limit > 0:
        raise ValueError(f"time_limit: must be positive, got {limit}")
    system, env = problem.make_system(), problem.environment()
    x_start = np.asarray(problem.start, float)
    goal, tol = np.asarray(problem.goal, float), np.asarray(problem.goal_tolerance, float)
    if not check_trajectory(env, system.footprint, system.config(x_start[None])).collision_free:
        raise ValueError("start: the footprint at the start collides or leaves the workspace")

    level = ou.getLogLevel()
    # OMPL ignores seed 0 and logs an (unfounded, here) error when the seed is set again in one
    # process: every RNG of this run is created below, after the seed, so runs repeat
    ou.setLogLevel(ou.LogLevel.LOG_NONE)
    ou.RNG.setSeed(seed + 1)
    ou.setLogLevel(ou.LogLevel.LOG_WARN)
    try:
        sp = _Space(system, env, options, ob, oc)
        ss = oc.SimpleSetup(sp.cspace)
        si = ss.getSpaceInformation()
        prop = _Propagator(sp, env, options.max_control_steps, options.cache_size)
        si.setStatePropagator(prop)
        si.setStateValidityChecker(_valid)
        si.setPropagationStepSize(system.dt)
        si.setMinMaxControlDuration(options.min_control_steps, options.max_control_steps)
        ang = sp.ang
        spread = float(options.goal_spread)
        rng = ou.RNG()  # created after the seed: reproducible

        class Goal(ob.GoalSampleableRegion):
            """The tolerance box: distance max_i |x_i - goal_i| / tol_i, satisfied below 1."""

            def distanceGoal(self, st) -> float:
                x = sp.read(st)
                e = np.abs(x - goal)
                for i in ang:
                    e[i] = abs(_wrap(x[i] - goal[i]))
                return float(np.max(e / tol))

            def sampleGoal(self, st) -> None:
                if spread > 0:
                    sp.write(st, goal + spread * tol * np.array([rng.uniformReal(-1.0, 1.0) for _ in tol]))
                else:
                    sp.write(st, goal)

            def maxSampleCount(self) -> int:
                return 1

        g = Goal(si)
        g.setThreshold(1.0 - 1e-6)  # strictly inside the box, so the re-simulation agrees
        start = sp.space.allocState()
        sp.write(start, x_start)
        ss.setStartState(start)
        ss.setGoal(g)
        planner = oc.RRT(si)
        planner.setGoalBias(float(options.goal_bias))
        planner.setIntermediateStates(bool(options.intermediate_states))
        ss.setPlanner(planner)

        count = [0]
        ended = ["solution"]
        t0 = time.perf_counter()

        def stop() -> bool:
            count[0] += 1
            if count[0] > options.max_iterations:
                ended[0] = "iterations"
                return True
            if time.perf_counter() - t0 > limit:
                ended[0] = "time"
                return True
            return False

        ss.solve(ob.PlannerTerminationCondition(stop))
        seconds = time.perf_counter() - t0
        found = bool(ss.haveExactSolutionPath())
        us = np.zeros((0, system.m))
        modes = np.zeros(0, int)
        if found:
            ended[0] = "solution"
            path = ss.getSolutionPath()
            u_rows, m_rows = [], []
            for i in range(path.getControlCount()):
                k = int(round(path.getControlDuration(i) / system.dt))
                a, u = sp.decode(sp.control_values(path.getControl(i)))
                u_rows += [u] * k
                m_rows += [a] * k
            us, modes = np.array(u_rows, float).reshape(-1, system.m), np.array(m_rows, int)
        return Plan(found=found, us=us, modes=modes, iterations=min(count[0], options.max_iterations),
                    extensions=prop.extensions, seconds=seconds, terminated_by=ended[0], seed=seed,
                    details=dict(ompl_seed=seed + 1, exact_checks=prop.exact_checks, time_limit=limit,
                                 max_iterations=options.max_iterations,
                                 control_steps=[options.min_control_steps, options.max_control_steps],
                                 goal_bias=options.goal_bias, goal_spread=options.goal_spread))
    finally:
        ou.setLogLevel(level)


def _record(p: Plan, sc: Score | None) -> StageRecord:
    """The KDRRT stage record: SOLVED when a plan passed the exact re-check."""
    details = dict(p.details, terminated_by=p.terminated_by, extensions=p.extensions,
                   horizon=p.horizon)
    if not p.found:
        status = StageStatus.TIME_LIMIT if p.terminated_by == "time" else StageStatus.MAX_ITERATIONS
        why = (f"no plan within the time limit ({p.details['time_limit']:g} s)" if p.terminated_by == "time"
               else f"no plan within {p.details['max_iterations']} iterations")
        return StageRecord(status, p.iterations, p.seconds, why, details)
    if sc is None or not sc.success:
        return StageRecord(StageStatus.FAILED, p.iterations, p.seconds,
                           "the plan failed the exact re-check (re-simulated)", details)
    return StageRecord(StageStatus.SOLVED, p.iterations, p.seconds, "", details)


def _switch_cost(problem: Problem, system: HybridSystem) -> np.ndarray:
    """(N_a, N_a) cost of each mode switch (reported as ``cost_terms.switching``, not part of
    ``cost``): the problem's ``mode_switch_cost``, else the system's default -- the pipeline's rule."""
    return switch_matrix(system, problem.mode_switch_cost)


def _plan_result(problem: Problem, system: HybridSystem, env: Environment, p: Plan, weights,
                 method: str, t_start: float) -> tuple[Result, Score | None]:
    """A KDRRT plan scored by :func:`chddp_opt.evaluation.score`, as a Result."""
    if not p.found:
        rec = _record(p, None)
        timings = dict(kdrrt=p.seconds, total=time.perf_counter() - t_start)
        return failure_result(problem, system, method, p.seed, timings, SolveStatus.NOT_FOUND,
                              f"KDRRT: {rec.reason}", dict(kdrrt=rec)), None
    t = time.perf_counter()
    sc = score(system, env, np.asarray(problem.start, float), np.asarray(problem.goal, float),
               np.asarray(problem.goal_tolerance, float), p.us, p.modes, weights,
               switch_cost=_switch_cost(problem, system))
    t_score = time.perf_counter() - t
    rec = _record(p, sc)
    if sc.success:
        status, reason = SolveStatus.SOLVED, ""
    elif not sc.collision.collision_free:
        status, reason = SolveStatus.COLLISION, "KDRRT plan collides when re-simulated"
    else:
        status = SolveStatus.GOAL_NOT_REACHED
        reason = f"KDRRT plan misses the goal when re-simulated (error {np.round(sc.goal_error, 4).tolist()})"
    res = scored_result(problem.name, method, p.seed, sc, p.us, p.modes, system.dt, status, reason,
                        timings=dict(kdrrt=p.seconds, score=t_score, total=time.perf_counter() - t_start),
                        stages=dict(kdrrt=rec))
    return res, sc


def solve(problem: Problem, options: SolveOptions | None = None, *, time_limit: float | None = None,
          kdrrt_options: KDRRTOptions | None = None) -> Result:
    """KDRRT on a problem -> Result (method "kdrrt", stages {"kdrrt": ...}).

    options: the pipeline's :class:`SolveOptions` (its ``seed`` seeds OMPL, its ``weights`` are the
    objective's); time_limit: wall-clock seconds (default ``kdrrt_options.time_limit``). The cost,
    goal error and collision verdict come from :func:`chddp_opt.evaluation.score` on the plan
    re-simulated from the start. Status NOT_FOUND when no plan was found within the budget.
    """
    t_start = time.perf_counter()
    options = options or SolveOptions()
    kopts = kdrrt_options or KDRRTOptions()
    system, env = problem.make_system(), problem.environment()
    p = plan(problem, options.seed, kopts, time_limit)
    return _plan_result(problem, system, env, p, options.weights, "kdrrt", t_start)[0]


def solve_then_chddp(problem: Problem, options: SolveOptions | None = None, *,
                     time_limit: float | None = None, kdrrt_options: KDRRTOptions | None = None,
                     how: str = DEFAULT_HOW) -> Result:
    """KDRRT, then the CHDDP pipeline initialised with its plan -> Result (method "kdrrt+chddp").

    how: ``"stage1"`` (default) runs stage 1 tracking the KDRRT states with its modes as the
    starting p, then stage 2; ``"stage2"`` keeps the KDRRT modes and runs stage 2 from its controls
    (:func:`chddp_opt.pipeline.solve_from_trajectory`). time_limit bounds the KDRRT part only.
    stages: ``kdrrt`` then the pipeline's ``stage1``, ``stage2``; timings add ``kdrrt``;
    ``extra["kdrrt"]`` holds the KDRRT plan's cost, mode switches and horizon. The cheaper valid
    trajectory of the two is returned: the refined one (``extra["origin"] = "chddp"``), or the KDRRT
    plan when the refinement failed or costs more (``extra["origin"] = "kdrrt"``, with the reason;
    the stage records still show what CHDDP did).
    """
    if how not in ("stage1", "stage2"):
        raise ValueError(f"how: 'stage1' or 'stage2', got {how!r}")
    t_start = time.perf_counter()
    options = options or SolveOptions()
    kopts = kdrrt_options or KDRRTOptions()
    system, env = problem.make_system(), problem.environment()
    p = plan(problem, options.seed, kopts, time_limit)
    base, sc = _plan_result(problem, system, env, p, options.weights, "kdrrt+chddp", t_start)
    if sc is None or not sc.success:
        skipped = StageRecord(StageStatus.SKIPPED, reason="no valid KDRRT plan")
        stages = dict(base.stages, stage1=skipped, stage2=skipped)
        return dataclasses.replace(base, stages=stages,
                                   timings=dict(base.timings, total=time.perf_counter() - t_start))
    refined = solve_from_trajectory(problem, sc.xs, p.us, p.modes, options, how=how, method="kdrrt+chddp")
    initial = dict(cost=base.cost, mode_switches=mode_switches(p.modes), horizon=p.horizon,
                   success=base.success)
    timings = dict(kdrrt=p.seconds, **{k: v for k, v in refined.timings.items() if k != "total"})
    timings["total"] = time.perf_counter() - t_start
    stages = dict(kdrrt=base.stages["kdrrt"], **refined.stages)
    extra = dict(refined.extra, kdrrt=initial, how=how)
    if refined.success and refined.cost <= base.cost:
        return dataclasses.replace(refined, seed=p.seed, stages=stages, timings=timings,
                                   extra=dict(extra, origin="chddp"))
    why = ("the refined trajectory costs more than the KDRRT plan; KDRRT plan kept" if refined.success
           else f"CHDDP refinement failed ({refined.status.value}: {refined.reason}); KDRRT plan kept")
    return dataclasses.replace(base, stages=stages, timings=timings, reason=why,
                               extra=dict(extra, origin="kdrrt"))
