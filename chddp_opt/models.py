"""Compiled per-knot models of an optimal control problem: dynamics + named cost terms.

A :class:`KnotModel` is built once from CasADi expressions in the state ``x`` (n), the DDP control
``w`` (m: the system control ``u``, plus the relaxed modes ``p`` in stage 1) and per-knot
parameters ``r`` (reference states, weights, the fixed mode in stage 2). It derives every
derivative DDP needs and compiles them to C (cached on disk, see :mod:`chddp_opt.compiled`) the
first time a solve needs them: derivatives, rollout step and terminal derivatives of a model go
into one library (one compiler run), the named cost terms into a second, smaller one compiled
when a result first reports them (a model used only to score trajectories compiles only that
one). Over a horizon the compiled C functions are called knot
by knot from numba kernels (``knot_diff``, ``native_rollout``: no CasADi virtual machine in the
loop, one library for every horizon); where a function is not a loaded library (no compiler)
the CasADi functions are mapped over the horizon (``Function.map`` / ``mapaccum``) instead, with
the same results.

Several models with one layout can share a problem: ``OCP(models=..., model_index=...)`` picks
knot t's model (the native kernels call its functions; :func:`build_models` makes a family, e.g.
one model per mode with only that mode's dynamics, in one library). A cost term that is a sum of
calls of one function of the state (:class:`CallTerm`, e.g. a barrier per chunk of region
faces) is compiled once however many calls use it, with its own derivatives, and calls that are
switched off by the parameters (padded rows) are skipped at run time.

Per-knot derivative row layout (``KnotModel.diff``, one row of length ``S`` per knot):
``f (n) | f_x (n*n) | f_w (n*m) | l (1) | l_x (n) | l_w (m) | l_xx (n*n) | l_wx (m*n) | l_ww (m*m)``,
matrices row-major. This is the model/data split of Crocoddyl: a :class:`KnotModel` and an
:class:`OCP` are immutable and may be shared (threads, batch studies); the work arrays of one
solve are an :class:`OCPData` made by :meth:`OCP.create_data`, owned by that solve.
"""

from __future__ import annotations

import ctypes
import functools
import threading
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import casadi as ca
import numpy as np

from .compiled import compile_functions, library_of
from .kernels import intrinsic, kernel, prepare
from .systems import HybridSystem
from .threads import SYMBOLIC_LOCK, on_caller


def _structure(a):
    """A builder argument's cache key: a system's structure (its run-time parameters aside),
    anything else by value."""
    return ("system", a.structure_key) if isinstance(a, HybridSystem) else a


def _bound(model, values):
    """A builder's model (or tuple of models) bound to a system's run-time parameters."""
    if isinstance(model, tuple):
        return tuple(_bound(md, values) for md in model)
    return model.bind(values) if isinstance(model, KnotModel) and model.n_theta else model


def model_cache(fn: Callable) -> Callable:
    """Memoise a model builder (its arguments hash by value, a system by its structure:
    :attr:`~chddp_opt.systems.HybridSystem.structure_key`). The model is returned bound to the
    run-time parameters of the system argument (:meth:`KnotModel.bind`), so a builder must
    use only a system's structure: its ``symbolic_*`` expressions in its ``theta``, sizes,
    pose and angle indices, never its numbers. A model is built once, under one
    lock, on the thread that runs the solve's threads (:func:`chddp_opt.threads.on_caller`):
    CasADi's symbolic layer is not thread-safe, and a worker must not hold the lock while that
    thread compiles for it. Hits are read without either. The 64 newest models are kept, and
    the 64 newest bound ones (by the arguments' values: a hit is one lookup)."""
    cache: dict = {}
    bound: dict = {}
    bound_lock = threading.Lock()

    def locked(key, args, kwargs):
        with SYMBOLIC_LOCK:
            if key not in cache:
                cache[key] = fn(*args, **kwargs)
                while len(cache) > 64:
                    cache.pop(next(iter(cache)))
            return cache[key]

    @functools.wraps(fn)
    def build(*args, **kwargs):
        key = (tuple(map(_structure, args)), tuple(sorted((k, _structure(v)) for k, v in kwargs.items())))
        by_value = (key, args, tuple(sorted(kwargs.items())))  # equal values of another structure apart
        out = bound.get(by_value)
        if out is not None:
            return out
        hit = cache.get(key)
        model = hit if hit is not None else on_caller(lambda: locked(key, args, kwargs))
        system = next((a for a in (*args, *kwargs.values()) if isinstance(a, HybridSystem)), None)
        out = model if system is None else _bound(model, system.theta_values)
        with bound_lock:  # a race stores one of two equal values
            bound[by_value] = out
            while len(bound) > 64:
                bound.pop(next(iter(bound)))
        return out

    def cache_clear() -> None:
        cache.clear()
        bound.clear()

    build.cache_clear = cache_clear
    return build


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

#: numba options of the kernels that allocate nothing (every array comes from the caller):
#: compiled without numba's reference counting (NRT), which otherwise increments and decrements
#: an atomic count for every array argument of every call and every view such as D[t], each
#: knot. The per-knot QP calls spent 15 % of the stage-1 backward pass on it (0.85x the time
#: without), and the counts were 13 % of a T = 1600 solve's samples (perf). Nothing is freed
#: in them, so nothing changes but the count (``_nrt`` is the flag numba's own helpers use).
KERNEL = dict(cache=True, nogil=True, _nrt=False)


@intrinsic
def _ccall(typingctx, fp, arg, res, iw, w, mem):
    """Call the C function at address ``fp`` with CasADi's calling convention (all int64:
    addresses of the arg / res pointer arrays and of the iw / w work arrays; mem id)."""
    from llvmlite import ir
    from numba import types

    sig = types.int32(types.int64, types.int64, types.int64, types.int64, types.int64, types.int64)

    def codegen(context, builder, signature, args):
        i32 = ir.IntType(32)
        ptr = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(i32, [ptr, ptr, ptr, ptr, i32])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        a = [builder.inttoptr(v, ptr) for v in args[1:5]]
        return builder.call(f, [*a, builder.trunc(args[5], i32)])

    return sig, codegen


