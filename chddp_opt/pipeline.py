"""The CHDDP pipeline (SPEC section 2, Algorithm 1 of the CHDDP paper): ``solve(problem) -> Result``.

    problem -> seed paths in distinct homotopy classes (:mod:`chddp_opt.seeds`)
            -> IRIS free-space regions (:mod:`chddp_opt.regions`)
            -> per seed: stage 1 (:mod:`chddp_opt.stage1`) -> stage 2 (:mod:`chddp_opt.stage2`)
            -> the best candidate, all kept

Every candidate is solved by :func:`solve_candidate` from the same immutable :class:`Context`, so
its result does not depend on which candidates ran before it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from .environment import Environment
from .evaluation import Score, mode_switches, score
from .objective import ObjectiveWeights, evaluate
from .paths import densify
from .problem import Problem
from .regions import RegionSet, compute_regions
from .result import Result, SolveStatus, StageRecord, StageStatus
from .seeds import SeedPath, homotopy_paths, rrt_path, seed_from_points
from .stage1 import Stage1Options, Stage1Result, reference_states, solve_stage1, track
from .stage2 import Feasibility, Stage2Options, Stage2Result, solve_stage2
from .systems import HybridSystem

__all__ = ["SolveOptions", "HorizonOptions", "Candidate", "Context", "solve", "solve_candidate",
           "solve_candidate_fixed_modes", "solve_from_trajectory", "choose_horizon", "failure_result"]


@dataclass(frozen=True)
class HorizonOptions:
    """How the horizon is chosen when the problem gives none.

    Attributes:
        speed_fraction: T = seed length / (speed_fraction * fastest sampled speed) / dt, in (0, 1].
        min_steps, max_steps: T is clipped to [min_steps, max_steps].
        samples: random controls sampled to estimate the fastest speed.
    """

    speed_fraction: float = 0.6
    min_steps: int = 20
    max_steps: int = 2000
    samples: int = 64

    def __post_init__(self):
        if not 0 < self.speed_fraction <= 1:
            raise ValueError(f"speed_fraction: must be in (0, 1], got {self.speed_fraction}")
        if not 1 <= self.min_steps <= self.max_steps:
            raise ValueError("min_steps, max_steps: need 1 <= min_steps <= max_steps")


@dataclass(frozen=True)
class SolveOptions:
    """Pipeline settings.

    Attributes:
        seed: seeds every random component (IRIS seeding order, OMPL).
        homotopy_classes: seed paths tried (k shortest in distinct homotopy classes), >= 1.
        seed_margin: extra inflation (m) of the obstacles for seed paths, beyond the circumradius.
        seed_max_pops: bound on the homotopy search (states expanded).
        rrt_time_limit: seconds for the OMPL RRT fallback; rrt_retry_margin: the inflation
            margin (m) of its second try, when the first (with seed_margin) finds nothing.
        densify_step: spacing (m) of the IRIS seed points placed along the seed paths.
        coverage_target, max_regions: IRIS stopping rule.
        multi_start: when no candidate succeeds, rerun both stages on the shortest seed from each
            single mode (p one-hot), then with a ``multi_start_factor`` times longer horizon (when
            the problem does not fix it), until one succeeds.
        modes_min_lengths: the mode-sequence search after stage 2 tries merging every run of one
            mode shorter than each of these lengths (knots), in turn (empty: no search).
        switch_weights, single_mode_starts, stage2_runs: the stage-1 portfolio per seed path.
            Stage 1 runs as plain HDDP and, when switching costs something, once per weight of
            its switching (total-variation) term (in units of the problem's switch cost, see
            ``Stage1Options.switch_weight``), from uniform modes and from each single mode.
            The distinct mode sequences are ranked by the original objective of their stage-1
            trajectory plus the switching cost; stage 2 runs on each seed's best and on the
            ``stage2_extra`` next best over all seeds.
        weights: the original objective's weights.
        stage1, stage2, horizon: options of the stages and of the horizon rule.
        cache_dir: IRIS cache folder (None: no cache).
    """

    seed: int = 0
    homotopy_classes: int = 3
    seed_margin: float = 0.15
    seed_max_pops: int = 200_000
    rrt_time_limit: float = 1.0
    rrt_retry_margin: float = 0.02
    densify_step: float = 0.5
    coverage_target: float = 0.9
    max_regions: int = 30
    multi_start: bool = True
    multi_start_factor: float = 1.6
    modes_min_lengths: tuple[int, ...] = (3, 10, 25)
    switch_weights: tuple[float, ...] = (1.0,)
    single_mode_starts: bool = True
    stage2_extra: int = 1
    weights: ObjectiveWeights = ObjectiveWeights()
    stage1: Stage1Options = Stage1Options()
    stage2: Stage2Options = Stage2Options()
    horizon: HorizonOptions = HorizonOptions()
    cache_dir: str | None = None

    def __post_init__(self):
        if self.homotopy_classes < 1:
            raise ValueError("homotopy_classes: must be >= 1")
        if self.seed_margin < 0 or self.rrt_retry_margin < 0 or self.densify_step <= 0:
            raise ValueError("seed_margin, rrt_retry_margin >= 0 and densify_step > 0 needed")
        if not 0 < self.coverage_target <= 1 or self.max_regions < 1:
            raise ValueError("coverage_target in (0, 1] and max_regions >= 1 needed")
        if self.multi_start_factor < 1:
            raise ValueError("multi_start_factor: must be >= 1")


@dataclass(frozen=True, eq=False)
class Context:
    """What every candidate of one solve shares (immutable): problem, system, environment,
    regions and options."""

    problem: Problem
    system: HybridSystem
    env: Environment
    regions: RegionSet
    options: SolveOptions

    @property
    def x0(self) -> np.ndarray:
        return np.asarray(self.problem.start, float)

    @property
    def switch_cost(self) -> float:
        """Cost of one mode switch: the problem's ``mode_switch_cost``, else the system's default."""
        c = getattr(self.problem, "mode_switch_cost", None)
        return self.system.mode_switch_cost if c is None else float(c)

    def score(self, us: np.ndarray, modes: np.ndarray) -> Score:
        p = self.problem
        return score(self.system, self.env, self.x0, p.goal, p.goal_tolerance, us, modes, self.options.weights)


@dataclass(frozen=True)
class Candidate:
    """One seed path carried through both stages.

    origin: which stage's trajectory the candidate returns ("stage 2", or "stage 1" when that
    trajectory is valid and cheaper); regions: the region set its stage 2 used.
    """

    seed_path: SeedPath
    horizon: int
    stage1: Stage1Result
    stage2: Stage2Result
    us: np.ndarray
    modes: np.ndarray
    score: Score
    origin: str = "stage 2"
    note: str = ""
    modes_record: StageRecord | None = None  # the mode-sequence search, when it ran

    xs = property(lambda self: self.score.xs)
    cost = property(lambda self: self.score.cost)
    cost_terms = property(lambda self: self.score.cost_terms)
    collision = property(lambda self: self.score.collision)
    reached_goal = property(lambda self: self.score.reached_goal)
    goal_error = property(lambda self: self.score.goal_error)
    success = property(lambda self: self.score.success)

    @property
    def regions(self) -> RegionSet:
        return self.stage2.regions

    @property
    def stage2_iterates(self) -> tuple:
        return self.stage2.iterates

    @property
    def K(self) -> np.ndarray | None:
        """Stage-2 gains about this candidate's trajectory (None when it is not stage 2's)."""
        ddp = self.stage2.ddp
        return ddp.K if (ddp is not None and self.origin == "stage 2") else None

    def stages(self) -> dict:
        out = dict(stage1=self.stage1.record, stage2=self.stage2.record)
        if self.modes_record is not None:
            out["modes"] = self.modes_record
        return out

    def to_json(self) -> dict:
        return dict(signature=list(self.seed_path.signature), source=self.seed_path.source,
                    seed_length=round(self.seed_path.length, 4), horizon=self.horizon,
                    cost=_num(self.cost), success=self.success,
                    collision_free=self.collision.collision_free, reached_goal=self.reached_goal,
                    mode_switches=mode_switches(self.modes), origin=self.origin, note=self.note,
                    stages={k: r.to_json() for k, r in self.stages().items()})


def _num(v):
    v = float(v)
    return v if math.isfinite(v) else None


def choose_horizon(system: HybridSystem, path_length: float, x0: np.ndarray, options: HorizonOptions = HorizonOptions(),
                   seed: int = 0) -> int:
    """Steps for a path of the given length at ``speed_fraction`` of the system's fastest sampled
    speed."""
    rng = np.random.default_rng(seed)
    lo, hi = np.max(system.lower, 0), np.min(system.upper, 0)
    lo, hi = np.where(np.isfinite(lo), lo, -1.0), np.where(np.isfinite(hi), hi, 1.0)
    us = lo + (hi - lo) * rng.uniform(size=(options.samples, system.m))
    xs = np.tile(np.asarray(x0, float), (options.samples, 1))
    nxt = system.next_states(xs, us)  # (samples, N_a, n)
    ix, iy, _ = system.pose
    speed = np.max(np.hypot(nxt[..., ix] - xs[:, None, ix], nxt[..., iy] - xs[:, None, iy])) / system.dt
    steps = math.ceil(path_length / (options.speed_fraction * speed) / system.dt)
    return int(np.clip(steps, options.min_steps, options.max_steps))


def stage1_portfolio(ctx: Context, seed_path: SeedPath, T: int, p_init: np.ndarray | None = None,
                     ref: np.ndarray | None = None, us_init: np.ndarray | None = None
                     ) -> tuple[np.ndarray, list[tuple[float, Stage1Result]]]:
    """Stage 1 from several starts on one seed path with T steps; returns (ref, ranked) where
    ranked lists (rank value, Stage1Result) for each distinct mode sequence, best first.

    Starts: plain HDDP and, when switching costs something, HDDP with its switching term
    (``options.switch_weights``) from uniform modes and from each single mode (when no p_init
    is given). Rank value: the original objective of the stage-1 trajectory (collision-unaware)
    plus the switching cost. p_init: (N_a,) or (T, N_a); ref: (T+1, n) (default: the seed
    path resampled); us_init: (T, m).
    """
    system, problem, opts = ctx.system, ctx.problem, ctx.options
    x0, goal, tol = ctx.x0, np.asarray(problem.goal, float), np.asarray(problem.goal_tolerance, float)
    if ref is None:
        ref = reference_states(system, seed_path.points, x0, goal, T)
    if p_init is not None:
        p_init = np.broadcast_to(np.asarray(p_init, float), (T, system.n_modes)).copy()
    c_sw = ctx.switch_cost
    starts = [(0.0, p_init)]
    if c_sw > 0 and system.n_modes > 1:
        for w in opts.switch_weights:
            starts.append((w, p_init))
            if p_init is None and opts.single_mode_starts:
                starts += [(w, np.tile(np.eye(system.n_modes)[a], (T, 1))) for a in range(system.n_modes)]
    ranked = []
    for w, p0 in starts:
        s1 = solve_stage1(system, x0, goal, tol, ref, replace(opts.stage1, switch_weight=w), us_init=us_init,
                          p_init=p0, switch_cost=c_sw)
        if any(np.array_equal(s1.modes, r[1].modes) for r in ranked):
            continue  # the same mode sequence: stage 2 would repeat itself
        j, _ = evaluate(system, x0, goal, tol, s1.us, s1.modes, opts.weights)
        ranked.append((j + c_sw * mode_switches(s1.modes), s1))
    ranked.sort(key=lambda r: r[0])
    return ref, ranked


def solve_candidate(ctx: Context, seed_path: SeedPath, T: int, p_init: np.ndarray | None = None,
                    ref: np.ndarray | None = None, us_init: np.ndarray | None = None) -> Candidate:
    """Stage 1 (its portfolio, :func:`stage1_portfolio`) then stage 2 on the best
    ``1 + options.stage2_extra`` mode sequences of one seed path; the better is kept.

    Pure in ``ctx``: the result depends only on its arguments.
    """
    ref, ranked = stage1_portfolio(ctx, seed_path, T, p_init, ref, us_init)
    best = None
    for _, s1 in ranked[:1 + ctx.options.stage2_extra]:
        c = _finish(ctx, seed_path, T, s1, ref)
        best = c if best is None or _better(c, best, ctx.switch_cost) else best
    return best


def _better(a: Candidate, b: Candidate, switch_cost: float) -> bool:
    """a beats b: success first, then objective plus switching cost."""
    if a.success != b.success:
        return a.success
    return a.cost + switch_cost * mode_switches(a.modes) < b.cost + switch_cost * mode_switches(b.modes)


def solve_candidate_fixed_modes(ctx: Context, seed_path: SeedPath, us: np.ndarray, modes: np.ndarray,
                                ref: np.ndarray | None = None) -> Candidate:
    """Stage 2 only, from controls us (T, m) under fixed modes (T,) (for example a KDRRT plan).

    The candidate's ``stage1`` records the given trajectory (status ``skipped``)."""
    system, problem = ctx.system, ctx.problem
    us, modes = np.asarray(us, float), np.asarray(modes, int)
    T = len(modes)
    xs = system.rollout(ctx.x0, us, modes)
    if ref is None:
        ref = xs
    s1 = Stage1Result(xs=xs, us=us, p=np.eye(system.n_modes)[modes], modes=modes, one_hot=True,
                      outer_iterations=0, iterations=0, c_st=0.0, seconds=0.0,
                      record=StageRecord(StageStatus.SKIPPED, reason="modes and controls given"),
                      last=None)
    return _finish(ctx, seed_path, T, s1, ref)


