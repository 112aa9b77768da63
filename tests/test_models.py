"""Knot models: one library per model, compiled on first use; per-knot model choice (one model
per mode) against the all-modes model; chunked region terms against their plain definition;
the native terms and the early-ending rollout against CasADi's own evaluation."""

from __future__ import annotations

import os

import casadi as ca
import numpy as np
import pytest

from chddp_opt import compiled, models
from chddp_opt.ddp import DDPOptions, solve_ddp
from chddp_opt.models import OCP, CallTerm, build_models
from chddp_opt.objective import ObjectiveWeights, control_cost
from chddp_opt.regions import RegionSet
from chddp_opt.stage2 import _region_terms, stage2_model
from chddp_opt.systems import available_systems, make_system

needs_compiler = pytest.mark.skipif(bool(os.environ.get("CHDDP_NO_COMPILE")), reason="no compiled code in this run")


@pytest.fixture
def fresh_cache(monkeypatch, tmp_path):
    cache = tmp_path / "cache"
    monkeypatch.setenv("CHDDP_CACHE", str(cache))
    monkeypatch.setattr(compiled, "_loaded", {})
    return cache


def _toy(name: str, fs=None):
    """A 2-state, 1-control model family with a CallTerm (x-only, two calls, one switchable,
    the weight r[2] shared by both calls)."""
    x, u, r = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("r", 3)
    q, s = ca.SX.sym("q", 1), ca.SX.sym("s", 1)
    g = ca.Function(f"{name}_g", [x, q, s], [s[0] * (x[0] - q[0]) ** 2 * ca.exp(0.3 * x[1])])
    term = CallTerm(g, (r[0], r[1]), (ca.SX(1), r[2] > 0), shared=r[2])
    fs = fs or [ca.vertcat(x[0] + 0.1 * x[1], x[1] + 0.1 * u[0])]
    rT = ca.SX.sym("rT", 1)
    return build_models(name, x, u, r, fs, {"u": 0.5 * ca.sumsqr(u), "pull": term},
                        rT, {"end": rT[0] * ca.sumsqr(x)})


# --------------------------------------------------------------------------------------------
# libraries: one per model, only what a run uses
# --------------------------------------------------------------------------------------------

@needs_compiler
def test_a_model_is_one_library_compiled_on_first_use_and_terms_apart(fresh_cache):
    (md,) = _toy("lib_probe")
    assert not md.library.compiled and list(fresh_cache.rglob("*.so")) == []  # building compiles nothing
    T = 5
    ocp = OCP(md, np.array([1.0, 0.0]), np.tile([0.5, -0.5, 1.0], (T, 1)), np.array([2.0]),
              np.full((T, 1), -1.0), np.full((T, 1), 1.0))
    res = solve_ddp(ocp, np.zeros((T, 1)), DDPOptions(stop="expected"))
    libs = sorted(p.name for p in fresh_cache.rglob("*.so"))
    assert len(libs) == 1 and libs[0].startswith("lib_probe_")  # diff, step and terminal in one
    assert res.cost_terms["pull"] > 0  # the terms: a second, small library, made when first read
    libs = sorted(p.name for p in fresh_cache.rglob("*.so"))
    assert len(libs) == 2 and any(n.startswith("lib_probe_terms_") for n in libs)
    path = compiled.library_of(md.diff)
    assert path is not None and path == compiled.library_of(md.step) == compiled.library_of(md.terminal_diff)
    assert models.native_function(md.diff) is not None


@needs_compiler
def test_a_model_read_only_for_its_terms_compiles_only_the_terms(fresh_cache):
    (md,) = _toy("terms_only_probe")
    T = 3
    ocp = OCP(md, np.zeros(2), np.tile([0.5, -0.5, 1.0], (T, 1)), np.array([2.0]),
              np.full((T, 1), -1.0), np.full((T, 1), 1.0))
    xs, ws = np.ones((T + 1, 2)), np.zeros((T, 1))
    terms = ocp.cost_terms(xs, ws)
    assert not md.library.compiled
    assert [p.name.startswith("terms_only_probe_terms_") for p in fresh_cache.rglob("*.so")] == [True]
    # independent truth: the formula by hand
    want = T * (0.25 + 2.25) * np.exp(0.3)
    assert terms["pull"] == pytest.approx(want, rel=1e-12) and terms["end"] == pytest.approx(4.0)


# --------------------------------------------------------------------------------------------
# CallTerm: skipped calls, shared code, same numbers as inlined expressions
# --------------------------------------------------------------------------------------------

