"""Closed-loop evaluation of a plan on a perturbed plant (issue 10, items 1 and 2).

A plan is a nominal trajectory ``xs (T+1, n)``, ``us (T, m)``, ``modes (T,)`` and, for CHDDP, the
time-varying gains ``K (T, m, n)`` of its last backward pass. The *policy* it defines is

    u_t = clip(us_t + K_t (x_t - xs_t), bounds of mode t)        (angle entries of x - xs wrapped)

with the modes as planned; *open loop* is the same with K = 0 (the nominal controls replayed).
:func:`simulate` runs N seeded rollouts of every plan it is given on a perturbed plant
(:class:`Disturbance`: initial-state and per-step state noise, control noise, model mismatch) and
reports, per policy, goal success at T, the exact collision check of the rolled-out poses
(:func:`chddp_opt.environment.check_trajectory`: the *true* footprint at every state and swept
between states) and the final goal error. Every policy sees the same draws (common random
numbers): rollout i of each policy has the same initial error and the same noise at each step, so
differences between policies are differences of the policies, not of luck.

The plant (:func:`make_plant`) is written in numpy, vectorised over the N rollouts:

* ``box_pushing``: SPEC 3.1's quasi-static pushing with one RK4 step per dt, with the *true*
  width and length (``size_scale``), the *true* limit-surface constant c (``c_scale`` times the
  uniform-pressure c of the true box; the shipped model derives c from the box size and cannot
  take it as a parameter, so the plant evaluates the same formulas with its own c -- with no
  mismatch it equals ``system.step`` to rounding, see tests), the *true* motion cone and a noisy
  pusher: speed ``v (1 + speed eps)`` (clipped at 0), angle ``phi + push_angle eps``. A push
  angle outside the true cone slips: the box moves as if pushed at the cone's edge with the same
  normal pusher velocity ``v cos(phi)`` (the motion-cone model of sliding contact).
* ``dubins_gears``: the car with its gear speed scaled by ``1 + speed eps`` and the curvature
  ``kappa + curvature eps`` clipped to the steering limit.
* any other system: its own dynamics (``system.next_states``); only the state noise applies.

The true system (footprint and bounds for the exact check) is ``make_system`` with the changed
parameters. State noise is added to the pose entries after each step.

:func:`barrier_gains` recomputes the gains about a CHDDP trajectory from stage 2's interior-point
model with a larger barrier weight, so that the local policy sees the walls (issue item 2).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .ddp import DDPOptions, final_gains
from .environment import check_trajectory, place_footprint
from .evaluation import goal_error
from .objective import ObjectiveWeights
from .problem import Problem
from .regions import RegionSet, segment_separating_regions
from .stage2 import Stage2Options, stage2_ocp
from .systems import HybridSystem, make_system
from .systems.box_pushing import limit_surface_c

__all__ = ["Disturbance", "Plan", "Plant", "PolicyStats", "SimulationReport", "make_plant",
           "draw_noise", "rollout", "simulate", "barrier_gains", "wilson_interval",
           "plan_from_json", "load_result_json", "find_problem_file", "check_plan_matches", "plot_report",
           "NOISE_CHANNELS", "DISTURBANCE_PRESETS"]

#: per-step standard-normal draws, in this order: pose x, pose y, pose angle, speed, push angle,
#: curvature (every rollout draws all six whatever the system, so the draws do not depend on it)
NOISE_CHANNELS = ("x", "y", "theta", "speed", "push_angle", "curvature")


# --------------------------------------------------------------------------------------------
# disturbances
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Disturbance:
    """How the plant differs from the model. Noise is Gaussian with these standard deviations.

    Attributes (units; which systems they apply to):
        init_pos: m, initial error of the pose's x and y (all systems).
        init_angle: rad, initial error of the pose angle (systems with an angle).
        step_pos: m per step, additive noise on x and y after every step (all systems).
        step_angle: rad per step, additive noise on the angle after every step.
        speed: relative, per step: the push speed v (box_pushing) or the gear speed (dubins_gears)
            is multiplied by ``1 + speed * eps`` (clipped at 0).
        push_angle: rad per step, additive noise on the push angle phi (box_pushing).
        curvature: 1/m per step, additive noise on the curvature (dubins_gears).
        c_scale: true limit-surface constant c over the uniform-pressure c of the true box
            (box_pushing; 1 = the model's pressure distribution; > 1 turns less per push).
        size_scale: true box width and length over the model's (box_pushing; it also changes
            the footprint of the exact check and, through it, c).
        motion_cone_deg: degrees, the true motion cone (box_pushing); None: the model's. Push
            angles outside it slip (see the module docstring).

    The defaults (:data:`DISTURBANCE_PRESETS` ``"default"``) are the ones the issue's numbers are
    measured under: a few centimetres of initial error, millimetres per step, 10 % speed noise
    and a 10 % larger c than the model assumes.
    """

    init_pos: float = 0.02
    init_angle: float = 0.03
    step_pos: float = 0.002
    step_angle: float = 0.004
    speed: float = 0.1
    push_angle: float = 0.0
    curvature: float = 0.05
    c_scale: float = 1.1
    size_scale: float = 1.0
    motion_cone_deg: float | None = None

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "motion_cone_deg" and v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"disturbance {f.name}: expected a finite number, got {v!r}")
            object.__setattr__(self, f.name, float(v))
        for name in ("init_pos", "init_angle", "step_pos", "step_angle", "speed", "push_angle", "curvature"):
            if getattr(self, name) < 0:
                raise ValueError(f"disturbance {name}: a standard deviation must be >= 0, got {getattr(self, name)}")
        for name in ("c_scale", "size_scale"):
            if not 0.1 <= getattr(self, name) <= 10:
                raise ValueError(f"disturbance {name}: must be in [0.1, 10], got {getattr(self, name)}")
        if self.motion_cone_deg is not None and not 0 < self.motion_cone_deg < 90:
            raise ValueError(f"disturbance motion_cone_deg: must be in (0, 90) degrees, got {self.motion_cone_deg}")

    @classmethod
    def zero(cls) -> "Disturbance":
        """No noise and no mismatch: the plant is the model."""
        return cls(init_pos=0.0, init_angle=0.0, step_pos=0.0, step_angle=0.0, speed=0.0, push_angle=0.0,
                   curvature=0.0, c_scale=1.0, size_scale=1.0, motion_cone_deg=None)

    @classmethod
    def parse(cls, items: Sequence[str], base: "Disturbance | None" = None) -> "Disturbance":
        """From ``NAME=VALUE`` strings (or a preset name, ``zero`` / ``default``, applied in order)
        over ``base`` (default: the defaults); ValueError with one line naming what is wrong."""
        d = base or cls()
        names = {f.name for f in dataclasses.fields(cls)}
        for item in items:
            if "=" not in item:
                if item not in DISTURBANCE_PRESETS:
                    raise ValueError(f"--disturbance: expected NAME=VALUE or a preset "
                                     f"({', '.join(DISTURBANCE_PRESETS)}), got {item!r}")
                d = DISTURBANCE_PRESETS[item]
                continue
            name, text = (s.strip() for s in item.split("=", 1))
            if name not in names:
                raise ValueError(f"--disturbance: unknown name {name!r} (known: {', '.join(sorted(names))})")
            if name == "motion_cone_deg" and text.lower() in ("none", "model", ""):
                value: float | None = None
            else:
                try:
                    value = float(text)
                except ValueError:
                    raise ValueError(f"--disturbance {name}: expected a number, got {text!r}") from None
            d = dataclasses.replace(d, **{name: value})
        return d

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    def applied(self, system: str) -> dict:
        """The fields that act on a plant of ``system`` (the others are ignored there)."""
        names = ["init_pos", "init_angle", "step_pos", "step_angle"] + {
            "box_pushing": ["speed", "push_angle", "c_scale", "size_scale", "motion_cone_deg"],
            "dubins_gears": ["speed", "curvature"]}.get(system, [])
        return {k: getattr(self, k) for k in names}


DISTURBANCE_PRESETS: dict[str, Disturbance] = {"default": Disturbance(), "zero": Disturbance.zero()}


def draw_noise(seed: int, rollouts: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Standard-normal draws of N = rollouts rollouts: initial (N, 3) (x, y, angle) and per step
    (N, horizon, 6) (:data:`NOISE_CHANNELS`).

    Rollout i draws from its own stream, ``SeedSequence(seed).spawn(N)[i]``, initial values first
    and then step by step, so its draws depend neither on N nor on the horizon (a longer horizon
    extends them): plans of different lengths (KDRRT's) share the draws of the common steps.
    """
    if rollouts < 1 or horizon < 0:
        raise ValueError(f"rollouts >= 1 and horizon >= 0 needed, got {rollouts}, {horizon}")
    init = np.empty((rollouts, 3))
    steps = np.empty((rollouts, horizon, len(NOISE_CHANNELS)))
    for i, child in enumerate(np.random.SeedSequence(int(seed)).spawn(rollouts)):
        g = np.random.Generator(np.random.PCG64(child))
        init[i] = g.standard_normal(3)
        steps[i] = g.standard_normal((horizon, len(NOISE_CHANNELS)))
    return init, steps


