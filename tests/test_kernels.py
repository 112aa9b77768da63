"""The kernels' extension module (chddp_opt.kernels) against numba's kernels: the same plans bit
for bit, the argument types it was built for, and every way it can be missing, stale or damaged
falls back to numba with the same results."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from chddp_opt import compiled, kernels

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"

# solves problems in a fresh process (CHECK: every call of the extension module's functions is
# checked against its built types); prints the plans and the kernels' mode after each
_SOLVE = """
import hashlib, json, sys
import numpy as np
from chddp_opt import kernels
kernels.CHECK = True
import chddp_opt
from chddp_opt.problem import load_problem
rows = []
for f in sys.argv[1:]:
    r = chddp_opt.solve(load_problem(f))
    h = hashlib.sha256(np.asarray(r.xs).tobytes() + np.asarray(r.us).tobytes() + np.asarray(r.modes).tobytes())
    rows.append(dict(problem=f, plan=h.hexdigest(), cost=repr(r.cost), success=r.success,
                     mode=kernels.mode(), numba="numba" in sys.modules))
print(json.dumps(rows))
"""


def _solve(*problems: str, **env: str) -> list[dict]:
    paths = [str(PROBLEMS / f"{p}.yaml") for p in problems]
    out = subprocess.run([sys.executable, "-c", _SOLVE, *paths], capture_output=True, text=True, timeout=600,
                         cwd=str(ROOT), env={**os.environ, **env})
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def _plans(rows: list[dict]) -> list[tuple]:
    return [(r["problem"], r["plan"], r["cost"], r["success"]) for r in rows]


def test_a_solve_runs_on_the_installed_module_with_the_bits_of_numba():
    """``make install`` built the module for every shipped size: a box, a car and an integrator
    problem (all six DDP sizes) solve without importing numba, every call of the types the module
    was built for, and the plans equal numba's to the bit."""
    path = kernels.library_path()
    assert path.exists(), f"no kernels' extension module at {path}: run `make install`"
    problems = ("box_medium", "dubins_slalom", "integrator_maze")
    aot = _solve(*problems)
    assert [(r["mode"], r["numba"]) for r in aot] == [("aot", False)] * 3
    jit = _solve(*problems, CHDDP_KERNELS="jit")
    assert [(r["mode"], r["numba"]) for r in jit] == [("jit", True)] * 3
    assert _plans(aot) == _plans(jit)
    assert all(r["success"] for r in aot)


