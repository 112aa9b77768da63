"""The compiled loops of the pipeline, ahead of time or just in time.

The DDP backward pass and rollouts, the knot calls into the models' libraries, the seeds'
tangent prefilter and stage 2's region slack are numba kernels, each declared with
:func:`kernel` in the module it belongs to (:data:`MODULES`). ``make install``
(:func:`chddp_opt.bench.install_kernels`) compiles all of them, for every DDP size the
registered systems use, into one extension module (``numba.pycc``: generic x86-64 code, the GIL
released as the kernels' ``nogil`` asks) in the cache folder. A process that finds it calls it
and never imports numba: numba's import, its CPU target and its cache loads are 0.25 s of a
1.5 s ``chddp solve``.

Otherwise the kernels compile with numba just in time, as before (numba's on-disk cache): no
module (never built, or no C compiler), a stale one (its name carries a hash of the kernels'
source files, so any edit of them means numba until the next ``make install``), a damaged one
(a checksum, as for the model libraries), ``CHDDP_KERNELS=jit``, or a call the module has no
function for (a user's system of another size). The first such call switches the whole process
to numba: the module names that held a kernel are rebound to numba's dispatchers, so kernels
compiled later call each other as numba code. Both are the same numba code with the same flags
(no fast-math, no FMA contraction) and give the same bits (tested on the shipped problems).

The extension module does not check its arguments' types (numba's dispatcher would compile a
new signature). The callers pass arrays a solve owns (C-contiguous float64 or int64, which the
kernels' raw-address arithmetic needs anyway); with ``CHECK`` set (the tests) every call is
checked against the types it was built for.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import json
import operator
import os
import sys
import tempfile
import threading
import warnings
from collections.abc import Callable
from pathlib import Path

__all__ = ["kernel", "intrinsic", "prepare", "mode", "use_jit", "build", "library_path", "MODULES", "CHECK"]

#: the modules that declare kernels: the extension module holds all of theirs, and its name
#: hashes their source files (and this one's)
MODULES = ("models", "ddp", "seeds", "stage2")
#: check every call of the extension module's functions against the types it was built for
#: (set before the first kernel call)
CHECK = False

_registry: list = []  # every Kernel and Intrinsic, in definition order
_lock = threading.RLock()
_state: dict = {"mode": None, "module": None, "kinds": {}}
_recorded: list | None = None  # (kernel, args) while build() collects its exports


class Kernel:
    """A numba kernel: called like the function, through the extension module or numba.

    sizes: the names of the arguments whose lengths are compile-time constants (the DDP
    kernels' ``nshape, mshape``, see :func:`chddp_opt.ddp._dims`): the extension module holds
    one function per size, those the warm-ups :func:`prepare`."""

    def __init__(self, py_func, options: dict, sizes: tuple[str, ...]):
        self.py_func = py_func
        self.options = options
        names = py_func.__code__.co_varnames[:py_func.__code__.co_argcount]
        self.sizes = tuple(names.index(s) for s in sizes)
        # the size key of a call: the size arguments themselves (tuples of zeros), read in C
        self._key = operator.itemgetter(*self.sizes) if len(self.sizes) > 1 else (
            (lambda a, i=self.sizes[0]: (a[i],)) if self.sizes else (lambda a: ()))
        self.__name__, self.__qualname__ = py_func.__name__, py_func.__qualname__
        self.__module__, self.__doc__ = py_func.__module__, py_func.__doc__
        self.dispatcher = None  # numba's, once the process uses numba
        self._aot: dict[tuple, Callable] = {}  # size key -> the extension module's function
        self._fixed = None  # the function every call goes to, once known

    def __repr__(self) -> str:
        return f"<kernel {self.__module__}.{self.__name__}>"

    def __call__(self, *args):
        f = self._fixed
        if f is None:
            f = self._aot.get(self._key(args)) or self._select(args)
        return f(*args)

    def _select(self, args) -> Callable:
        _resolve()
        if self._fixed is None:
            f = self._aot.get(self._key(args))
            if f is not None:
                return f
            use_jit()
        return self._fixed

    def _prepare(self, args) -> None:
        if _recorded is not None:
            _recorded.append((self, args))
            return
        _resolve()
        if self.dispatcher is None and self._key(args) in self._aot:
            return
        use_jit()
        import numba

        self.dispatcher.compile(tuple(numba.typeof(a) for a in args))


class Intrinsic:
    """A numba intrinsic (``numba.extending.intrinsic``), made when the process uses numba; its
    typing function imports what it needs itself."""

    def __init__(self, py_func):
        self.py_func = py_func
        self.__name__, self.__module__ = py_func.__name__, py_func.__module__
        self.dispatcher = None

    def __call__(self, *args):
        raise TypeError(f"{self.__name__} is callable from numba kernels only")


def kernel(*, sizes: tuple[str, ...] = (), **options):
    """Declare a numba kernel (``options``: ``numba.njit``'s; ``sizes``: see :class:`Kernel`)."""

    def wrap(fn):
        k = Kernel(fn, options, sizes)
        with _lock:
            _registry.append(k)
            if _state["mode"] == "jit":  # declared after the switch: numba's at once
                k.dispatcher = k._fixed = _numba_kernel(k)
                return k.dispatcher
            if _state["mode"] == "aot":
                _attach(k)
        return k

    return wrap


def intrinsic(fn):
    """Declare a numba intrinsic (see :class:`Intrinsic`)."""
    k = Intrinsic(fn)
    with _lock:
        _registry.append(k)
        if _state["mode"] == "jit":
            k.dispatcher = _numba_kernel(k)
            return k.dispatcher
    return k


def prepare(fn, *args) -> None:
    """Have kernel ``fn`` ready for arguments like ``args`` (their types and sizes): nothing when
    the extension module has it, else numba compiles it or loads it from its cache. While
    :func:`build` collects its exports, records them instead. ``fn``: the kernel, or the numba
    dispatcher its module's name is bound to once the process uses numba."""
    for k in _registry:
        if isinstance(k, Kernel) and (fn is k or (fn is not None and fn is k.dispatcher)):
            return k._prepare(args)
    raise TypeError(f"{fn!r} is not a kernel")


def mode() -> str:
    """``"aot"`` (the extension module) or ``"jit"`` (numba), resolving it now if needed."""
    _resolve()
    return _state["mode"]


# ----------------------------------------------------------------------------------------------
# the extension module: its name, loading it


def _key() -> str:
    """Hash of what the extension module is built from: the kernels' source files and this one,
    and the Python and numpy it is built for."""
    import numpy as np

    h = hashlib.sha256(f"{sys.version}|{np.__version__}".encode())
    here = Path(__file__).resolve()
    for name in (*MODULES, "kernels"):
        h.update(here.with_name(f"{name}.py").read_bytes())
    return h.hexdigest()[:16]


def library_path() -> Path:
    """Where this code's extension module is (or would be built): ``CACHE/kernels/_kernels_HASH``
    (``CACHE``: ``$CHDDP_CACHE`` or ``~/.cache/chddp_opt``)."""
    from .compiled import cache_dir

    return cache_dir().parent / "kernels" / f"_kernels_{_key()}{importlib.machinery.EXTENSION_SUFFIXES[0]}"


def sweep(keep: int = 4) -> list[str]:
    """Remove the extension modules (with their checksum and kinds files) of other versions of
    the kernels' source from the cache folder, all but the ``keep`` newest; this code's module
    stays. Returns the names removed. (A process that loaded one keeps its mapping: removing
    the file does not unload it.)"""
    from .compiled import _sidecar

    here = library_path()
    folder = here.parent
    if not folder.is_dir():
        return []
    suffix = importlib.machinery.EXTENSION_SUFFIXES[0]
    modules = sorted((p for p in folder.glob(f"_kernels_*{suffix}") if p != here),
                     key=lambda p: p.stat().st_mtime, reverse=True)
    removed = []
    for p in modules[max(0, keep - 1):]:  # this code's module counts as one of the kept
        for f in (p, _kinds_file(p), _sidecar(p)):
            try:
                f.unlink()
            except FileNotFoundError:
                pass
        removed.append(p.name)
    return removed


def _kinds_file(path: Path) -> Path:
    return path.with_name(path.name + ".kinds.json")


def _export_name(k: Kernel, key: tuple) -> str:
    return "__".join([k.__module__.rsplit(".", 1)[-1], k.__name__.lstrip("_"), *map(str, key)])


def _kinds(args) -> list:
    """What an exported function assumes of its arguments: dtype, ndim, C order and writability of
    each array, the type of each scalar, the length of each tuple (JSON-like)."""
    return [[a.dtype.str, a.ndim, bool(a.flags.c_contiguous), bool(a.flags.writeable)] if hasattr(a, "flags")
            else [type(a).__name__, len(a)] if isinstance(a, tuple) else type(a).__name__ for a in args]


def _checked(f: Callable, name: str, want: list) -> Callable:
    def call(*args):
        got = _kinds(args)
        if got != want:
            raise TypeError(f"kernel {name}: arguments {got} do not match the exported {want}")
        return f(*args)

    return call


def _load():
    """The extension module, or None (none built for this code, damaged, or not loadable)."""
    from .compiled import CompiledCodeWarning, _intact

    path = library_path()
    if not path.exists():
        return None
    if not _intact(path):
        warnings.warn(f"chddp_opt: the kernels' library {path} is damaged; numba compiles them "
                      "instead (`make install` rebuilds it)", CompiledCodeWarning, stacklevel=5)
        return None
    try:
        spec = importlib.util.spec_from_file_location(path.name.split(".")[0], path)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        if CHECK:
            _state["kinds"] = json.loads(_kinds_file(path).read_text())
    except Exception as e:  # noqa: BLE001 - any failure means numba instead
        warnings.warn(f"chddp_opt: cannot load the kernels' library {path} ({type(e).__name__}: {e}); "
                      "numba compiles them instead", CompiledCodeWarning, stacklevel=5)
        return None
    return mod


def _attach(k) -> None:
    """k's functions in the loaded extension module."""
    if not isinstance(k, Kernel):
        return
    mod, kinds = _state["module"], _state["kinds"]
    prefix = _export_name(k, ())
    for attr in dir(mod):
        if attr == prefix or attr.startswith(prefix + "__"):
            f = getattr(mod, attr)
            key = tuple((0,) * int(v) for v in attr[len(prefix):].split("__")[1:])
            k._aot[key] = _checked(f, attr, kinds[attr]) if CHECK else f
    if not k.sizes and () in k._aot:
        k._fixed = k._aot[()]


def _resolve() -> None:
    if _state["mode"] is not None:
        return
    with _lock:
        if _state["mode"] is not None:
            return
        mod = None if os.environ.get("CHDDP_KERNELS") == "jit" else _load()
        if mod is None:
            use_jit()
            return
        _state["module"] = mod
        for k in _registry:
            _attach(k)
        _state["mode"] = "aot"


# ----------------------------------------------------------------------------------------------
# numba


def _load_numba_target() -> None:
    """Load numba's CPU target now (its first cached kernel would) without the BLAS probe in it:
    the probe imports scipy.linalg, 0.2 s of a ``chddp solve``, only to learn whether ``np.dot``
    could call BLAS, and no kernel here calls BLAS (their loops are explicit). Numba code that
    calls ``np.dot`` later imports it then as usual; only numba's ``np.correlate`` and
    ``np.convolve`` keep their plain loops in this process."""
    probe = "scipy.linalg.cython_blas"
    if "numba.np.arraymath" in sys.modules or probe in sys.modules:
        return  # loaded already, or BLAS is there anyway
    sys.modules[probe] = None  # importing it raises ImportError: numba records "no BLAS"
    try:
        from numba.core.registry import cpu_target

        cpu_target.target_context.refresh()
    finally:
        if sys.modules.get(probe, 0) is None:
            del sys.modules[probe]


def _numba_kernel(k):
    import numba
    from numba.extending import intrinsic as numba_intrinsic

    return numba_intrinsic(k.py_func) if isinstance(k, Intrinsic) else numba.njit(**k.options)(k.py_func)


def use_jit() -> None:
    """Switch this process to numba for every kernel (see the module docstring); idempotent."""
    with _lock:
        if _state["mode"] == "jit":
            return
        _load_numba_target()
        for k in _registry:
            if k.dispatcher is None:
                k.dispatcher = _numba_kernel(k)
        ours = {id(k): k for k in _registry}
        for name, module in list(sys.modules.items()):
            if name.startswith("chddp_opt") and module is not None:
                for attr, v in list(vars(module).items()):
                    if v is not None and ours.get(id(v)) is v:
                        setattr(module, attr, v.dispatcher)
        for k in _registry:
            if isinstance(k, Kernel):
                k._fixed = k.dispatcher
        _state["mode"] = "jit"


# ----------------------------------------------------------------------------------------------
# building the extension module


def build(prepare_all: Callable[[], None], path: Path | None = None) -> Path:
    """Compile into the extension module at ``path`` (default :func:`library_path`) every kernel
    for the arguments ``prepare_all()`` passes to :func:`prepare` (the warm-ups), published
    atomically with its checksum and its argument kinds; returns the path. Switches this process
    to numba (the exports call each other as dispatchers). Needs numba's ``pycc`` and a C
    compiler; raises when either fails."""
    global _recorded
    import numba
    import numba.pycc.compiler as pycc_compiler
    from numba.pycc import CC

    from .compiled import _digest, _sidecar

    path = Path(path or library_path())
    use_jit()
    with _lock:
        _recorded = []
        try:
            prepare_all()
            recorded = _recorded
        finally:
            _recorded = None
    exports: dict[str, tuple[Kernel, tuple]] = {}
    for k, args in recorded:
        exports.setdefault(_export_name(k, tuple(len(v) for v in k._key(args))), (k, args))
    options = {k.py_func: k.options for k, _ in exports.values()}
    plain = pycc_compiler.compile_extra

    def compile_extra(typingctx, targetctx, func, args, return_type, flags, *rest, **kw):
        flags = flags.copy()
        flags.release_gil = True  # the kernels' nogil: the pipeline's threads run them at once
        if func in options:
            flags.nrt = options[func].get("_nrt", True)
        return plain(typingctx, targetctx, func, args, return_type, flags, *rest, **kw)

    name = path.name.split(".")[0]
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=path.parent, prefix="tmp-build-") as tmp:
        cc = CC(name, source_module=sys.modules[__name__])
        cc.output_dir = tmp
        cc.target_cpu = ""  # generic x86-64: portable, and measured as fast as the host's here
        for export, (k, args) in exports.items():
            cc.export(export, tuple(numba.typeof(a) for a in args))(k.py_func)
        pycc_compiler.compile_extra = compile_extra
        try:
            cc.compile()
        finally:
            pycc_compiler.compile_extra = plain
        built = Path(tmp) / cc.output_file
        kinds, side = Path(tmp) / "kinds.json", Path(tmp) / "sha256"
        kinds.write_text(json.dumps({e: _kinds(args) for e, (_, args) in exports.items()}))
        side.write_text(_digest(built))
        os.replace(kinds, _kinds_file(path))
        os.replace(side, _sidecar(path))  # the checksum before the library: one without it is not loaded
        os.replace(built, path)
    return path