@kernel(**KERNEL)
def _addr(a) -> np.int64:
    return np.int64(a.ctypes.data)


@kernel(**KERNEL)
def knot_diff(ctx, index, iw, w, argv, resv, xs, ws, params, D, t) -> int:
    """D[t] = diff(xs[t], ws[t], params[t]) through knot t's compiled library.

    ctx: int64 (K, 6), one row per model [diff address, mem, step address, mem, terminal
    address, mem] (OCPData.ctx); index: int64 (T,), knot t's row of ctx.
    """
    n, m, nr, S = xs.shape[1], ws.shape[1], params.shape[1], D.shape[1]
    c = index[t]
    argv[0] = _addr(xs) + 8 * n * t
    argv[1] = _addr(ws) + 8 * m * t
    argv[2] = _addr(params) + 8 * nr * t
    resv[0] = _addr(D) + 8 * S * t
    return _ccall(ctx[c, 0], _addr(argv), _addr(resv), _addr(iw), _addr(w), ctx[c, 1])


@kernel(**KERNEL)
def terminal_diff(ctx, iw, w, argv, resv, xs, rT, DT) -> int:
    """DT = terminal_diff(xs[-1], rT) through the first model's library (the terminal cost does
    not depend on which model a knot uses)."""
    n = xs.shape[1]
    argv[0] = _addr(xs) + 8 * n * (xs.shape[0] - 1)
    argv[1] = _addr(rT)
    resv[0] = _addr(DT)
    return _ccall(ctx[0, 4], _addr(argv), _addr(resv), _addr(iw), _addr(w), ctx[0, 5])


@kernel(**KERNEL)
def native_rollout(ctx, index, iw, w, argv, resv, x0, xb, wb, k, K, alpha, lower, upper, params, rT,
                   xs, ws, lbuf, DT) -> float:
    """Closed-loop rollout through the compiled step and terminal functions (ctx, index: see
    knot_diff).

    Writes xs (T+1, n) and ws (T, m); returns the total cost (inf when not finite). alpha: (1,);
    lbuf: (1,) scratch for a knot's cost; DT: terminal-derivative scratch. A knot whose cost is
    not finite (a barrier left its region) ends the rollout: the cost is inf whatever follows,
    and the rest of xs and ws is set to NaN.
    """
    T, n = ws.shape[0], xs.shape[1]
    m, nr = ws.shape[1], params.shape[1]
    for i in range(n):
        xs[0, i] = x0[i]
    pa, pr, pi, pw = _addr(argv), _addr(resv), _addr(iw), _addr(w)
    total = 0.0
    for t in range(T):
        c = index[t]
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
        _ccall(ctx[c, 2], pa, pr, pi, pw, ctx[c, 3])
        total += lbuf[0]
        if not np.isfinite(total):
            for tt in range(t + 1, T + 1):
                for i in range(n):
                    xs[tt, i] = np.nan
            for tt in range(t + 1, T):
                for i in range(m):
                    ws[tt, i] = np.nan
            return np.inf
    terminal_diff(ctx, iw, w, argv, resv, xs, rT, DT)
    total += DT[0]
    if not np.isfinite(total):
        return np.inf
    for i in range(n):  # a finite sum can hide a non-finite state only through inf - inf: none
        if not np.isfinite(xs[T, i]):
            return np.inf
    return total


@kernel(**KERNEL)
def native_derivatives(ctx, index, iw, w, argv, resv, xs, ws, params, rT, D, DT) -> None:
    """All knot derivatives D (T, S) and the terminal ones DT about (xs (T+1, n), ws (T, m))."""
    for t in range(ws.shape[0]):
        knot_diff(ctx, index, iw, w, argv, resv, xs, ws, params, D, t)
    terminal_diff(ctx, iw, w, argv, resv, xs, rT, DT)


@kernel(cache=True, nogil=True)
def native_terms(fp, mem, iw, w, argv, resv, xs, ws, params, out):
    """out[t] = terms(xs[t], ws[t], params[t]) through the compiled library (fp: address, mem:
    its memory id); returns out (T, n_terms)."""
    n, m, nr, S = xs.shape[1], ws.shape[1], params.shape[1], out.shape[1]
    for t in range(ws.shape[0]):
        argv[0] = _addr(xs) + 8 * n * t
        argv[1] = _addr(ws) + 8 * m * t
        argv[2] = _addr(params) + 8 * nr * t
        resv[0] = _addr(out) + 8 * S * t
        _ccall(fp, _addr(argv), _addr(resv), _addr(iw), _addr(w), mem)
    return out


def kernel_arrays() -> tuple:
    """Dummy (ctx, index, iw, w, argv, resv) with the types OCPData passes (for warm-ups)."""
    return (np.zeros((1, 6), np.int64), np.zeros(0, np.int64), np.zeros(1, np.int64), np.zeros(1),
            np.zeros(1, np.int64), np.zeros(1, np.int64))


def warm_up() -> None:
    """Have the knot-call kernels ready (:func:`chddp_opt.kernels.prepare`): their types do
    not depend on the model, so one signature serves every model."""
    n, m = 1, 1
    ctx, index, iw, w, argv, resv = kernel_arrays()
    xs, ws, params = np.zeros((1, n)), np.zeros((0, m)), np.zeros((0, 0))
    # compiled for the argument types only (never run: there is no function at address 0)
    prepare(native_rollout, ctx, index, iw, w, argv, resv, np.zeros(n), xs, ws, np.zeros((0, m)),
            np.zeros((0, m, n)), np.zeros(1), ws.copy(), ws.copy(), params, np.zeros(0), xs.copy(), ws.copy(),
            np.zeros(1), np.zeros(3))
    prepare(native_derivatives, ctx, index, iw, w, argv, resv, xs, ws, params, np.zeros(0), np.zeros((0, 3)),
            np.zeros(3))
    prepare(knot_diff, ctx, index, iw, w, argv, resv, xs, ws, params, np.zeros((0, 3)), 0)
    prepare(terminal_diff, ctx, iw, w, argv, resv, xs, np.zeros(0), np.zeros(3))
    prepare(native_terms, 0, 0, iw, w, argv, resv, xs, ws, params, np.zeros((0, 1)))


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
    path = library_of(f)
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