# --------------------------------------------------------------------------------------------
# the plant
# --------------------------------------------------------------------------------------------

def _rk4(f, X: np.ndarray, dt: float) -> np.ndarray:
    k1 = f(X)
    k2 = f(X + dt / 2 * k1)
    k3 = f(X + dt / 2 * k2)
    k4 = f(X + dt * k3)
    return X + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


@dataclass(frozen=True, eq=False)
class Plant:
    """The perturbed plant of one problem under one disturbance.

    system: the true system (``make_system`` with the mismatched parameters): its footprint is
    the one checked for collisions. kind: ``"box_pushing"``, ``"dubins_gears"`` or
    ``"generic"``; params: what the numpy dynamics use (true c, width, length, cone, gears...).
    """

    system: HybridSystem
    disturbance: Disturbance
    kind: str
    params: dict = field(default_factory=dict)

    def step(self, X: np.ndarray, U: np.ndarray, modes: np.ndarray, eps: np.ndarray) -> np.ndarray:
        """Next states (N, n) from states X (N, n), applied controls U (N, m) (already within the
        controller's bounds), modes (N,) int and this step's draws eps (N, 6) (the state noise
        is added here too)."""
        d, dt = self.disturbance, self.system.dt
        X = np.asarray(X, float)
        modes = np.asarray(modes, int)
        if self.kind == "box_pushing":
            Xn = self._box_step(X, U, modes, eps, dt)
        elif self.kind == "dubins_gears":
            g = np.asarray(self.params["gears"], float)[modes] * np.maximum(1.0 + d.speed * eps[:, 3], 0.0)
            kmax = self.params["max_curvature"]
            kappa = np.clip(U[:, 0] + d.curvature * eps[:, 5], -kmax, kmax)

            def f(Z):
                return np.column_stack([g * np.cos(Z[:, 2]), g * np.sin(Z[:, 2]), g * kappa])
            Xn = _rk4(f, X, dt)
        else:
            Xn = self.system.next_states(X, U)[np.arange(len(X)), modes]
        ix, iy, ith = self.system.pose
        Xn[:, ix] += d.step_pos * eps[:, 0]
        Xn[:, iy] += d.step_pos * eps[:, 1]
        if ith is not None:
            Xn[:, ith] += d.step_angle * eps[:, 2]
        return Xn

    def _box_step(self, X, U, modes, eps, dt) -> np.ndarray:
        d, p = self.disturbance, self.params
        c2 = p["c"] ** 2
        v = U[:, 0] * np.maximum(1.0 + d.speed * eps[:, 3], 0.0)
        phi = U[:, 1] + d.push_angle * eps[:, 4]
        cone = p["cone"]
        slip = np.abs(phi) > cone
        # sliding contact: the box moves as if pushed at the cone edge, same normal velocity
        v = np.where(slip, v * np.cos(phi) / math.cos(cone), v)
        phi = np.clip(phi, -cone, cone)
        ang = modes * (math.pi / 2)
        nx, ny = np.cos(ang), np.sin(ang)
        dd = np.where(modes % 2 == 0, p["width"] / 2, p["length"] / 2)
        rx, ry = -dd * nx, -dd * ny
        vpx = v * (nx * np.cos(phi) - ny * np.sin(phi))
        vpy = v * (ny * np.cos(phi) + nx * np.sin(phi))
        den = c2 + rx**2 + ry**2
        Vx = ((c2 + rx**2) * vpx + rx * ry * vpy) / den
        Vy = (rx * ry * vpx + (c2 + ry**2) * vpy) / den
        w = (rx * Vy - ry * Vx) / c2

        def f(Z):
            c, s = np.cos(Z[:, 2]), np.sin(Z[:, 2])
            return np.column_stack([c * Vx - s * Vy, s * Vx + c * Vy, w])
        return _rk4(f, X, dt)


