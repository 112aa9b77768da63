"""Stage 1, HDDP: hybrid DDP over relaxed modes (Pajarinen et al., IROS 2017) finds the mode sequence.

The control is ``w = (u, p)`` with ``p`` on the probability simplex and the dynamics
``sum_a p_a F_a(x, u)``. The cost tracks a reference path with the pseudo-Huber function, penalises
controls, and adds the mode-sparsity cost ``C_ST sum_a g(p_a)`` (the continuous tent of
:func:`chddp_opt.costs.sparsity_tent`). Schedule: DDP is solved with ``C_ST = c_st_init``, then
``C_ST`` is multiplied by ``c_st_factor`` and DDP warm-started again, until every ``p_t`` is within
``one_hot_tol`` of a vertex of the simplex (or ``max_outer`` solves). The mode sequence is then
``argmax_a p_t``. A run whose last ``stall_rounds`` inner solves all ended at their iteration limit,
or whose last one ended there still regularised by ``crawl_mu`` or more, ends its schedule there
(it crawls: more rounds rarely change its sequence, see Stage1Options).
The stage reports a :class:`~chddp_opt.result.StageRecord`: ``not_one_hot`` when
the schedule ended with mixed modes, else the last inner DDP's status; how every inner solve
ended is counted in its details.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .costs import pseudo_huber, sparsity_tent, state_error
from .ddp import DDPOptions, DDPResult, Status, solve_ddp
from .models import OCP, KnotModel, build_model, model_cache
from .objective import goal_cost, symbolic_control_cost
from .paths import resample
from .result import StageRecord, StageStatus
from .systems import HybridSystem


@dataclass(frozen=True)
class Stage1Options:
    """Stage-1 settings.

    Attributes:
        c_st_init, c_st_factor: sparsity weight schedule (C_ST grows geometrically per outer solve);
            c_st_init > 0, c_st_factor > 1.
        max_outer: outer solves at most (>= 1); one_hot_tol: stop when max_a p_t >= 1 - one_hot_tol.
        tracking_delta: pseudo-Huber width of the tracking cost (metres / radians).
        position_weight, angle_weight: tracking weights of pose positions and other state entries.
        control_weight: weight of the control term; goal_weight: terminal goal term.
        switch_weight: weight of the switching term, in stage 1's objective units per full
            switch (0: plain HDDP); the term is the total variation of p, smoothed with a
            pseudo-Huber of width switch_delta. It regularises the relaxed problem towards
            piecewise-constant modes (fewer, better-placed switches); the pipeline runs stage 1
            with several weights and keeps what the original objective prefers.
        stall_rounds: end the schedule when this many inner solves in a row have ended at their
            iteration limit (0: never). Such a run crawls at a large regularisation from a
            start far from its minimum; on the 9 shipped and 36 seeded random problems, ending
            it after 3 such rounds left 42 plans as they were and made 3 cheaper, for 0.44-1.0x
            the stage-1 iterations (box_hard 0.48x); its rounded sequence still joins the
            portfolio.
        crawl_mu: end the schedule after a round that ended at its iteration limit with the
            DDP regularisation mu at or above this over its last 10 iterations (0: never).
            Such a run sits at the edge of convexity (the exact Hessian far from the minimum
            is indefinite, so every step needs a large mu) and moves a little per iteration;
            its later rounds do the same. On the 9 shipped and 72 seeded random problems
            (two sets of 36) the plans were the same, bit for bit, with 1e3 (the runs that
            crawl there sit at 3e3-5e4) for 0.83x the one-thread time on box_medium and
            box_hard (0.88x on two threads); at 1e2 one random Dubins plan changed (its winning run ends its first
            round at mu 281, then converges). Its rounded sequence still joins the portfolio.
        ddp: options of each inner DDP solve.
    """

    c_st_init: float = 0.01
    c_st_factor: float = 3.0
    max_outer: int = 12
    one_hot_tol: float = 1e-2
    tracking_delta: float = 0.5
    position_weight: float = 1.0
    angle_weight: float = 0.1
    control_weight: float = 0.1
    goal_weight: float = 10.0
    switch_weight: float = 0.0
    switch_delta: float = 0.05
    stall_rounds: int = 3
    crawl_mu: float = 1e3
    ddp: DDPOptions = field(default_factory=lambda: DDPOptions(max_iter=60, tol_cost=1e-6))

    def __post_init__(self):
        if not (self.c_st_init > 0 and self.c_st_factor > 1 and self.max_outer >= 1):
            raise ValueError("stage 1: need c_st_init > 0, c_st_factor > 1 and max_outer >= 1")
        if not (isinstance(self.stall_rounds, int) and self.stall_rounds >= 0):
            raise ValueError(f"stall_rounds: must be an integer >= 0, got {self.stall_rounds!r}")
        if not self.crawl_mu >= 0:
            raise ValueError(f"crawl_mu: must be >= 0 (0: off), got {self.crawl_mu}")
        if not 0 < self.one_hot_tol < 0.5:
            raise ValueError(f"one_hot_tol: must be in (0, 0.5), got {self.one_hot_tol}")


@dataclass(frozen=True)
class Stage1Result:
    """Stage-1 outcome: xs (T+1, n), us (T, m), p (T, N_a) relaxed modes, modes (T,) = argmax p;
    record: the stage's status record; last: the final inner DDP solve."""

    xs: np.ndarray
    us: np.ndarray
    p: np.ndarray
    modes: np.ndarray
    one_hot: bool
    outer_iterations: int
    iterations: int
    c_st: float
    seconds: float
    record: StageRecord
    last: DDPResult = field(repr=False)

    @property
    def mode_switches(self) -> int:
        return int(np.count_nonzero(np.diff(self.modes)))


