"""Compiled per-knot models of an optimal control problem: dynamics + named cost terms.

A :class:`KnotModel` is built once from CasADi expressions in the state ``x`` (n), the DDP control
``w`` (m: the system control ``u``, plus the relaxed modes ``p`` in stage 1) and per-knot
parameters ``r`` (reference states, weights, the fixed mode in stage 2). It derives every
derivative DDP needs and compiles them to C (cached on disk, see :mod:`chddp_opt.compiled`). Over a
horizon the compiled C functions are called knot by knot from numba kernels (``knot_diff``,
``native_rollout``: no CasADi virtual machine in the loop, one library for every horizon); where
a function is not a loaded library (no compiler) the CasADi functions are mapped over the horizon
(``Function.map`` / ``mapaccum``) instead, with the same results.

Per-knot derivative row layout (``KnotModel.diff``, one row of length ``S`` per knot):
``f (n) | f_x (n*n) | f_w (n*m) | l (1) | l_x (n) | l_w (m) | l_xx (n*n) | l_wx (m*n) | l_ww (m*m)``,
matrices row-major. This is the model/data split of Crocoddyl: a :class:`KnotModel` and an
:class:`OCP` are immutable and may be shared (threads, batch studies); the work arrays of one
solve are an :class:`OCPData` made by :meth:`OCP.create_data`, owned by that solve.
"""

from __future__ import annotations

import ctypes
import re
import threading
import warnings
from dataclasses import dataclass, field

import casadi as ca
import numba as nb
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from .compiled import compile_function


def row_major(J: ca.SX) -> ca.SX:
    return ca.vec(J.T)


# ----------------------------------------------------------------------------------------------
# Calling compiled CasADi functions from numba, one knot at a time.
#
# CasADi's ``map`` / ``mapaccum`` around a loaded library evaluates each knot through its
# virtual machine (0.1-0.4 us per knot of pure overhead on the unicycle, more than the maths).
# The compiled library exports the plain C function
#     int name(const double** arg, double** res, long long* iw, double* w, int mem)
# so numba kernels can loop over the knots and call it directly (0.02 us per knot): no per-T
# compile, one library serves every horizon. Where a function is not a loaded library (no
# compiler: CasADi's virtual machine), or its library cannot be opened by ctypes, the mapped
# CasADi functions are used instead (same numbers, slower).

@intrinsic
def _ccall(typingctx, fp, arg, res, iw, w, mem):
    """Call the C function at address ``fp`` with CasADi's calling convention (all int64:
    addresses of the arg / res pointer arrays and of the iw / w work arrays; mem id)."""
    sig = types.int32(types.int64, types.int64, types.int64, types.int64, types.int64, types.int64)

    def codegen(context, builder, signature, args):
        i64, i32 = ir.IntType(64), ir.IntType(32)
        ptr = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(i32, [ptr, ptr, ptr, ptr, i32])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        a = [builder.inttoptr(v, ptr) for v in args[1:5]]
        return builder.call(f, [*a, builder.trunc(args[5], i32)])

    return sig, codegen


@nb.njit(cache=True)
def _addr(a) -> np.int64:
    return np.int64(a.ctypes.data)


@nb.njit(cache=True)
def knot_diff(ctx, iw, w, argv, resv, xs, ws, params, D, t) -> int:
    """D[t] = diff(xs[t], ws[t], params[t]) through the compiled library.

    ctx: int64 [diff address, mem, step address, mem, terminal address, mem] (OCPData.ctx).
    """
    n, m, nr, S = xs.shape[1], ws.shape[1], params.shape[1], D.shape[1]
    argv[0] = _addr(xs) + 8 * n * t
    argv[1] = _addr(ws) + 8 * m * t
    argv[2] = _addr(params) + 8 * nr * t
    resv[0] = _addr(D) + 8 * S * t
    return _ccall(ctx[0], _addr(argv), _addr(resv), _addr(iw), _addr(w), ctx[1])


@nb.njit(cache=True)
def terminal_diff(ctx, iw, w, argv, resv, xs, rT, DT) -> int:
    """DT = terminal_diff(xs[-1], rT) through the compiled library."""
    n = xs.shape[1]
    argv[0] = _addr(xs) + 8 * n * (xs.shape[0] - 1)
    argv[1] = _addr(rT)
    resv[0] = _addr(DT)
    return _ccall(ctx[4], _addr(argv), _addr(resv), _addr(iw), _addr(w), ctx[5])