class _Library:
    """Source functions compiled together into one library the first time any is needed
    (:func:`chddp_opt.compiled.compile_functions`); thread-safe. ``sources``: the functions,
    or a zero-argument function that builds them when first needed (a model that fixes a
    layout and is rarely evaluated, so that no solve pays for its symbolic build)."""

    def __init__(self, name: str, sources: list[ca.Function] | Callable[[], list[ca.Function]]):
        self.name = name
        self._make = sources if callable(sources) else None
        self._sources = None if callable(sources) else list(sources)
        self._out: list[ca.Function] | None = None
        self._lock = threading.Lock()

    @property
    def compiled(self) -> bool:
        return self._out is not None

    @property
    def sources(self) -> list[ca.Function]:
        if self._sources is None:
            on_caller(self._make_sources)
        return self._sources

    def _make_sources(self) -> None:
        with SYMBOLIC_LOCK:
            if self._sources is None:
                self._sources = list(self._make())

    def functions(self) -> list[ca.Function]:
        if self._out is None:
            # built by the thread that runs the pool (threads.on_caller), which alone takes the
            # lock: a worker must not hold it while it waits for that thread
            on_caller(self._build)
        return self._out

    def _build(self) -> None:
        with self._lock:
            if self._out is None:
                self._out = compile_functions(self.sources, self.name)


@dataclass(frozen=True, eq=False)
class KnotModel:
    """Compiled knot functions; see the module docstring for the derivative layout.

    Every function is compiled (with the rest of its library: ``library`` for diff, step and
    terminal_diff, ``terms_library`` for the two terms functions) on first access; the models of
    one family share both libraries (their terms are the same functions). Signatures:
    diff (x, w, r) -> (S,); step (x, xb, wb, k, K_rowmajor, alpha, lo, hi, r) -> (x_next, w, l);
    terms (x, w, r) -> (n_terms,); terminal_diff (x, rT) -> (1 + n + n*n,);
    terminal_terms (x, rT) -> (n_terminal_terms,).
    """

    name: str
    n: int
    m: int
    nr: int
    nr_terminal: int
    term_names: tuple[str, ...]
    terminal_term_names: tuple[str, ...]
    simplex: tuple[int, int] | None  # [start, stop) of w on the probability simplex
    library: _Library = field(repr=False)
    terms_library: _Library = field(repr=False)
    slots: tuple[int, int, int] = (0, 1, 2)  # (diff, step, terminal_diff) in library
    offsets: dict = field(default_factory=dict)
    n_theta: int = 0  # run-time parameters appended to r and rT (a system's, see build_models)
    theta: tuple = ()  # their values, once bound (:meth:`bind`)
    # where f_x and f_w can be nonzero (row-major indices), None: anywhere (see jacobian_columns)
    jacobian: tuple[tuple[int, ...], tuple[int, ...]] | None = None

    _maps: dict = field(default_factory=dict, repr=False)  # (kind, T) -> mapped Function
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def size(self) -> int:
        return self.offsets["end"]

    def bind(self, values) -> "KnotModel":
        """This model with its run-time parameters set to ``values`` (n_theta,): the same
        compiled functions, so one library serves every system of one structure."""
        values = tuple(float(v) for v in np.asarray(values, float).ravel())
        if len(values) != self.n_theta:
            raise ValueError(f"{self.name}: {self.n_theta} run-time parameters, got {len(values)} values")
        return replace(self, theta=values)

    def knot_params(self, r) -> np.ndarray:
        """What the compiled functions take for r: the knot parameters r (..., nr) followed by
        the bound run-time parameters."""
        r = np.asarray(r, float)
        if not self.n_theta:
            return r
        if len(self.theta) != self.n_theta:
            raise ValueError(f"{self.name}: its run-time parameters are not bound (KnotModel.bind)")
        k = r.shape[-1]
        out = np.empty((*r.shape[:-1], k + self.n_theta))
        out[..., :k] = r
        out[..., k:] = self.theta
        return out

    @property
    def diff(self) -> ca.Function:
        return self.library.functions()[self.slots[0]]

    @property
    def step(self) -> ca.Function:
        return self.library.functions()[self.slots[1]]

    @property
    def terminal_diff(self) -> ca.Function:
        return self.library.functions()[self.slots[2]]

    @property
    def terms(self) -> ca.Function:
        return self.terms_library.functions()[0]

    @property
    def terminal_terms(self) -> ca.Function:
        return self.terms_library.functions()[1]

    @property
    def sources(self) -> tuple[ca.Function, ...]:
        """(diff, step, terminal_diff, terms, terminal_terms) before compilation (CasADi's
        virtual machine)."""
        src = self.library.sources
        return (*(src[i] for i in self.slots), *self.terms_library.sources)

    def native_terms(self) -> NativeFunction | None:
        """C entry point of ``terms`` (None: not a loaded library)."""
        with self._lock:
            if "native_terms" in self._maps:
                return self._maps["native_terms"]
        fn = None if FORCE_CASADI_MAPS else native_function(self.terms)
        with self._lock:
            return self._maps.setdefault("native_terms", fn)

    def same_layout(self, other: "KnotModel") -> bool:
        """Both models take the same x, w, r, rT and write the same derivative rows."""
        return ((self.n, self.m, self.nr, self.nr_terminal, self.n_theta, self.simplex, self.offsets,
                 self.term_names, self.terminal_term_names)
                == (other.n, other.m, other.nr, other.nr_terminal, other.n_theta, other.simplex, other.offsets,
                    other.term_names, other.terminal_term_names))

    def _mapped(self, kind: str, T: int) -> ca.Function:
        key = (kind, T)
        hit = self._maps.get(key)  # hits without the lock (a model build holds it for long)
        if hit is not None:
            return hit
        fn = self.step if kind == "rollout" else getattr(self, kind)  # compiled (on_caller) before any lock
        with SYMBOLIC_LOCK:
            if key not in self._maps:
                self._maps[key] = fn.mapaccum(T) if kind == "rollout" else fn.map(T)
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
            if "native" in self._maps:
                return self._maps["native"]
        fns = _native_triple(self)  # outside the lock: it compiles the library on first use
        with self._lock:
            return self._maps.setdefault("native", fns)


