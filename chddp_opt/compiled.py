"""CasADi functions compiled to C once and cached on disk, a cache that heals itself.

Per-knot functions (dynamics, cost and their derivatives) are generated as C, compiled with the
system C compiler into a shared library named by a hash of the functions, and loaded back with
``casadi.external``. A second run finds the library and does not recompile. Mapping over the horizon
(``Function.map``) happens on the loaded function, so one library serves every horizon length.
:func:`compile_functions` puts several functions (a knot model's derivatives, rollout step and
terminal derivatives) in one library: one compiler run per model, and subfunctions they share
(a cost term called by several of them) are emitted once. Libraries are built at ``-O3``
(:data:`OPT_FLAGS`). ``-O1`` compiles 1.7x faster (SPEC 8 measured it as fast as ``-O2`` when
CasADi's virtual machine called the functions); since the kernels call them knot by knot and
``make install`` builds the shipped systems' libraries, ``-O3`` with ``-fno-math-errno`` (sqrt
inlined: the same correctly rounded result, errno unused) gives warm solves of the 9 shipped
problems 0.91-0.98x the time (median 0.95) with the same bits on 81 problems, for 13.4 s
instead of 7.6 s of install and 1.75x the compile time of a user's own system at its first
solve. No ``-march``: the host's FMA contraction would change the bits (and the libraries
would not run elsewhere). ``-fno-semantic-interposition`` lets the compiler inline the small
helpers CasADi emits as exported functions (``casadi_sq``, ``casadi_fmax``), which were
otherwise called through the PLT: 147 such calls in box pushing's stage-2 library, 5 % of the
samples of a T = 1600 solve; a T = 1600 solve on one thread takes 0.87-0.90x the time, with
the same bits (the same operations, inlined) and the same compile time. The flags are part of
a library's name, so changing them rebuilds.

What can go wrong, and what happens then (each at most one warning line, ``CompiledCodeWarning``):

* **Damaged library** (truncated, emptied, garbage, bit flips): every library has a checksum file
  beside it (``NAME.so.sha256``); a library whose bytes do not match it, or whose ELF segments
  reach past the end of the file, is never handed to ``dlopen`` (mapping a truncated library
  kills the process with SIGBUS) and is rebuilt. A library that loads is also evaluated once on a
  fixed random input and compared with CasADi's virtual machine; a wrong answer means rebuild.
* **Compiler missing, failing or lying** (exits 0 but writes garbage): the output is verified the
  same way *before* it enters the cache; if it fails, the function runs on CasADi's virtual
  machine (same results, slower) and nothing is cached.
* **Cache folder not writable** (read-only, or ``HOME`` is a file or read-only): libraries are
  built in a private temporary folder removed at exit; if there is none, the virtual machine.
* **Interrupted builds**: each build works in its own ``tmp-build-*`` folder inside the cache
  and publishes by ``os.replace`` (checksum first, then library), so concurrent first runs on one
  empty cache never see half a library; build folders older than ``STALE_BUILD_SECONDS`` (left by
  a killed process) are swept.
"""

from __future__ import annotations

import atexit
import hashlib
import os
import re
import shutil
import struct
import subprocess
import tempfile
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

import casadi as ca
import numpy as np

from .threads import on_caller

__all__ = ["compile_function", "compile_functions", "library_of", "cache_dir", "writable_folder",
           "CompiledCodeWarning", "STALE_BUILD_SECONDS", "OPT_FLAGS", "UNUSED_DAYS", "sweep_unused"]

#: build folders in the cache older than this (seconds) belong to a dead process and are removed
STALE_BUILD_SECONDS = 3600.0
#: a compiler taking longer than this (seconds) on one function counts as failed
COMPILE_TIMEOUT = 600.0
#: ``make install`` removes the libraries no process has loaded for this many days (sweep_unused)
UNUSED_DAYS = 30.0
_BUILD_PREFIX = "tmp-build-"
#: optimisation flags of every build (``CHDDP_CFLAGS``, space separated, replaces them)
OPT_FLAGS: tuple[str, ...] = ("-O3", "-fno-math-errno", "-fno-semantic-interposition")

_loaded: dict[str, list[ca.Function]] = {}
_paths: dict[int, tuple[ca.Function, str]] = {}  # id(loaded function) -> (it, its library's path)
_warned: set[str] = set()
_fallback: list[Path | None] = []  # [] = not made yet; [None] = none could be made


class CompiledCodeWarning(UserWarning):
    """Compiled code is not used as intended (one line: what happened and what is used instead)."""


class _BuildFailed(Exception):
    """The compiler failed or produced a library that does not compute the function."""