def make_plant(problem: Problem, disturbance: Disturbance = Disturbance()) -> Plant:
    """The plant of ``problem`` under ``disturbance`` (see the module docstring)."""
    model = problem.make_system()
    if problem.system == "box_pushing":
        mp = model.params
        true = {**mp, "width": mp["width"] * disturbance.size_scale,
                "length": mp["length"] * disturbance.size_scale}
        if disturbance.motion_cone_deg is not None:
            true["motion_cone_deg"] = disturbance.motion_cone_deg
        system = make_system("box_pushing", true, problem.dt)
        c = disturbance.c_scale * limit_surface_c(true["width"], true["length"])
        return Plant(system, disturbance, "box_pushing",
                     dict(c=c, width=true["width"], length=true["length"],
                          cone=math.radians(true["motion_cone_deg"])))
    if problem.system == "dubins_gears":
        mp = model.params
        return Plant(model, disturbance, "dubins_gears",
                     dict(gears=list(mp["gears"]), max_curvature=float(mp["max_curvature"])))
    return Plant(model, disturbance, "generic")


# --------------------------------------------------------------------------------------------
# plans and rollouts
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Plan:
    """A nominal trajectory and, optionally, its gains: the policy to simulate.

    xs (T+1, n), us (T, m), modes (T,), K (T, m, n) or None (open loop). label: how tables
    name it; info: what is known about the plan (``cost``, ``min_clearance`` of a Result).
    """

    label: str
    xs: np.ndarray
    us: np.ndarray
    modes: np.ndarray
    K: np.ndarray | None = None
    info: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        xs = np.asarray(self.xs, float)
        us = np.asarray(self.us, float)
        modes = np.asarray(self.modes, int)
        T = len(us)
        if xs.ndim != 2 or len(xs) != T + 1 or us.ndim != 2 or modes.shape != (T,):
            raise ValueError(f"plan {self.label!r}: need xs (T+1, n), us (T, m), modes (T,); got "
                             f"{xs.shape}, {us.shape}, {modes.shape}")
        K = None if self.K is None else np.asarray(self.K, float)
        if K is not None and K.shape != (T, us.shape[1], xs.shape[1]):
            raise ValueError(f"plan {self.label!r}: K must be (T, m, n) = {(T, us.shape[1], xs.shape[1])}, got {K.shape}")
        object.__setattr__(self, "xs", xs)
        object.__setattr__(self, "us", us)
        object.__setattr__(self, "modes", modes)
        object.__setattr__(self, "K", K)

    @property
    def horizon(self) -> int:
        return len(self.us)

    def open_loop(self, label: str | None = None) -> "Plan":
        """The same nominal controls without feedback."""
        return dataclasses.replace(self, label=label or f"{self.label} open loop", K=None)

    @classmethod
    def from_result(cls, result: Any, label: str | None = None, K: np.ndarray | None = None) -> "Plan":
        """From a :class:`chddp_opt.result.Result` (its K unless ``K`` is given)."""
        info = {k: float(getattr(result, k)) for k in ("cost", "min_clearance") if hasattr(result, k)}
        return cls(label or result.method, result.xs, result.us, result.modes,
                   result.K if K is None else K, info)