#: set by tests (or a user hunting a suspected native-call problem) to force CasADi's mapped
#: evaluation everywhere: same numbers, slower
FORCE_CASADI_MAPS = False


def _native_triple(md: "KnotModel"):
    fns = tuple(native_function(f) for f in (md.diff, md.step, md.terminal_diff))
    if any(f is None for f in fns):
        return None
    # one knot through both paths: a wrong library or calling convention shows up here
    rng = np.random.default_rng(7)
    T, n, m, nr = 1, md.n, md.m, md.nr + md.n_theta
    xs, ws = rng.uniform(-0.9, 0.9, (2, n)), rng.uniform(0.05, 0.3, (T, m))
    params, rT = rng.uniform(0.1, 0.9, (T, nr)), rng.uniform(0.1, 0.9, md.nr_terminal + md.n_theta)
    ctx, iw, w, argv, resv = _work_arrays([fns])
    D, DT = np.zeros((T, md.size)), np.zeros(1 + n + n * n)
    knot_diff(ctx, np.zeros(T, np.int64), iw, w, argv, resv, xs, ws, params, D, 0)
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


def jacobian_columns(n: int, m: int, models=()) -> tuple[np.ndarray, np.ndarray]:
    """Where the knot derivatives f_x (n, n) and f_w (n, m) written by ``models`` can be
    nonzero, for the backward pass (:func:`chddp_opt.ddp._backward`): per matrix, int64
    ``[ptr (columns + 1) | rows]``, column c's rows ``rows[ptr[c]:ptr[c + 1]]`` ascending (compressed
    columns). The union of the models' ``jacobian``; every entry when one has none (or none is
    given)."""
    pats = [md.jacobian for md in models]
    out = []
    for which, cols in ((0, n), (1, m)):
        if not pats or any(p is None for p in pats):
            nz = set(range(n * cols))
        else:
            nz = set().union(*(p[which] for p in pats))
        ptr, rows = [0], []
        for c in range(cols):
            rows += [q for q in range(n) if q * cols + c in nz]
            ptr.append(len(rows))
        out.append(np.array(ptr + rows, np.int64))
    return out[0], out[1]


def _nonzeros(J: ca.SX) -> tuple[int, ...]:
    """J's structural nonzeros as row-major flat indices."""
    rows, cols = J.sparsity().get_triplet()
    return tuple(sorted(r * J.size2() + c for r, c in zip(rows, cols)))


def _work_arrays(triples) -> tuple[np.ndarray, ...]:
    """ctx (K, 6) int64, one row per (diff, step, terminal) triple, and the work arrays iw, w,
    argv, resv shared by all their functions."""
    fns = [f for t in triples for f in t]
    ctx = np.array([[v for f in t for v in (f.address, f.mem)] for t in triples], np.int64).reshape(-1, 6)
    iw = np.zeros(max(1, *(f.sz_iw for f in fns)), np.int64)
    w = np.zeros(max(1, *(f.sz_w for f in fns)))
    argv = np.zeros(max(f.sz_arg for f in fns), np.int64)
    resv = np.zeros(max(f.sz_res for f in fns), np.int64)
    return ctx, iw, w, argv, resv


# ----------------------------------------------------------------------------------------------
# building models


@dataclass(frozen=True, eq=False)
class CallTerm:
    """A cost term ``sum_i [active_i != 0] g(x, q_i)``: calls of one function of the state.

    In the compiled diff and step functions g and its derivatives are emitted once however many
    calls use them (a long straight-line function per knot costs the C compiler time that grows
    faster than its length), and a call whose ``active_i`` is 0 is skipped at run time; it must
    then contribute 0 (padded region rows, a weight of 0). The named ``terms`` inline every call.

    Attributes:
        g: SX Function (x (n,), q (nq,), s (ns,)) -> scalar.
        qs: per call, an SX (nq,) in the knot parameters (r; rT for a terminal term).
        active: per call, an SX scalar in the same parameters (0: skipped), or None (always on).
        g_diff: SX Function (x, q, s) -> (value, gradient (n,), Hessian (n*n, row-major)), exact
            derivatives written by hand where automatic differentiation makes long code; default
            (None): derived from g.
        shared: an SX (ns,) in the same parameters that every call takes as its s (e.g. a
            system's footprint among its run-time parameters), computed once per knot rather
            than copied into each call's q; default: empty.
    """

    g: ca.Function
    qs: tuple
    active: tuple | None = None
    g_diff: ca.Function | None = None
    shared: ca.SX = field(default_factory=lambda: ca.SX(0, 1))

    def __post_init__(self):
        if self.active is not None and len(self.active) != len(self.qs):
            raise ValueError("CallTerm: one active flag per call")

    def expr(self, x: ca.SX) -> ca.SX:
        """The term in x and the parameters, every call inlined (SX)."""
        out = ca.SX(0)
        for i, q in enumerate(self.qs):
            v = self.g(x, q, self.shared)
            out += v if self.active is None else ca.if_else(self.active[i] != 0, v, 0)
        return out

    def derivatives(self) -> ca.Function:
        if self.g_diff is not None:
            return self.g_diff
        x = ca.SX.sym("x", self.g.numel_in(0))
        q = ca.SX.sym("q", self.g.numel_in(1))
        sh = ca.SX.sym("s", self.g.numel_in(2))
        v = self.g(x, q, sh)
        gx = ca.gradient(v, x)
        return ca.Function(f"{self.g.name()}_d", [x, q, sh], [v, gx, row_major(ca.jacobian(gx, x))])