def cache_dir() -> Path:
    """Folder of compiled libraries: ``$CHDDP_CACHE`` or ``~/.cache/chddp_opt``."""
    root = os.environ.get("CHDDP_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "chddp_opt")
    return Path(root) / f"casadi-{ca.__version__}"


def _warn_once(kind: str, message: str) -> None:
    if kind not in _warned:
        _warned.add(kind)
        warnings.warn(message, CompiledCodeWarning, stacklevel=3)


def _compiler() -> str | None:
    for name in (os.environ.get("CC"), "gcc", "cc", "clang"):
        if name and shutil.which(name):
            return name
    return None


# --------------------------------------------------------------------------------------------
# checks made before a library is loaded, and after
# --------------------------------------------------------------------------------------------

def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _sidecar(lib: Path) -> Path:
    return lib.with_name(lib.name + ".sha256")


def _elf_complete(path: Path) -> bool:
    """True when ``path`` is an ELF file whose loadable segments and section table lie inside it.

    ``dlopen`` maps segments with mmap; touching a page past the end of a truncated file raises
    SIGBUS, which no Python code can catch, so this must hold before loading. Non-ELF platforms
    (Mach-O, PE) are left to the checksum.
    """
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            head = fh.read(64)
            if head[:4] != b"\x7fELF":
                return not _is_elf_platform()
            is64, little = head[4] == 2, head[5] == 1
            end = "<" if little else ">"
            if is64:
                phoff, shoff = struct.unpack_from(end + "QQ", head, 32)
                phentsize, phnum, shentsize, shnum = struct.unpack_from(end + "HHHH", head, 54)
            else:
                phoff, shoff = struct.unpack_from(end + "II", head, 28)
                phentsize, phnum, shentsize, shnum = struct.unpack_from(end + "HHHH", head, 42)
            if phnum == 0 or phoff + phnum * phentsize > size or shoff + shnum * shentsize > size:
                return False
            fh.seek(phoff)
            table = fh.read(phnum * phentsize)
        for i in range(phnum):
            entry = table[i * phentsize:(i + 1) * phentsize]
            if is64:
                p_type, _, p_offset, _, _, p_filesz = struct.unpack_from(end + "IIQQQQ", entry)
            else:
                p_type, p_offset, _, _, p_filesz = struct.unpack_from(end + "IIIII", entry)
            if p_type == 1 and p_offset + p_filesz > size:  # PT_LOAD past the end
                return False
        return True
    except (OSError, struct.error):
        return False


def _is_elf_platform() -> bool:
    import sys
    return not (sys.platform == "darwin" or sys.platform.startswith("win"))


def _intact(lib: Path) -> bool:
    """The library matches its checksum file and is structurally complete (safe to dlopen)."""
    try:
        want = _sidecar(lib).read_text().strip()
        return bool(want) and _digest(lib) == want and _elf_complete(lib)
    except OSError:
        return False


def _probe(f: ca.Function) -> list[ca.DM]:
    """Fixed pseudo-random inputs for ``f`` (the same in every process)."""
    rng = np.random.default_rng(20240611)
    return [ca.DM(f.sparsity_in(i), rng.uniform(-0.9, 0.9, f.nnz_in(i))) for i in range(f.n_in())]


def _agrees(g: ca.Function, f: ca.Function) -> bool:
    """``g`` computes what ``f`` computes on the probe input (NaN where f has NaN)."""
    try:
        if g.n_in() != f.n_in() or g.n_out() != f.n_out():
            return False
        args = _probe(f)
        want, got = f.call(args), g.call(args)
        for a, b in zip(want, got):
            a, b = np.asarray(ca.DM(a).full(), float), np.asarray(ca.DM(b).full(), float)
            if a.shape != b.shape:
                return False
            scale = 1.0 + float(np.max(np.abs(a[np.isfinite(a)]), initial=0.0))
            if not np.allclose(a, b, rtol=1e-8, atol=1e-10 * scale, equal_nan=True):
                return False
        return True
    except Exception:  # noqa: BLE001 - any failure of the library means: do not use it
        return False


def _load(lib: Path, fs: list[ca.Function]) -> list[ca.Function] | None:
    """The verified functions ``fs`` from ``lib``, or None (not loaded, or any of them computes
    something else)."""
    out = []
    for f in fs:
        try:
            g = ca.external(f.name(), str(lib))
        except Exception:  # noqa: BLE001 - casadi raises RuntimeError on any dlopen failure
            return None
        if not _agrees(g, f):
            return None
        out.append(g)
    for g in out:
        _paths[id(g)] = (g, str(lib))
    return out


def library_of(f: ca.Function) -> str | None:
    """Path of the shared library the loaded function ``f`` comes from, or None (a CasADi
    function on the virtual machine). Functions loaded here are looked up; others (``External``
    functions made elsewhere) are read from their serialised form, which names the library."""
    hit = _paths.get(id(f))
    if hit is not None and hit[0] is f:
        return hit[1]
    if f.class_name() != "External":
        return None
    s = f.serialize()
    # CasADi's text serialisation writes each byte as two letters 'a' + nibble, low nibble first
    raw = bytes(((ord(s[i + 1]) - 97) << 4) | (ord(s[i]) - 97) for i in range(0, len(s) - 1, 2))
    paths = [p.decode() for p in re.findall(rb"[ -~]{4,}", raw) if p.endswith((b".so", b".dylib", b".dll"))]
    return paths[-1] if paths else None


# --------------------------------------------------------------------------------------------
# building
# --------------------------------------------------------------------------------------------

def _sweep(folder: Path) -> None:
    """Remove build folders left by killed processes (older than STALE_BUILD_SECONDS)."""
    now = time.time()
    try:
        entries = list(folder.iterdir())
    except OSError:
        return
    for p in entries:
        if not p.name.startswith("tmp"):
            continue
        try:
            if now - p.stat().st_mtime < STALE_BUILD_SECONDS:
                continue  # possibly another process's build in progress
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink()
        except OSError:
            pass


def _mark_used(lib: Path) -> None:
    """The checksum file's time becomes the library's last use (what :func:`sweep_unused`
    reads); nothing happens in a read-only cache."""
    try:
        os.utime(_sidecar(lib))
    except OSError:
        pass


def sweep_unused(days: float = UNUSED_DAYS) -> list[str]:
    """Remove the compiled libraries (with their checksum files) that no process has loaded or
    built for ``days`` days: in the cache folder and in those of other CasADi versions
    (``casadi-*`` beside it), whose libraries this version never loads. Earlier releases'
    libraries, or those of other flags, would otherwise stay forever (every edit of a model
    or of the flags names a new library). A library loaded by this process stays. Returns
    the names removed; ``make install`` runs it."""
    home = cache_dir()
    now = time.time()
    in_use = {Path(path).name for _, path in _paths.values()}
    removed = []
    folders = [home] + sorted(p for p in home.parent.glob("casadi-*") if p != home)
    for folder in folders:
        try:
            libs = [p for p in folder.iterdir() if p.suffix in (".so", ".dylib", ".dll")]
        except OSError:
            continue
        for lib in libs:
            side = _sidecar(lib)
            try:
                last = (side if side.exists() else lib).stat().st_mtime
                if now - last < days * 86400.0 or (folder == home and lib.name in in_use):
                    continue
                lib.unlink()
                side.unlink(missing_ok=True)
                removed.append(lib.name)
            except OSError:
                continue
        if folder != home:
            try:
                folder.rmdir()  # only when nothing is left in it
            except OSError:
                pass
    return removed


def _flags() -> list[str]:
    env = os.environ.get("CHDDP_CFLAGS")
    return env.split() if env else list(OPT_FLAGS)


def _build(fs: ca.Function | Sequence[ca.Function], folder: Path, lib: Path, cc: str):
    """Compile ``fs`` (one function or several, into one library) in a private folder under
    ``folder``, verify every function, publish the library as ``lib``. Returns the loaded
    function (or the list, for a list).

    Raises OSError when ``folder`` is not writable, _BuildFailed when the compiler fails or its
    output does not compute ``fs``.
    """
    single = isinstance(fs, ca.Function)
    fs = [fs] if single else list(fs)
    folder.mkdir(parents=True, exist_ok=True)
    _sweep(folder)
    with tempfile.TemporaryDirectory(dir=folder, prefix=_BUILD_PREFIX) as tmp:
        src_name = lib.stem + ".c"
        gen = ca.CodeGenerator(src_name, {"with_header": False})
        for f in fs:
            gen.add(f)
        gen.generate(tmp + os.sep)
        # a unique file name per build: dlopen returns an already-open library by name, so a
        # rebuilt library must not be loaded from the path of a damaged one in this process
        out = Path(tmp) / lib.name
        try:
            proc = subprocess.run([cc, *_flags(), "-fPIC", "-shared", "-o", str(out), str(Path(tmp) / src_name),
                                   "-lm"], capture_output=True, text=True, timeout=COMPILE_TIMEOUT)
        except (OSError, subprocess.TimeoutExpired) as e:
            raise _BuildFailed(f"{cc} could not run ({type(e).__name__})") from None
        if proc.returncode != 0:
            first = (proc.stderr.strip().splitlines() or [f"exit {proc.returncode}"])[0][:120]
            raise _BuildFailed(f"{cc} failed: {first}")
        if not out.is_file() or not _elf_complete(out):
            raise _BuildFailed(f"{cc} wrote no usable library")
        gs = _load(out, fs)
        if gs is None:
            raise _BuildFailed(f"the library {cc} built does not compute {', '.join(f.name() for f in fs)}")
        side = Path(tmp) / "sum"
        side.write_text(_digest(out) + "\n")
        for p in (out, side):
            os.chmod(p, 0o644)
        # checksum first, then the library: a reader that sees the library sees its checksum
        os.replace(side, _sidecar(lib))
        os.replace(out, lib)
    return gs[0] if single else gs


def _fallback_dir() -> Path | None:
    """A private temporary cache folder for this process (removed at exit), or None."""
    if not _fallback:
        try:
            d = Path(tempfile.mkdtemp(prefix="chddp_opt-cache-"))
            atexit.register(shutil.rmtree, d, True)
            _fallback.append(d)
        except OSError:
            _fallback.append(None)
    return _fallback[0]


def compile_function(f: ca.Function) -> ca.Function:
    """Return ``f`` compiled to native code (cached on disk), or ``f`` itself (virtual machine)
    when no working compiler or writable folder exists; see the module docstring."""
    return compile_functions([f])[0]


def compile_functions(fs: Sequence[ca.Function], name: str | None = None) -> list[ca.Function]:
    """The functions ``fs`` compiled into one shared library (cached on disk, named ``name``,
    default the first function's name, plus a hash of all of them), in order; or ``fs``
    themselves (virtual machine) when no working compiler or writable folder exists. Function
    names must be distinct. See the module docstring for what happens when something fails."""
    fs = list(fs)
    if not fs:
        return []
    if len({f.name() for f in fs}) != len(fs):
        raise ValueError("compile_functions: function names must be distinct")
    blob = fs[0].serialize() if len(fs) == 1 else "\n".join(f.name() + "=" + f.serialize() for f in fs)
    key = hashlib.sha256((" ".join(_flags()) + "\n" + blob).encode()).hexdigest()[:20]
    if key in _loaded:
        return list(_loaded[key])
    cc = _compiler()
    if cc is None or os.environ.get("CHDDP_NO_COMPILE"):
        _warn_once("no compiler", "chddp_opt: no C compiler found; using CasADi's virtual machine (slower)")
        _loaded[key] = fs
        return list(fs)
    home = cache_dir()
    lib_name = f"{name or fs[0].name()}_{key}.so"
    lib = home / lib_name
    if lib.exists():
        gs = _load(lib, fs) if _intact(lib) else None
        if gs is not None:
            _mark_used(lib)
            _loaded[key] = gs
            return list(gs)
        _warn_once("damaged", f"chddp_opt: damaged compiled library {lib.name} in {home}; rebuilding it")
    # the thread that runs a pool of solves builds (threads.on_caller): a signal reaches it, and
    # it stops the compiler and removes the build folder
    gs = on_caller(lambda: _loaded.get(key) or _build_anywhere(fs, home, lib_name, cc))
    _loaded[key] = gs
    return list(gs)


def _build_anywhere(fs: list[ca.Function], home: Path, lib_name: str, cc: str) -> list[ca.Function]:
    """The library built in ``home`` or, where it is not writable, in this process's temporary
    folder; ``fs`` themselves (virtual machine) when neither works."""
    gs, compiler_failed = None, False
    for folder in (home, None):
        if folder is None:
            folder = _fallback_dir()
            if folder is None:
                break
            _warn_once("unwritable", f"chddp_opt: cache folder {home} is not writable; "
                                     f"compiling into a temporary folder for this run")
        try:
            gs = _build(fs, folder, folder / lib_name, cc)
            break
        except OSError:
            continue
        except _BuildFailed as e:
            _warn_once("compiler", f"chddp_opt: {e}; using CasADi's virtual machine (slower)")
            compiler_failed = True
            break
    if gs is None:
        if not compiler_failed:
            _warn_once("no folder", "chddp_opt: no writable folder for compiled code; "
                                    "using CasADi's virtual machine (slower)")
        gs = fs
    return gs


def writable_folder(name: str) -> Path | None:
    """``cache_dir() / name`` created and writable (IRIS cache, logs), else the same name in this
    process's temporary cache folder, else None."""
    for root in (cache_dir(), None):
        if root is None:
            tmp = _fallback_dir()
            if tmp is None:
                return None
            root = tmp
        folder = root / name
        try:
            folder.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=folder, prefix=".probe-"):
                pass
            return folder
        except OSError:
            continue
    return None


def iris_cache() -> str | None:
    """The IRIS region cache folder every command shares (:func:`writable_folder` ``"iris"``),
    or None when no folder is writable (regions are then computed every time)."""
    folder = writable_folder("iris")
    return None if folder is None else str(folder)