def relaxed_model(system: HybridSystem, options: Stage1Options) -> KnotModel:
    """The stage-1 knot model (cached by the system's value and the options that shape it)."""
    return _relaxed_model(system, options.tracking_delta, options.control_weight, options.goal_weight,
                          options.switch_delta)


@model_cache
def _relaxed_model(system: HybridSystem, tracking_delta: float, control_weight: float,
                   goal_weight: float, switch_delta: float) -> KnotModel:
    """State z = (x, q): the system state and, with several modes, the previous knot's p (so that
    the switching term can compare p_t with p_{t-1}); control w = (u, p).

    Per-knot parameters r = (reference state, tracking weights, C_ST, switching weight).
    """
    n, m, na = system.n, system.m, system.n_modes
    nq = na if na > 1 else 0
    z, w = ca.SX.sym("z", n + nq), ca.SX.sym("w", m + na)
    x, q_prev = z[:n], z[n:]
    u, p = w[:m], w[m:]
    r = ca.SX.sym("r", 2 * n + 2)
    ref, q, c_st, c_sw = r[:n], r[n:2 * n], r[2 * n], r[2 * n + 1]
    e = state_error(x, ref, system.angle_indices)
    tracking = ca.dot(q, pseudo_huber(e, tracking_delta))
    sparsity = c_st * sum(sparsity_tent(p[a], na) for a in range(na)) if na > 1 else ca.SX(0)
    # total variation of p (a smoothed L1 norm, 1 per full switch between two one-hot modes):
    # convex, and it favours piecewise-constant mode sequences
    switching = (c_sw * 0.5 * ca.sum1(pseudo_huber(p - q_prev, switch_delta)) / float(pseudo_huber(1.0, switch_delta))
                 if nq else ca.SX(0))
    f = system.symbolic_relaxed(x, u, p)
    if nq:
        f = ca.vertcat(f, p)
    rT = ca.SX.sym("rT", 2 * n)
    return build_model(
        f"{system.name}_relaxed_tv", z, w, r, f,
        {"tracking": tracking, "control": symbolic_control_cost(system, u, control_weight), "sparsity": sparsity,
         "switching": switching},
        rT, {"goal": goal_cost(system, x, rT[:n], rT[n:], goal_weight)}, simplex=(m, m + na),
        linearised=("sparsity",), theta=system.theta)