def test_call_terms_equal_the_inlined_expression_and_skip_switched_off_calls():
    (md,) = _toy("call_probe")
    x, u, r = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("r", 3)
    l = 0.5 * ca.sumsqr(u) + r[2] * ((x[0] - r[0]) ** 2 + ca.if_else(r[2] > 0, (x[0] - r[1]) ** 2, 0)) \
        * ca.exp(0.3 * x[1])
    lx = ca.gradient(l, x)
    ref = ca.Function("ref", [x, u, r], [l, lx, ca.jacobian(lx, x)])
    rng = np.random.default_rng(0)
    o = md.offsets
    for weight in (0.7, 0.0, -0.4):  # -0.4: the second call is off, the first still on
        xv, uv = rng.normal(size=2), rng.normal(size=1)
        rv = np.array([0.3, -0.2, weight])
        D = np.asarray(md.diff(xv, uv, md.knot_params(rv))).ravel()
        want_l, want_g, want_H = (np.asarray(v, float) for v in ref(xv, uv, rv))
        assert D[o["l"]] == pytest.approx(want_l.item(), rel=1e-13, abs=1e-15)
        np.testing.assert_allclose(D[o["lx"]:o["lx"] + 2], want_g.ravel(), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(D[o["lxx"]:o["lxx"] + 4].reshape(2, 2), want_H, rtol=1e-12, atol=1e-14)


def _old_stage2_reference(system, faces: int):
    """The stage-2 running cost as one SX expression (a log per vertex and face, automatic
    derivatives), on CasADi's virtual machine: the definition the chunked model must match."""
    n, m, na = system.n, system.m, system.n_modes
    x, u = ca.SX.sym("x", n), ca.SX.sym("u", m)
    F = faces
    r = ca.SX.sym("r", na + 6 * F + 2)
    w, mu = r[na + 6 * F], r[na + 6 * F + 1]
    pen1, bar1 = _region_terms(system, x, r[na:na + 3 * F], F)
    pen2, bar2 = _region_terms(system, x, r[na + 3 * F:na + 6 * F], F)
    l = control_cost(system, u, ObjectiveWeights().control) + w * (pen1 + pen2) \
        + ca.if_else(mu > 0, mu * (bar1 + bar2), 0)
    lx = ca.gradient(l, x)
    return ca.Function("ref", [x, u, r], [l, lx, ca.jacobian(lx, x)])


def _regions_around(system, x, rng, faces: int, real: int, slack: float) -> np.ndarray:
    V = np.asarray(system.footprint_world(x), float).reshape(-1, 2)
    ang = np.sort(rng.uniform(0, 2 * np.pi, real))
    A = np.column_stack([np.cos(ang), np.sin(ang)])
    b = np.max(V @ A.T, axis=0) + slack + rng.uniform(0, 0.5, real)
    return RegionSet(A=(A,), b=(b,), coverage=1.0, seconds=0.0, inflation=0.0).padded(np.array([0]), faces)[0]


@pytest.mark.parametrize("name", available_systems())
def test_chunked_region_terms_match_the_plain_definition(name):
    """Barrier (inside, mu > 0) and penalty (partly outside, w > 0) of the compiled model, with
    hand-written derivatives per chunk of faces and padded chunks skipped, against automatic
    derivatives of one log per vertex and face; region sizes 3 ... 12 faces in a 16-face layout
    (one, two, three real chunks and a short real chunk)."""
    system = make_system(name)
    F = 16
    model = stage2_model(system, faces=F)
    ref = _old_stage2_reference(system, F)
    rng = np.random.default_rng(11)
    o, n, na = model.offsets, system.n, system.n_modes
    for real in (3, 4, 5, 9, 12):
        x = rng.uniform(-2, 2, n)
        u = rng.uniform(0.05, 0.3, system.m)
        p = np.eye(na)[rng.integers(na)]
        inside = np.concatenate([_regions_around(system, x, rng, F, real, 0.05) for _ in range(2)])
        outside = np.concatenate([_regions_around(system, x, rng, F, real, -0.2) for _ in range(2)])
        for rows, w, mu in ((inside, 0.0, 0.3), (outside, 40.0, 0.0)):
            rv = np.concatenate([p, rows, [w, mu]])
            D = np.asarray(model.diff(x, u, model.knot_params(rv))).ravel()
            want_l, want_g, want_H = (np.asarray(v, float) for v in ref(x, u, rv))
            scale = 1 + np.max(np.abs(want_H))
            assert D[o["l"]] == pytest.approx(want_l.item(), rel=1e-11)
            np.testing.assert_allclose(D[o["lx"]:o["lx"] + n], want_g.ravel(), rtol=1e-10, atol=1e-11 * scale)
            np.testing.assert_allclose(D[o["lxx"]:o["lxx"] + n * n].reshape(n, n), want_H, rtol=1e-10,
                                       atol=1e-11 * scale)


def test_barrier_is_infinite_outside_its_region():
    """One log per face of the product of its vertex slacks: a vertex outside (or two, whose
    negative slacks would multiply to a positive number) still makes the cost infinite."""
    system = make_system("box_pushing")
    F = 8
    model = stage2_model(system, faces=F)
    x = np.array([0.0, 0.0, 0.3])
    A = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    for b in ([5.0, 5.0, 5.0, 5.0], [0.1, 5.0, 5.0, 5.0]):  # inside; two vertices past x = 0.1
        rows = RegionSet(A=(A,), b=(np.array(b),), coverage=1.0, seconds=0.0, inflation=0.0).padded(np.array([0]), F)[0]
        rv = np.concatenate([[1, 0, 0, 0], rows, rows, [0.0, 0.1]])
        terms = dict(zip(model.term_names, np.asarray(model.terms(x, [0.1, 0.0], model.knot_params(rv))).ravel()))
        assert np.isfinite(terms["barrier"]) == (b[0] == 5.0)


# --------------------------------------------------------------------------------------------
# one model per knot
# --------------------------------------------------------------------------------------------

def _stage2_problem(system, T: int, modes: np.ndarray):
    """A stage-2 OCP in one big square region around a straight push, built with the all-modes
    model and with one model per mode."""
    F = 8
    rng = np.random.default_rng(2)
    x0 = np.array([1.0, 1.0, 0.0])
    reg = RegionSet(A=(np.array([[1.0, 0], [-1, 0], [0, 1], [0, -1]]),), b=(np.array([6.0, 1.0, 4.0, 3.0]),),
                    coverage=1.0, seconds=0.0, inflation=0.0)
    rows = reg.padded(np.zeros(T, int), F)
    P = np.eye(system.n_modes)[modes]
    params = np.hstack([P, rows, rows, np.zeros((T, 1)), np.full((T, 1), 1e-2)])
    terminal = np.concatenate([[3.0, 1.5, 0.0], [0.1, 0.1, 0.2], rows[0], [1e-2]])
    lower, upper = system.lower[modes], system.upper[modes]
    allm = stage2_model(system, faces=F)
    per = tuple(stage2_model(system, faces=F, mode=a) for a in range(system.n_modes))
    both = (OCP(allm, x0, params, terminal, lower, upper),
            OCP(allm, x0, params, terminal, lower, upper, models=per, model_index=modes))
    us = np.column_stack([rng.uniform(0.1, 0.3, T), rng.uniform(-0.2, 0.2, T)])
    return both, us


@needs_compiler
def test_one_model_per_mode_gives_the_all_modes_iterates():
    system = make_system("box_pushing")
    T = 60
    modes = np.repeat([0, 1, 0, 3], T // 4)
    (allm, per), us = _stage2_problem(system, T, modes)
    assert per.create_data().native
    opts = DDPOptions(max_iter=40, stop="expected", tol_expected=1e-9)
    a, b = solve_ddp(allm, us, opts), solve_ddp(per, us, opts)
    assert a.iterations == b.iterations >= 3
    assert [h.alpha for h in a.history] == [h.alpha for h in b.history]
    np.testing.assert_allclose(b.ws, a.ws, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.xs, a.xs, rtol=0, atol=1e-12)
    assert b.cost == pytest.approx(a.cost, rel=1e-13)
    # and the per-mode models really are different models: a wrong index changes the dynamics
    wrong = OCP(per.model, per.x0, per.params, per.terminal_params, per.lower, per.upper,
                models=per.models, model_index=(modes + 1) % 4)
    assert not np.allclose(wrong.simulate(us)[0], per.simulate(us)[0])


@needs_compiler
def test_the_all_modes_model_is_built_only_when_evaluated():
    """Stage 2's all-modes model only fixes the layout while the knots call the per-mode family:
    a native solve never builds it; built on demand, its functions are what an eager build of
    the same model makes (the same serialisation: the same library), and a wrong layout is
    refused."""
    from chddp_opt.stage2 import _stage2_models

    system = make_system("dubins_gears")
    F = 8
    allm = stage2_model(system, faces=F)
    per = tuple(stage2_model(system, faces=F, mode=a) for a in range(system.n_modes))
    modes = np.repeat([0, 1], 10)
    reg = RegionSet(A=(np.array([[1.0, 0], [-1, 0], [0, 1], [0, -1]]),), b=(np.array([6.0, 1.0, 4.0, 3.0]),),
                    coverage=1.0, seconds=0.0, inflation=0.0)
    rows = reg.padded(np.zeros(20, int), F)
    params = np.hstack([np.eye(system.n_modes)[modes], rows, rows, np.zeros((20, 1)), np.full((20, 1), 1e-2)])
    terminal = np.concatenate([[3.0, 1.5, 0.0], [0.1, 0.1, 0.2], rows[0], [1e-2]])
    ocp = OCP(allm, np.array([1.0, 1.0, 0.0]), params, terminal, system.lower[modes], system.upper[modes],
              models=per, model_index=modes)
    res = solve_ddp(ocp, np.tile([0.5, 0.0], (20, 1)), DDPOptions(max_iter=3))
    assert res.iterations >= 1 and ocp.create_data().native
    assert allm.library._sources is None and allm.terms_library._sources is None
    eager = _stage2_models(system, ObjectiveWeights(), F, None)[0]
    got = allm.library.sources + allm.terms_library.sources
    want = eager.library.sources + eager.terms_library.sources
    assert [f.serialize() for f in got] == [f.serialize() for f in want]
    wrong = models.deferred_model(per[0], "wrong", lambda: stage2_model(system, faces=16, mode=0))
    with pytest.raises(ValueError, match="layout"):
        wrong.library.sources


@needs_compiler
def test_per_knot_models_fall_back_to_the_layout_model_on_casadi_maps(monkeypatch):
    system = make_system("box_pushing")
    T = 24
    modes = np.repeat([2, 1], T // 2)
    (_, per), us = _stage2_problem(system, T, modes)
    native = per.create_data()
    monkeypatch.setattr(models, "FORCE_CASADI_MAPS", True)
    mapped = per.create_data()
    assert native.native and not mapped.native
    rng = np.random.default_rng(1)
    xs, _, _ = native.simulate(us)
    k, K = rng.normal(size=(T, 2)) * 1e-3, rng.normal(size=(T, 2, 3)) * 1e-3
    D1, DT1 = (v.copy() for v in native.derivatives(xs, us))
    D2, DT2 = mapped.derivatives(xs, us)
    np.testing.assert_allclose(D1, D2, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(DT1, DT2, rtol=1e-12, atol=1e-13)
    r1, r2 = native.rollout(xs, us, k, K, 0.5), mapped.rollout(xs, us, k, K, 0.5)
    np.testing.assert_allclose(r1[0], r2[0], rtol=0, atol=1e-12)
    assert r1[2] == pytest.approx(r2[2], rel=1e-12)


def test_ocp_checks_its_per_knot_models():
    system = make_system("box_pushing")
    T = 6
    (_, per), _ = _stage2_problem(system, T, np.zeros(T, int))
    base = dict(model=per.model, x0=per.x0, params=per.params, terminal_params=per.terminal_params,
                lower=per.lower, upper=per.upper)
    with pytest.raises(ValueError, match="together"):
        OCP(**base, models=per.models)
    with pytest.raises(ValueError, match="model_index"):
        OCP(**base, models=per.models, model_index=np.full(T, 4))
    with pytest.raises(ValueError, match="model_index"):
        OCP(**base, models=per.models, model_index=np.zeros(T - 1, int))
    other = stage2_model(system, faces=16)
    with pytest.raises(ValueError, match="layout"):
        OCP(**base, models=(other,), model_index=np.zeros(T, int))


# --------------------------------------------------------------------------------------------
# rollouts that leave the barrier's domain end early; terms evaluated natively
# --------------------------------------------------------------------------------------------

@needs_compiler
def test_rollout_leaving_its_region_is_infinite_and_ends_early():
    system = make_system("box_pushing")
    T = 120
    (_, per), us = _stage2_problem(system, T, np.zeros(T, int))
    data = per.create_data()
    xs, ws, c = data.simulate(us)
    assert np.isfinite(c)
    push = np.zeros((T, 2))
    push[:, 0] = 0.5  # full speed, straight: the box's front face reaches the wall x = 6 at knot 95
    xs2, ws2, c2 = data.simulate(push)
    assert c2 == np.inf
    bad = np.flatnonzero(np.isnan(xs2[:, 0]))
    assert 0 < bad[0] < T and np.all(np.isnan(xs2[bad[0]:]))  # ended at the first infinite knot
    # the knots before it were simulated normally: a plain rollout agrees there
    plain = system.rollout(per.x0, push, np.zeros(T, int))
    np.testing.assert_allclose(xs2[:bad[0]], plain[:bad[0]], atol=1e-12)
    front = plain[:, 0] + 0.25  # the box's front vertices (it does not turn)
    assert bad[0] == np.flatnonzero(front >= 6.0)[0] + 1  # the knot past the wall set the cost to inf


@needs_compiler
def test_native_cost_terms_match_the_virtual_machine():
    system = make_system("box_pushing")
    T = 30
    (allm, per), us = _stage2_problem(system, T, np.repeat([0, 3], 15))
    xs, _, cost = per.simulate(us)
    got = per.cost_terms(xs, us)
    diff_src, step_src, tdiff_src, terms_src, tterms_src = per.model.sources
    vals = np.asarray(terms_src.map(T)(xs[:-1].T, us.T, per.knot_params.T)).sum(axis=1)
    tvals = np.asarray(tterms_src(xs[-1], per.knot_terminal_params)).ravel()
    want = dict(zip(per.model.term_names, vals))
    for k, v in zip(per.model.terminal_term_names, tvals):
        want[k] = want.get(k, 0.0) + v
    assert set(got) == set(want)
    for k in want:
        assert got[k] == pytest.approx(want[k], rel=1e-12, abs=1e-14)
    assert sum(got.values()) == pytest.approx(cost, rel=1e-12)


def test_kernels_load_without_importing_scipy_linalg_and_numba_blas_still_works():
    """The kernels load numba's target without its BLAS probe (scipy.linalg, 0.2 s per process):
    a solve's kernels run on numba (``CHDDP_KERNELS=jit``) without scipy.linalg, and numba code
    using np.dot afterwards gets BLAS as usual (its product equals numpy's)."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "import numpy as np\n"
        "from chddp_opt import ddp\n"
        "from chddp_opt.objective import fixed_mode_ocp\n"
        "from chddp_opt.systems import make_system\n"
        "s = make_system('unicycle')\n"
        "ocp = fixed_mode_ocp(s, np.zeros(3), np.array([1.0, 0.5, 0.0]), np.full(3, 0.1), np.zeros(30, int))\n"
        "r = ddp.solve_ddp(ocp, np.zeros((30, s.m)))\n"
        "assert r.status.ok, r.status\n"
        "from chddp_opt import kernels\n"
        "assert kernels.mode() == 'jit' and 'numba' in sys.modules\n"
        "assert 'scipy.linalg' not in sys.modules, 'scipy.linalg imported'\n"
        "import numba\n"
        "f = numba.njit(lambda a, b: np.dot(a, b))\n"
        "a = np.arange(12.0).reshape(3, 4)\n"
        "assert np.array_equal(f(a, a.T), a @ a.T)\n"
        "print('ok')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "CHDDP_KERNELS": "jit"})
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


@pytest.mark.parametrize("name", available_systems())
def test_declared_jacobian_zeros_are_zero_in_every_derivative_row(name):
    """The backward pass skips the f_x and f_w entries outside ``KnotModel.jacobian``: for stage
    1's model and stage 2's per-mode family of every shipped system, those entries are exactly 0
    in the derivative rows at random points, and box pushing's stage 1 declares few nonzeros."""
    from chddp_opt.stage1 import Stage1Options, relaxed_model

    system = make_system(name)
    rng = np.random.default_rng(3)
    for md in (relaxed_model(system, Stage1Options()), *[stage2_model(system, faces=8, mode=a)
                                                         for a in range(system.n_modes)]):
        n, m, o = md.n, md.m, md.offsets
        fx_nz, fw_nz = md.jacobian
        off_x = np.setdiff1d(np.arange(n * n), fx_nz)
        off_w = np.setdiff1d(np.arange(n * m), fw_nz)
        for _ in range(20):
            x, w = rng.normal(size=n), rng.uniform(0.05, 1.0, size=m)
            r = md.knot_params(rng.uniform(0.1, 1.0, size=md.nr))
            row = np.asarray(md.diff(x, w, r)).ravel()
            assert np.all(row[o["fx"] + off_x] == 0.0) and np.all(row[o["fw"] + off_w] == 0.0)
    if name == "box_pushing":
        md = relaxed_model(system, Stage1Options())
        assert (len(md.jacobian[0]), len(md.jacobian[1])) == (5, 22)