@nb.njit(cache=True)
def native_rollout(ctx, iw, w, argv, resv, x0, xb, wb, k, K, alpha, lower, upper, params, rT,
                   xs, ws, lbuf, DT) -> float:
    """Closed-loop rollout through the compiled step and terminal functions (ctx: see knot_diff).

    Writes xs (T+1, n) and ws (T, m); returns the total cost (inf when not finite). alpha: (1,);
    lbuf: (1,) scratch for a knot's cost; DT: terminal-derivative scratch.
    """
    T, n = ws.shape[0], xs.shape[1]
    m, nr = ws.shape[1], params.shape[1]
    for i in range(n):
        xs[0, i] = x0[i]
    pa, pr, pi, pw = _addr(argv), _addr(resv), _addr(iw), _addr(w)
    total = 0.0
    for t in range(T):
        argv[0] = _addr(xs) + 8 * n * t
        argv[1] = _addr(xb) + 8 * n * t
        argv[2] = _addr(wb) + 8 * m * t
        argv[3] = _addr(k) + 8 * m * t
        argv[4] = _addr(K) + 8 * m * n * t
        argv[5] = _addr(alpha)
        argv[6] = _addr(lower) + 8 * m * t
        argv[7] = _addr(upper) + 8 * m * t
        argv[8] = _addr(params) + 8 * nr * t
        resv[0] = _addr(xs) + 8 * n * (t + 1)
        resv[1] = _addr(ws) + 8 * m * t
        resv[2] = _addr(lbuf)
        _ccall(ctx[2], pa, pr, pi, pw, ctx[3])
        total += lbuf[0]
    terminal_diff(ctx, iw, w, argv, resv, xs, rT, DT)
    total += DT[0]
    if not np.isfinite(total):
        return np.inf
    for i in range(n):  # a finite sum can hide a non-finite state only through inf - inf: none
        if not np.isfinite(xs[T, i]):
            return np.inf
    return total


@nb.njit(cache=True)
def native_derivatives(ctx, iw, w, argv, resv, xs, ws, params, rT, D, DT) -> None:
    """All knot derivatives D (T, S) and the terminal ones DT about (xs (T+1, n), ws (T, m))."""
    for t in range(ws.shape[0]):
        knot_diff(ctx, iw, w, argv, resv, xs, ws, params, D, t)
    terminal_diff(ctx, iw, w, argv, resv, xs, rT, DT)


def warm_up() -> None:
    """Compile (or load from numba's cache) the knot-call kernels: their types do not depend on
    the model, so one call serves every model."""
    n, m = 1, 1
    ctx = np.zeros(6, np.int64)
    iw, w, argv, resv = np.zeros(1, np.int64), np.zeros(1), np.zeros(1, np.int64), np.zeros(1, np.int64)
    xs, ws, params = np.zeros((1, n)), np.zeros((0, m)), np.zeros((0, 0))
    # compiled for the argument types only (never run: there is no function at address 0)
    for f, args in ((native_rollout, (ctx, iw, w, argv, resv, np.zeros(n), xs, ws, np.zeros((0, m)),
                                      np.zeros((0, m, n)), np.zeros(1), ws.copy(), ws.copy(), params,
                                      np.zeros(0), xs.copy(), ws.copy(), np.zeros(1), np.zeros(3))),
                    (native_derivatives, (ctx, iw, w, argv, resv, xs, ws, params, np.zeros(0),
                                          np.zeros((0, 3)), np.zeros(3))),
                    (knot_diff, (ctx, iw, w, argv, resv, xs, ws, params, np.zeros((0, 3)), 0))):
        f.compile(tuple(nb.typeof(a) for a in args))
    terminal_diff.compile(tuple(nb.typeof(a) for a in (ctx, iw, w, argv, resv, xs, np.zeros(0), np.zeros(3))))


def _library_path(f: ca.Function) -> str | None:
    """Path of the shared library an External CasADi function was loaded from (its serialised
    form names it), or None."""
    if f.class_name() != "External":
        return None
    s = f.serialize()
    # CasADi's text serialisation writes each byte as two letters 'a' + nibble, low nibble first
    raw = bytes(((ord(s[i + 1]) - 97) << 4) | (ord(s[i]) - 97) for i in range(0, len(s) - 1, 2))
    paths = [p.decode() for p in re.findall(rb"[ -~]{4,}", raw) if p.endswith((b".so", b".dylib", b".dll"))]
    return paths[-1] if paths else None