def _split(terms: dict) -> tuple[dict, dict]:
    return ({k: v for k, v in terms.items() if not isinstance(v, CallTerm)},
            {k: v for k, v in terms.items() if isinstance(v, CallTerm)})


_CONDITIONALS: dict[int, tuple] = {}  # id(CallTerm.g) -> (g, value call, derivative call)
_CONDITIONALS_LOCK = threading.Lock()


def _conditional(ct: CallTerm) -> tuple[ca.Function, ca.Function]:
    """(value, derivatives) of ct's function as conditional calls (index 0: zero, skipped; else
    evaluated), the same Function objects for every CallTerm of one g: code generation emits a
    function once per library however many callers (running and terminal terms, every model of
    a family) use it."""
    with _CONDITIONALS_LOCK:
        hit = _CONDITIONALS.get(id(ct.g))
        if hit is not None and hit[0] is ct.g and hit[1] is ct.g_diff:
            return hit[2], hit[3]
        g = ct.g
        n, nq, ns = g.numel_in(0), g.numel_in(1), g.numel_in(2)
        x, q, sh = ca.SX.sym("x", n), ca.SX.sym("q", nq), ca.SX.sym("s", ns)
        name = g.name()
        dense = ca.Function(f"{name}_v", [x, q, sh], [ca.densify(g(x, q, sh))])
        zero = ca.Function(f"{name}_v0", [x, q, sh], [ca.DM.zeros(1, 1)])
        d = ct.derivatives()
        dv = ca.Function(f"{name}_dd", [x, q, sh], [ca.densify(o) for o in d(x, q, sh)])
        dz = ca.Function(f"{name}_d0", [x, q, sh], [ca.DM.zeros(1, 1), ca.DM.zeros(n, 1), ca.DM.zeros(n * n, 1)])
        out = (ca.Function.conditional(f"{name}_vc", [zero], dense), ca.Function.conditional(f"{name}_dc", [dz], dv))
        _CONDITIONALS[id(g)] = (g, ct.g_diff, *out)
        return out


class _Calls:
    """The MX side of a model's CallTerms for one parameter vector: the parameters of every call
    (one SX function of the parameter vector), then conditional calls of the value or of the
    derivatives; contributions summed."""

    def __init__(self, tag: str, par: ca.SX, calls: dict[str, CallTerm], hess: set[str]):
        self.calls, self.hess = calls, hess
        qs, acts = [], []
        for ct in calls.values():
            qs.extend(ct.qs)
            acts.extend(ct.active if ct.active is not None else [ca.SX(1)] * len(ct.qs))
        shared = [ca.densify(ca.vec(ct.shared)) for ct in calls.values()]  # once per term, not per call
        self.Q = ca.Function(f"{tag}_q", [par], [ca.densify(ca.vec(q)) for q in qs] + [ca.densify(a) for a in acts]
                             + shared)
        self.n_calls = len(qs)
        self._val = {name: _conditional(ct)[0] for name, ct in calls.items()}
        self._diff = {name: _conditional(ct)[1] for name, ct in calls.items()}

    def _each(self, par: ca.MX):
        out = self.Q(par)
        k = self.n_calls
        qs, acts, shared = out[:k], out[k:2 * k], out[2 * k:]
        i = 0
        for j, (name, ct) in enumerate(self.calls.items()):
            for _ in ct.qs:
                yield name, acts[i], qs[i], shared[j]
                i += 1

    def value(self, x: ca.MX, par: ca.MX, only: str | None = None) -> ca.MX:
        """Sum of the calls' values (of the term ``only``, if given)."""
        total = ca.MX(0)
        for name, a, q, sh in self._each(par):
            if only is None or name == only:
                total += self._val[name](a, x, q, sh)
        return total

    def derivatives(self, x: ca.MX, par: ca.MX, n: int) -> tuple[ca.MX, ca.MX, ca.MX]:
        """(value, gradient (n,), Hessian (n*n,)) summed over the calls (no Hessian for the
        names outside ``hess``)."""
        v, g, H = ca.MX(0), ca.MX.zeros(n, 1), ca.MX.zeros(n * n, 1)
        for name, a, q, sh in self._each(par):
            cv, cg, cH = self._diff[name](a, x, q, sh)
            v, g = v + cv, g + cg
            if name in self.hess:
                H = H + cH
        return v, g, H


