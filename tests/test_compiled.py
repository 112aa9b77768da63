"""The compiled-code cache: reused across runs, and healing every damage of issue 10.

Each failure of the issue is reproduced first (a truncated, empty or garbage library, a failing or
lying compiler, an unwritable cache, a HOME that is a file, stale build folders, concurrent first
runs). Damage that could kill the process (SIGBUS on a truncated library) is exercised in a
subprocess, so a regression shows as a failed assertion on its exit status, not a dead pytest.
"""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from chddp_opt import compiled

PROBE_NAME = "cache_probe"


def _probe_function(name: str = PROBE_NAME) -> ca.Function:
    x = ca.SX.sym("x", 2)
    return ca.Function(name, [x], [ca.vertcat(ca.sin(x[0]) * x[1], x[0] ** 2)])


@pytest.fixture
def fresh(monkeypatch, tmp_path):
    """An empty cache in tmp_path and a process that has loaded nothing and warned nothing."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("CHDDP_CACHE", str(cache))
    monkeypatch.delenv("CHDDP_NO_COMPILE", raising=False)
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setattr(compiled, "_loaded", {})
    monkeypatch.setattr(compiled, "_warned", set())
    monkeypatch.setattr(compiled, "_fallback", [])
    return cache


def _new_process(monkeypatch) -> None:
    """Forget what this process loaded and warned about, as a new process would."""
    monkeypatch.setattr(compiled, "_loaded", {})
    monkeypatch.setattr(compiled, "_warned", set())


def _compile(f: ca.Function) -> tuple[ca.Function, list[str]]:
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        g = compiled.compile_function(f)
    return g, [str(m.message) for m in w if issubclass(m.category, compiled.CompiledCodeWarning)]


def _assert_computes(g: ca.Function, f: ca.Function) -> None:
    for v in ([0.3, -1.2], [2.0, 0.5]):
        np.testing.assert_allclose(np.asarray(g(v)).ravel(), np.asarray(f(v)).ravel(), rtol=1e-14)


def _libs(cache: Path) -> list[Path]:
    return sorted(cache.rglob("*.so"))


def _leftovers(cache: Path) -> list[str]:
    return sorted(p.name for p in cache.rglob("tmp*"))


def _script(tmp_path: Path, name: str, body: str) -> str:
    path = tmp_path / name
    path.write_text("#!/bin/sh\n" + body)
    path.chmod(0o755)
    return str(path)


# --------------------------------------------------------------------------------------------
# the cache works
# --------------------------------------------------------------------------------------------

def test_second_load_reuses_the_library(fresh, monkeypatch):
    f = _probe_function()
    g, warned = _compile(f)
    assert not warned
    libs = _libs(fresh)
    assert len(libs) == 1 and compiled._intact(libs[0])  # a checksum file beside it
    mtime = libs[0].stat().st_mtime_ns
    _new_process(monkeypatch)
    h, warned = _compile(f)
    assert not warned and h is not f
    assert _libs(fresh) == libs and libs[0].stat().st_mtime_ns == mtime  # not rebuilt
    _assert_computes(g, f)
    _assert_computes(h, f)
    assert _leftovers(fresh) == []
    assert stat.S_IMODE(libs[0].stat().st_mode) == 0o644


def test_without_compiler_falls_back_to_the_virtual_machine(fresh, monkeypatch):
    monkeypatch.setenv("CHDDP_NO_COMPILE", "1")
    f = ca.Function("vm_probe", [ca.SX.sym("x")], [ca.SX.sym("x") * 0 + 3])
    g, warned = _compile(f)
    assert g is f and len(warned) == 1 and "virtual machine" in warned[0]


# --------------------------------------------------------------------------------------------
# damaged libraries are rebuilt (issue 10: truncated -> bus error; empty/garbage -> traceback)
# --------------------------------------------------------------------------------------------

_CHILD = textwrap.dedent("""
    import warnings, numpy as np, casadi as ca
    from chddp_opt import compiled
    warnings.simplefilter("always")
    x = ca.SX.sym("x", 2)
    f = ca.Function("cache_probe", [x], [ca.vertcat(ca.sin(x[0]) * x[1], x[0] ** 2)])
    g = compiled.compile_function(f)
    print("native" if g is not f else "vm", float(g([0.3, -1.2])[0]))
