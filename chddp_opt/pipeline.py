"""The CHDDP pipeline (SPEC section 2, Algorithm 1 of the CHDDP paper): ``solve(problem) -> Result``.

    problem -> seed paths in distinct homotopy classes (:mod:`chddp_opt.seeds`)
            -> IRIS free-space regions (:mod:`chddp_opt.regions`)
            -> horizon, when the problem gives none (:func:`search_horizon`)
            -> per seed: stage 1 from several starts (:func:`stage1_portfolio`), stage 2 on the
               best few mode sequences (:func:`stage2_plans`, :mod:`chddp_opt.stage2`)
            -> a search over the mode sequence of the best plan (:func:`merge_search`)
            -> the plan with the lowest objective plus switching cost; all plans kept

What is explored does not depend on the switch cost; only the final choice weighs it, so a
larger switch cost never gives more switches. Every plan is solved from the same immutable
:class:`Context`, so it does not depend on which plans ran before it; that is also what lets the
independent runs go on threads (``SolveOptions.workers``) with the same result for any number.
"""

from __future__ import annotations

import math
import os
import threading
import time
from dataclasses import dataclass, replace

import numpy as np

from . import threads
from .environment import Environment
from .evaluation import Score, mode_switches, reaches_goal, score, switch_matrix, switching
from .files import number
from .objective import ObjectiveWeights, evaluate
from .paths import densify
from .problem import Problem
from .regions import RegionSet, compute_regions
from .result import Result, SolveStatus, StageRecord, StageStatus, scored_result
from .seeds import SeedPath, homotopy_paths, rrt_path, seed_from_points
from .stage1 import Stage1Options, Stage1Result, Stage1Run, reference_states, solve_stage1, track
from .stage2 import Feasibility, Stage2Options, Stage2Result, Stage2Run, solve_stage2
from .systems import HybridSystem

__all__ = ["SolveOptions", "HorizonOptions", "Candidate", "Context", "solve", "solve_candidate",
           "solve_candidate_fixed_modes", "solve_plans", "stage2_plans", "solve_from_trajectory", "choose_horizon",
           "failure_result", "seed_paths", "free_space_regions"]