def reference_states(system: HybridSystem, path_xy: np.ndarray, x0: np.ndarray, goal: np.ndarray,
                     T: int) -> np.ndarray:
    """Reference states (T+1, n) along a planar path (N, 2), resampled by arc length.

    Positions follow the path; the remaining entries (the heading) go linearly from x0 to the goal,
    angles along the shorter way round.
    """
    xy = resample(np.asarray(path_xy, float), T + 1)
    s = np.linspace(0.0, 1.0, T + 1)[:, None]
    d = np.asarray(goal, float) - x0
    for i in system.angle_indices:
        d[i] = (d[i] + np.pi) % (2 * np.pi) - np.pi
    ref = x0 + s * d
    ix, iy, _ = system.pose
    ref[:, ix], ref[:, iy] = xy[:, 0], xy[:, 1]
    return ref


def fill_idle_modes(system: HybridSystem, xs: np.ndarray, us: np.ndarray, modes: np.ndarray,
                    tol: float = 1e-9) -> np.ndarray:
    """Give knots where every mode has the same effect (e.g. the pusher at rest) the mode of the
    previous knot (of the next one at the start), so that they add no spurious mode switches."""
    nxt = system.next_states(xs, us)
    idle = np.ptp(nxt, axis=1).max(axis=1) <= tol * (1.0 + np.abs(xs).max(axis=1))
    modes = np.array(modes, int)
    if idle.all():
        return np.zeros_like(modes)
    for t in range(len(modes)):
        if idle[t] and t > 0:
            modes[t] = modes[t - 1]
    first = int(np.argmin(idle))  # leading idle knots take the first active mode
    modes[:first] = modes[first]
    return modes


def _tracking_params(system: HybridSystem, ref: np.ndarray, options: Stage1Options) -> np.ndarray:
    """Knot parameters (T, 2n + 2) of the relaxed model: the reference state (the running cost
    at knot t acts on x_t), the tracking weights per state entry, the sparsity weight C_ST and
    the switching weight (both 0 here; the caller sets them)."""
    n = system.n
    q = np.full(n, options.angle_weight)
    ix, iy, _ = system.pose
    q[[ix, iy]] = options.position_weight
    params = np.zeros((len(ref) - 1, 2 * n + 2))
    params[:, :n] = ref[:-1]
    params[:, n:2 * n] = q
    return params


