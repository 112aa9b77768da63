"""Run-time system parameters: one compiled model serves every system of one structure, and
computes each system's own numbers (against the system's numeric step and objective)."""

import casadi as ca
import numpy as np
import pytest

from chddp_opt import models
from chddp_opt.objective import ObjectiveWeights, control_scale, fixed_mode_model, one_hot
from chddp_opt.stage1 import Stage1Options, _relaxed_model, relaxed_model
from chddp_opt.stage2 import _stage2_family, stage2_model
from chddp_opt.systems import HybridSystem, make_system

VARIANTS = [
    ("box_pushing", {}, 0.1, {"width": 0.37, "length": 0.61, "max_speed": 0.3, "motion_cone_deg": 50.0}, 0.07),
    ("dubins_gears", {}, 0.1, {"gears": [0.8, 0.4, -0.6], "max_curvature": 0.7, "length": 0.9}, 0.05),
    ("hybrid_integrator", {}, 0.1, {"max_speed": 2.5}, 0.2),
    ("unicycle", {}, 0.1, {}, 0.03),
]


@pytest.mark.parametrize("name,pa,dta,pb,dtb", VARIANTS, ids=[v[0] for v in VARIANTS])
def test_systems_of_one_structure_share_one_compiled_model_with_their_own_numbers(name, pa, dta, pb, dtb):
    a, b = make_system(name, pa, dta), make_system(name, pb, dtb)
    assert a.structure_key == b.structure_key and a.key != b.key
    builders = (fixed_mode_model, lambda s: relaxed_model(s, Stage1Options(switch_weight=1.0)),
                lambda s: stage2_model(s, ObjectiveWeights(), 8, s.n_modes - 1))
    for build in builders:
        ma, mb = build(a), build(b)
        assert ma.library is mb.library and ma.terms_library is mb.terms_library
        assert ma.theta == tuple(a.theta_values) and mb.theta == tuple(b.theta_values) and ma.theta != mb.theta
    # the shared model bound to b: b's next state (its numeric step) and b's control cost
    rng = np.random.default_rng(3)
    for system in (b, a):
        model = fixed_mode_model(system)
        centre, scale = control_scale(system)
        lo, hi = np.max(system.lower, axis=0), np.min(system.upper, axis=0)
        for mode in range(system.n_modes):
            x = rng.uniform(-1, 1, system.n)
            u = np.clip(rng.uniform(-0.5, 0.5, system.m), lo, hi)
            row = np.asarray(model.diff(x, u, model.knot_params(one_hot([mode], system.n_modes)[0]))).ravel()
            o = model.offsets
            np.testing.assert_allclose(row[:system.n], system.step(x, u, mode), rtol=1e-14, atol=1e-15)
            want = ObjectiveWeights().control * np.sum(((u - centre) / scale) ** 2)
            assert row[o["l"]] == pytest.approx(want, rel=1e-13, abs=1e-15)


def test_a_solve_of_another_box_and_step_compiles_nothing_and_equals_a_fresh_build(monkeypatch):
    """After one box problem, a problem with another box size and dt compiles no library, and
    its plan equals the plan solved with every model built afresh from its own system: the
    model built from the first system takes the second's numbers at run time."""
    from chddp_opt.pipeline import SolveOptions, solve
    from chddp_opt.problem import random_problem

    opts = SolveOptions(workers=1, homotopy_classes=1, modes_min_lengths=())
    first = random_problem(3, "box_pushing", horizon=60)
    other = random_problem(3, "box_pushing", horizon=60, system_params={"width": 0.42, "length": 0.56}, dt=0.12)
    solve(first, opts)
    calls = []
    real = models.compile_functions
    monkeypatch.setattr(models, "compile_functions", lambda *a, **k: calls.append(a[1]) or real(*a, **k))
    shared = solve(other, opts)
    assert calls == []
    for builder in (fixed_mode_model, _relaxed_model, stage2_model, _stage2_family):  # built again
        builder.cache_clear()
    fresh = solve(other, opts)
    assert (repr(shared.cost), shared.success) == (repr(fresh.cost), fresh.success)
    np.testing.assert_array_equal(shared.xs, fresh.xs)
    np.testing.assert_array_equal(shared.modes, fresh.modes)


def test_symbols_and_values_are_checked(capfd):
    x, u, k = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("k", 2)
    with pytest.raises(ValueError, match="symbols, values: need SX symbols and one finite value each"):
        HybridSystem("p", x, u, [x + k[0] * u], [-1.0], [1.0], pose=(0, 1, None), symbols=k, values=[1.0])
    with pytest.raises(ValueError, match="symbols, values"):
        HybridSystem("p", x, u, [x + k[0] * u], [-1.0], [1.0], pose=(0, 1, None), symbols=k, values=[1.0, np.nan])
    with pytest.raises(TypeError, match="symbols: must be casadi.SX symbols, got list"):
        HybridSystem("p", x, u, [x + u], [-1.0], [1.0], pose=(0, 1, None), symbols=[1.0], values=[1.0])
    with pytest.raises(ValueError, match="symbols: must be a column of symbols, got 1x2"):
        HybridSystem("p", x, u, [x + u], [-1.0], [1.0], pose=(0, 1, None), symbols=k.T, values=[1.0, 2.0])
    with pytest.raises(ValueError, match="values: must be numbers"):
        HybridSystem("p", x, u, [x + u], [-1.0], [1.0], pose=(0, 1, None), symbols=k, values=["a", 2.0])
    with pytest.raises(ValueError, match="symbols: must be new symbols, each once"):
        HybridSystem("p", x, u, [x + u], [-1.0], [1.0], pose=(0, 1, None), symbols=ca.vertcat(k[0], k[0]),
                     values=[1.0, 2.0])
    with pytest.raises(ValueError, match="symbols: must be new symbols, each once"):
        HybridSystem("p", x, u, [x + u], [-1.0], [1.0], pose=(0, 1, None), symbols=x[0], values=[1.0])
    assert capfd.readouterr().err == ""  # the one-line error alone: no CasADi warning before it
    with pytest.raises(ValueError, match="mode 0: its dynamics use symbols other than"):
        HybridSystem("p", x, u, [x + k[0] * u], [-1.0], [1.0], pose=(0, 1, None))
    s = HybridSystem("p", x, u, [ca.vertcat(k[0] * u, k[1] * u)], [-1.0], [1.0], pose=(0, 1, None),
                     symbols=k, values=[2.0, -3.0])
    np.testing.assert_allclose(s.step(np.zeros(2), np.array([0.5]), 0), [0.1, -0.15], rtol=1e-15)