def _finish(ctx: Context, seed_path: SeedPath, T: int, s1: Stage1Result, ref: np.ndarray) -> Candidate:
    """Stage 2 from a stage-1 result; keep the cheaper valid of the two trajectories."""
    system, problem, opts = ctx.system, ctx.problem, ctx.options
    x0, goal, tol = ctx.x0, np.asarray(problem.goal, float), np.asarray(problem.goal_tolerance, float)
    feas = Feasibility(system, ctx.env, ctx.regions, opts.stage2.region_test)
    s2 = solve_stage2(system, x0, goal, tol, s1.modes, s1.us, ref, feas, opts.stage2, opts.weights)
    # the stage-1 trajectory is kept only when it is a valid solution and cheaper (restoration
    # into the regions can cost more than it saves)
    best = Candidate(seed_path, T, s1, s2, s1.us, s1.modes, ctx.score(s1.us, s1.modes), "stage 1", s2.note)
    if s2.ddp is not None:
        c2 = replace(best, us=s2.ddp.ws, score=ctx.score(s2.ddp.ws, s1.modes), origin="stage 2")
        if not (best.success and (not c2.success or best.cost < c2.cost)):
            best = c2
    return best


def merge_short_segments(modes: np.ndarray, min_length: int) -> np.ndarray:
    """modes (T,) with every constant-mode run shorter than min_length knots merged into a
    neighbour (the longer one), shortest run first, until none is left."""
    modes = np.array(modes, int)
    while True:
        starts = np.flatnonzero(np.r_[True, np.diff(modes) != 0])
        ends = np.r_[starts[1:], len(modes)]
        lengths = ends - starts
        if len(lengths) <= 1 or lengths.min() >= min_length:
            return modes
        i = int(np.argmin(lengths))
        left = lengths[i - 1] if i > 0 else -1
        right = lengths[i + 1] if i + 1 < len(lengths) else -1
        modes[starts[i]:ends[i]] = modes[starts[i] - 1] if left >= right else modes[ends[i]]