def plan_from_json(doc: Mapping, system: HybridSystem, label: str | None = None) -> Plan:
    """A plan from a result.json document (``trajectory`` and, when present, ``policy.K``),
    checked against ``system``; ValueError with one line naming the field on bad content."""
    if not isinstance(doc, Mapping):
        raise ValueError("expected a JSON object (a result.json)")
    traj = doc.get("trajectory")
    if not isinstance(traj, Mapping) or not all(k in traj for k in ("x", "u", "mode")):
        raise ValueError("trajectory: missing (need trajectory.x, trajectory.u, trajectory.mode)")

    def array(value, name, dtype=float):
        try:
            a = np.array(value, dtype=dtype)
        except (TypeError, ValueError, OverflowError):
            raise ValueError(f"{name}: not a rectangular array of numbers") from None
        if a.dtype == object or (a.size and not np.all(np.isfinite(a.astype(float)))):
            raise ValueError(f"{name}: not a rectangular array of finite numbers")
        return a

    xs = array(traj["x"], "trajectory.x")
    us = array(traj["u"], "trajectory.u")
    modes = array(traj["mode"], "trajectory.mode")
    T, n, m = len(modes), system.n, system.m
    if T == 0:
        raise ValueError("trajectory: empty (the solve found no trajectory to simulate)")
    if xs.shape != (T + 1, n):
        raise ValueError(f"trajectory.x: expected {T + 1} states of {n} numbers ({system.name}), got shape {xs.shape}")
    if us.shape != (T, m):
        raise ValueError(f"trajectory.u: expected {T} controls of {m} numbers ({system.name}), got shape {us.shape}")
    if modes.ndim != 1 or np.any(modes != np.round(modes)) or np.any((modes < 0) | (modes >= system.n_modes)):
        raise ValueError(f"trajectory.mode: expected {T} integers in [0, {system.n_modes - 1}]")
    K = None
    policy = doc.get("policy")
    if policy is not None:
        if not isinstance(policy, Mapping) or "K" not in policy:
            raise ValueError("policy: expected an object with K")
        K = array(policy["K"], "policy.K")
        if K.shape != (T, m, n):
            raise ValueError(f"policy.K: expected shape {(T, m, n)}, got {K.shape}")
    info = {k: float(doc[k]) for k in ("cost", "min_clearance") if isinstance(doc.get(k), (int, float))}
    return Plan(label or str(doc.get("method", "plan")), xs, us, modes.astype(int), K, info)


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def rollout(plant: Plant, plan: Plan, model: HybridSystem, x0: np.ndarray, init: np.ndarray,
            steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Run the plan's policy from x0 (n,) on the plant for N rollouts at once.

    model: the controller's system (its per-mode bounds clip the policy's controls; its angle
    entries are wrapped in x - xs). init (N, 3), steps (N, >= T, 6): standard-normal draws
    (:func:`draw_noise`). Returns states (N, T+1, n) and the controls the policy applied (N, T, m).
    """
    d = plant.disturbance
    N, T = len(init), plan.horizon
    if steps.shape[1] < T:
        raise ValueError(f"noise for {steps.shape[1]} steps, plan has {T}")
    X = np.empty((N, T + 1, model.n))
    U = np.empty((N, T, model.m))
    x = np.repeat(np.asarray(x0, float)[None, :], N, axis=0)
    ix, iy, ith = model.pose
    x[:, ix] += d.init_pos * init[:, 0]
    x[:, iy] += d.init_pos * init[:, 1]
    if ith is not None:
        x[:, ith] += d.init_angle * init[:, 2]
    X[:, 0] = x
    angles = list(model.angle_indices)
    lo, hi = model.lower[plan.modes], model.upper[plan.modes]
    for t in range(T):
        u = np.repeat(plan.us[t][None, :], N, axis=0)
        if plan.K is not None:
            dx = x - plan.xs[t]
            dx[:, angles] = _wrap(dx[:, angles])
            u = u + dx @ plan.K[t].T
        u = np.clip(u, lo[t], hi[t])
        U[:, t] = u
        x = plant.step(x, u, np.full(N, plan.modes[t]), steps[:, t])
        X[:, t + 1] = x
    return X, U


# --------------------------------------------------------------------------------------------
# statistics and the report
# --------------------------------------------------------------------------------------------

def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval (95 % by default) of a binomial rate k / n."""
    if n <= 0:
        return (math.nan, math.nan)
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