@dataclass(frozen=True)
class NativeFunction:
    """A compiled CasADi function callable from numba: address, mem id, work sizes."""

    address: int
    mem: int
    sz_arg: int
    sz_res: int
    sz_iw: int
    sz_w: int
    library: object = field(repr=False, compare=False)  # keeps the ctypes handle alive


def native_function(f: ca.Function) -> NativeFunction | None:
    """The C entry point of a loaded CasADi library function, or None (virtual machine, or the
    library cannot be opened by ctypes: then callers use the CasADi function)."""
    path = _library_path(f)
    if path is None:
        return None
    try:
        lib = ctypes.CDLL(path)  # the library CasADi has open: dlopen returns the same handle
        name = f.name()
        fn = getattr(lib, name)
        for kind in ("int", "real"):  # newer CasADi exports the sizes (default: long long, double)
            size_fn = getattr(lib, f"{name}_casadi_{kind}_size", None)
            if size_fn is not None and size_fn() != 8:
                return None
        sizes = (ctypes.c_longlong * 4)()
        getattr(lib, f"{name}_work")(*(ctypes.byref(sizes, 8 * i) for i in range(4)))
        getattr(lib, f"{name}_incref")()
        mem = int(getattr(lib, f"{name}_checkout")())
    except (OSError, AttributeError):
        return None
    return NativeFunction(ctypes.cast(fn, ctypes.c_void_p).value, mem, max(int(sizes[0]), f.sz_arg()),
                          max(int(sizes[1]), f.sz_res()), max(int(sizes[2]), f.sz_iw()),
                          max(int(sizes[3]), f.sz_w()), lib)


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

    def native(self) -> tuple[NativeFunction, NativeFunction, NativeFunction] | None:
        """C entry points of (diff, step, terminal_diff), checked once against CasADi's own
        evaluation on a fixed input; None when any is not a loaded library (see ``_ccall``)."""
        with self._lock:
            if "native" not in self._maps:
                self._maps["native"] = _native_triple(self)
            return self._maps["native"]


#: set by tests (or a user hunting a suspected native-call problem) to force CasADi's mapped
#: evaluation everywhere: same numbers, slower
FORCE_CASADI_MAPS = False


def _native_triple(md: "KnotModel"):
    fns = tuple(native_function(f) for f in (md.diff, md.step, md.terminal_diff))
    if any(f is None for f in fns):
        return None
    # one knot through both paths: a wrong library or calling convention shows up here
    rng = np.random.default_rng(7)
    T, n, m, nr = 1, md.n, md.m, md.nr
    xs, ws = rng.uniform(-0.9, 0.9, (2, n)), rng.uniform(0.05, 0.3, (T, m))
    params, rT = rng.uniform(0.1, 0.9, (T, nr)), rng.uniform(0.1, 0.9, md.nr_terminal)
    ctx, iw, w, argv, resv = _work_arrays(fns)
    D, DT = np.zeros((T, md.size)), np.zeros(1 + n + n * n)
    knot_diff(ctx, iw, w, argv, resv, xs, ws, params, D, 0)
    terminal_diff(ctx, iw, w, argv, resv, xs, rT, DT)
    want = np.asarray(md.diff(xs[0], ws[0], params[0])).ravel()
    want_T = np.asarray(md.terminal_diff(xs[1], rT)).ravel()
    both = np.concatenate([want, want_T])
    scale = 1.0 + float(np.max(np.abs(both[np.isfinite(both)]), initial=0.0))  # NaN where CasADi has NaN
    if not (np.allclose(D[0], want, rtol=1e-12, atol=1e-12 * scale, equal_nan=True)
            and np.allclose(DT, want_T, rtol=1e-12, atol=1e-12 * scale, equal_nan=True)):
        warnings.warn(f"chddp_opt: native calls of {md.name} disagree with CasADi; using CasADi's maps",
                      stacklevel=3)
        return None
    return fns


def _work_arrays(fns) -> tuple[np.ndarray, ...]:
    """ctx (6,) int64 and the work arrays iw, w, argv, resv shared by the three functions."""
    ctx = np.array([v for f in fns for v in (f.address, f.mem)], np.int64)
    iw = np.zeros(max(1, *(f.sz_iw for f in fns)), np.int64)
    w = np.zeros(max(1, *(f.sz_w for f in fns)))
    argv = np.zeros(max(f.sz_arg for f in fns), np.int64)
    resv = np.zeros(max(f.sz_res for f in fns), np.int64)
    return ctx, iw, w, argv, resv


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