def _carry_controls(us: np.ndarray, old: np.ndarray, new: np.ndarray) -> np.ndarray:
    """Initial controls for a changed mode sequence: at each knot whose mode changed, the control of
    the nearest unchanged knot that has the new mode (controls mean different things per mode)."""
    us = np.array(us, float)
    same = old == new
    for t in np.flatnonzero(~same):
        for d in range(1, len(new)):
            hits = [k for k in (t - d, t + d) if 0 <= k < len(new) and same[k] and new[k] == new[t]]
            if hits:
                us[t] = us[hits[0]]
                break
    return us


def refine_modes(ctx: Context, cand: Candidate, lengths: tuple[int, ...] | None = None) -> Candidate:
    """Local search over the mode sequence of a solved candidate, after stage 2.

    For each minimum segment length L (``options.modes_min_lengths``), every constant-mode run
    shorter than L is merged into a neighbour; the current trajectory is re-tracked with the new
    modes (:func:`chddp_opt.stage1.track`) and stage 2 re-run from there. A change is kept only when
    the result is a valid solution whose objective plus switching cost is lower. Returns the best
    candidate found (``cand`` itself when nothing helped), with the search's record.
    """
    t0 = time.perf_counter()
    system, problem, opts = ctx.system, ctx.problem, ctx.options
    x0, goal, tol = ctx.x0, np.asarray(problem.goal, float), np.asarray(problem.goal_tolerance, float)
    c_sw = ctx.switch_cost
    total = lambda c: c.cost + c_sw * mode_switches(c.modes)
    best, tried, kept, iterations = cand, [], [], 0
    switches0 = mode_switches(cand.modes)
    for L in (opts.modes_min_lengths if lengths is None else lengths):
        if not best.success:
            break
        modes = merge_short_segments(best.modes, L)
        if np.array_equal(modes, best.modes):
            continue
        us0 = _carry_controls(best.us, best.modes, modes)
        _, us_t, tr = track(system, x0, goal, tol, best.xs, modes, us0, opts.stage1)
        feas = Feasibility(system, ctx.env, ctx.regions, opts.stage2.region_test)
        s2 = solve_stage2(system, x0, goal, tol, modes, us_t, best.xs, feas, opts.stage2, opts.weights,
                          guide=best.stage2.segment_regions)
        iterations += tr.iterations + s2.record.iterations
        tried.append(int(L))
        if s2.ddp is None:
            continue
        c = replace(best, stage2=s2, us=s2.ddp.ws, modes=modes, score=ctx.score(s2.ddp.ws, modes),
                    origin="stage 2")
        if c.success and total(c) < total(best) - 1e-9 * abs(total(best)):
            best = c
            kept.append(int(L))
    record = StageRecord(StageStatus.CONVERGED, iterations, time.perf_counter() - t0,
                         details=dict(switch_cost=c_sw, tried=tried, kept=kept, switches_before=switches0,
                                      switches_after=mode_switches(best.modes)))
    note = best.note if not kept else f"{best.note}; merged runs shorter than {kept[-1]} knots".lstrip("; ")
    return replace(best, modes_record=record, note=note)