@dataclass(frozen=True)
class PolicyStats:
    """Per-rollout outcomes of one policy (N rollouts).

    reached (N,): every goal-error entry within tolerance at T; collision (N,): the exact check
    failed (true footprint, poses and sweep); success = reached and not collision;
    goal_error (N, n) at T (angles wrapped); position_error (N,) metres at T; first_collision
    (N,) step index of the first collision or -1; xs (N, T+1, n) the rolled-out states.
    """

    label: str
    reached: np.ndarray
    collision: np.ndarray
    goal_error: np.ndarray
    position_error: np.ndarray
    first_collision: np.ndarray
    xs: np.ndarray = field(repr=False)
    closed_loop: bool = True

    @property
    def n(self) -> int:
        return len(self.reached)

    @property
    def success(self) -> np.ndarray:
        return self.reached & ~self.collision

    def rate(self, name: str) -> dict:
        """{rate, k, n, se, wilson: [lo, hi]} of ``success``, ``reached`` or ``collision``."""
        flags = getattr(self, name)
        k, n = int(np.count_nonzero(flags)), self.n
        p = k / n
        return dict(rate=p, k=k, n=n, se=math.sqrt(p * (1 - p) / n), wilson=list(wilson_interval(k, n)))

    def to_json(self) -> dict:
        return dict(policy=self.label, feedback=self.closed_loop,
                    **{name: self.rate(name) for name in ("success", "reached", "collision")},
                    median_position_error=float(np.median(self.position_error)),
                    median_goal_error=np.median(self.goal_error, axis=0).tolist())


@dataclass(frozen=True)
class SimulationReport:
    """Everything :func:`simulate` measured: one :class:`PolicyStats` per plan, in order."""

    problem: str
    disturbance: Disturbance
    rollouts: int
    seed: int
    policies: tuple[PolicyStats, ...]
    plans: tuple[Plan, ...] = field(repr=False, default=())
    system: str = ""

    def __getitem__(self, label: str) -> PolicyStats:
        for p in self.policies:
            if p.label == label:
                return p
        raise KeyError(label)

    def paired(self, a: str, b: str, what: str = "success") -> dict:
        """Paired comparison of policies a and b on the same draws: diff = rate(b) - rate(a),
        its standard error from the discordant rollouts (b_only: b has ``what`` and a not;
        a_only: the reverse), for ``success``, ``reached`` or ``collision``."""
        fa, fb = getattr(self[a], what), getattr(self[b], what)
        n = len(fa)
        b_only, a_only = int(np.count_nonzero(fb & ~fa)), int(np.count_nonzero(fa & ~fb))
        diff = (b_only - a_only) / n
        se = math.sqrt(max(b_only + a_only - n * diff * diff, 0.0)) / n
        return dict(diff=diff, se=se, b_only=b_only, a_only=a_only, n=n)

    def to_json(self) -> dict:
        policies = [dict(p.to_json(), plan=plan.info) for p, plan in zip(self.policies, self.plans)]
        return dict(problem=self.problem, rollouts=self.rollouts, seed=self.seed,
                    disturbance=self.disturbance.to_json(), applied=list(self.disturbance.applied(self.system)),
                    policies=policies)

    def table(self) -> str:
        """A plain-text table: per policy success, goal and collision rates (95 % Wilson
        intervals) and the median final position error."""
        head = (f"{'policy':<28} {'success':>20} {'goal reached':>20} {'collision':>20} {'pos err med':>12}"
                "  plan")
        applied = self.disturbance.applied(self.system)
        lines = [f"{self.problem}: {self.rollouts} rollouts, seed {self.seed}; disturbance "
                 + ", ".join(f"{k}={v:g}" if v is not None else f"{k}=model" for k, v in applied.items()),
                 head]

        def cell(r: dict) -> str:
            lo, hi = r["wilson"]
            return f"{r['rate']:.2f} [{lo:.2f}, {hi:.2f}]"
        for i, p in enumerate(self.policies):
            info = self.plans[i].info if i < len(self.plans) else {}
            plan = "  ".join(f"{k.replace('min_clearance', 'clearance')} {v:.4g}" for k, v in info.items())
            lines.append(f"{p.label:<28} {cell(p.rate('success')):>20} {cell(p.rate('reached')):>20} "
                         f"{cell(p.rate('collision')):>20} {np.median(p.position_error):>10.3f} m  {plan}".rstrip())
        return "\n".join(lines)


