"""A hybrid system declared with CasADi expressions: one state, one control, several modes."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import casadi as ca
import numpy as np

from ..threads import SYMBOLIC_LOCK as _LOCK, lazy


def rk4(f: ca.Function, x: ca.SX, u: ca.SX, dt: float) -> ca.SX:
    """One classical Runge-Kutta step of ``xdot = f(x, u)`` with zero-order-hold ``u``."""
    k1 = f(x, u)
    k2 = f(x + dt / 2 * k1, u)
    k3 = f(x + dt / 2 * k2, u)
    k4 = f(x + dt * k3, u)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def euler(f: ca.Function, x: ca.SX, u: ca.SX, dt: float) -> ca.SX:
    return x + dt * f(x, u)


INTEGRATORS = {"rk4": rk4, "euler": euler}


class HybridSystem:
    """N_a modes ``x' = f_a(x, u)`` over one state ``x`` (n) and control ``u`` (m).

    Args:
        name: registry name.
        state, control: CasADi ``SX`` column symbols, (n, 1) and (m, 1).
        modes: one expression per mode in ``state`` and ``control``: the time derivative when
            ``continuous`` (discretised with ``integrator`` over ``dt``), else the next state.
        lower, upper: control bounds, (m,) shared by all modes or (N_a, m) per mode.
        dt: step length in seconds.
        footprint: (k, 2) convex polygon in the body frame, or None for a point.
        pose: indices of (x, y, theta) in the state; theta may be None (no orientation).
        angle_indices: state entries that are angles (errors are wrapped); default: the pose angle.
        mode_labels, state_labels, control_labels: names for plots and results.
        contact: optional ``(x (n,), mode) -> (2,)`` world point where the actuator touches
            (drawn in animations).
        mode_switch_cost: default cost of a mode switch in the objective's units: one number for
            every switch, or an (N_a, N_a) matrix whose entry [a, b] is the cost of switching from
            mode a to mode b (a problem may override it with one number, ``mode_switch_cost``);
            switching is reported as its own cost term.
        symbols, values: run-time parameters: an SX column of symbols that the mode expressions
            may use besides ``state`` and ``control`` (a box's size, a car's speeds), and their
            values. Write a parameter this way rather than as a number and the compiled models
            take it at run time: systems that differ only in these values, in dt (when
            ``continuous``), in the control bounds (which entries are bounded aside) or in the
            footprint's vertices share one compiled model (:attr:`structure_key`, :attr:`theta`).

    The system is immutable and compares by value (:attr:`key`: a hash of its discrete dynamics,
    bounds, footprint and labels). Its numeric and symbolic pieces (:meth:`discrete`,
    :meth:`relaxed`, :meth:`footprint_expr`) hold its values; the ``symbolic_*`` ones hold the
    run-time parameters :attr:`theta` instead, for the model builders of
    :mod:`chddp_opt.models`, whose compiled models serve every system of one structure.
    """

    def __init__(self, name: str, state: ca.SX, control: ca.SX, modes: Sequence[ca.SX],
                 lower: Sequence[float] | np.ndarray, upper: Sequence[float] | np.ndarray, *,
                 dt: float = 0.1, continuous: bool = True, integrator: str = "rk4",
                 footprint: np.ndarray | None = None, pose: tuple[int, int, int | None] = (0, 1, 2),
                 angle_indices: Sequence[int] | None = None,
                 mode_labels: Sequence[str] | None = None, state_labels: Sequence[str] | None = None,
                 control_labels: Sequence[str] | None = None, contact=None,
                 params: dict | None = None, mode_switch_cost: float | Sequence = 0.0,
                 symbols: ca.SX | None = None, values: Sequence[float] = ()):
        if not isinstance(state, ca.SX) or not isinstance(control, ca.SX):
            raise TypeError("state and control must be casadi.SX symbols")
        if not modes:
            raise ValueError("a hybrid system needs at least one mode")
        if dt <= 0:
            raise ValueError(f"dt: must be positive, got {dt}")
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator: unknown {integrator!r}, choose from {sorted(INTEGRATORS)}")
        self.name = name
        self.n, self.m = state.numel(), control.numel()
        self.n_modes = len(modes)
        self.dt = float(dt)
        self.params = dict(params or {})
        lo = np.broadcast_to(np.asarray(lower, float), (self.n_modes, self.m)).copy()
        hi = np.broadcast_to(np.asarray(upper, float), (self.n_modes, self.m)).copy()
        if np.any(lo > hi):
            raise ValueError("control bounds: lower exceeds upper")
        lo.flags.writeable = hi.flags.writeable = False
        self.lower, self.upper = lo, hi
        self.footprint = None if footprint is None else np.asarray(footprint, float).reshape(-1, 2)
        finite = self.footprint is None or bool(np.all(np.isfinite(self.footprint)))
        if self.footprint is not None and not (len(self.footprint) >= 3 and finite):
            what = f"{len(self.footprint)} vertices" + ("" if finite else ", not all finite")
            raise ValueError(f"footprint: need at least 3 finite vertices (a convex polygon), got {what}; "
                             f"None for a point")
        self.pose = pose
        if angle_indices is None:
            angle_indices = () if pose[2] is None else (pose[2],)
        self.angle_indices = tuple(int(i) for i in angle_indices)
        self.mode_labels = tuple(mode_labels or (f"mode {a}" for a in range(self.n_modes)))
        self.state_labels = tuple(state_labels or (f"x{i}" for i in range(self.n)))
        self.control_labels = tuple(control_labels or (f"u{i}" for i in range(self.m)))
        self._contact = contact
        C = np.broadcast_to(np.asarray(mode_switch_cost, float), (self.n_modes, self.n_modes)).copy()
        if not (np.all(np.isfinite(C)) and np.all(C >= 0)):
            raise ValueError("mode_switch_cost: must be finite and >= 0")
        np.fill_diagonal(C, 0.0)
        C.flags.writeable = False
        self.switch_costs = C  # (N_a, N_a): cost of switching from mode a to mode b

        if symbols is not None and not isinstance(symbols, ca.SX):
            raise TypeError(f"symbols: must be casadi.SX symbols, got {type(symbols).__name__}")
        if symbols is not None and symbols.size2() != 1:
            raise ValueError(f"symbols: must be a column of symbols, got {symbols.size1()}x{symbols.size2()}")
        sym = ca.SX(0, 1) if symbols is None else symbols
        try:
            vals = np.asarray(values, float).ravel()
        except (TypeError, ValueError):
            raise ValueError(f"values: must be numbers, got {values!r}"[:160]) from None
        if not sym.is_valid_input() or sym.numel() != vals.size or not np.all(np.isfinite(vals)):
            raise ValueError(f"symbols, values: need SX symbols and one finite value each, got "
                             f"{sym.numel()} symbols and {vals.size} values")
        inputs = ca.vertcat(state, control, sym)  # each symbol once, none a state or control entry
        if not inputs.is_valid_input() or len(ca.symvar(inputs)) != inputs.numel():
            raise ValueError("symbols: must be new symbols, each once (not entries of the state or the "
                             "control)")
        # the control cost's centre and scale per entry (the objective's, see chddp_opt.objective):
        # the box all modes share; c = clip(0, lo, hi), s = max(hi - c, c - lo), both continuous
        # in the bounds; c = 0, s = 1 on an entry with an infinite (or empty) box
        lo, hi = np.max(self.lower, axis=0), np.min(self.upper, axis=0)
        self.bounded = np.isfinite(lo) & np.isfinite(hi) & (hi > lo)
        self.bounded.flags.writeable = False
        fin = self.bounded
        centre = np.where(fin, np.clip(0.0, np.where(fin, lo, 0.0), np.where(fin, hi, 0.0)), 0.0)
        scale = np.where(fin, np.maximum(hi - centre, centre - lo), 1.0)
        centre.flags.writeable = scale.flags.writeable = False
        self.control_scale = (centre, scale)
        # the run-time parameters theta of the compiled models: the system's symbols, dt (when
        # this class integrates), the control cost's centre and scale and the footprint's vertices
        dt_sym = ca.SX.sym("dt") if continuous else ca.SX(0, 1)
        c_s, s_s = ca.SX.sym("u_centre", self.m), ca.SX.sym("u_scale", self.m)
        k = 0 if self.footprint is None else len(self.footprint)
        fp_s = ca.SX.sym("footprint", 2 * k)  # row-major (k, 2)
        self._theta = ca.vertcat(sym, dt_sym, c_s, s_s, fp_s)
        theta_values = np.concatenate([vals, [self.dt] if continuous else [], centre, scale,
                                       np.zeros(0) if k == 0 else self.footprint.ravel()])
        theta_values.flags.writeable = False
        self.theta_values = theta_values
        self._scale_s, self._footprint_s = (c_s, s_s), fp_s

        x, u = ca.SX.sym("x", self.n), ca.SX.sym("u", self.m)
        steps = []
        for a, expr in enumerate(modes):
            try:
                fa = ca.Function(f"f{a}", [state, control, sym], [ca.vec(expr)])
            except RuntimeError as e:
                raise ValueError(f"mode {a}: its dynamics use symbols other than the state, the control and "
                                 f"the run-time parameters (symbols)") from e
            if fa.numel_out(0) != self.n:
                raise ValueError(f"mode {a}: dynamics have {fa.numel_out(0)} entries, state has {self.n}")
            f2 = lambda xx, uu, fa=fa: fa(xx, uu, sym)  # noqa: E731 - the integrators take f(x, u)
            steps.append(INTEGRATORS[integrator](f2, x, u, dt_sym) if continuous else f2(x, u))
        self._x, self._u = x, u
        self._steps = steps  # discrete maps F_a(x, u), SX in (x, u, theta)
        # the same with the values in (CasADi folds the constants)
        self._num_steps = list(ca.substitute(steps, [self._theta], [ca.SX(ca.DM(theta_values))]))

    # -- symbolic pieces ---------------------------------------------------------------------
    def discrete(self, x: ca.SX, u: ca.SX, mode: int) -> ca.SX:
        """Next state of mode ``mode`` (symbolic in x and u, with this system's values)."""
        return ca.substitute(self._num_steps[mode], ca.vertcat(self._x, self._u), ca.vertcat(x, u))

    def relaxed(self, x: ca.SX, u: ca.SX, p: ca.SX) -> ca.SX:
        """Relaxed dynamics ``sum_a p_a F_a(x, u)`` (linear in p)."""
        return sum(p[a] * self.discrete(x, u, a) for a in range(self.n_modes))

    @property
    def theta(self) -> ca.SX:
        """The run-time parameters (SX column) of the ``symbolic_*`` pieces; their values are
        :attr:`theta_values` (the system's symbols, dt, the shared control box, the footprint)."""
        return self._theta

    def symbolic_discrete(self, x: ca.SX, u: ca.SX, mode: int) -> ca.SX:
        """:meth:`discrete` in the run-time parameters :attr:`theta` instead of their values."""
        return ca.substitute(self._steps[mode], ca.vertcat(self._x, self._u), ca.vertcat(x, u))

    def symbolic_relaxed(self, x: ca.SX, u: ca.SX, p: ca.SX) -> ca.SX:
        """:meth:`relaxed` in :attr:`theta`."""
        return sum(p[a] * self.symbolic_discrete(x, u, a) for a in range(self.n_modes))

    def symbolic_control_scale(self) -> tuple[ca.SX, ca.SX]:
        """:attr:`control_scale` (the control cost's centre and scale, (m,) each) as entries of
        :attr:`theta`."""
        return self._scale_s

    def symbolic_footprint(self) -> list[tuple[ca.SX, ca.SX]] | None:
        """The footprint's body-frame vertices as entries of :attr:`theta` (None for a point)."""
        if self.footprint is None:
            return None
        fp = self._footprint_s
        return [(fp[2 * i], fp[2 * i + 1]) for i in range(len(self.footprint))]

    @lazy(lock=_LOCK)
    def _step_fn(self) -> ca.Function:
        p = ca.SX.sym("p", self.n_modes)
        return ca.Function("step", [self._x, self._u, p], [self.relaxed(self._x, self._u, p)])

    @lazy(lock=_LOCK)
    def _all_steps_fn(self) -> ca.Function:
        return ca.Function("all_steps", [self._x, self._u], [ca.vertcat(*self._num_steps)])

    # -- numeric helpers --------------------------------------------------------------------
    def step(self, x: np.ndarray, u: np.ndarray, mode: int) -> np.ndarray:
        """Next state (n,) of mode ``mode`` from x (n,) and u (m,)."""
        p = np.zeros(self.n_modes)
        p[mode] = 1.0
        return np.asarray(self._step_fn(x, u, p)).ravel()

    def next_states(self, xs: np.ndarray, us: np.ndarray) -> np.ndarray:
        """Next state under every mode: (T, N_a, n) from xs (T, n) and us (T, m)."""
        T = len(us)
        out = np.asarray(self._mapped("all", T)(np.asarray(xs, float).T, np.asarray(us, float).T))
        return out.T.reshape(T, self.n_modes, self.n)

    def rollout(self, x0: np.ndarray, us: np.ndarray, modes: np.ndarray) -> np.ndarray:
        """States (T+1, n) from x0 (n,), controls (T, m) and modes (T,)."""
        T = len(us)
        P = np.zeros((T, self.n_modes))
        P[np.arange(T), np.asarray(modes, int)] = 1.0
        xs = np.empty((T + 1, self.n))
        xs[0] = x0
        if T:
            xs[1:] = np.asarray(self._mapped("rollout", T)(np.asarray(x0, float), np.asarray(us, float).T,
                                                             P.T)).T
        return xs

    def _mapped(self, kind: str, T: int) -> ca.Function:
        """The step over T knots ("all": every mode, ``map``; "rollout": ``mapaccum``), built once
        per T under a lock (CasADi's symbolic layer is not thread-safe; the pipeline solves on
        several threads); hits are read without it."""
        hit = self.__dict__.get("_maps", {}).get((kind, T))
        if hit is not None:
            return hit
        with _LOCK:
            cache = self.__dict__.setdefault("_maps", {})
            if (kind, T) not in cache:
                cache[kind, T] = self._all_steps_fn.map(T) if kind == "all" else self._step_fn.mapaccum(T)
            return cache[kind, T]

    def config(self, xs: np.ndarray) -> np.ndarray:
        """Poses (N, 3) = (x, y, theta) from states (N, n); theta = 0 without orientation."""
        xs = np.atleast_2d(xs)
        ix, iy, ith = self.pose
        th = np.zeros(len(xs)) if ith is None else xs[:, ith]
        return np.column_stack([xs[:, ix], xs[:, iy], th])

    def footprint_expr(self, x: ca.SX) -> list[ca.SX]:
        """World footprint vertices as CasADi expressions (2,) of the state x (one for a point)."""
        ix, iy, ith = self.pose
        p = ca.vertcat(x[ix], x[iy])
        if self.footprint is None:
            return [p]
        c, s = (1.0, 0.0) if ith is None else (ca.cos(x[ith]), ca.sin(x[ith]))
        return [p + ca.vertcat(c * vx - s * vy, s * vx + c * vy) for vx, vy in self.footprint]

    def footprint_world(self, x: np.ndarray) -> np.ndarray:
        """Footprint vertices (k, 2) in the world at state x (n,); (1, 2) for a point."""
        px, py, th = self.config(x)[0]
        if self.footprint is None:
            return np.array([[px, py]])
        c, s = np.cos(th), np.sin(th)
        return self.footprint @ np.array([[c, s], [-s, c]]) + [px, py]

    def contact_point(self, x: np.ndarray, mode: int) -> np.ndarray | None:
        """World point (2,) where the actuator touches in ``mode``, or None."""
        return None if self._contact is None else np.asarray(self._contact(np.asarray(x, float), int(mode)))

    @property
    def circumradius(self) -> float:
        """Radius of the smallest origin-centred circle holding the footprint (0 for a point)."""
        return 0.0 if self.footprint is None else float(np.max(np.linalg.norm(self.footprint, axis=1)))

    @lazy(lock=_LOCK)
    def key(self) -> str:
        """Value key: equal for two systems with the same dynamics, bounds, footprint and dt."""
        h = hashlib.sha256(self.name.encode())
        h.update(self._all_steps_fn.serialize().encode())
        for a in (self.lower, self.upper, np.zeros(0) if self.footprint is None else self.footprint):
            h.update(np.ascontiguousarray(a, float).tobytes())
        h.update(repr((self.dt, self.pose, self.angle_indices, self.mode_labels, self.state_labels,
                       self.control_labels)).encode())
        h.update(self.switch_costs.tobytes())
        return h.hexdigest()[:24]

    @lazy(lock=_LOCK)
    def structure_key(self) -> str:
        """Structure key: equal for two systems whose dynamics are the same expressions in the
        state, the control and :attr:`theta` (whatever its values) and whose sizes, pose, angle
        indices, footprint vertex count and finite control bounds agree: one compiled model
        serves them all (:func:`chddp_opt.models.model_cache`)."""
        h = hashlib.sha256(self.name.encode())
        h.update(ca.Function("structure", [self._x, self._u, self._theta], [ca.vertcat(*self._steps)]
                             ).serialize().encode())
        h.update(repr((self.n, self.m, self.n_modes, self._theta.numel(), self.pose, self.angle_indices,
                       None if self.footprint is None else len(self.footprint), self.bounded.tolist())).encode())
        return h.hexdigest()[:24]

    def __eq__(self, other: object) -> bool:
        return isinstance(other, HybridSystem) and (self is other or self.key == other.key)

    def __hash__(self) -> int:
        return hash(self.key)

    def __repr__(self) -> str:
        return (f"HybridSystem({self.name!r}, n={self.n}, m={self.m}, modes={list(self.mode_labels)}, "
                f"dt={self.dt})")