def solve_from_trajectory(problem: Problem, xs: np.ndarray, us: np.ndarray, modes: np.ndarray,
                          options: SolveOptions = SolveOptions(), how: str = "stage1",
                          method: str = "chddp") -> Result:
    """The pipeline initialised with a given trajectory (for example a KDRRT plan): xs (T+1, n),
    us (T, m), modes (T,).

    how: ``"stage1"`` runs stage 1 tracking xs with its modes as the starting p, then stage 2;
    ``"stage2"`` keeps the modes and runs stage 2 from us directly. Regions are seeded along xs.
    """
    if how not in ("stage1", "stage2"):
        raise ValueError(f"how: 'stage1' or 'stage2', got {how!r}")
    t_start = time.perf_counter()
    system, env = problem.make_system(), problem.environment()
    xs, us, modes = np.asarray(xs, float), np.asarray(us, float), np.asarray(modes, int)
    pts = system.config(xs)[:, :2]
    sp = seed_from_points(env, pts, system.circumradius + options.seed_margin, "trajectory")
    t = time.perf_counter()
    regions = compute_regions(env, 0.0, seed_points=densify(pts, options.densify_step),
                              coverage_target=options.coverage_target, max_regions=options.max_regions,
                              seed=options.seed, cache_dir=options.cache_dir)
    timings = dict(regions=time.perf_counter() - t, seed=0.0)
    ctx = Context(problem, system, env, regions, options)
    if how == "stage1":
        c = solve_candidate(ctx, sp, len(modes), p_init=np.eye(system.n_modes)[modes], ref=xs, us_init=us)
    else:
        c = solve_candidate_fixed_modes(ctx, sp, us, modes)
    timings.update(stage1=c.stage1.record.seconds, stage2=c.stage2.record.seconds)
    if options.modes_min_lengths and c.success:
        c = refine_modes(ctx, c)
        timings["modes"] = c.modes_record.seconds
    timings["total"] = time.perf_counter() - t_start
    return _result(problem, system, method, options.seed, [c], [sp], timings, ctx.switch_cost)