def simulate(problem: Problem, plans: Sequence[Plan], disturbance: Disturbance = Disturbance(),
             rollouts: int = 100, seed: int = 0) -> SimulationReport:
    """N = rollouts seeded rollouts of every plan on the plant of ``problem`` under
    ``disturbance``, all on the same draws (:func:`draw_noise`; a plan shorter than another uses
    the first steps' draws). Deterministic in (problem, plans, disturbance, rollouts, seed).
    """
    if not plans:
        raise ValueError("no plan to simulate")
    if not 1 <= int(rollouts):
        raise ValueError(f"rollouts: must be >= 1, got {rollouts}")
    model = problem.make_system()
    plant = make_plant(problem, disturbance)
    env = problem.environment()
    tol = np.asarray(problem.goal_tolerance, float)
    init, steps = draw_noise(seed, int(rollouts), max(p.horizon for p in plans))
    ix, iy, _ = model.pose
    out = []
    for plan in plans:
        if plan.xs.shape[1] != model.n or plan.us.shape[1] != model.m:
            raise ValueError(f"plan {plan.label!r}: state/control sizes do not match {model.name}")
        X, _ = rollout(plant, plan, model, problem.start, init, steps)
        err = np.array([goal_error(model, x[-1], problem.goal) for x in X])
        reached = np.all(err <= tol + 1e-9, axis=1)
        collision = np.zeros(len(X), bool)
        first = np.full(len(X), -1)
        for i, x in enumerate(X):
            rep = check_trajectory(env, plant.system.footprint, plant.system.config(x))
            collision[i] = not rep.collision_free
            first[i] = -1 if rep.first_collision is None else rep.first_collision
        pos = np.hypot(X[:, -1, ix] - problem.goal[ix], X[:, -1, iy] - problem.goal[iy])
        out.append(PolicyStats(plan.label, reached, collision, err, pos, first, X, plan.K is not None))
    return SimulationReport(problem.name, disturbance, int(rollouts), int(seed), tuple(out), tuple(plans),
                            problem.system)


# --------------------------------------------------------------------------------------------
# collision-aware gains (issue item 2)
# --------------------------------------------------------------------------------------------

def _returned_candidate(result: Any):
    """The candidate whose trajectory ``result`` returns, or None."""
    for c in getattr(result, "candidates", ()):
        if c.us is result.us or (np.shape(c.us) == np.shape(result.us) and np.array_equal(c.us, result.us)
                                 and np.array_equal(c.modes, result.modes)):
            return c
    return None


def _regions_around(problem: Problem, system: HybridSystem, xs: np.ndarray,
                    pieces_per_segment: int) -> RegionSet:
    """Per-segment free regions grown around xs (stage 2's ``"around"`` regions), for a result
    that does not carry the ones its stage 2 used (read from result.json)."""
    verts = place_footprint(system.footprint, system.config(xs))
    regions, _ = segment_separating_regions(problem.environment(), verts, pieces_per_segment)
    return regions