def build_models(name: str, x: ca.SX, w: ca.SX, r: ca.SX, fs: list[ca.SX], running: dict,
                 rT: ca.SX, terminal: dict, simplex: tuple[int, int] | None = None,
                 linearised: tuple[str, ...] = (), theta: ca.SX | None = None) -> tuple[KnotModel, ...]:
    """Derive a family of knot models, one per dynamics in ``fs``, with one cost, one layout and
    one library (compiled when a solve first needs it): e.g. one model per mode for a problem
    whose modes are fixed, so that a knot evaluates only its own mode's dynamics (see
    :class:`OCP` ``models``). Arguments as :func:`build_model`."""
    n, m = x.numel(), w.numel()
    nr, nr_terminal = r.numel(), rT.numel()
    # run-time parameters: the compiled functions take them after r and after rT
    theta = ca.SX(0, 1) if theta is None else theta
    r, rT = ca.vertcat(r, theta), ca.vertcat(rT, theta)
    plain, calls = _split(running)
    plain_T, calls_T = _split(terminal)
    l = sum(plain.values()) if plain else ca.SX(0)
    lT = sum(plain_T.values()) if plain_T else ca.SX(0)
    lx, lw = ca.gradient(l, x), ca.gradient(l, w)
    lc = sum((v for k, v in plain.items() if k not in linearised), ca.SX(0))
    lcx, lcw = ca.gradient(lc, x), ca.gradient(lc, w)
    cost = [l, lx, lw, row_major(ca.jacobian(lcx, x)), row_major(ca.jacobian(lcw, x)),
            row_major(ca.jacobian(lcw, w))]
    sizes = [n, n * n, n * m, 1, n, m, n * n, m * n, m * m]
    names = ["f", "fx", "fw", "l", "lx", "lw", "lxx", "lwx", "lww"]
    offsets, o = {}, 0
    for nm, sz in zip(names, sizes):
        offsets[nm] = o
        o += sz
    offsets["end"] = o
    hess = {k for k in calls if k not in linearised}  # a linearised CallTerm: value and gradient
    run_calls = _Calls(f"{name}_run", r, calls, hess) if calls else None
    term_calls = _Calls(f"{name}_ter", rT, calls_T, set(calls_T)) if calls_T else None
    X, W, R = ca.MX.sym("x", n), ca.MX.sym("w", m), ca.MX.sym("r", r.numel())

    # rollout step pieces: the DDP control law w = clamp(wb + alpha k + K (x - xb))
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
    step_in = [x, xb, wb, k, K, alpha, lo, hi, r]

    sources, slots_of = [], []
    family = len(fs) > 1
    fx_nz, fw_nz = set(), set()  # the family's union: every model of an OCP skips the same zeros
    for i, f in enumerate(fs):
        sfx = str(i) if family else ""
        Jx, Jw = ca.jacobian(f, x), ca.jacobian(f, w)
        fx_nz.update(_nonzeros(Jx))
        fw_nz.update(_nonzeros(Jw))
        pieces = [f, row_major(Jx), row_major(Jw), *cost]
        fx_sub = ca.Function("fsub", [x, w, r], [f, l])
        xnext, lval = fx_sub(x, wn, r)
        if run_calls is None:
            diff = ca.Function(f"{name}_diff{sfx}", [x, w, r], [ca.densify(ca.vertcat(*pieces))])
            step = ca.Function(f"{name}_step{sfx}", step_in,
                               [ca.densify(xnext), ca.densify(wn), ca.densify(lval)])
        else:
            P = ca.Function(f"{name}_plain{sfx}", [x, w, r], [ca.densify(ca.vertcat(*pieces))])
            cv, cg, cH = run_calls.derivatives(X, R, n)
            add = ca.vertcat(ca.MX.zeros(offsets["l"], 1), cv, cg, ca.MX.zeros(m, 1), cH,
                             ca.MX.zeros(m * n + m * m, 1))
            diff = ca.Function(f"{name}_diff{sfx}", [X, W, R], [P(X, W, R) + add])
            law = ca.Function(f"{name}_law{sfx}", step_in, [ca.densify(xnext), ca.densify(wn), ca.densify(lval)])
            S_in = [ca.MX.sym(nm, v.sparsity()) for nm, v in
                    zip(("x", "xb", "wb", "k", "K", "alpha", "lo", "hi", "r"), step_in)]
            xn_, wn_, l_ = law(*S_in)
            step = ca.Function(f"{name}_step{sfx}", S_in, [xn_, wn_, l_ + run_calls.value(S_in[0], S_in[-1])])
        slots_of.append((len(sources), len(sources) + 1))
        sources += [diff, step]

    lTx = ca.gradient(lT, x)
    tpieces = ca.densify(ca.vertcat(lT, lTx, row_major(ca.jacobian(lTx, x))))
    if term_calls is None:
        tdiff = ca.Function(f"{name}_tdiff", [x, rT], [tpieces])
    else:
        XT, RT = ca.MX.sym("x", n), ca.MX.sym("rT", rT.numel())
        PT = ca.Function(f"{name}_tplain", [x, rT], [tpieces])
        cv, cg, cH = term_calls.derivatives(XT, RT, n)
        tdiff = ca.Function(f"{name}_tdiff", [XT, RT], [PT(XT, RT) + ca.vertcat(cv, cg, cH)])
    # named terms (plain ones in one SX function, CallTerms through the same calls as above)
    def named(tag, args, syms, plain_d, calls_d, calls_obj, names):
        if not names:
            return ca.Function(tag, syms, [ca.SX(0, 1)])
        if calls_obj is None:
            return ca.Function(tag, syms, [ca.vertcat(*plain_d.values())])
        MXs = [ca.MX.sym(f"a{i}", v.sparsity()) for i, v in enumerate(syms)]
        if plain_d:
            Pn = ca.Function(f"{tag}_plain", syms, [ca.densify(v) for v in plain_d.values()])
            pv = dict(zip(plain_d, Pn(*MXs) if len(plain_d) > 1 else [Pn(*MXs)]))
        else:
            pv = {}
        vals = [pv[k] if k in plain_d else calls_obj.value(MXs[0], MXs[-1], only=k) for k in names]
        return ca.Function(tag, MXs, [ca.vertcat(*vals)])

    tdiff_slot = len(sources)
    sources.append(tdiff)
    library = _Library(name, sources)
    terms_library = _Library(f"{name}_terms", [
        named(f"{name}_terms", None, [x, w, r], plain, calls, run_calls, list(running)),
        named(f"{name}_tterms", None, [x, rT], plain_T, calls_T, term_calls, list(terminal))])
    return tuple(KnotModel(name=f"{name}_m{i}" if family else name, n=n, m=m, nr=nr,
                           nr_terminal=nr_terminal, term_names=tuple(running),
                           terminal_term_names=tuple(terminal), simplex=simplex, library=library,
                           terms_library=terms_library, slots=(d, st, tdiff_slot), offsets=dict(offsets),
                           n_theta=theta.numel(), jacobian=(tuple(sorted(fx_nz)), tuple(sorted(fw_nz))))
                 for i, (d, st) in enumerate(slots_of))