def test_the_module_checks_argument_types_when_asked():
    """With CHECK, a call with arguments unlike those the module was built for is refused with
    the kernel's name (without it, the module would read a float32 array as float64)."""
    code = (
        "import numpy as np\n"
        "from chddp_opt import kernels\n"
        "kernels.CHECK = True\n"
        "from chddp_opt import models\n"
        "a = models.kernel_arrays()\n"
        "xs, ws, out = np.zeros((2, 1), np.float32), np.zeros((1, 1)), np.zeros((1, 1))\n"
        "try:\n"
        "    models.native_terms(0, 0, a[2], a[3], a[4], a[5], xs, ws, np.zeros((1, 0)), out)\n"
        "except TypeError as e:\n"
        "    print(kernels.mode(), e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=str(ROOT))
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.startswith("aot kernel models__native_terms: arguments"), out.stdout
    assert "do not match" in out.stdout


@pytest.fixture(scope="module")
def car_only(tmp_path_factory) -> Path:
    """A cache whose kernels' module is built for the car's sizes only (the model libraries are the
    usual cache's, linked in: nothing to compile)."""
    cache = tmp_path_factory.mktemp("kernels-cache")
    real = compiled.cache_dir()
    (cache / real.name).symlink_to(real, target_is_directory=True)
    code = ("from chddp_opt import bench, kernels\n"
            "print(kernels.build(lambda: bench.load_kernels(['dubins_gears'])))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
                         cwd=str(ROOT), env={**os.environ, "CHDDP_CACHE": str(cache)})
    assert out.returncode == 0, out.stderr[-3000:]
    assert Path(out.stdout.strip().splitlines()[-1]).is_file()
    return cache


def test_a_build_serves_its_sizes_and_another_size_switches_the_process_to_numba(car_only):
    """A module built for the car alone: the car's problem runs on it; a box problem (sizes it
    lacks) then switches the process to numba; both plans equal an all-numba run's."""
    rows = _solve("dubins_slalom", "box_homotopy", CHDDP_CACHE=str(car_only))
    assert [(r["mode"], r["numba"]) for r in rows] == [("aot", False), ("jit", True)]
    jit = _solve("dubins_slalom", "box_homotopy", CHDDP_CACHE=str(car_only), CHDDP_KERNELS="jit")
    assert _plans(rows) == _plans(jit)


def test_a_damaged_or_stale_module_means_numba(car_only, tmp_path):
    """A module whose bytes do not match its checksum is never loaded (one warning line, numba
    instead, the same plan); a module of other source (another hash in its name) is not looked at."""
    cache = tmp_path / "cache"
    shutil.copytree(car_only, cache, symlinks=True)
    lib = next((cache / "kernels").glob("_kernels_*.so"))
    data = bytearray(lib.read_bytes())
    data[len(data) // 2] ^= 0xFF
    lib.write_bytes(bytes(data))
    out = subprocess.run([sys.executable, "-W", "always", "-c", _SOLVE, str(PROBLEMS / "dubins_slalom.yaml")],
                         capture_output=True, text=True, timeout=600, cwd=str(ROOT),
                         env={**os.environ, "CHDDP_CACHE": str(cache)})
    assert out.returncode == 0, out.stderr[-3000:]
    [row] = json.loads(out.stdout.strip().splitlines()[-1])
    assert (row["mode"], row["numba"], row["success"]) == ("jit", True, True)
    assert "is damaged; numba compiles them instead" in out.stderr
    lib.rename(lib.with_name("_kernels_0000000000000000" + lib.name[len("_kernels_") + 16:]))
    [row] = _solve("dubins_slalom", CHDDP_CACHE=str(cache))
    assert (row["mode"], row["numba"]) == ("jit", True)


def test_the_module_name_follows_the_kernels_source(tmp_path):
    """The module's hash covers the kernels' source files: a copy of the package elsewhere (another
    clone) finds the same module, a copy with one kernel file edited (a comment) does not."""
    code = "from chddp_opt import kernels; print(kernels.library_path().name)"

    def name(root: Path) -> str:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                             cwd=str(root), env={**os.environ, "PYTHONPATH": str(root)})
        assert out.returncode == 0, out.stderr[-2000:]
        return out.stdout.strip()

    here = name(ROOT)
    copy = tmp_path / "clone"
    shutil.copytree(ROOT / "chddp_opt", copy / "chddp_opt", ignore=shutil.ignore_patterns("__pycache__"))
    assert name(copy) == here == kernels.library_path().name
    with open(copy / "chddp_opt" / "stage2.py", "a") as f:
        f.write("# an edit\n")
    assert name(copy) != here


def test_an_install_without_a_working_compiler_warns_once_and_leaves_numba(tmp_path):
    """``make install``'s step with a C compiler that does not exist: one warning line, no module
    (nothing half-written in the cache), and the kernels run on numba."""
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / compiled.cache_dir().name).symlink_to(compiled.cache_dir(), target_is_directory=True)
    code = ("import json\n"
            "from chddp_opt import bench, kernels\n"
            "out = bench.install_kernels(['unicycle'])\n"
            "print(json.dumps(dict(aot=out['aot'], mode=kernels.mode())))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, cwd=str(ROOT),
                         env={**os.environ, "CHDDP_CACHE": str(cache), "CC": str(tmp_path / "no-such-cc")})
    assert out.returncode == 0, out.stderr[-3000:]
    row = json.loads(out.stdout.strip().splitlines()[-1])
    assert row["mode"] == "jit" and "error" in row["aot"]
    warning = [line for line in out.stderr.splitlines() if "kernels not compiled ahead of time" in line]
    assert len(warning) == 1 and warning[0].startswith("chddp: warning: "), out.stderr[-2000:]
    assert not list((cache / "kernels").glob("*")), list((cache / "kernels").glob("*"))


def test_sweep_keeps_this_module_and_the_newest_others(tmp_path, monkeypatch):
    """Modules of other source versions beyond the newest few go, with their checksum and
    kinds files; this code's module stays whatever its age; other files are left alone."""
    import importlib.machinery
    import os

    monkeypatch.setenv("CHDDP_CACHE", str(tmp_path))
    here = kernels.library_path()
    here.parent.mkdir(parents=True)
    suffix = importlib.machinery.EXTENSION_SUFFIXES[0]
    names = [here.name] + [f"_kernels_{i:016x}{suffix}" for i in range(6)]
    for age, name in enumerate(names[1:] + names[:1]):  # others newest first, this code's the oldest
        for f in (name, name + ".sha256", name + ".kinds.json"):
            (here.parent / f).write_text("x")
            os.utime(here.parent / f, (1e9 - 100 * age, 1e9 - 100 * age))
    (here.parent / "notes.txt").write_text("mine")
    removed = kernels.sweep(keep=3)
    assert removed == names[3:]  # kept: this one and the two newest others
    left = sorted(p.name for p in here.parent.iterdir())
    want = sorted([f for n in names[:3] for f in (n, n + ".sha256", n + ".kinds.json")] + ["notes.txt"])
    assert left == want
    assert kernels.sweep(keep=3) == []


def test_prepare_refuses_what_is_not_a_kernel():
    with pytest.raises(TypeError, match="is not a kernel"):
        kernels.prepare(len, [])