def barrier_gains(problem: Problem, result: Any, mu: float, *, regions: RegionSet | None = None,
                  weights: ObjectiveWeights = ObjectiveWeights(),
                  stage2: Stage2Options = Stage2Options(), ddp: DDPOptions = DDPOptions()
                  ) -> np.ndarray:
    """Feedback gains K (T, m, n) about the result's trajectory from stage 2's interior-point
    model with barrier weight ``mu`` (> 0): the backward pass sees the log barrier
    ``mu * -sum log(b - A v)`` on each segment's convex free region, so the local policy is
    stiffer towards the walls the larger mu is (stage 2 itself returns the gains at its last,
    smallest mu, 1e-6 by default, which barely see them).

    result: a :class:`chddp_opt.result.Result` of the pipeline, or anything with xs (T+1, n),
    us (T, m), modes (T,); regions: one region per segment (region t for segment t); default:
    the returned candidate's ``stage2.segment_regions`` (what the barrier saw), else regions
    grown around the trajectory (:func:`chddp_opt.regions.segment_separating_regions`).
    The knot model is :func:`chddp_opt.stage2.stage2_model` with the parameters stage 2 gives it
    (one-hot mode, regions of the segments before and after each knot, penalty weight 0, mu);
    gains are zero on controls at a bound. ValueError when the trajectory is not strictly inside
    its regions (the barrier is undefined) or the backward pass fails.
    """
    if not (mu > 0 and math.isfinite(mu)):
        raise ValueError(f"mu: must be positive and finite, got {mu}")
    system = problem.make_system()
    xs, us = np.asarray(result.xs, float), np.asarray(result.us, float)
    modes = np.asarray(result.modes, int)
    T = len(modes)
    if regions is None:
        cand = _returned_candidate(result)
        seg_regions = None if cand is None or cand.stage2 is None else cand.stage2.segment_regions
        if seg_regions is not None and cand.origin == "stage 2" and len(seg_regions) == T:
            regions = seg_regions
        else:
            regions = _regions_around(problem, system, xs, stage2.pieces_per_segment)
    if len(regions) != T:
        raise ValueError(f"regions: need one per segment ({T}), got {len(regions)}")
    ocp = stage2_ocp(system, weights, problem.start, np.asarray(problem.goal, float),
                     np.asarray(problem.goal_tolerance, float), modes, regions, np.arange(T), 0.0, float(mu),
                     stage2.face_buckets, slack=False)
    data = ocp.create_data()
    cost = ocp.cost_terms(xs, us).get("barrier", 0.0)
    if not np.isfinite(cost):
        raise ValueError("the trajectory is not strictly inside its regions (barrier undefined)")
    a = np.zeros(system.m)
    model = ocp.model
    if model.simplex is not None:
        a[model.simplex[0]:model.simplex[1]] = 1.0
    gains = final_gains(data, xs, us, a, ddp.mu_min, ddp)
    if gains is None:
        raise ValueError(f"the backward pass failed at mu = {mu}")
    return gains[1]


# --------------------------------------------------------------------------------------------
# finding the problem of a result.json
# --------------------------------------------------------------------------------------------

def find_problem_file(result_path: str | os.PathLike, name: str) -> Path:
    """The problem file of a result.json named ``name``: ``NAME.yaml`` (or .yml) beside the
    result, in ./problems, or in the shipped problems folder. ValueError unless exactly one
    distinct file (by content) is found."""
    result_path = Path(result_path)
    if not name or any(ch in name for ch in "/\\") or name in (".", ".."):
        raise ValueError(f"result.json names problem {name!r}, which is not a file name")
    folders = [result_path.parent, result_path.parent.parent, Path.cwd() / "problems",
               Path(__file__).resolve().parents[1] / "problems"]
    found: dict[bytes, Path] = {}
    for folder in folders:
        for ext in (".yaml", ".yml"):
            p = folder / f"{name}{ext}"
            try:
                if p.is_file():
                    found.setdefault(p.read_bytes(), p)
            except OSError:
                continue
    if len(found) == 1:
        return next(iter(found.values()))
    if not found:
        raise ValueError(f"cannot find the problem {name!r} of this result (looked for {name}.yaml beside "
                         "it and in problems/); give --problem")
    raise ValueError(f"problem {name!r} is ambiguous ({', '.join(str(p) for p in found.values())}); give --problem")


def load_result_json(path: str | os.PathLike) -> dict:
    """A result.json document; ValueError with one line on an unreadable or non-JSON file."""
    path = Path(path)
    try:
        if not path.is_file():
            raise ValueError(f"{path}: not a regular file")
        if path.stat().st_size > 256 * 2**20:
            raise ValueError(f"{path}: larger than 256 MiB, not a result.json")
        text = path.read_text()
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror or e})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file") from None

    def bad_constant(c):
        raise ValueError(f"{path}: non-JSON constant {c}")
    try:
        doc = json.loads(text, parse_constant=bad_constant)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    except RecursionError:
        raise ValueError(f"{path}: nested too deeply to be a result.json") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a JSON object (a result.json)")
    return doc


def check_plan_matches(problem: Problem, plan: Plan, tol: float = 1e-6) -> None:
    """ValueError unless the plan starts at the problem's start (a result of another problem)."""
    err = np.abs(plan.xs[0] - problem.start)
    if np.any(err > tol):
        raise ValueError(f"the result's trajectory does not start at problem {problem.name!r}'s start "
                         f"({np.round(plan.xs[0], 4).tolist()} vs {np.round(problem.start, 4).tolist()}); "
                         "is it the right --problem?")



def plot_report(report: SimulationReport, problem: Problem, path: str | os.PathLike) -> str:
    """Draw the rollout spread of every policy of ``report`` (one panel each) to a PNG at path
    (:func:`chddp_opt.plotting.plot_rollouts`). Returns the path."""
    from .plotting import plot_rollouts  # matplotlib only when a figure is asked for

    panels = []
    for stats, plan in zip(report.policies, report.plans):
        s = stats.rate("success")
        c = stats.rate("collision")
        panels.append(dict(title=f"{stats.label}: success {s['rate']:.0%}, collision {c['rate']:.0%}",
                           nominal=plan.xs, rollouts=stats.xs, success=stats.success,
                           collision=stats.collision))
    return plot_rollouts(path, problem.workspace, list(problem.obstacles), panels, problem.make_system(),
                         start=problem.start, goal=problem.goal,
                         title=f"{problem.name}: {report.rollouts} rollouts, seed {report.seed}")


