"""Compiled code is cached on disk: a second load does not recompile."""

import casadi as ca
import numpy as np

from chddp_opt import compiled


def test_second_load_reuses_the_library(tmp_path, monkeypatch):
    monkeypatch.setenv("CHDDP_CACHE", str(tmp_path))
    monkeypatch.setattr(compiled, "_loaded", {})
    x = ca.SX.sym("x", 2)
    f = ca.Function("cache_probe", [x], [ca.vertcat(ca.sin(x[0]) * x[1], x[0] ** 2)])
    g = compiled.compile_function(f)
    libs = list(tmp_path.rglob("*.so"))
    assert len(libs) == 1
    mtime = libs[0].stat().st_mtime_ns
    monkeypatch.setattr(compiled, "_loaded", {})  # as in a new process
    h = compiled.compile_function(f)
    assert list(tmp_path.rglob("*.so")) == libs and libs[0].stat().st_mtime_ns == mtime
    v = np.array([0.3, -1.2])
    np.testing.assert_allclose(np.asarray(g(v)).ravel(), np.asarray(f(v)).ravel(), rtol=1e-15)
    np.testing.assert_allclose(np.asarray(h(v)).ravel(), np.asarray(f(v)).ravel(), rtol=1e-15)


def test_without_compiler_falls_back_to_the_virtual_machine(monkeypatch):
    monkeypatch.setenv("CHDDP_NO_COMPILE", "1")
    monkeypatch.setattr(compiled, "_loaded", {})
    monkeypatch.setattr(compiled, "_warned_no_compiler", False)
    x = ca.SX.sym("x")
    f = ca.Function("vm_probe", [x], [x * 3])
    import warnings
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        g = compiled.compile_function(f)
    assert g is f and any("virtual machine" in str(m.message) for m in w)