def solve(problem: Problem, options: SolveOptions = SolveOptions()) -> Result:
    """Run the CHDDP pipeline on a problem; see the module docstring and SPEC section 2."""
    t_start = time.perf_counter()
    timings = dict(regions=0.0, seed=0.0, stage1=0.0, stage2=0.0)
    system = problem.make_system()
    env = problem.environment()
    start, goal = np.asarray(problem.start, float), np.asarray(problem.goal, float)
    ix, iy, _ = system.pose

    t = time.perf_counter()
    inflation = system.circumradius + options.seed_margin
    try:
        seeds = homotopy_paths(env, start[[ix, iy]], goal[[ix, iy]], inflation, k=options.homotopy_classes,
                               max_pops=options.seed_max_pops)
    except ValueError:
        seeds = []  # start or goal too close to an obstacle for this inflation: try RRT below
    if not seeds:
        for infl in (inflation, system.circumradius + options.rrt_retry_margin):
            path = rrt_path(env, start[[ix, iy]], goal[[ix, iy]], infl, seed=options.seed,
                            time_limit=options.rrt_time_limit)
            if path is not None:
                seeds = [path]
                break
    timings["seed"] = time.perf_counter() - t
    if not seeds:
        timings["total"] = time.perf_counter() - t_start
        skipped = StageRecord(StageStatus.SKIPPED, reason="no seed path")
        return failure_result(problem, system, "chddp", options.seed, timings, SolveStatus.NO_PATH,
                              "no collision-free path between start and goal (goal enclosed or unreachable)",
                              dict(stage1=skipped, stage2=skipped))

    t = time.perf_counter()
    pts = np.vstack([densify(s.points, options.densify_step) for s in seeds])
    regions = compute_regions(env, 0.0, seed_points=pts, coverage_target=options.coverage_target,
                              max_regions=options.max_regions, seed=options.seed, cache_dir=options.cache_dir)
    timings["regions"] = time.perf_counter() - t
    ctx = Context(problem, system, env, regions, options)

    def horizon(sp: SeedPath) -> int:
        return problem.horizon or choose_horizon(system, sp.length, start, options.horizon, options.seed)

    def finish(sp, T, s1, ref) -> Candidate:
        c = _finish(ctx, sp, T, s1, ref)
        timings["stage2"] += c.stage2.record.seconds
        return c

    t = time.perf_counter()
    portfolios = [(sp, horizon(sp)) for sp in seeds]
    portfolios = [(sp, T, *stage1_portfolio(ctx, sp, T)) for sp, T in portfolios]
    timings["stage1"] += time.perf_counter() - t
    # stage 2 on each seed's best stage-1 result, then on the next best over all seeds
    candidates = [finish(sp, T, ranked[0][1], ref) for sp, T, ref, ranked in portfolios]
    pool = sorted(((ranked[k][0], i, k) for i, (_, _, _, ranked) in enumerate(portfolios)
                   for k in range(1, len(ranked))), key=lambda r: r[0])
    for _, i, k in pool[:options.stage2_extra]:
        sp, T, ref, ranked = portfolios[i]
        c = finish(sp, T, ranked[k][1], ref)
        if _better(c, candidates[i], ctx.switch_cost):
            candidates[i] = c
    if not any(c.success for c in candidates) and options.multi_start:
        # multi-start on the shortest seed: stage 1 from each single mode (uniform p can average
        # opposite modes away, e.g. forward and reverse gears), then, if the horizon was chosen
        # here, with more steps (slow modes need them)
        T0 = horizon(seeds[0])
        singles = list(range(system.n_modes)) if system.n_modes > 1 else []
        starts = [(T0, a) for a in singles]
        if problem.horizon is None:
            starts += [(int(options.multi_start_factor * T0), a) for a in [None] + singles]
        for T, a in starts:
            t = time.perf_counter()
            ref, ranked = stage1_portfolio(ctx, seeds[0], T, None if a is None else np.eye(system.n_modes)[a])
            timings["stage1"] += time.perf_counter() - t
            c = finish(seeds[0], T, ranked[0][1], ref)
            how = f"multi-start T={T}" + ("" if a is None else f" from mode {a}")
            candidates.append(replace(c, note=f"{how}; {c.note}".rstrip("; ")))
            if c.success:
                break
    # the mode-sequence search on the best successful candidate
    ok = [i for i, c in enumerate(candidates) if c.success]
    if ok and options.modes_min_lengths:
        i = min(ok, key=lambda i: candidates[i].cost + ctx.switch_cost * mode_switches(candidates[i].modes))
        candidates[i] = refine_modes(ctx, candidates[i])
        timings["modes"] = candidates[i].modes_record.seconds
    timings["total"] = time.perf_counter() - t_start
    return _result(problem, system, "chddp", options.seed, candidates, seeds, timings, ctx.switch_cost)