class Stage1Run:
    """One stage-1 solve, advanced a sparsity round at a time (:meth:`advance`), so that the
    pipeline can compare the runs of a portfolio after their first round; :func:`solve_stage1`
    runs one to its end. Arguments as :func:`solve_stage1`."""

    def __init__(self, system: HybridSystem, x0: np.ndarray, goal: np.ndarray, tol: np.ndarray, ref: np.ndarray,
                 options: Stage1Options = Stage1Options(), us_init: np.ndarray | None = None,
                 p_init: np.ndarray | None = None):
        t0 = time.perf_counter()
        n, m, na = system.n, system.m, system.n_modes
        T = len(ref) - 1
        self.system, self.options, self.T = system, options, T
        self.model = relaxed_model(system, options)
        self.params = _tracking_params(system, ref, options)
        self.params[1:, 2 * n + 1] = options.switch_weight  # no previous mode at t = 0
        lo_u, hi_u = np.max(system.lower, axis=0), np.min(system.upper, axis=0)  # bounds all modes share
        self.lower = np.tile(np.concatenate([lo_u, np.zeros(na)]), (T, 1))
        self.upper = np.tile(np.concatenate([hi_u, np.ones(na)]), (T, 1))
        if us_init is None:
            mid = np.where(np.isfinite(lo_u) & np.isfinite(hi_u), (lo_u + hi_u) / 2, 0.0)
            us_init = np.tile(mid, (T, 1))
        if p_init is None:
            p_init = np.full((T, na), 1.0 / na)
        self.ws = np.hstack([us_init, p_init])
        self.z0 = np.concatenate([x0, p_init[0] if na > 1 else []]).astype(float)
        self.rT = np.concatenate([goal, tol]).astype(float)
        self.c_st = options.c_st_init
        self.iterations, self.outer, self.stalled = 0, 0, 0
        self.crawled = False
        self.inner = Counter()
        self.last: DDPResult | None = None
        self.timed_out = self.done = False
        self.seconds = time.perf_counter() - t0

    @property
    def one_hot(self) -> bool:
        m = self.system.m
        return bool(np.all(self.ws[:, m:].max(axis=1) >= 1 - self.options.one_hot_tol))

    @property
    def stalled_out(self) -> bool:
        return bool(self.options.stall_rounds and self.stalled >= self.options.stall_rounds)

    def _crawls(self, res: DDPResult) -> bool:
        """The round ended at its iteration limit still regularised by crawl_mu or more."""
        mu = self.options.crawl_mu
        return bool(mu > 0 and res.status is Status.MAX_ITERATIONS and res.history
                    and min(h.mu for h in res.history[-10:]) >= mu)

    def distance(self, other: "Stage1Run") -> float:
        """How far apart two runs' current controls and modes are: max over knots and entries of
        |w - w'| / scale, scale the shared control box's width (1 + |w| where unbounded) and 1
        for the modes' p."""
        system = self.system
        lo, hi = np.max(system.lower, axis=0), np.min(system.upper, axis=0)
        a, b = self.ws, other.ws
        if a.shape != b.shape:
            return np.inf
        m = system.m
        width = np.where(np.isfinite(hi - lo) & (hi > lo), hi - lo, np.nan)
        scale_u = np.where(np.isnan(width), 1.0 + np.maximum(np.abs(a[:, :m]), np.abs(b[:, :m])), width)
        du = np.abs(a[:, :m] - b[:, :m]) / scale_u
        dp = np.abs(a[:, m:] - b[:, m:])
        return float(max(du.max(initial=0.0), dp.max(initial=0.0)))

    def advance(self, rounds: int | None = None, deadline: float | None = None) -> "Stage1Run":
        """Run up to ``rounds`` more sparsity rounds (None: until the schedule ends); no round
        after the first starts past ``deadline`` (a ``time.perf_counter()`` value)."""
        t0 = time.perf_counter()
        opts, n = self.options, self.system.n
        done_rounds = 0
        while not self.done and (rounds is None or done_rounds < rounds):
            if self.outer >= 1 and deadline is not None and time.perf_counter() > deadline:
                self.timed_out = self.done = True
                break
            self.outer += 1
            done_rounds += 1
            if self.outer > 1:
                self.c_st *= opts.c_st_factor
            self.params[:, 2 * n] = self.c_st
            ocp = OCP(self.model, self.z0, self.params.copy(), self.rT, self.lower, self.upper)
            res = solve_ddp(ocp, self.ws, opts.ddp)
            self.last, self.ws = res, res.ws
            self.iterations += res.iterations
            self.inner[res.status.value] += 1
            self.stalled = self.stalled + 1 if res.status is Status.MAX_ITERATIONS else 0
            self.crawled = self._crawls(res)
            # one-hot: done; a crawl: see Stage1Options.stall_rounds and crawl_mu
            self.done = self.one_hot or self.stalled_out or self.crawled or self.outer >= opts.max_outer
        self.seconds += time.perf_counter() - t0
        return self

    def result(self) -> Stage1Result:
        """The mode sequence and trajectory the run has reached (after at least one round)."""
        if self.last is None:
            raise ValueError("stage 1: no sparsity round has run yet")
        system, opts, T, res = self.system, self.options, self.T, self.last
        n, m = system.n, system.m
        ws, outer, c_st = self.ws, self.outer, self.c_st
        p = ws[:, m:]
        xs = res.xs[:, :n]
        modes = fill_idle_modes(system, xs[:-1], ws[:, :m], np.argmax(p, axis=1))
        one_hot = self.one_hot
        if self.timed_out:
            status, reason = StageStatus.TIME_LIMIT, f"time limit reached after {outer} sparsity rounds"
            if not one_hot:
                reason += "; rounded to the most likely mode"
        elif one_hot:
            status, reason = StageStatus.from_ddp(res.status), res.reason
        else:
            mixed = int(np.sum(p.max(axis=1) < 1 - opts.one_hot_tol))
            status = StageStatus.NOT_ONE_HOT
            reason = f"{mixed} of {T} knots still mixed after {outer} sparsity rounds (C_ST {c_st:.3g})"
            if self.stalled_out:
                reason += f", the last {self.stalled} ended at the iteration limit"
            elif self.crawled:
                reason += f", the last ended at the iteration limit with mu >= {opts.crawl_mu:g}"
            reason += "; rounded to the most likely mode"
        record = StageRecord(status, self.iterations, self.seconds, reason,
                             dict(one_hot=one_hot, outer_iterations=outer, c_st=c_st, inner=dict(self.inner),
                                  stalled=self.stalled_out, crawled=self.crawled))
        return Stage1Result(xs=xs, us=ws[:, :m].copy(), p=p.copy(), modes=modes, one_hot=one_hot,
                            outer_iterations=outer, iterations=self.iterations, c_st=c_st,
                            seconds=self.seconds, record=record, last=res)