def deferred_model(layout: KnotModel, name: str, build: Callable[[], KnotModel]) -> KnotModel:
    """The model ``build()`` returns, with the layout of ``layout`` (which it must have), built
    only when one of its functions is first needed: for a model that fixes an OCP's layout and
    serves CasADi's mapped fallback while the knots call ``models`` (see :class:`OCP`), so that
    a solve does not pay for its symbolic build (40 ms for box pushing's stage 2)."""
    made: list[KnotModel] = []

    def model() -> KnotModel:  # on the calling thread, under SYMBOLIC_LOCK (_Library)
        if not made:
            md = build()
            if not md.same_layout(layout) or md.slots != (0, 1, 2):
                raise ValueError(f"deferred_model: {name} does not have the layout it was given")
            made.append(md)
        return made[0]

    # its jacobian is unknown until it is built: None, so a kernel reading its rows skips nothing
    return replace(layout, name=name, jacobian=None, library=_Library(name, lambda: model().library.sources),
                   terms_library=_Library(f"{name}_terms", lambda: model().terms_library.sources),
                   slots=(0, 1, 2), offsets=dict(layout.offsets), _maps={}, _lock=threading.Lock())


def build_model(name: str, x: ca.SX, w: ca.SX, r: ca.SX, f: ca.SX, running: dict,
                rT: ca.SX, terminal: dict, simplex: tuple[int, int] | None = None,
                linearised: tuple[str, ...] = (), theta: ca.SX | None = None) -> KnotModel:
    """Derive a knot model (compiled when a solve first needs it).

    Args:
        x, w, r: SX symbols (n,), (m,), (nr,).
        f: next state (n,) in (x, w, r).
        running: named running-cost terms, scalars in (x, w, r), or :class:`CallTerm` (in x and r).
        rT: terminal parameter symbol; terminal: named terminal-cost terms in (x, rT) (or
            CallTerm in x and rT).
        simplex: slice of w constrained to the probability simplex (projected in the rollout).
        linearised: running terms whose Hessian is left out (concave terms such as the mode
            sparsity: their linearisation bounds them from above, so the DDP model stays convex
            and a step that decreases the model decreases the cost, as in majorise-minimise).
        theta: run-time parameters (SX symbols, e.g. a system's :attr:`HybridSystem.theta`) that
            f and the costs may use besides r and rT: the compiled functions take them after r
            and after rT, so one library serves every value. The model comes unbound; an OCP
            needs it bound (:meth:`KnotModel.bind`), and then appends the values itself.
    """
    return build_models(name, x, w, r, [f], running, rT, terminal, simplex, linearised, theta)[0]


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
        model: the knot model (every knot's, unless ``models`` is given: then it fixes the
            layout and is what CasADi's mapped fallback evaluates, e.g. an all-modes model).
        x0: (n,) initial state.
        params: (T, nr) per-knot parameters; terminal_params: (nr_terminal,).
        lower, upper: (T, m) bounds on w (may be +-inf).
        models: optional knot models with ``model``'s layout, one chosen per knot: knot t uses
            ``models[model_index[t]]`` when the models are called natively (e.g. one model per
            fixed mode, each evaluating only its own dynamics). They must compute what ``model``
            computes at those knots (same cost; same dynamics under the knot's parameters); the
            terminal cost is the first one's.
        model_index: (T,) ints in [0, len(models)).
        slack: optional function of the states (T+1, n) -> array of slacks that a barrier in the
            cost keeps positive (the cost is not finite where one is <= 0); the line search's
            fraction-to-boundary rule uses it (:class:`~chddp_opt.ddp.DDPOptions`), through its
            method ``max_step(xs, dx, tau)`` where it has one (the rule's bound along the
            linearised rollout dx, e.g. :class:`chddp_opt.stage2.RegionSlack`), else by a
            forward difference.
        knot_params, knot_terminal_params (derived): params and terminal_params followed by the
            model's bound run-time parameters (:meth:`KnotModel.knot_params`), what the
            compiled functions take.
    """

    model: KnotModel
    x0: np.ndarray
    params: np.ndarray
    terminal_params: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    models: tuple = ()
    model_index: np.ndarray | None = None
    slack: Callable[[np.ndarray], np.ndarray] | None = None
    knot_params: np.ndarray = field(init=False, repr=False)
    knot_terminal_params: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        md, T = self.model, self.params.shape[0]
        if self.params.shape != (T, md.nr) or self.lower.shape != (T, md.m) or self.upper.shape != (T, md.m):
            raise ValueError(f"OCP: params must be ({T}, {md.nr}) and bounds ({T}, {md.m})")
        if np.shape(self.terminal_params) != (md.nr_terminal,):
            raise ValueError(f"OCP: terminal_params must be ({md.nr_terminal},), got {np.shape(self.terminal_params)}")
        for name in ("x0", "params", "terminal_params", "lower", "upper"):
            a = np.array(getattr(self, name), float)
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        models = tuple(self.models)
        object.__setattr__(self, "models", models)
        if (self.model_index is None) != (not models):
            raise ValueError("OCP: models and model_index come together")
        if models:
            if not all(md.same_layout(other) for other in models):
                raise ValueError("OCP: every model in models needs the layout of model")
            index = np.array(self.model_index)
            if index.shape != (T,) or not np.issubdtype(index.dtype, np.integer) \
                    or (T and (index.min() < 0 or index.max() >= len(models))):
                raise ValueError(f"OCP: model_index must be ({T},) ints in [0, {len(models)})")
            index = index.astype(np.int64)
            index.setflags(write=False)
            object.__setattr__(self, "model_index", index)
            if any(other.theta != md.theta for other in models):
                raise ValueError("OCP: every model in models needs the run-time parameters of model")
        for name, v in (("knot_params", self.params), ("knot_terminal_params", self.terminal_params)):
            a = md.knot_params(v)  # ValueError when the model's run-time parameters are not bound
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
        """Named cost terms summed over the horizon (running) plus terminal terms (xs (T+1, n),
        ws (T, m)). The terms are the same for every model of ``models``: the first one's
        library evaluates them (knot by knot from numba where it is loaded)."""
        md = self.models[0] if self.models else self.model
        out: dict[str, float] = {}
        if md.term_names:
            fn = md.native_terms()
            if fn is not None:
                vals = native_terms(fn.address, fn.mem, np.zeros(max(1, fn.sz_iw), np.int64),
                                    np.zeros(max(1, fn.sz_w)), np.zeros(fn.sz_arg, np.int64),
                                    np.zeros(fn.sz_res, np.int64), _owned(xs), _owned(ws), _owned(self.knot_params),
                                    np.zeros((self.T, len(md.term_names)))).sum(axis=0)
            else:
                vals = np.asarray(md.terms_map(self.T)(xs[:-1].T, ws.T, self.knot_params.T)).sum(axis=1)
            out.update({k: float(v) for k, v in zip(md.term_names, vals)})
        if md.terminal_term_names:
            vals = np.asarray(md.terminal_terms(xs[-1], self.knot_terminal_params)).ravel()
            for k, v in zip(md.terminal_term_names, vals):
                out[k] = out.get(k, 0.0) + float(v)
        return out


def _owned(a: np.ndarray) -> np.ndarray:
    """a as a C-contiguous, writable float64 array (a itself when it already is one)."""
    a = np.asarray(a, float)
    return a if a.flags.c_contiguous and a.flags.writeable else np.array(a, order="C")


class OCPData:
    """Preallocated buffers of one solve of an :class:`OCP` (Crocoddyl's ``createData``).

    ``native``: the models' functions are called knot by knot from numba (``ctx``, one row per
    model, ``index``, knot t's row, and the work arrays below); otherwise through CasADi's mapped
    functions of ``ocp.model``. Either way the numbers are the same.
    """

    def __init__(self, ocp: OCP):
        md, T = ocp.model, ocp.T
        n, m, nr = md.n, md.m, md.nr + md.n_theta
        self.ocp = ocp
        triples = None
        if not FORCE_CASADI_MAPS:
            triples = [k.native() for k in (ocp.models or (md,))]
            if any(t is None for t in triples):
                triples = None
        self.native = triples is not None
        self.D = np.zeros((T, md.size))  # knot derivatives (module docstring layout)
        self.DT = np.zeros(1 + n + n * n)  # terminal l, l_x, l_xx
        # writable contiguous copies: the kernels take raw row addresses, and one array type
        # (numba types read-only arrays apart) means one compiled signature per kernel
        self.x0, self.params, self.terminal_params, self.lower, self.upper = (
            _owned(v) for v in (ocp.x0, ocp.knot_params, ocp.knot_terminal_params, ocp.lower, ocp.upper))
        self.index = (np.array(ocp.model_index, np.int64) if ocp.models and self.native
                      else np.zeros(T, np.int64))
        # the structural zeros of f_x and f_w in D, of the models that write it
        self.fxs, self.fws = jacobian_columns(n, m, (ocp.models or (md,)) if self.native else (md,))
        if self.native:
            self.ctx, self.iw, self.w, self.argv, self.resv = _work_arrays(triples)
            self._alpha = np.zeros(1)
            self._lbuf = np.zeros(1)
            self._DTbuf = np.zeros(1 + n + n * n)
            return
        self.ctx = np.zeros((1, 6), np.int64)  # address 0: kernels take D and DT as given
        self.iw, self.w = np.zeros(1, np.int64), np.zeros(1)
        self.argv, self.resv = np.zeros(1, np.int64), np.zeros(1, np.int64)
        self._diff = Evaluator(md.diff_map(T), [(T, n), (T, m), (T, nr)], [(T, md.size)])
        self._roll = Evaluator(md.rollout(T), [(n,), (T, n), (T, m), (T, m), (T, m, n), (T,), (T, m), (T, m),
                                               (T, nr)], [(T, n), (T, m), (T,)])
        self._term = Evaluator(md.terminal_diff, [(n,), (md.nr_terminal + md.n_theta,)], [(1 + n + n * n,)])
        for ev, i, val in ((self._diff, 2, ocp.knot_params), (self._roll, 0, ocp.x0), (self._roll, 6, ocp.lower),
                           (self._roll, 7, ocp.upper), (self._roll, 8, ocp.knot_params),
                           (self._term, 1, ocp.knot_terminal_params)):
            ev.args[i][...] = val

    def rollout(self, xs_bar: np.ndarray, ws_bar: np.ndarray, k: np.ndarray, K: np.ndarray,
                alpha: float) -> tuple[np.ndarray, np.ndarray, float]:
        """Closed-loop rollout w = clamp(ws_bar + alpha k + K (x - xs_bar)).

        xs_bar (T+1, n), ws_bar (T, m), k (T, m), K (T, m, n) C-contiguous. Returns xs (T+1, n),
        ws (T, m), total cost (fresh arrays; cost inf when not finite, and then the natively
        evaluated states after the first non-finite knot cost are NaN).
        """
        T, n, m = self.ocp.T, self.ocp.model.n, self.ocp.model.m
        if self.native:
            xs, ws = np.empty((T + 1, n)), np.empty((T, m))
            self._alpha[0] = alpha
            cost = native_rollout(self.ctx, self.index, self.iw, self.w, self.argv, self.resv, self.x0, xs_bar,
                                  ws_bar, k, K, self._alpha, self.lower, self.upper, self.params,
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
            native_derivatives(self.ctx, self.index, self.iw, self.w, self.argv, self.resv, xs, ws, self.params,
                               self.terminal_params, self.D, self.DT)
            return self.D, self.DT
        self._diff.args[0][...] = xs[:-1]
        self._diff.args[1][...] = ws
        self._term.args[0][...] = xs[-1]
        self.D[...] = self._diff()[0]
        self.DT[...] = self._term()[0]
        return self.D, self.DT