def _result(problem: Problem, system: HybridSystem, method: str, seed: int, candidates: list,
            seeds: list, timings: dict, switch_cost: float = 0.0) -> Result:
    """The best candidate as a Result (successful ones first, by objective plus switching cost;
    then the least bad), all kept."""
    ok = [c for c in candidates if c.success]
    best = min(ok or candidates, key=lambda c: (not c.collision.collision_free, not c.reached_goal,
                                                 c.cost + switch_cost * mode_switches(c.modes)))
    if ok:
        status, reason = SolveStatus.SOLVED, ""
    elif not best.collision.collision_free:
        status = SolveStatus.COLLISION
        reason = ("stage 2 could not make any candidate collision free"
                  if best.stage2.ddp is None else "no candidate trajectory is collision free")
    else:
        status = SolveStatus.GOAL_NOT_REACHED
        reason = f"goal error {np.round(best.goal_error, 3).tolist()} above tolerance"
    return Result(problem=problem.name, method=method, seed=seed, status=status, cost=best.cost,
                  cost_terms=best.cost_terms, reached_goal=best.reached_goal, goal_error=best.goal_error,
                  collision_free=best.collision.collision_free, min_clearance=best.collision.min_clearance,
                  horizon=len(best.us), dt=system.dt, timings=timings, xs=best.xs, us=best.us,
                  modes=best.modes, stages=best.stages(), K=best.K, reason=reason,
                  candidates=tuple(candidates), regions=best.regions, seed_paths=tuple(seeds))


def failure_result(problem: Problem, system: HybridSystem, method: str, seed: int, timings: dict,
                   status: SolveStatus, reason: str, stages: dict | None = None) -> Result:
    """A result with no trajectory (nothing was found)."""
    n, m = system.n, system.m
    return Result(problem=problem.name, method=method, seed=seed, status=status, cost=float("nan"),
                  cost_terms={}, reached_goal=False, goal_error=np.full(n, np.nan), collision_free=False,
                  min_clearance=float("nan"), horizon=0, dt=system.dt, timings=timings,
                  xs=np.zeros((0, n)), us=np.zeros((0, m)), modes=np.zeros(0, int),
                  stages=stages or {}, reason=reason)