# --------------------------------------------------------------------------------------------
# the study behind the issue's numbers
# --------------------------------------------------------------------------------------------

def closed_loop_study(paths: Sequence[str | os.PathLike], disturbance: Disturbance = Disturbance(),
                      rollouts: int = 100, seed: int = 0, mus: Sequence[float] = (1e-4, 1e-3, 1e-2),
                      floors: Sequence[float] = (1e-3, 1e-2), kdrrt: bool = True,
                      kdrrt_time_limit: float = 120.0) -> list[SimulationReport]:
    """Per problem file: solve it (pipeline defaults, ``seed``), then simulate on the same draws
    the policies ``closed loop`` (the returned gains), ``closed loop, barrier MU`` for each mu in
    ``mus`` (:func:`barrier_gains`), ``open loop``, ``kdrrt open loop`` (when ``kdrrt`` and
    KDRRT finds a plan) and, for each mu in ``floors``, ``floor MU closed loop`` / ``floor MU
    open loop``: the pipeline rerun with stage 2's barrier stopping at that weight
    (``Stage2Options(barrier_min=MU)``), so the plan itself keeps away from the walls and its
    gains come from that barrier. Returns one report per problem (plans, with their cost and
    clearance in ``Plan.info``, in ``report.plans``)."""
    from .compiled import iris_cache
    from .pipeline import SolveOptions, solve
    from .problem import load_problem

    cache = iris_cache()  # the regions of every solve below are the same
    reports = []
    for path in paths:
        problem = load_problem(path)
        result = solve(problem, SolveOptions(seed=seed, cache_dir=cache))
        if not len(result.us):
            continue
        base = Plan.from_result(result, "closed loop")
        plans = [base] if base.K is not None else []
        for mu in mus:
            try:
                plans.append(dataclasses.replace(base, label=f"closed loop, barrier {mu:g}",
                                                 K=barrier_gains(problem, result, mu)))
            except ValueError:
                pass  # reported by its absence
        plans.append(base.open_loop("open loop"))
        if kdrrt:
            from .baselines.kdrrt import solve as kd_solve
            kd = kd_solve(problem, SolveOptions(seed=seed), time_limit=kdrrt_time_limit)
            if len(kd.us):
                plans.append(Plan.from_result(kd, "kdrrt open loop", K=None).open_loop("kdrrt open loop"))
        for floor in floors:
            opts = SolveOptions(seed=seed, cache_dir=cache, stage2=dataclasses.replace(
                Stage2Options(), barrier_min=floor, barrier_init=max(floor, Stage2Options().barrier_init)))
            r2 = solve(problem, opts)
            if len(r2.us):
                p2 = Plan.from_result(r2, f"floor {floor:g} closed loop")
                if p2.K is not None:
                    plans.append(p2)
                plans.append(p2.open_loop(f"floor {floor:g} open loop"))
        reports.append(simulate(problem, plans, disturbance, rollouts, seed))
    return reports


def _main(argv: Sequence[str] | None = None) -> int:
    """``python -m chddp_opt.simulate [--rollouts N] [--seed S] [--no-kdrrt] [--json OUT]
    [--disturbance NAME=VALUE ...] [--mus MU ...] [--floors MU ...] PROBLEM.yaml ...``: :func:`closed_loop_study`, one table per
    problem (the numbers in the README)."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m chddp_opt.simulate", description=_main.__doc__)
    ap.add_argument("problems", nargs="+")
    ap.add_argument("--rollouts", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-kdrrt", action="store_true")
    ap.add_argument("--json", default=None, metavar="OUT.json")
    ap.add_argument("--disturbance", action="extend", nargs="+", default=[])
    ap.add_argument("--mus", type=float, nargs="*", default=[1e-4, 1e-3, 1e-2],
                    help="barrier weights of the collision-aware gains about the returned plan")
    ap.add_argument("--floors", type=float, nargs="*", default=[1e-3, 1e-2],
                    help="stage-2 barrier floors (the plan re-solved)")
    args = ap.parse_args(argv)
    reports = closed_loop_study(args.problems, Disturbance.parse(args.disturbance), args.rollouts, args.seed,
                                mus=args.mus, floors=args.floors, kdrrt=not args.no_kdrrt)
    for rep in reports:
        print(rep.table())
        labels = [p.label for p in rep.policies]
        if "closed loop" in labels:
            for other in labels[1:]:
                d = rep.paired("closed loop", other)
                print(f"  {other} - closed loop: success {d['diff']:+.2f} +- {d['se']:.2f} "
                      f"({d['b_only']} rollouts only {other}, {d['a_only']} only closed loop)")
        print()
    if args.json:
        from .files import write_json_atomic

        write_json_atomic(args.json, [r.to_json() for r in reports])
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