def solve_stage1(system: HybridSystem, x0: np.ndarray, goal: np.ndarray, tol: np.ndarray, ref: np.ndarray,
                 options: Stage1Options = Stage1Options(), us_init: np.ndarray | None = None,
                 p_init: np.ndarray | None = None, deadline: float | None = None) -> Stage1Result:
    """Run stage 1 (HDDP) tracking ``ref`` (T+1, n); returns the mode sequence and its trajectory.

    us_init (T, m), p_init (T, N_a): initial controls and relaxed modes (default: mid-box controls,
    uniform p). deadline: a ``time.perf_counter()`` value after which no further sparsity round
    starts (the stage then ends with status ``time_limit``).
    """
    return Stage1Run(system, x0, goal, tol, ref, options, us_init, p_init).advance(deadline=deadline).result()


def track(system: HybridSystem, x0: np.ndarray, goal: np.ndarray, tol: np.ndarray, ref: np.ndarray,
          modes: np.ndarray, us_init: np.ndarray, options: Stage1Options = Stage1Options()
          ) -> tuple[np.ndarray, np.ndarray, DDPResult]:
    """Controls that follow ref (T+1, n) as closely as stage 1's tracking cost asks, with the modes
    (T,) fixed: the stage-1 model with p held at one-hot by its bounds (no sparsity, no switching).

    Used to carry a trajectory over to a changed mode sequence. Returns xs (T+1, n), us (T, m) and
    the DDP result.
    """
    n, m, na = system.n, system.m, system.n_modes
    modes = np.asarray(modes, int)
    model = relaxed_model(system, options)
    params = _tracking_params(system, ref, options)  # switching weight 0: p is fixed
    P = np.eye(na)[modes]
    lower = np.hstack([system.lower[modes], P])
    upper = np.hstack([system.upper[modes], P])
    z0 = np.concatenate([x0, P[0] if na > 1 else []]).astype(float)
    ocp = OCP(model, z0, params, np.concatenate([goal, tol]).astype(float), lower, upper)
    us0 = np.clip(np.asarray(us_init, float), system.lower[modes], system.upper[modes])
    res = solve_ddp(ocp, np.hstack([us0, P]), options.ddp)
    return res.xs[:, :n], res.ws[:, :m].copy(), res