def _owned(a: np.ndarray) -> np.ndarray:
    """a as a C-contiguous, writable float64 array (a itself when it already is one)."""
    a = np.asarray(a, float)
    return a if a.flags.c_contiguous and a.flags.writeable else np.array(a, order="C")


class OCPData:
    """Preallocated buffers of one solve of an :class:`OCP` (Crocoddyl's ``createData``).

    ``native``: the model's functions are called knot by knot from numba (``ctx`` and the work
    arrays below); otherwise through CasADi's mapped functions. Either way the numbers are the
    same (one compiled library computes them).
    """

    def __init__(self, ocp: OCP):
        md, T = ocp.model, ocp.T
        n, m, nr = md.n, md.m, md.nr
        self.ocp = ocp
        fns = None if FORCE_CASADI_MAPS else md.native()
        self.native = fns is not None
        self.D = np.zeros((T, md.size))  # knot derivatives (module docstring layout)
        self.DT = np.zeros(1 + n + n * n)  # terminal l, l_x, l_xx
        # writable contiguous copies: the kernels take raw row addresses, and one array type
        # (numba types read-only arrays apart) means one compiled signature per kernel
        self.x0, self.params, self.terminal_params, self.lower, self.upper = (
            _owned(v) for v in (ocp.x0, ocp.params, ocp.terminal_params, ocp.lower, ocp.upper))
        if self.native:
            self.ctx, self.iw, self.w, self.argv, self.resv = _work_arrays(fns)
            self._alpha = np.zeros(1)
            self._lbuf = np.zeros(1)
            self._DTbuf = np.zeros(1 + n + n * n)
            return
        self.ctx = np.zeros(6, np.int64)  # address 0: kernels take D and DT as given
        self.iw, self.w = np.zeros(1, np.int64), np.zeros(1)
        self.argv, self.resv = np.zeros(1, np.int64), np.zeros(1, np.int64)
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

        xs_bar (T+1, n), ws_bar (T, m), k (T, m), K (T, m, n) C-contiguous. Returns xs (T+1, n),
        ws (T, m), total cost (fresh arrays; cost inf when not finite).
        """
        T, n, m = self.ocp.T, self.ocp.model.n, self.ocp.model.m
        if self.native:
            xs, ws = np.empty((T + 1, n)), np.empty((T, m))
            self._alpha[0] = alpha
            cost = native_rollout(self.ctx, self.iw, self.w, self.argv, self.resv, self.x0, xs_bar, ws_bar,
                                  k, K, self._alpha, self.lower, self.upper, self.params,
                                  self.terminal_params, xs, ws, self._lbuf, self._DTbuf)
            return xs, ws, cost
        a = self._roll.args
        a[1][...] = xs_bar[:-1]
        a[2][...] = ws_bar
        a[3][...] = k
        a[4][...] = K
        a[5][...] = alpha
        X, W, L = self._roll()
        xs = np.empty((T + 1, n))
        xs[0] = self.ocp.x0
        xs[1:] = X
        self._term.args[0][...] = xs[-1]
        cost = float(L.sum() + self._term()[0][0])
        return xs, W.copy(), cost if np.isfinite(cost) and np.all(np.isfinite(xs[-1])) else np.inf

    def simulate(self, ws: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """Open-loop rollout of controls ws (T, m), clamped to the bounds."""
        T, n, m = self.ocp.T, self.ocp.model.n, self.ocp.model.m
        return self.rollout(np.zeros((T + 1, n)), _owned(ws), np.zeros((T, m)),
                            np.zeros((T, m, n)), 0.0)

    def derivatives(self, xs: np.ndarray, ws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Knot derivatives (T, S) and terminal derivatives (1 + n + n*n,) about (xs, ws), written
        into ``self.D`` and ``self.DT`` (returned; overwritten by the next call)."""
        if self.native:
            xs, ws = _owned(xs), _owned(ws)
            native_derivatives(self.ctx, self.iw, self.w, self.argv, self.resv, xs, ws, self.params,
                               self.terminal_params, self.D, self.DT)
            return self.D, self.DT
        self._diff.args[0][...] = xs[:-1]
        self._diff.args[1][...] = ws
        self._term.args[0][...] = xs[-1]
        self.D[...] = self._diff()[0]
        self.DT[...] = self._term()[0]
        return self.D, self.DT