""")


def _child(cache: Path, **env: str) -> subprocess.CompletedProcess:
    e = {**os.environ, "CHDDP_CACHE": str(cache), **env}
    e.pop("CHDDP_NO_COMPILE", None)
    return subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True, timeout=120, env=e)


def test_truncated_library_is_rebuilt_not_a_bus_error(tmp_path):
    cache = tmp_path / "cache"
    first = _child(cache)
    assert first.returncode == 0 and first.stdout.startswith("native"), first.stderr
    (lib,) = _libs(cache)
    data = lib.read_bytes()
    lib.write_bytes(data[: len(data) // 2])  # truncated: mmap past the end is SIGBUS
    second = _child(cache)
    assert second.returncode == 0, f"exit {second.returncode} (-7 is SIGBUS): {second.stderr}"
    assert second.stdout == first.stdout
    assert "damaged" in second.stderr and "Traceback" not in second.stderr
    assert lib.read_bytes() == data and compiled._intact(lib)  # healed
    third = _child(cache)
    assert third.returncode == 0 and "damaged" not in third.stderr and third.stdout == first.stdout


def _rewrite(lib: Path, data: bytes) -> None:
    """Replace the file's bytes through a new inode: this process still maps the old one, and
    changing a mapped library in place would crash it (the subprocess test above does that)."""
    lib.unlink()
    lib.write_bytes(data)


def _truncate(lib: Path) -> None:
    _rewrite(lib, lib.read_bytes()[:3000])


def _empty(lib: Path) -> None:
    _rewrite(lib, b"")


def _garbage(lib: Path) -> None:
    _rewrite(lib, os.urandom(lib.stat().st_size))


def _garbage_with_matching_checksum(lib: Path) -> None:
    _garbage(lib)
    compiled._sidecar(lib).write_text(compiled._digest(lib))  # passes the checksum, not dlopen


def _bit_flip(lib: Path) -> None:
    data = bytearray(lib.read_bytes())
    data[len(data) // 2] ^= 0xFF
    _rewrite(lib, bytes(data))


def _no_checksum(lib: Path) -> None:
    compiled._sidecar(lib).unlink()  # e.g. a library from before checksums


def _another_function(lib: Path) -> None:
    """A valid library with its checksum that computes something else (reused cache, bad key)."""
    x = ca.SX.sym("x", 2)
    other = ca.Function(PROBE_NAME, [x], [ca.vertcat(ca.cos(x[0]) * x[1], x[0] ** 3)])
    folder = lib.parent / "other"
    compiled._build(other, folder, folder / lib.name, compiled._compiler())
    _rewrite(lib, (folder / lib.name).read_bytes())
    shutil.copy(compiled._sidecar(folder / lib.name), compiled._sidecar(lib))
    shutil.rmtree(folder)


DAMAGE = [_truncate, _empty, _garbage, _garbage_with_matching_checksum, _bit_flip, _no_checksum,
          _another_function]


@pytest.mark.parametrize("damage", DAMAGE, ids=[d.__name__.strip("_") for d in DAMAGE])
def test_damaged_library_heals_on_the_next_run(fresh, monkeypatch, damage):
    f = _probe_function()
    _compile(f)
    (lib,) = _libs(fresh)
    damage(lib)
    _new_process(monkeypatch)
    g, warned = _compile(f)
    assert g is not f, "fell back to the virtual machine instead of rebuilding"
    _assert_computes(g, f)
    assert len(warned) == 1 and "damaged" in warned[0] and "\n" not in warned[0]
    assert compiled._intact(lib) and _leftovers(fresh) == []
    _new_process(monkeypatch)
    h, warned = _compile(f)  # healed: the run after loads it silently
    assert not warned
    _assert_computes(h, f)


# --------------------------------------------------------------------------------------------
# failing or lying compilers (issue 10: traceback, and the garbage stayed in the cache)
# --------------------------------------------------------------------------------------------

def _failing(tmp_path: Path) -> str:
    return _script(tmp_path, "cc_fails", "echo 'cc_fails: internal compiler error' >&2\nexit 1\n")


def _garbage_writer(tmp_path: Path) -> str:
    # finds the -o argument and writes garbage there, then claims success
    return _script(tmp_path, "cc_lies", 'while [ $# -gt 0 ]; do if [ "$1" = -o ]; then '
                                        'head -c 20000 /dev/urandom > "$2"; fi; shift; done\nexit 0\n')


def _wrong_code(tmp_path: Path) -> str:
    # a real library, valid ELF, computing cos where the function says sin
    real = shutil.which("gcc") or shutil.which("cc")
    return _script(tmp_path, "cc_wrong", f'exec {real} -Dsin=cos "$@"\n')


def _empty_writer(tmp_path: Path) -> str:
    return _script(tmp_path, "cc_empty", 'while [ $# -gt 0 ]; do if [ "$1" = -o ]; then '
                                         ': > "$2"; fi; shift; done\nexit 0\n')


COMPILERS = [_failing, _garbage_writer, _wrong_code, _empty_writer]


@pytest.mark.parametrize("bad_cc", COMPILERS, ids=[c.__name__.strip("_") for c in COMPILERS])
def test_bad_compiler_falls_back_to_the_virtual_machine_and_caches_nothing(fresh, monkeypatch, tmp_path,
                                                                           bad_cc):
    if bad_cc is _wrong_code and not (shutil.which("gcc") or shutil.which("cc")):
        pytest.skip("needs a real C compiler")
    monkeypatch.setenv("CC", bad_cc(tmp_path))
    f = _probe_function()
    g, warned = _compile(f)
    assert g is f  # the virtual machine
    assert len(warned) == 1 and "virtual machine" in warned[0] and "\n" not in warned[0], warned
    assert _libs(fresh) == [] and _leftovers(fresh) == []
    # the real compiler is back: the next run builds a real library
    monkeypatch.delenv("CC")
    _new_process(monkeypatch)
    h, warned = _compile(f)
    assert h is not f and not warned
    _assert_computes(h, f)
    assert len(_libs(fresh)) == 1


# --------------------------------------------------------------------------------------------
# unwritable cache, HOME a file (issue 10: traceback)
# --------------------------------------------------------------------------------------------

def _unwritable(tmp_path: Path) -> Path:
    """A folder this process cannot create files in (chmod for users; a sysfs path for root)."""
    d = tmp_path / "readonly"
    d.mkdir()
    d.chmod(0o500)
    try:
        (d / "probe").touch()
    except OSError:
        return d / "cache"
    d.chmod(0o700)
    alt = Path("/sys/chddp_opt_cache_probe")
    try:
        alt.mkdir()
    except OSError:
        return alt / "cache"
    alt.rmdir()
    pytest.skip("no unwritable folder can be made here")


@pytest.mark.parametrize("how", ["read_only_cache", "home_is_a_file", "cache_under_a_file"])
def test_unwritable_cache_falls_back_to_a_temporary_folder(fresh, monkeypatch, tmp_path, how):
    if how == "read_only_cache":
        monkeypatch.setenv("CHDDP_CACHE", str(_unwritable(tmp_path)))
    elif how == "home_is_a_file":
        home = tmp_path / "home"
        home.write_text("not a folder")
        monkeypatch.delenv("CHDDP_CACHE")
        monkeypatch.setenv("HOME", str(home))
    else:
        (tmp_path / "file").write_text("")
        monkeypatch.setenv("CHDDP_CACHE", str(tmp_path / "file" / "cache"))
    f, f2 = _probe_function(), _probe_function("cache_probe_two")
    g, warned = _compile(f)
    g2, warned2 = _compile(f2)
    assert g is not f and g2 is not f2  # still compiled, in a temporary folder
    _assert_computes(g, f)
    assert len(warned) == 1 and "not writable" in warned[0] and "\n" not in warned[0]
    assert warned2 == []  # one line per process, not per function
    (tmp,) = compiled._fallback
    assert tmp is not None and len(list(tmp.glob("*.so"))) == 2


def test_no_writable_folder_at_all_uses_the_virtual_machine(fresh, monkeypatch, tmp_path):
    (tmp_path / "file").write_text("")
    monkeypatch.setenv("CHDDP_CACHE", str(tmp_path / "file" / "cache"))
    monkeypatch.setattr(compiled, "_fallback", [None])  # TMPDIR unusable as well
    f = _probe_function()
    g, warned = _compile(f)
    assert g is f and len(warned) == 1 and "virtual machine" in warned[0]


def test_read_only_cache_with_a_good_library_is_used(fresh, monkeypatch):
    f = _probe_function()
    _compile(f)
    (lib,) = _libs(fresh)
    fresh.chmod(0o500)
    lib.parent.chmod(0o500)
    try:
        _new_process(monkeypatch)
        g, warned = _compile(f)
    finally:
        lib.parent.chmod(0o755)
        fresh.chmod(0o755)
    assert g is not f and not warned


# --------------------------------------------------------------------------------------------
# build folders: swept when stale, never left by a concurrent first run
# --------------------------------------------------------------------------------------------

def test_stale_build_folders_are_swept(fresh):
    folder = compiled.cache_dir()
    folder.mkdir(parents=True)
    old, recent = folder / "tmp-build-dead", folder / "tmpabc123"
    for d in (old, recent):
        d.mkdir()
        (d / "x.c").write_text("int x;")
    (folder / "tmpold_other").mkdir()
    past = time.time() - 2 * compiled.STALE_BUILD_SECONDS
    for d in (old, folder / "tmpold_other"):
        os.utime(d, (past, past))
    g, _ = _compile(_probe_function())
    assert not old.exists() and not (folder / "tmpold_other").exists()
    assert recent.exists()  # may be another process's build in progress
    assert len(_libs(fresh)) == 1


def test_concurrent_first_runs_share_one_empty_cache(tmp_path):
    cache = tmp_path / "cache"
    env = {**os.environ, "CHDDP_CACHE": str(cache)}
    env.pop("CHDDP_NO_COMPILE", None)
    procs = [subprocess.Popen([sys.executable, "-c", _CHILD], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=env) for _ in range(4)]
    outs = [p.communicate(timeout=180) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1] for o in outs]
    assert all(o[0].startswith("native") for o in outs) and len({o[0] for o in outs}) == 1
    assert not any("damaged" in o[1] or "Traceback" in o[1] for o in outs)
    (lib,) = _libs(cache)
    assert compiled._intact(lib) and _leftovers(cache) == []


def test_writable_folder_falls_back_when_the_cache_is_unusable(fresh, monkeypatch, tmp_path):
    assert compiled.writable_folder("iris") == compiled.cache_dir() / "iris"
    (tmp_path / "file").write_text("")
    monkeypatch.setenv("CHDDP_CACHE", str(tmp_path / "file" / "cache"))
    folder = compiled.writable_folder("iris")  # the CLI's IRIS cache and crash logs go here
    assert folder is not None and folder.is_dir() and folder.parent == compiled._fallback[0]
    monkeypatch.setattr(compiled, "_fallback", [None])
    assert compiled.writable_folder("logs") is None


# --------------------------------------------------------------------------------------------
# several functions in one library
# --------------------------------------------------------------------------------------------

def _family() -> list[ca.Function]:
    x = ca.SX.sym("x", 2)
    return [ca.Function("fam_a", [x], [ca.sin(x[0]) * x[1]]), ca.Function("fam_b", [x], [x[0] ** 2 - x[1]]),
            ca.Function("fam_c", [x], [ca.vertcat(ca.exp(x[1]), x[0])])]


def test_several_functions_share_one_library_and_each_is_verified(fresh, monkeypatch):
    fs = _family()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gs = compiled.compile_functions(fs, "family")
    (lib,) = _libs(fresh)
    assert lib.name.startswith("family_") and compiled._intact(lib)
    for g, f in zip(gs, fs):
        assert g is not f and g.name() == f.name()
        _assert_computes(g, f)
        assert compiled.library_of(g) is not None
    assert len({compiled.library_of(g) for g in gs}) == 1
    assert compiled.library_of(fs[0]) is None  # a function on the virtual machine has none
    _new_process(monkeypatch)
    again = compiled.compile_functions(fs, "family")
    assert _libs(fresh) == [lib] and all(g is not f for g, f in zip(again, fs))  # loaded, not rebuilt
    with pytest.raises(ValueError, match="distinct"):
        compiled.compile_functions([fs[0], fs[0]])


def test_a_library_computing_one_function_wrongly_is_rebuilt_whole(fresh, monkeypatch):
    """A shared library whose second function computes something else is damaged: rebuilt."""
    fs = _family()
    compiled.compile_functions(fs, "family")
    (lib,) = _libs(fresh)
    x = ca.SX.sym("x", 2)
    wrong = [fs[0], ca.Function("fam_b", [x], [x[0] ** 2 + x[1]]), fs[2]]
    folder = lib.parent / "other"
    compiled._build(wrong, folder, folder / lib.name, compiled._compiler())
    _rewrite(lib, (folder / lib.name).read_bytes())
    shutil.copy(compiled._sidecar(folder / lib.name), compiled._sidecar(lib))
    shutil.rmtree(folder)
    _new_process(monkeypatch)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        gs = compiled.compile_functions(fs, "family")
    assert [str(m.message) for m in w if "damaged" in str(m.message)]
    for g, f in zip(gs, fs):
        assert g is not f
        _assert_computes(g, f)


def test_the_default_flags_compute_what_plain_o1_computes_to_the_bit(fresh, monkeypatch):
    """The default flags may only make the same operations cheaper (SPEC 8: the plans must not
    depend on them): box pushing's stage-1 functions (dynamics of four modes by RK4, sines,
    cosines, fmax in the simplex retraction) built with them and with plain -O1 give the same
    bits on random inputs. A flag such as -ffast-math or -march=native (fused multiply-adds)
    fails this."""
    if shutil.which("gcc") is None and shutil.which("cc") is None:
        pytest.skip("needs a real C compiler")
    from chddp_opt import make_system
    from chddp_opt.stage1 import Stage1Options, relaxed_model

    fs = [f for f in relaxed_model(make_system("box_pushing"), Stage1Options()).sources[:3]]
    default = compiled.compile_functions(fs, "bits")
    monkeypatch.setenv("CHDDP_CFLAGS", "-O1")
    plain = compiled.compile_functions(fs, "bits")
    assert all(a is not f and b is not f for a, b, f in zip(default, plain, fs))  # both compiled
    rng = np.random.default_rng(0)
    for a, b in zip(default, plain):
        for _ in range(50):
            args = [2 * rng.standard_normal(a.size_in(i)) for i in range(a.n_in())]
            for x, y in zip(a.call(args), b.call(args)):
                np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_build_flags_come_from_the_environment(fresh, monkeypatch, tmp_path):
    """compiled.OPT_FLAGS by default (-O3 -fno-math-errno -fno-semantic-interposition);
    CHDDP_CFLAGS replaces them, and a library built with other flags is another library (the
    same function is built again, not taken from the cache)."""
    seen = tmp_path / "args"
    real = shutil.which("gcc") or shutil.which("cc")
    if real is None:
        pytest.skip("needs a real C compiler")
    monkeypatch.setenv("CC", _script(tmp_path, "cc_log", f'echo "$@" >> {seen}\nexec {real} "$@"\n'))
    compiled.compile_function(_probe_function("flags"))
    monkeypatch.setenv("CHDDP_CFLAGS", "-O0 -g0")
    g = compiled.compile_function(_probe_function("flags"))
    first, second = seen.read_text().splitlines()
    assert first.split()[:3] == ["-O3", "-fno-math-errno", "-fno-semantic-interposition"]
    assert "-march=native" not in first and "-ffast-math" not in first
    assert second.split()[:2] == ["-O0", "-g0"]
    assert len(list(compiled.cache_dir().glob("flags_*.so"))) == 2
    _assert_computes(g, _probe_function("flags"))


def test_sweep_unused_removes_what_no_process_loaded_for_a_while(fresh, monkeypatch):
    """make install's sweep: a library whose checksum file is older than UNUSED_DAYS goes with
    it (here and in another CasADi version's folder, which goes too once empty); one built or
    loaded since stays, and loading an old library from the cache marks it used again."""
    if shutil.which("gcc") is None and shutil.which("cc") is None:
        pytest.skip("needs a real C compiler")
    f = compiled.compile_function(_probe_function("kept"))
    home = compiled.cache_dir()
    lib = home / Path(compiled.library_of(f)).name  # (a fresh build is loaded from its build folder)
    old = time.time() - (compiled.UNUSED_DAYS + 1) * 86400.0
    stale = home / "stale_0123456789abcdef0123.so"
    stale.write_bytes(b"\x7fELF")
    (home / (stale.name + ".sha256")).write_text("x\n")
    other = home.parent / "casadi-0.0.0"
    other.mkdir()
    (other / "gone_0123456789abcdef0123.so").write_bytes(b"\x7fELF")
    for p in (stale, home / (stale.name + ".sha256"), other / "gone_0123456789abcdef0123.so",
              lib, lib.with_name(lib.name + ".sha256")):
        os.utime(p, (old, old))
    # a new process loads the old library from the cache: its checksum file is touched
    monkeypatch.setattr(compiled, "_loaded", {})
    monkeypatch.setattr(compiled, "_paths", {})
    g = compiled.compile_function(_probe_function("kept"))
    assert compiled.library_of(g) == str(lib)
    monkeypatch.setattr(compiled, "_paths", {})  # not protected by being loaded here
    removed = compiled.sweep_unused()
    assert sorted(removed) == ["gone_0123456789abcdef0123.so", stale.name]
    assert lib.exists() and not stale.exists() and not (home / (stale.name + ".sha256")).exists()
    assert not other.exists()
    assert compiled.sweep_unused() == []
