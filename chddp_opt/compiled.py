"""CasADi functions compiled to C once and cached on disk.

Per-knot functions (dynamics, cost and their derivatives) are generated as C, compiled with the
system C compiler into a shared library named by a hash of the function, and loaded back with
``casadi.external``. A second run finds the library and does not recompile. Mapping over the horizon
(``Function.map``) happens on the loaded function, so one library serves every horizon length.

Where no C compiler is present the plain CasADi virtual machine is used (same results, slower) and
a one-line warning says so once.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import casadi as ca

_warned_no_compiler = False
_loaded: dict[str, ca.Function] = {}


def cache_dir() -> Path:
    """Folder of compiled libraries: ``$CHDDP_CACHE`` or ``~/.cache/chddp_opt``."""
    root = os.environ.get("CHDDP_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "chddp_opt")
    return Path(root) / f"casadi-{ca.__version__}"


def _compiler() -> str | None:
    for name in (os.environ.get("CC"), "gcc", "cc", "clang"):
        if name and shutil.which(name):
            return name
    return None


def compile_function(f: ca.Function) -> ca.Function:
    """Return ``f`` compiled to native code (cached on disk), or ``f`` itself without a compiler."""
    global _warned_no_compiler
    key = hashlib.sha256(f.serialize().encode()).hexdigest()[:20]
    if key in _loaded:
        return _loaded[key]
    cc = _compiler()
    if cc is None or os.environ.get("CHDDP_NO_COMPILE"):
        if not _warned_no_compiler:
            warnings.warn("chddp_opt: no C compiler found; using CasADi's virtual machine (slower)",
                          stacklevel=2)
            _warned_no_compiler = True
        _loaded[key] = f
        return f
    folder = cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    lib = folder / f"{f.name()}_{key}.so"
    if not lib.exists():
        with tempfile.TemporaryDirectory(dir=folder) as tmp:
            src_name = f"{f.name()}_{key}.c"
            gen = ca.CodeGenerator(src_name, {"with_header": False})
            gen.add(f)
            gen.generate(tmp + os.sep)
            out = Path(tmp) / "lib.so"
            subprocess.run([cc, "-O2", "-fPIC", "-shared", "-o", str(out), str(Path(tmp) / src_name), "-lm"],
                           check=True, capture_output=True)
            os.replace(out, lib)  # atomic: concurrent processes never load a half-written library
    g = ca.external(f.name(), str(lib))
    _loaded[key] = g
    return g
