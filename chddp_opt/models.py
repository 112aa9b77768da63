"""Compiled per-knot models of an optimal control problem: dynamics + named cost terms.

A :class:`KnotModel` is built once from CasADi expressions in the state ``x`` (n), the DDP control
``w`` (m: the system control ``u``, plus the relaxed modes ``p`` in stage 1) and per-knot
parameters ``r`` (reference states, weights, the fixed mode in stage 2). It derives every
derivative DDP needs and compiles them to C (cached on disk, see :mod:`chddp_opt.compiled`); over a
horizon the functions are mapped (``Function.map``) so one call evaluates all knots.

Per-knot derivative row layout (``KnotModel.diff``, one row of length ``S`` per knot):
``f (n) | f_x (n*n) | f_w (n*m) | l (1) | l_x (n) | l_w (m) | l_xx (n*n) | l_wx (m*n) | l_ww (m*m)``,
matrices row-major. This is the model/data split of Crocoddyl: a :class:`KnotModel` and an
:class:`OCP` are immutable and may be shared (threads, batch studies); the work arrays of one
solve are an :class:`OCPData` made by :meth:`OCP.create_data`, owned by that solve.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .compiled import compile_function


def row_major(J: ca.SX) -> ca.SX:
    return ca.vec(J.T)


@dataclass(frozen=True, eq=False)
class KnotModel:
    """Compiled knot functions; see the module docstring for the derivative layout."""

    name: str
    n: int
    m: int
    nr: int
    nr_terminal: int
    term_names: tuple[str, ...]
    terminal_term_names: tuple[str, ...]
    simplex: tuple[int, int] | None  # [start, stop) of w on the probability simplex
    diff: ca.Function  # (x, w, r) -> (S,)
    step: ca.Function  # (x, xb, wb, k, K_rowmajor, alpha, lo, hi, r) -> (x_next, w, l)
    terms: ca.Function  # (x, w, r) -> (n_terms,)
    terminal_diff: ca.Function  # (x, rT) -> (1 + n + n*n,)
    terminal_terms: ca.Function  # (x, rT) -> (n_terminal_terms,)
    offsets: dict = field(default_factory=dict)

    _maps: dict = field(default_factory=dict, repr=False)  # (kind, T) -> mapped Function
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def size(self) -> int:
        return self.offsets["end"]

    def _mapped(self, kind: str, T: int) -> ca.Function:
        key = (kind, T)
        with self._lock:
            if key not in self._maps:
                if kind == "rollout":
                    self._maps[key] = self.step.mapaccum(T)
                else:
                    self._maps[key] = getattr(self, kind).map(T)
            return self._maps[key]

    def diff_map(self, T: int) -> ca.Function:
        return self._mapped("diff", T)

    def rollout(self, T: int) -> ca.Function:
        return self._mapped("rollout", T)

    def terms_map(self, T: int) -> ca.Function:
        return self._mapped("terms", T)


def build_model(name: str, x: ca.SX, w: ca.SX, r: ca.SX, f: ca.SX, running: dict[str, ca.SX],
                rT: ca.SX, terminal: dict[str, ca.SX], simplex: tuple[int, int] | None = None,
                linearised: tuple[str, ...] = ()) -> KnotModel:
    """Derive and compile a knot model.

    Args:
        x, w, r: SX symbols (n,), (m,), (nr,).
        f: next state (n,) in (x, w, r).
        running: named running-cost terms, scalars in (x, w, r).
        rT: terminal parameter symbol; terminal: named terminal-cost terms in (x, rT).
        simplex: slice of w constrained to the probability simplex (projected in the rollout).
        linearised: running terms whose Hessian is left out (concave terms such as the mode
            sparsity: their linearisation bounds them from above, so the DDP model stays convex
            and a step that decreases the model decreases the cost, as in majorise-minimise).
    """
    n, m = x.numel(), w.numel()
    l = sum(running.values()) if running else ca.SX(0)
    lT = sum(terminal.values()) if terminal else ca.SX(0)
    lx, lw = ca.gradient(l, x), ca.gradient(l, w)
    lc = sum((v for k, v in running.items() if k not in linearised), ca.SX(0))
    lcx, lcw = ca.gradient(lc, x), ca.gradient(lc, w)
    pieces = [f, row_major(ca.jacobian(f, x)), row_major(ca.jacobian(f, w)), l, lx, lw,
              row_major(ca.jacobian(lcx, x)), row_major(ca.jacobian(lcw, x)), row_major(ca.jacobian(lcw, w))]
    sizes = [n, n * n, n * m, 1, n, m, n * n, m * n, m * m]
    names = ["f", "fx", "fw", "l", "lx", "lw", "lxx", "lwx", "lww"]
    offsets, o = {}, 0
    for nm, s in zip(names, sizes):
        offsets[nm] = o
        o += s
    offsets["end"] = o
    diff = ca.Function(f"{name}_diff", [x, w, r], [ca.densify(ca.vertcat(*pieces))])

    # Rollout step with the DDP control law w = clamp(wb + alpha k + K (x - xb)).
    xb, wb, k = ca.SX.sym("xb", n), ca.SX.sym("wb", m), ca.SX.sym("k", m)
    K = ca.SX.sym("K", m * n)
    alpha = ca.SX.sym("alpha")
    lo, hi = ca.SX.sym("lo", m), ca.SX.sym("hi", m)
    Kmat = ca.reshape(K, n, m).T
    wn = ca.fmin(ca.fmax(wb + alpha * k + ca.mtimes(Kmat, x - xb), lo), hi)
    if simplex is not None:
        a, b = simplex
        p = ca.fmax(wn[a:b], 0)
        p = p / ca.sum1(p)  # clip-and-renormalise retraction onto the simplex
        wn = ca.vertcat(wn[:a], p, wn[b:])
    fx_sub = ca.Function("fsub", [x, w, r], [f, l])
    xnext, lval = fx_sub(x, wn, r)
    step = ca.Function(f"{name}_step", [x, xb, wb, k, K, alpha, lo, hi, r],
                       [ca.densify(xnext), ca.densify(wn), ca.densify(lval)])

    term_names = tuple(running)
    terms = ca.Function(f"{name}_terms", [x, w, r], [ca.vertcat(*running.values()) if running else ca.SX(0, 1)])
    lTx = ca.gradient(lT, x)
    terminal_diff = ca.Function(f"{name}_tdiff", [x, rT], [ca.densify(ca.vertcat(lT, lTx, row_major(ca.jacobian(lTx, x))))])
    terminal_terms = ca.Function(f"{name}_tterms", [x, rT],
                                 [ca.vertcat(*terminal.values()) if terminal else ca.SX(0, 1)])
    return KnotModel(name=name, n=n, m=m, nr=r.numel(), nr_terminal=rT.numel(), term_names=term_names,
                     terminal_term_names=tuple(terminal), simplex=simplex,
                     diff=compile_function(diff), step=compile_function(step),
                     terms=compile_function(terms), terminal_diff=compile_function(terminal_diff),
                     terminal_terms=compile_function(terminal_terms), offsets=offsets)


class Evaluator:
    """Zero-copy evaluation of a CasADi function on fixed numpy arrays (``Function.buffer``).

    Converting CasADi matrices to numpy costs more than evaluating the compiled code, so inputs
    and outputs live in preallocated C-ordered arrays: a (T, k) array is CasADi's (k, T) matrix.
    """

    def __init__(self, f: ca.Function, arg_shapes: list[tuple], res_shapes: list[tuple]):
        self.args = [np.zeros(s) for s in arg_shapes]
        self.res = [np.zeros(s) for s in res_shapes]
        self._buf, self._eval = f.buffer()
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, memoryview(a if a.size else np.zeros(1)))
        for i, r in enumerate(self.res):
            self._buf.set_res(i, memoryview(r if r.size else np.zeros(1)))

    def __call__(self) -> list[np.ndarray]:
        self._eval()
        return self.res


@dataclass(frozen=True, eq=False)
class OCP:
    """One discretised optimal control problem for the DDP core (immutable data).

    Attributes:
        model: the compiled knot model.
        x0: (n,) initial state.
        params: (T, nr) per-knot parameters; terminal_params: (nr_terminal,).
        lower, upper: (T, m) bounds on w (may be +-inf).
    """

    model: KnotModel
    x0: np.ndarray
    params: np.ndarray
    terminal_params: np.ndarray
    lower: np.ndarray
    upper: np.ndarray

    def __post_init__(self):
        md, T = self.model, self.params.shape[0]
        if self.params.shape != (T, md.nr) or self.lower.shape != (T, md.m) or self.upper.shape != (T, md.m):
            raise ValueError(f"OCP: params must be ({T}, {md.nr}) and bounds ({T}, {md.m})")
        for name in ("x0", "params", "terminal_params", "lower", "upper"):
            a = np.array(getattr(self, name), float)
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    @property
    def T(self) -> int:
        return self.params.shape[0]

    def create_data(self) -> "OCPData":
        """Work arrays for one solve of this problem (not shared between solves)."""
        return OCPData(self)

    # conveniences that allocate their own data (not for inner loops)
    def simulate(self, ws: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        return self.create_data().simulate(ws)

    def cost(self, xs: np.ndarray, ws: np.ndarray) -> float:
        return float(sum(self.cost_terms(xs, ws).values()))

    def cost_terms(self, xs: np.ndarray, ws: np.ndarray) -> dict[str, float]:
        """Named cost terms summed over the horizon (running) plus terminal terms."""
        out: dict[str, float] = {}
        if self.model.term_names:
            vals = np.asarray(self.model.terms_map(self.T)(xs[:-1].T, ws.T, self.params.T)).sum(axis=1)
            out.update({k: float(v) for k, v in zip(self.model.term_names, vals)})
        if self.model.terminal_term_names:
            vals = np.asarray(self.model.terminal_terms(xs[-1], self.terminal_params)).ravel()
            for k, v in zip(self.model.terminal_term_names, vals):
                out[k] = out.get(k, 0.0) + float(v)
        return out


class OCPData:
    """Preallocated buffers of one solve of an :class:`OCP` (Crocoddyl's ``createData``)."""

    def __init__(self, ocp: OCP):
        md, T = ocp.model, ocp.T
        n, m, nr = md.n, md.m, md.nr
        self.ocp = ocp
        self._diff = Evaluator(md.diff_map(T), [(T, n), (T, m), (T, nr)], [(T, md.size)])
        self._roll = Evaluator(md.rollout(T), [(n,), (T, n), (T, m), (T, m), (T, m, n), (T,), (T, m), (T, m),
                                               (T, nr)], [(T, n), (T, m), (T,)])
        self._term = Evaluator(md.terminal_diff, [(n,), (md.nr_terminal,)], [(1 + n + n * n,)])
        for ev, i, val in ((self._diff, 2, ocp.params), (self._roll, 0, ocp.x0), (self._roll, 6, ocp.lower),
                           (self._roll, 7, ocp.upper), (self._roll, 8, ocp.params),
                           (self._term, 1, ocp.terminal_params)):
            ev.args[i][...] = val

    def rollout(self, xs_bar: np.ndarray, ws_bar: np.ndarray, k: np.ndarray, K: np.ndarray,
                alpha: float) -> tuple[np.ndarray, np.ndarray, float]:
        """Closed-loop rollout w = clamp(ws_bar + alpha k + K (x - xs_bar)).

        Returns xs (T+1, n), ws (T, m), total cost (fresh arrays).
        """
        a = self._roll.args
        a[1][...] = xs_bar[:-1]
        a[2][...] = ws_bar
        a[3][...] = k
        a[4][...] = K
        a[5][...] = alpha
        X, W, L = self._roll()
        xs = np.empty((self.ocp.T + 1, self.ocp.model.n))
        xs[0] = self.ocp.x0
        xs[1:] = X
        self._term.args[0][...] = xs[-1]
        lT = self._term()[0][0]
        return xs, W.copy(), float(L.sum() + lT)

    def simulate(self, ws: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """Open-loop rollout of controls ws (T, m), clamped to the bounds."""
        T, n, m = self.ocp.T, self.ocp.model.n, self.ocp.model.m
        return self.rollout(np.zeros((T + 1, n)), ws, np.zeros((T, m)), np.zeros((T, m, n)), 0.0)

    def derivatives(self, xs: np.ndarray, ws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Knot derivatives (T, S) and terminal derivatives (1 + n + n*n,); views of work arrays."""
        self._diff.args[0][...] = xs[:-1]
        self._diff.args[1][...] = ws
        self._term.args[0][...] = xs[-1]
        return self._diff()[0], self._term()[0]