@dataclass(frozen=True)
class HorizonOptions:
    """How the horizon is chosen when the problem gives none.

    T minimises the objective plus a time cost: the stage-1 trajectory's original objective
    (plain HDDP on the shortest seed, collision-unaware, as in the stage-1 portfolio) plus
    ``time_cost`` per step, over the horizons
    ``factors x T0``, where T0 = seed length / (speed_fraction x fastest sampled speed) / dt.
    The other seeds get the chosen T scaled by their length.

    Attributes:
        speed_fraction: sets T0, in (0, 1].
        time_cost: objective units per step of duration; None: speed_fraction^2, the control
            cost of one step at speed_fraction of full effort (for systems whose effort falls
            as 1/T, such as box pushing, T0 is then about optimal; fixed-speed systems such as
            ``dubins_gears`` get the short horizon they need instead of burning time).
        factors: horizons tried, as multiples of T0 (one entry: the fixed rule T0 x factor).
        min_steps, max_steps: T is clipped to [min_steps, max_steps].
        samples: random controls sampled to estimate the fastest speed.
    """

    speed_fraction: float = 0.6
    time_cost: float | None = None
    factors: tuple[float, ...] = (0.6, 0.75, 0.9, 1.1, 1.35)
    min_steps: int = 20
    max_steps: int = 2000
    samples: int = 64

    def __post_init__(self):
        if not 0 < self.speed_fraction <= 1:
            raise ValueError(f"speed_fraction: must be in (0, 1], got {self.speed_fraction}")
        if not 1 <= self.min_steps <= self.max_steps:
            raise ValueError("min_steps, max_steps: need 1 <= min_steps <= max_steps")
        if not self.factors or any(not f > 0 for f in self.factors):
            raise ValueError("factors: need positive multiples of T0")
        if self.time_cost is not None and not self.time_cost >= 0:
            raise ValueError(f"time_cost: must be >= 0, got {self.time_cost}")

    @property
    def step_cost(self) -> float:
        return self.speed_fraction ** 2 if self.time_cost is None else float(self.time_cost)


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
        switch_weights, single_mode_starts, stage2_runs: the stage-1 portfolio. On the shortest
            seed stage 1 runs as plain HDDP and once per weight of its switching (total-variation)
            term (``Stage1Options.switch_weight``) from uniform modes and from each single mode;
            on the other seeds plain and with the start that won on the shortest. Of the distinct
            mode sequences, up to ``stage2_runs`` non-dominated in (stage-1 objective, switches)
            go through stage 2. None of this depends on the switch cost: only the final choice
            (objective plus switching cost) does, so a larger cost never gives more switches.
        merge_tol: a portfolio run whose first sparsity round ends within this distance
            (:meth:`~chddp_opt.stage1.Stage1Run.distance`: controls relative to their box, p
            absolute) of an earlier run's of the same weight goes no further: it is headed for
            the same minimum (the single-mode starts of a many-mode system mostly are). 0: off.
            On 45 problems the plans were the same, bit for bit, for 0.46x the stage-1
            iterations on hybrid_integrator (median); a plan can change where the merged run
            would have ended at another sequence (on one integrator test, a cheaper plan).
        prune_ratio, prune_after: the stage-2 runs of a solve are compared after their first
            ``prune_after`` barrier runs: one whose trajectory then reaches the goal, and whose
            objective and objective plus switching cost are both over ``prune_ratio`` times the
            lowest of those (each taken on its own, over the shortest seed's picked runs),
            ends there (status ``pruned``; its valid trajectory is kept). It is then
            neither the plan the mode-sequence search starts from nor the one returned. A run
            that has not reached the goal is never pruned (its goal term can still fall
            50-fold). On 47 problems the runs that had reached the goal ended no lower than
            0.60 times their objective after the first barrier run, so at 2 a pruned run could
            not have won; the plans were the same, bit for bit (README). None: off.
        weights: the original objective's weights.
        stage1, stage2, horizon: options of the stages and of the horizon rule.
        cache_dir: IRIS cache folder (None: no cache).
        workers: threads for the independent stage runs (the horizon search, the stage-1
            portfolio, the stage-2 runs of its mode sequences, the other seeds (their plain
            stage-1 runs beside the portfolio, the rest beside the shortest seed's stage 2),
            the merge search's next lengths speculatively once a trial has failed;
            :mod:`chddp_opt.threads`); None: ``$CHDDP_THREADS``, else
            min(2, CPU count) (batch runs set 1 in their worker processes); 1: one after the
            other. The result does not depend on it (each run is pure in its arguments and
            results are taken in the one-by-one order; only a time limit can cut at a
            different run).
        time_limit: seconds (None: none). No stage run starts after it (a DDP solve that runs
            on ends normally, about a second at most on the shipped problems); the best valid
            trajectory found so far is returned and ``stages["limit"]`` says where it stopped.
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
    switch_weights: tuple[float, ...] = (1.0, 9.0)
    single_mode_starts: bool = True
    merge_tol: float = 1e-2
    stage2_runs: int = 3
    prune_ratio: float | None = 2.0
    prune_after: int = 1
    weights: ObjectiveWeights = ObjectiveWeights()
    stage1: Stage1Options = Stage1Options()
    stage2: Stage2Options = Stage2Options()
    horizon: HorizonOptions = HorizonOptions()
    cache_dir: str | None = None
    workers: int | None = None
    time_limit: float | None = None

    def __post_init__(self):
        if self.homotopy_classes < 1:
            raise ValueError("homotopy_classes: must be >= 1")
        if self.seed_margin < 0 or self.rrt_retry_margin < 0 or self.densify_step <= 0:
            raise ValueError("seed_margin, rrt_retry_margin >= 0 and densify_step > 0 needed")
        if not 0 < self.coverage_target <= 1 or self.max_regions < 1:
            raise ValueError("coverage_target in (0, 1] and max_regions >= 1 needed")
        if self.multi_start_factor < 1:
            raise ValueError("multi_start_factor: must be >= 1")
        if not self.merge_tol >= 0:
            raise ValueError(f"merge_tol: must be >= 0, got {self.merge_tol}")
        if self.prune_ratio is not None and not self.prune_ratio >= 1:
            raise ValueError(f"prune_ratio: must be None or >= 1, got {self.prune_ratio}")
        if self.prune_after < 1:
            raise ValueError(f"prune_after: must be >= 1 barrier run, got {self.prune_after}")
        if self.time_limit is not None and not (self.time_limit > 0 and math.isfinite(self.time_limit)):
            raise ValueError(f"time_limit: must be a positive number of seconds, got {self.time_limit}")
        if self.workers is not None and not (isinstance(self.workers, int) and self.workers >= 1):
            raise ValueError(f"workers: must be None or an integer >= 1, got {self.workers!r}")

    @property
    def threads(self) -> int:
        if self.workers is not None:
            return self.workers
        env = os.environ.get("CHDDP_THREADS", "")
        return int(env) if env.isdigit() and int(env) >= 1 else max(1, min(2, os.cpu_count() or 1))


@dataclass(frozen=True, eq=False)
class Context:
    """What every candidate of one solve shares (immutable): problem, system, environment,
    regions and options."""

    problem: Problem
    system: HybridSystem
    env: Environment
    regions: RegionSet
    options: SolveOptions
    deadline: float | None = None  # time.perf_counter() value of the time limit

    def expired(self) -> bool:
        return self.deadline is not None and time.perf_counter() > self.deadline

    @property
    def x0(self) -> np.ndarray:
        return np.asarray(self.problem.start, float)

    @property
    def switch_cost(self) -> np.ndarray:
        """(N_a, N_a) cost of each mode switch: the problem's ``mode_switch_cost``, else the
        system's default (:func:`chddp_opt.evaluation.switch_matrix`)."""
        return switch_matrix(self.system, self.problem.mode_switch_cost)

    def score(self, us: np.ndarray, modes: np.ndarray) -> Score:
        p = self.problem
        return score(self.system, self.env, self.x0, p.goal, p.goal_tolerance, us, modes, self.options.weights,
                     self.switch_cost)


@dataclass(frozen=True)
class Candidate:
    """One plan: a seed path carried through stage 1 and stage 2 (and, for plans of the
    mode-sequence search, with a changed mode sequence).

    origin: which stage's trajectory the candidate returns ("stage 2", or "stage 1" when that
    trajectory is valid and cheaper); regions: the IRIS region set its stage 2 used (with any
    separating regions it added); modes_record: the mode-sequence search that produced it.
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
    start: tuple = ()  # the stage-1 start (switching weight, start) the plan came from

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
                    cost=number(self.cost), success=self.success,
                    collision_free=self.collision.collision_free, reached_goal=self.reached_goal,
                    mode_switches=mode_switches(self.modes), origin=self.origin, note=self.note,
                    start=list(self.start),
                    stages={k: r.to_json() for k, r in self.stages().items()})


def run_all(ctx: Context, jobs: list, order: list[int] | None = None) -> list:
    """Results of the zero-argument callables ``jobs``, in order, on ``options.threads`` threads
    (:func:`chddp_opt.threads.run_all`). order: the order to start them in on threads (long
    runs first, so that none is left finishing alone); on one thread they run in the list's
    order, which is what a time limit cuts."""
    if order is None or ctx.options.threads <= 1:
        return threads.run_all(jobs, ctx.options.threads)
    out: list = [None] * len(jobs)
    for i, r in zip(order, threads.run_all([jobs[i] for i in order], ctx.options.threads)):
        out[i] = r
    return out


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


def search_horizon(ctx: Context, seed_path: SeedPath) -> tuple[int, dict, Stage1Result | None]:
    """The horizon for a seed path when the problem gives none (see :class:`HorizonOptions`).

    Returns (T, {T: score}, stage 1 at T) with the score of every horizon tried; the stage-1
    result is the portfolio's plain run from uniform modes at T, which need not run again
    (None when only one horizon was tried).
    """
    system, problem, opts = ctx.system, ctx.problem, ctx.options
    x0, goal, tol = ctx.x0, np.asarray(problem.goal, float), np.asarray(problem.goal_tolerance, float)
    h = opts.horizon
    T0 = choose_horizon(system, seed_path.length, x0, h, opts.seed)
    Ts = sorted({int(np.clip(round(f * T0), h.min_steps, h.max_steps)) for f in h.factors})
    if len(Ts) == 1:
        return Ts[0], {}, None

    def run(i: int, T: int) -> Stage1Result | None:
        if i > 0 and ctx.expired():
            return None
        ref = reference_states(system, seed_path.points, x0, goal, T)
        return solve_stage1(system, x0, goal, tol, ref, replace(opts.stage1, switch_weight=0.0))

    longest_first = sorted(range(len(Ts)), key=lambda i: -Ts[i])
    scores, runs = {}, {}
    for T, s1 in zip(Ts, run_all(ctx, [lambda i=i, T=T: run(i, T) for i, T in enumerate(Ts)], longest_first)):
        if s1 is None:
            break
        runs[T] = s1
        j, _ = evaluate(system, x0, goal, tol, s1.us, s1.modes, opts.weights)
        scores[T] = j + h.step_cost * T
    best = min(scores, key=scores.get)
    return best, scores, runs[best]


def portfolio_starts(ctx: Context, p_init: np.ndarray | None = None) -> list[tuple[float, object]]:
    """The stage-1 starts (switching weight, start) of the portfolio: plain HDDP and HDDP with
    each of ``options.switch_weights`` from uniform modes and (when no p_init is given and
    ``single_mode_starts``) from each single mode. start: "given", "uniform" or a mode index.

    The set does not depend on the switch cost: what is explored is the same for every cost, and
    only the final choice weighs switches (so a larger cost never gives more switches)."""
    system, opts = ctx.system, ctx.options
    first = "given" if p_init is not None else "uniform"
    starts = [(0.0, first)]
    if system.n_modes > 1:
        for w in opts.switch_weights:
            starts.append((w, first))
            if p_init is None and opts.single_mode_starts:
                starts += [(w, a) for a in range(system.n_modes)]
    return starts


@dataclass(frozen=True)
class Stage1Entry:
    """One stage-1 result of the portfolio: the original objective of its (collision-unaware)
    trajectory, its mode switches, the result and the start (switching weight, start)."""

    objective: float
    switches: int
    result: Stage1Result
    start: tuple


def stage1_portfolio(ctx: Context, seed_path: SeedPath, T: int, p_init: np.ndarray | None = None,
                     ref: np.ndarray | None = None, us_init: np.ndarray | None = None,
                     starts: list | None = None, work: dict | None = None, known: dict | None = None
                     ) -> tuple[np.ndarray, list[Stage1Entry]]:
    """Stage 1 from several starts on one seed path with T steps; returns (ref, entries), one
    entry per distinct mode sequence, lowest objective first.

    starts: (switching weight, start) pairs (default :func:`portfolio_starts`). p_init: (N_a,) or
    (T, N_a); ref: (T+1, n) (default: the seed path resampled); us_init: (T, m). work: the runs'
    seconds (which overlap on threads) are added to its "stage1" entry. known: {start:
    Stage1Result} already solved with these arguments (the horizon search's plain run), used
    instead of solving again. The runs go on the solve's threads (:func:`run_all`).
    """
    system, problem, opts = ctx.system, ctx.problem, ctx.options
    x0, goal, tol = ctx.x0, np.asarray(problem.goal, float), np.asarray(problem.goal_tolerance, float)
    if ref is None:
        ref = reference_states(system, seed_path.points, x0, goal, T)
    if p_init is not None:
        p_init = np.broadcast_to(np.asarray(p_init, float), (T, system.n_modes)).copy()
    starts = list(starts or portfolio_starts(ctx, p_init))

    def first(i: int, w: float, start) -> Stage1Run | Stage1Result | None:
        s1 = (known or {}).get((w, start))
        if s1 is not None or (i > 0 and ctx.expired()):
            return s1
        p0 = p_init if start == "given" else None if start == "uniform" else \
            np.tile(np.eye(system.n_modes)[start], (T, 1))
        return Stage1Run(system, x0, goal, tol, ref, replace(opts.stage1, switch_weight=w), us_init, p0
                         ).advance(1, ctx.deadline)

    # on threads, the first (plain) run first, then the others from the last: the long runs (the
    # larger switching weight, single-mode starts) come last in the list
    order = [0] + list(range(len(starts) - 1, 0, -1))
    runs = run_all(ctx, [lambda i=i: first(i, *starts[i]) for i in range(len(starts))], order)
    # a run whose first sparsity round ended where an earlier run of the same weight's did is
    # headed for the same minimum (the single-mode starts of a many-mode system mostly are):
    # it goes no further (taken in list order, so the same runs stop on any number of threads)
    merged = set()
    for i, r in enumerate(runs):
        if isinstance(r, Stage1Run) and not r.done and opts.merge_tol > 0:
            if any(isinstance(q, Stage1Run) and j not in merged and starts[j][0] == starts[i][0]
                   and r.distance(q) <= opts.merge_tol for j, q in enumerate(runs[:i])):
                merged.add(i)
    # the rest to their end, started in the same order (on one thread: the list's)
    rest = [i for i, r in enumerate(runs) if isinstance(r, Stage1Run) and i not in merged]
    rest_order = sorted(range(len(rest)), key=lambda k: order.index(rest[k]))
    jobs = [lambda i=i: runs[i].advance(deadline=ctx.deadline).result() for i in rest]
    for i, s1 in zip(rest, run_all(ctx, jobs, rest_order)):
        runs[i] = s1
    entries: list[Stage1Entry] = []
    for i, ((w, start), s1) in enumerate(zip(starts, runs)):
        if s1 is None:
            continue  # the time limit: not started
        if work is not None and s1 is not (known or {}).get((w, start)):
            work["stage1"] = work.get("stage1", 0.0) + s1.seconds
        if i in merged or any(np.array_equal(s1.modes, e.result.modes) for e in entries):
            continue  # merged (stopped after its first round), or the same mode sequence
        j, _ = evaluate(system, x0, goal, tol, s1.us, s1.modes, opts.weights)
        entries.append(Stage1Entry(j, mode_switches(s1.modes), s1, (w, start)))
    entries.sort(key=lambda e: (e.objective, e.switches))
    return ref, entries


def pareto_pick(entries: list[Stage1Entry], k: int) -> list[Stage1Entry]:
    """Up to k entries from the non-dominated ones in (objective, switches): the lowest
    objective, the fewest switches, then the rest of the front by objective."""
    front = [e for e in entries
             if not any((f.objective <= e.objective and f.switches <= e.switches)
                        and (f.objective < e.objective or f.switches < e.switches) for f in entries)]
    front.sort(key=lambda e: e.objective)
    picked = front[:1] + sorted(front[1:], key=lambda e: e.switches)[:1]
    picked += [e for e in front if not any(e is q for q in picked)]  # identity: entries hold arrays
    return picked[:max(1, k)]


def solve_plans(ctx: Context, seed_path: SeedPath, T: int, p_init: np.ndarray | None = None,
                ref: np.ndarray | None = None, us_init: np.ndarray | None = None,
                starts: list | None = None, work: dict | None = None, known: dict | None = None
                ) -> tuple[list[Candidate], tuple]:
    """Stage 1 (:func:`stage1_portfolio`; ``known`` goes to it) then stage 2 on its mode
    sequences (:func:`stage2_plans`); returns every stage-2 plan and the start that gave the
    lowest stage-1 objective.

    Pure in ``ctx``: the result depends only on its arguments. work: the seconds of the stage-1
    and stage-2 runs (which overlap on threads) are added to its "stage1" and "stage2" entries.
    """
    ref, entries = stage1_portfolio(ctx, seed_path, T, p_init, ref, us_init, starts, work, known)
    return stage2_plans(ctx, seed_path, T, ref, entries, work), entries[0].start


def stage2_picks(ctx: Context, entries: list[Stage1Entry]) -> tuple[list[Stage1Entry], list[Stage1Entry]]:
    """The entries stage 2 runs on first (:func:`pareto_pick`, up to ``options.stage2_runs``)
    and the ones tried next when some of those fail (by stage-1 objective, as many)."""
    k = ctx.options.stage2_runs
    picked = pareto_pick(entries, k)
    # the stage-1 objective ignores collisions: when a picked sequence fails in stage 2, the
    # next ones (by objective) are tried, at most k more
    return picked, [e for e in entries if not any(e is q for q in picked)][:k]


def stage2_starts(ctx: Context, T: int, ref: np.ndarray, picked: list[Stage1Entry]) -> list:
    """The stage-2 runs of the picked entries, each advanced to the pruning point
    (:func:`_start`), on the solve's threads; None for one that the time limit kept from starting."""
    return run_all(ctx, [lambda i=i, e=e: _start(ctx, T, e.result, ref, i) for i, e in enumerate(picked)])


def stage2_plans(ctx: Context, seed_path: SeedPath, T: int, ref: np.ndarray, entries: list[Stage1Entry],
                 work: dict | None = None, anchor: np.ndarray | None = None, started: list | None = None
                 ) -> list[Candidate]:
    """Stage 2 on up to ``options.stage2_runs`` of the stage-1 entries' mode sequences
    (:func:`stage2_picks`), and on as many more (lowest stage-1 objective first) while fewer than
    that succeeded; every stage-2 plan, in that order. work: as for :func:`solve_plans`.

    Pruning (``SolveOptions.prune_ratio``): each run is compared with ``anchor``
    (:func:`_anchor`; None: no pruning) at its pruning point. ``started``: the picked entries'
    runs already at that point (:func:`stage2_starts`), whose own lowest then join the anchor.
    """
    picked, rest = stage2_picks(ctx, entries)
    if started is not None:
        anchor = _anchor(ctx, started, picked, anchor)

    def end(e: Stage1Entry, run: Stage2Run | None) -> Candidate | None:
        if run is None:
            return None
        return replace(_end(ctx, seed_path, T, e.result, run, anchor), start=e.start)

    def job(i: int, e: Stage1Entry) -> Candidate | None:
        if started is not None and i < len(started):
            return end(e, started[i])
        return end(e, _start(ctx, T, e.result, ref, i))

    # the picked ones, then the rest in order while fewer than len(picked) have succeeded; a
    # failure's replacement starts as soon as a thread is free (threads.run_with_spares), and
    # plans are taken in order and end where that rule would have ended them
    done = threads.run_with_spares([lambda i=i, e=e: job(i, e) for i, e in enumerate(picked)],
                                   [lambda e=e: job(len(picked), e) for e in rest],
                                   lambda c: not c.success, ctx.options.threads)
    if work is not None:
        work["stage2"] = work.get("stage2", 0.0) + sum(c.stage2.record.seconds for c in done if c is not None)
    plans = []
    for i, c in enumerate(done):
        if c is None or (i >= len(picked) and sum(p.success for p in plans) >= len(picked)):
            break
        plans.append(c)
    return plans


def _add_wall(timings: dict, busy: dict, wall: float) -> None:
    """timings' "stage1" and "stage2" grow by ``wall`` seconds, split by each stage's share of
    ``busy`` (the seconds of the runs, which overlap on threads)."""
    total = busy.get("stage1", 0.0) + busy.get("stage2", 0.0)
    for key in ("stage1", "stage2"):
        timings[key] = timings.get(key, 0.0) + (wall * busy.get(key, 0.0) / total if total > 0 else 0.0)


def solve_candidate(ctx: Context, seed_path: SeedPath, T: int, p_init: np.ndarray | None = None,
                    ref: np.ndarray | None = None, us_init: np.ndarray | None = None,
                    starts: list | None = None, work: dict | None = None) -> tuple[Candidate, tuple]:
    """:func:`solve_plans`, keeping the plan with the lowest objective plus switching cost."""
    plans, won = solve_plans(ctx, seed_path, T, p_init, ref, us_init, starts, work)
    best = plans[0]
    for c in plans[1:]:
        best = c if _better(c, best, ctx.switch_cost) else best
    return best, won


def _better(a: Candidate, b: Candidate, switch_cost) -> bool:
    """a beats b: success first, then objective plus switching cost."""
    if a.success != b.success:
        return a.success
    return a.cost + switching(switch_cost, a.modes) < b.cost + switching(switch_cost, b.modes)


def solve_candidate_fixed_modes(ctx: Context, seed_path: SeedPath, us: np.ndarray, modes: np.ndarray,
                                ref: np.ndarray | None = None) -> Candidate:
    """Stage 2 only, from controls us (T, m) under fixed modes (T,) (for example a KDRRT plan).

    The candidate's ``stage1`` records the given trajectory (status ``skipped``)."""
    system = ctx.system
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


def _start(ctx: Context, T: int, s1: Stage1Result, ref: np.ndarray, i: int = 0) -> Stage2Run | None:
    """Stage 2 from a stage-1 result, advanced to the pruning point (``options.prune_after``
    barrier runs; to its end when pruning is off); None when it is not the first (``i > 0``) and
    the time limit has passed."""
    if i > 0 and ctx.expired():
        return None
    system, problem, opts = ctx.system, ctx.problem, ctx.options
    x0, goal, tol = ctx.x0, np.asarray(problem.goal, float), np.asarray(problem.goal_tolerance, float)
    feas = Feasibility(system, ctx.env, ctx.regions, opts.stage2.region_test)
    run = Stage2Run(system, x0, goal, tol, s1.modes, s1.us, ref, feas, opts.stage2, opts.weights,
                    deadline=ctx.deadline)
    return run.advance(opts.prune_after if opts.prune_ratio is not None else None)


def _checkpoint(ctx: Context, run: Stage2Run | None, modes: np.ndarray) -> np.ndarray:
    """A started stage-2 run's (objective, objective plus switching cost) when its trajectory
    reaches the goal, else (inf, inf): its goal term can still fall far, so it neither prunes
    nor is pruned."""
    if run is None or run.objective is None or not reaches_goal(ctx.system, run.xs[-1], ctx.problem.goal,
                                                                 ctx.problem.goal_tolerance):
        return np.full(2, np.inf)
    return np.array([run.objective, run.objective + switching(ctx.switch_cost, modes)])


def _anchor(ctx: Context, runs: list, entries: list[Stage1Entry], anchor: np.ndarray | None = None) -> np.ndarray:
    """The lowest objective and the lowest objective plus switching cost (each on its own) of
    the started runs' checkpoints and of ``anchor``."""
    points = [_checkpoint(ctx, r, e.result.modes) for e, r in zip(entries, runs)]
    return np.min([np.full(2, np.inf) if anchor is None else anchor] + points, axis=0)


def _end(ctx: Context, seed_path: SeedPath, T: int, s1: Stage1Result, run: Stage2Run,
         anchor: np.ndarray | None = None) -> Candidate:
    """A started stage-2 run taken to its end, or pruned (``SolveOptions.prune_ratio``) when
    its objective and its objective plus switching cost are both over the ratio times
    ``anchor``'s (:func:`_anchor`): then it is neither the plan the mode-sequence search starts
    from (the lowest objective) nor the one returned (the lowest with switching). Keeps the
    cheaper valid of the stage-2 and stage-1 trajectories."""
    ratio, point = ctx.options.prune_ratio, _checkpoint(ctx, run, s1.modes)
    if (ratio is not None and anchor is not None and not run.finished and np.all(np.isfinite(point))
            and np.all(point > ratio * anchor)):
        run.stop(f"pruned after {run.runs} barrier run{'s' if run.runs > 1 else ''}: objective {point[0]:.6g} "
                 f"(with switching {point[1]:.6g}), over {ratio:g} x the lowest ({anchor[0]:.6g}, {anchor[1]:.6g})")
    s2 = run.result()
    # the stage-1 trajectory is kept only when it is a valid solution and cheaper (restoration
    # into the regions can cost more than it saves)
    best = Candidate(seed_path, T, s1, s2, s1.us, s1.modes, ctx.score(s1.us, s1.modes), "stage 1", s2.note)
    if s2.ddp is not None:
        c2 = replace(best, us=s2.ddp.ws, score=ctx.score(s2.ddp.ws, s1.modes), origin="stage 2")
        if not (best.success and (not c2.success or best.cost < c2.cost)):
            best = c2
    return best


def _finish(ctx: Context, seed_path: SeedPath, T: int, s1: Stage1Result, ref: np.ndarray) -> Candidate:
    """Stage 2 from a stage-1 result, to its end; keep the cheaper valid of the two trajectories."""
    return _end(ctx, seed_path, T, s1, _start(ctx, T, s1, ref))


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


class _Stale(Exception):
    """Ends a speculative merge trial whose result will not be read."""


def merge_search(ctx: Context, cand: Candidate) -> tuple[list[Candidate], StageRecord]:
    """The mode-sequence search after stage 2, from a solved candidate.

    For each minimum segment length L in ``options.modes_min_lengths``, every constant-mode run
    of the current plan shorter than L is merged into a neighbour, the current trajectory is
    re-tracked with the new modes (:func:`chddp_opt.stage1.track`) and stage 2 re-run from there
    (a colliding start is restored into the current trajectory's regions); a valid result becomes
    the current plan. Returns the valid plans found (the caller keeps one only when objective
    plus switching cost drops) and the search's record. Nothing here depends on the switch cost.
    On several threads the next lengths' trials run side by side (see below); the plans and the
    record are the same.
    """
    t0 = time.perf_counter()
    system, problem, opts = ctx.system, ctx.problem, ctx.options
    x0, goal, tol = ctx.x0, np.asarray(problem.goal, float), np.asarray(problem.goal_tolerance, float)

    def trial(current: Candidate, modes: np.ndarray, stale: threading.Event, later: list
              ) -> tuple[int, Stage2Result, Score | None] | None:
        """Stage 2 with the merged modes, or None (time limit, or ``stale``: a trial before it
        succeeded, so its result would not be read). A success makes the ``later`` ones stale."""
        if ctx.expired() or stale.is_set():
            return None

        def check(_info) -> None:  # every DDP iteration
            if stale.is_set():
                raise _Stale

        o1 = replace(opts.stage1, ddp=replace(opts.stage1.ddp, callbacks=opts.stage1.ddp.callbacks + (check,)))
        o2 = replace(opts.stage2, ddp=replace(opts.stage2.ddp, callbacks=opts.stage2.ddp.callbacks + (check,)))
        try:
            us0 = _carry_controls(current.us, current.modes, modes)
            _, us_t, tr = track(system, x0, goal, tol, current.xs, modes, us0, o1)
            feas = Feasibility(system, ctx.env, ctx.regions, opts.stage2.region_test)
            s2 = solve_stage2(system, x0, goal, tol, modes, us_t, current.xs, feas, o2, opts.weights,
                              guide=current.stage2.segment_regions, deadline=ctx.deadline)
        except _Stale:
            return None
        sc = None if s2.ddp is None else ctx.score(s2.ddp.ws, modes)
        if sc is not None and sc.success:
            for e in later:
                e.set()
        return tr.iterations + s2.record.iterations, s2, sc

    # Speculative, once a trial has failed: the trials of the next lengths run side by side
    # from the current plan, as if each before them fails; they are read in order, and after a
    # success the rest are run again from the new plan (the ones still running stop at their
    # next DDP iteration: nothing would read them). Until a failure, one trial at a time: a
    # search's first trial mostly succeeds (32 of the 54 searches of the 81 study problems),
    # and a trial beside another runs 25-35 % slower, so a speculative trial beside a success
    # only slows it. A trial is pure in its arguments, so the plans and the record are those of
    # trying one length after another.
    current, plans, tried, iterations = cand, [], [], 0
    lengths = list(opts.modes_min_lengths)
    failed = False  # a trial read so far has failed: speculate from now on
    while lengths:
        merged = [merge_short_segments(current.modes, L) for L in lengths]
        distinct = []  # the trials to run: each new mode sequence once, as many as there are threads
        for modes in merged:
            if not np.array_equal(modes, current.modes) and not any(np.array_equal(modes, d) for d in distinct):
                distinct.append(modes)
        distinct = distinct[:ctx.options.threads if failed else 1]
        stale = [threading.Event() for _ in distinct]
        try:
            done = run_all(ctx, [lambda cur=current, md=md, i=i, st=stale: trial(cur, md, st[i], st[i + 1:])
                                 for i, md in enumerate(distinct)])
        finally:
            for e in stale:  # the trials have ended: their options' checks are no-ops from now on
                e.clear()  # (bench.stage2_calls replays stage-2 calls with the options they got)
        read = 0
        for L, modes in zip(lengths, merged):
            if np.array_equal(modes, current.modes):
                read += 1
                continue
            j = next((j for j, d in enumerate(distinct) if np.array_equal(modes, d)), None)
            if j is None or done[j] is None:  # not run yet (beyond this batch) or the time limit
                break
            read += 1
            its, s2, sc = done[j]
            iterations += its
            tried.append(int(L))
            if s2.ddp is None:
                failed = True
                continue
            c = replace(current, stage2=s2, us=s2.ddp.ws, modes=modes, score=sc,
                        origin="stage 2", note=f"{cand.note}; merged runs shorter than {L} knots".lstrip("; "))
            if c.success:
                plans.append(c)
                current = c
                break
            failed = True
        if ctx.expired():  # the next length would not start
            break
        lengths = lengths[read:]
    record = StageRecord(StageStatus.CONVERGED, iterations, time.perf_counter() - t0,
                         details=dict(tried=tried, valid=len(plans), switches_before=mode_switches(cand.modes),
                                      switches=[mode_switches(c.modes) for c in plans]))
    return plans, record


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
    timings = dict(regions=time.perf_counter() - t, seed=0.0, stage1=0.0, stage2=0.0)
    ctx = Context(problem, system, env, regions, options)
    if how == "stage1":
        t, busy = time.perf_counter(), {}
        candidates, _ = solve_plans(ctx, sp, len(modes), p_init=np.eye(system.n_modes)[modes], ref=xs,
                                    us_init=us, work=busy)
        _add_wall(timings, busy, time.perf_counter() - t)
    else:
        candidates = [solve_candidate_fixed_modes(ctx, sp, us, modes)]
        timings["stage2"] = candidates[0].stage2.record.seconds
    ok = [c for c in candidates if c.success]
    c = min(ok, key=lambda c: c.cost) if ok else candidates[0]
    if options.modes_min_lengths and c.success:
        plans, record = merge_search(ctx, c)
        candidates += [replace(p, modes_record=record) for p in plans]
        timings["modes"] = record.seconds
    timings["total"] = time.perf_counter() - t_start
    return _result(problem, system, method, options.seed, candidates, [sp], timings, ctx.switch_cost)


def seed_paths(problem: Problem, system: HybridSystem, env: Environment, options: SolveOptions) -> list[SeedPath]:
    """The geometric seeds (SPEC 5): k shortest paths in distinct homotopy classes over the
    obstacles inflated by the circumradius plus ``seed_margin``; OMPL RRT when none is found
    (then with the smaller ``rrt_retry_margin``). Empty when start and goal are not connected."""
    start, goal = np.asarray(problem.start, float), np.asarray(problem.goal, float)
    ix, iy, _ = system.pose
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
                return [path]
    return seeds


def free_space_regions(env: Environment, seeds: list[SeedPath], options: SolveOptions) -> RegionSet:
    """IRIS regions seeded along the seed paths first (every ``densify_step`` metres), then
    greedily until ``coverage_target`` (SPEC 5)."""
    pts = np.vstack([densify(s.points, options.densify_step) for s in seeds])
    return compute_regions(env, 0.0, seed_points=pts, coverage_target=options.coverage_target,
                           max_regions=options.max_regions, seed=options.seed, cache_dir=options.cache_dir)


def solve(problem: Problem, options: SolveOptions = SolveOptions()) -> Result:
    """Run the CHDDP pipeline on a problem; see the module docstring and SPEC section 2."""
    t_start = time.perf_counter()
    timings = dict(regions=0.0, seed=0.0, stage1=0.0, stage2=0.0)
    system = problem.make_system()
    env = problem.environment()

    t = time.perf_counter()
    seeds = seed_paths(problem, system, env, options)
    timings["seed"] = time.perf_counter() - t
    if not seeds:
        timings["total"] = time.perf_counter() - t_start
        skipped = StageRecord(StageStatus.SKIPPED, reason="no seed path")
        return failure_result(problem, system, "chddp", options.seed, timings, SolveStatus.NO_PATH,
                              "no collision-free path between start and goal (goal enclosed or unreachable)",
                              dict(stage1=skipped, stage2=skipped))

    t = time.perf_counter()
    regions = free_space_regions(env, seeds, options)
    timings["regions"] = time.perf_counter() - t
    deadline = None if options.time_limit is None else t_start + options.time_limit
    ctx = Context(problem, system, env, regions, options, deadline)
    stopped = []  # where the time limit stopped the search

    def expired(where: str) -> bool:
        if ctx.expired() and not stopped:
            stopped.append(where)
        return bool(stopped)

    horizon_scores, plain = {}, None
    if problem.horizon is None:
        t = time.perf_counter()
        T_best, horizon_scores, plain = search_horizon(ctx, seeds[0])
        timings["horizon"] = time.perf_counter() - t

    def horizon(sp: SeedPath) -> int:
        if problem.horizon is not None:
            return problem.horizon
        h = options.horizon
        return int(np.clip(round(T_best * sp.length / max(seeds[0].length, 1e-9)), h.min_steps, h.max_steps))

    # the whole portfolio on the shortest seed; on the others plain HDDP and the start that gave
    # the shortest seed its lowest stage-1 objective. The other seeds' plain runs go beside the
    # portfolio (they need nothing from it); the shortest seed's stage-2 runs and the rest of the
    # other seeds run side by side (their stage 1 needs only the winning start; their stage 2
    # is pruned against the shortest seed's, see below).
    # the horizon search's plain stage-1 run at the chosen T is the portfolio's first run
    t, busy = time.perf_counter(), {}
    T0 = horizon(seeds[0])
    known = {(0.0, "uniform"): plain} if plain is not None and T0 == T_best else None
    plain_start = (0.0, "uniform")

    def plain_run(k: int, sp: SeedPath) -> tuple[dict, dict] | None:
        if expired(f"the stages of homotopy seed {k} of {len(seeds)}"):
            return None
        work = {}
        _, entries = stage1_portfolio(ctx, sp, horizon(sp), starts=[plain_start], work=work)
        return {plain_start: entries[0].result}, work

    # (on one thread they stay with their seeds' other runs: a time limit then cuts the same runs)
    early = ctx.options.threads > 1
    first, *plains = run_all(ctx, [lambda: stage1_portfolio(ctx, seeds[0], T0, work=busy, known=known)]
                             + [lambda k=k, sp=sp: plain_run(k, sp)
                                for k, sp in enumerate(seeds[1:] if early else [], start=2)])
    for out in plains:
        for key, v in (out or ({}, {}))[1].items():
            busy[key] = busy.get(key, 0.0) + v
    plains = [out and out[0] for out in plains] if early else [{}] * (len(seeds) - 1)
    ref0, entries0 = first
    won = entries0[0].start
    others = [plain_start] + ([won] if won != plain_start else [])

    # the shortest seed's stage-2 runs go to the pruning point together; the lowest of them
    # (numbers fixed by then, so any number of threads prunes the same runs) is what every
    # seed's stage-2 runs are pruned against: the other seeds' stage 2 waits for it (a waiting
    # thread runs queued jobs meanwhile), their stage 1 does not
    picked0, _ = stage2_picks(ctx, entries0)
    anchor = threads.Later()

    def first_seed() -> tuple[list, dict]:
        work, started = {}, None
        try:
            started = stage2_starts(ctx, T0, ref0, picked0)
        finally:  # set on every path: the other seeds wait for it
            anchor.set(None if started is None else _anchor(ctx, started, picked0))
        return stage2_plans(ctx, seeds[0], T0, ref0, entries0, work, started=started), work

    def other_seed(k: int, sp: SeedPath, known: dict | None) -> tuple[list, dict] | None:
        # known: its plain run ({} when not made yet; None: the time limit stopped it)
        if known is None or expired(f"the stages of homotopy seed {k} of {len(seeds)}"):
            return None
        work = {}
        ref, entries = stage1_portfolio(ctx, sp, horizon(sp), starts=others, work=work, known=known)
        return stage2_plans(ctx, sp, horizon(sp), ref, entries, work, anchor.get()), work

    candidates = []
    for out in run_all(ctx, [first_seed] + [lambda k=k, sp=sp, kn=kn: other_seed(k, sp, kn)
                                            for k, sp, kn in zip(range(2, len(seeds) + 1), seeds[1:], plains)]):
        if out is None:
            break
        candidates += out[0]
        for key, v in out[1].items():
            busy[key] = busy.get(key, 0.0) + v
    _add_wall(timings, busy, time.perf_counter() - t)
    if not any(c.success for c in candidates) and options.multi_start and not expired("the multi-start"):
        # multi-start on the shortest seed: stage 1 from each single mode (uniform p can average
        # opposite modes away, e.g. forward and reverse gears), then, if the horizon was chosen
        # here, with more steps (slow modes need them)
        singles = list(range(system.n_modes)) if system.n_modes > 1 else []
        starts = [(T0, a) for a in singles]
        if problem.horizon is None:
            starts += [(int(options.multi_start_factor * T0), a) for a in [None] + singles]
        for T, a in starts:
            if expired("the multi-start"):
                break
            t, busy = time.perf_counter(), {}
            c = solve_plans(ctx, seeds[0], T, None if a is None else np.eye(system.n_modes)[a],
                            starts=[(0.0, "uniform" if a is None else "given")], work=busy)[0][0]
            _add_wall(timings, busy, time.perf_counter() - t)
            how = f"multi-start T={T}" + ("" if a is None else f" from mode {a}")
            candidates.append(replace(c, note=f"{how}; {c.note}".rstrip("; ")))
            if c.success:
                break
    # the mode-sequence search from the successful candidate with the lowest objective; its
    # plans join the candidates, and the choice below weighs switches
    ok = [c for c in candidates if c.success]
    if ok and options.modes_min_lengths and not expired("the mode-sequence search"):
        plans, record = merge_search(ctx, min(ok, key=lambda c: c.cost))
        candidates += [replace(c, modes_record=record) for c in plans]
        timings["modes"] = record.seconds
    expired("the last stage run")  # a run that started in time may end after the limit
    timings["total"] = time.perf_counter() - t_start
    extra = {}
    if stopped:
        extra["limit"] = StageRecord(StageStatus.TIME_LIMIT, seconds=timings["total"],
                                     reason=f"time limit of {options.time_limit:g} s reached in {stopped[0]}")
    if horizon_scores:
        extra["horizon"] = StageRecord(StageStatus.CONVERGED, len(horizon_scores), timings["horizon"],
                                       details=dict(chosen=T_best, scores={str(k): round(v, 6)
                                                                          for k, v in horizon_scores.items()}))
    return _result(problem, system, "chddp", options.seed, candidates, seeds, timings, ctx.switch_cost, extra,
                   timed_out=bool(stopped))


def _result(problem: Problem, system: HybridSystem, method: str, seed: int, candidates: list,
            seeds: list, timings: dict, switch_cost=0.0, extra_stages: dict | None = None,
            timed_out: bool = False) -> Result:
    """The best candidate as a Result (successful ones first, by objective plus switching cost;
    then the least bad), all kept."""
    ok = [c for c in candidates if c.success]
    best = min(ok or candidates, key=lambda c: (not c.collision.collision_free, not c.reached_goal,
                                                 c.cost + switching(switch_cost, c.modes)))
    if ok:
        status, reason = SolveStatus.SOLVED, ""
    elif timed_out:
        status = SolveStatus.TIME_LIMIT
        reason = f"{extra_stages['limit'].reason} before a valid trajectory was found"
    elif not best.collision.collision_free:
        status = SolveStatus.COLLISION
        reason = ("stage 2 could not make any candidate collision free"
                  if best.stage2.ddp is None else "no candidate trajectory is collision free")
    else:
        status = SolveStatus.GOAL_NOT_REACHED
        reason = f"goal error {np.round(best.goal_error, 3).tolist()} above tolerance"
    return scored_result(problem.name, method, seed, best, best.us, best.modes, system.dt, status, reason,
                         timings=timings, stages={**(extra_stages or {}), **best.stages()}, K=best.K,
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
