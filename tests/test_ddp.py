"""DDP core against independent truth: IPOPT on the same discretised problem, brute-force QPs."""

from dataclasses import replace

import casadi as ca
import numpy as np
import pytest

from chddp_opt.ddp import QP_OK, DDPOptions, HistoryCallback, Status, _qp, solve_ddp
from chddp_opt.models import OCP, build_model
from chddp_opt.objective import ObjectiveWeights, control_cost, fixed_mode_ocp, goal_cost
from chddp_opt.systems import make_system

TIGHT = DDPOptions(max_iter=500, tol_cost=1e-12, tol_step=1e-9, mu_init=1e-6)


def unicycle_ocp(T, x0=(-1.0, -1.0, 1.0), bound=np.inf):
    s = make_system("unicycle")
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
    model = build_model("unicycle_lqr", x, u, ca.SX.sym("r", 0), s.discrete(x, u, 0),
                        {"state": 0.5 * ca.sumsqr(x), "control": 0.5 * ca.sumsqr(u)},
                        ca.SX.sym("rT", 0), {"terminal": 0.5 * ca.sumsqr(x)})
    b = np.full((T, 2), bound)
    return s, OCP(model, np.array(x0), np.zeros((T, 0)), np.zeros(0), -b, b)


def ipopt_reference(step, stage_cost, terminal_cost, x0, T, n, m, lo, hi, w0):
    """Multiple shooting with IPOPT: min sum l(x_t, u_t) + l_T(x_T), x_{t+1} = step(x_t, u_t)."""
    X = ca.MX.sym("X", n, T + 1)
    U = ca.MX.sym("U", m, T)
    J, g = 0, [X[:, 0] - x0]
    for t in range(T):
        J += stage_cost(X[:, t], U[:, t], t)
        g.append(X[:, t + 1] - step(X[:, t], U[:, t], t))
    J += terminal_cost(X[:, T])
    z = ca.vertcat(ca.vec(X), ca.vec(U))
    solver = ca.nlpsol("s", "ipopt", {"x": z, "f": J, "g": ca.vertcat(*g)},
                       {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": 1e-12,
                        "ipopt.constr_viol_tol": 1e-12, "ipopt.max_iter": 3000})
    lbz = np.concatenate([np.full(n * (T + 1), -np.inf), lo.ravel()])
    ubz = np.concatenate([np.full(n * (T + 1), np.inf), hi.ravel()])
    zinit = np.concatenate([np.zeros(n * (T + 1)), w0.ravel()])
    sol = solver(x0=zinit, lbx=lbz, ubx=ubz, lbg=0, ubg=0)
    assert solver.stats()["success"]
    return float(sol["f"]), np.asarray(sol["x"][n * (T + 1):]).reshape(T, m)


@pytest.mark.parametrize("T, expected", [(100, 17.238749), (200, 17.507575)])
def test_unicycle_matches_ipopt_and_crocoddyl_costs(T, expected):
    s, ocp = unicycle_ocp(T)
    res = solve_ddp(ocp, np.zeros((T, 2)), TIGHT)
    assert res.status is Status.CONVERGED
    f = lambda x, u, t: s._step_fn(x, u, 1)
    ref, _ = ipopt_reference(f, lambda x, u, t: 0.5 * ca.sumsqr(x) + 0.5 * ca.sumsqr(u),
                             lambda x: 0.5 * ca.sumsqr(x), np.array([-1.0, -1, 1]), T, 3, 2,
                             np.full((T, 2), -np.inf), np.full((T, 2), np.inf), np.zeros((T, 2)))
    assert res.cost == pytest.approx(ref, rel=1e-4)
    assert res.cost == pytest.approx(expected, rel=1e-6)  # Crocoddyl's value (SPEC 8)


def test_bounded_unicycle_matches_ipopt_with_active_bounds():
    T, bound = 100, 0.4
    s, ocp = unicycle_ocp(T, bound=bound)
    res = solve_ddp(ocp, np.zeros((T, 2)), TIGHT)
    f = lambda x, u, t: s._step_fn(x, u, 1)
    b = np.full((T, 2), bound)
    ref, u_ref = ipopt_reference(f, lambda x, u, t: 0.5 * ca.sumsqr(x) + 0.5 * ca.sumsqr(u),
                                 lambda x: 0.5 * ca.sumsqr(x), np.array([-1.0, -1, 1]), T, 3, 2, -b, b,
                                 np.zeros((T, 2)))
    active = np.abs(np.abs(res.ws) - bound) < 1e-7
    assert active.sum() >= 5, "the bounds must bind in this test"
    assert np.all(np.abs(res.ws) <= bound + 1e-12)
    assert res.cost == pytest.approx(ref, rel=1e-4)
    assert np.all(res.K[active.any(axis=1) & active[:, 0], 0] == 0.0)  # no feedback on clamped v


def test_box_pushing_single_face_matches_ipopt_with_active_bounds():
    s = make_system("box_pushing")
    T = 60
    x0, goal, tol = np.zeros(3), np.array([3.0, 0.6, 0.4]), np.array([0.1, 0.1, 0.2])
    ocp = fixed_mode_ocp(s, x0, goal, tol, np.zeros(T, int))
    w0 = np.tile([0.25, 0.0], (T, 1))
    res = solve_ddp(ocp, w0, TIGHT)
    w = ObjectiveWeights()
    step = lambda x, u, t: s._step_fn(x, u, np.eye(4)[0])
    ref, u_ref = ipopt_reference(step, lambda x, u, t: control_cost(s, u, w.control),
                                 lambda x: goal_cost(s, x, goal, tol, w.goal), x0, T, 3, 2,
                                 ocp.lower, ocp.upper, w0)
    at_vmax = np.abs(res.ws[:, 0] - s.upper[0, 0]) < 1e-7
    assert at_vmax.sum() >= 5, "the speed bound must bind in this test"
    assert res.cost == pytest.approx(ref, rel=1e-4)
    np.testing.assert_allclose(res.ws, u_ref, atol=2e-3)


def test_history_callback_and_monotone_cost():
    _, ocp = unicycle_ocp(80)
    hist = HistoryCallback()
    res = solve_ddp(ocp, np.zeros((80, 2)), DDPOptions(callbacks=(hist,)))
    costs = [h.cost for h in hist.history if h.accepted]
    assert len(costs) >= 2 and all(b <= a for a, b in zip(costs, costs[1:]))
    assert costs[-1] == pytest.approx(res.cost)
    assert "converged" in str(res)


def _brute_force_qp(H, g, lo, hi, a):
    """Enumerate active sets (each variable free, at lower or at upper) and keep the best feasible KKT point."""
    import itertools
    m = len(g)
    best, best_val = None, np.inf
    for states in itertools.product((0, -1, 1), repeat=m):
        fixed = np.array([s != 0 for s in states])
        d = np.where(np.array(states) < 0, lo, hi) * fixed
        F = ~fixed
        if F.any():
            HF = H[np.ix_(F, F)]
            rhs = -(g[F] + H[np.ix_(F, fixed)] @ d[fixed])
            aF = a[F]
            if np.any(aF):
                KKT = np.block([[HF, aF[:, None]], [aF[None], np.zeros((1, 1))]])
                sol = np.linalg.solve(KKT, np.concatenate([rhs, [-a[fixed] @ d[fixed]]]))
                d[F] = sol[:-1]
            else:
                d[F] = np.linalg.solve(HF, rhs)
        if np.all(d >= lo - 1e-9) and np.all(d <= hi + 1e-9) and abs(a @ d) < 1e-9:
            val = 0.5 * d @ H @ d + g @ d
            if val < best_val:
                best, best_val = d, val
    return best, best_val


@pytest.mark.parametrize("seed", range(40))
def test_knot_qp_matches_brute_force(seed):
    """Random QPs; odd seeds start p at or next to a vertex of the simplex (every p entry at a
    bound: the degenerate case in which the equality's multiplier is not fixed by the free set),
    with stage-1-like gradients (large and nearly equal on p)."""
    rng = np.random.default_rng(seed)
    m_u, na = 2, 3 + seed % 2
    m = m_u + na
    A = rng.normal(size=(m, m))
    H = A @ A.T + 0.1 * np.eye(m)
    g = rng.normal(size=m) * 3
    p = rng.dirichlet(np.ones(na))
    p[rng.integers(na)] = 0.0
    p /= p.sum()
    if seed % 2:
        p = np.zeros(na)
        p[rng.integers(na)] = 1.0
        if seed % 4 == 1:  # two entries sharing the mass, the rest at zero
            p[:2] = [0.5, 0.5] if p[0] == 1.0 or p[1] == 1.0 else p[:2]
            p /= p.sum()
        g[m_u:] = -650.0 + rng.normal(size=na)
        H[m_u:, m_u:] += 3.0
    lo = np.concatenate([rng.uniform(-1, -0.01, m_u), -p])
    hi = np.concatenate([rng.uniform(0.01, 1, m_u), 1 - p])
    a = np.concatenate([np.zeros(m_u), np.ones(na)])
    d, K, free = np.zeros(m), np.zeros((m, 3)), np.zeros(m, np.bool_)
    Qux = rng.normal(size=(m, 3))
    assert _qp(H, g, lo, hi, a, Qux, d, K, free, 100) == QP_OK
    ref, ref_val = _brute_force_qp(H, g, lo, hi, a)
    assert 0.5 * d @ H @ d + g @ d == pytest.approx(ref_val, abs=1e-9)
    assert abs(a @ d) < 1e-12 and np.all(d >= lo - 1e-12) and np.all(d <= hi + 1e-12)
    assert np.all(K[~free] == 0.0)
    assert np.allclose(a @ K, 0.0)  # gains keep p on the simplex


def _riccati(D, DT, n, m, mu):
    """Tassa's backward recursion in dense numpy (no bounds): k, K, dV1, dV2."""
    T = len(D)
    o = np.cumsum([n, n * n, n * m + 1, n, m, n * n, m * n, m * m])
    Vx, Vxx = DT[1:1 + n], DT[1 + n:].reshape(n, n)
    k, K, dV1, dV2 = np.zeros((T, m)), np.zeros((T, m, n)), 0.0, 0.0
    for t in range(T - 1, -1, -1):
        r = D[t]
        fx, fw = r[o[0]:o[1]].reshape(n, n), r[o[1]:o[1] + n * m].reshape(n, m)
        lx, lw = r[o[2]:o[3]], r[o[3]:o[4]]
        lxx, lwx, lww = r[o[4]:o[5]].reshape(n, n), r[o[5]:o[6]].reshape(m, n), r[o[6]:o[7]].reshape(m, m)
        Qx, Qu = lx + fx.T @ Vx, lw + fw.T @ Vx
        Qxx, Qux, Quu = lxx + fx.T @ Vxx @ fx, lwx + fw.T @ Vxx @ fx, lww + fw.T @ Vxx @ fw
        H = 0.5 * (Quu + Quu.T) + mu * np.eye(m)
        k[t], K[t] = -np.linalg.solve(H, Qu), -np.linalg.solve(H, Qux)
        dV1 += k[t] @ Qu
        dV2 += 0.5 * k[t] @ Quu @ k[t]
        Vx = Qx + K[t].T @ Quu @ k[t] + K[t].T @ Qu + Qux.T @ k[t]
        Vxx = Qxx + K[t].T @ Quu @ K[t] + K[t].T @ Qux + Qux.T @ K[t]
        Vxx = 0.5 * (Vxx + Vxx.T)
    return k, K, dV1, dV2


@pytest.mark.parametrize("zeros", [0.0, 0.5, 0.9])
def test_backward_pass_matches_dense_riccati(zeros):
    """On random knot derivatives, dense or with exact zeros in f_x and f_w as in the shipped
    models (structural ones, the same at every knot and declared to the kernel, and others at
    some knots only, whole rows and columns among them), the backward pass gives the gains and
    expected improvement of Tassa's recursion written out in numpy, and the same bits as when
    no zero is declared."""
    from types import SimpleNamespace

    from chddp_opt.ddp import _backward, _dims
    from chddp_opt.models import jacobian_columns, kernel_arrays

    n, m, T, mu = 3, 2, 12, 0.5  # the warmed-up unicycle size: no new compile
    rng = np.random.default_rng(int(zeros * 10))
    S = n + n * n + n * m + 1 + n + m + n * n + m * n + m * m
    D = rng.normal(size=(T, S))
    o = np.cumsum([n, n * n, n * m + 1, n, m, n * n, m * n, m * m])
    structural = rng.random(n * n + n * m) < zeros
    for t in range(T):
        f = D[t, o[0]:o[1] + n * m]
        f[structural | (rng.random(f.size) < zeros / 2)] = 0.0
        if t % 3 == 0:
            D[t, o[0] + n * (t % n):o[0] + n * (t % n + 1)] = 0.0  # a row of f_x
            D[t, o[1] + (t % m):o[1] + n * m:m] = 0.0  # a column of f_w
        A, B = rng.normal(size=(n, n)), rng.normal(size=(m, m))
        D[t, o[4]:o[5]] = (A @ A.T + np.eye(n)).ravel()
        D[t, o[6]:o[7]] = (B @ B.T + np.eye(m)).ravel()
    C = rng.normal(size=(n, n))
    DT = np.concatenate([[0.0], rng.normal(size=n), (C @ C.T).ravel()])
    declared = SimpleNamespace(jacobian=(tuple(np.flatnonzero(~structural[:n * n])),
                                         tuple(np.flatnonzero(~structural[n * n:]))))
    out = []
    for pattern in (jacobian_columns(n, m), jacobian_columns(n, m, [declared])):
        k, K, free = np.zeros((T, m)), np.zeros((T, m, n)), np.zeros((T, m), np.bool_)
        big = np.full((T, m), 1e9)
        code, dV1, dV2, _ = _backward(*kernel_arrays(), np.zeros((T + 1, n)), np.zeros((T, m)), np.zeros((T, 0)),
                                      np.zeros(0), D, DT, *pattern, False, mu, -big, big, np.zeros(m),
                                      k, K, free, 50, *_dims(n, m))
        assert code == QP_OK and free.all()
        out.append((k, K, dV1, dV2))
    k_ref, K_ref, dV1_ref, dV2_ref = _riccati(D, DT, n, m, mu)
    k, K, dV1, dV2 = out[0]
    assert np.allclose(k, k_ref, rtol=1e-9, atol=1e-12) and np.allclose(K, K_ref, rtol=1e-9, atol=1e-12)
    assert dV1 == pytest.approx(dV1_ref, rel=1e-9) and dV2 == pytest.approx(dV2_ref, rel=1e-9)
    assert all(np.array_equal(a, b) for a, b in zip(out[0], out[1]))
    if zeros:
        assert structural.any() and len(jacobian_columns(n, m, [declared])[0]) < n + 1 + n * n


def test_jacobian_columns_are_the_union_of_a_family():
    """build_models records where f_x and f_w can be nonzero, the union over its models (one
    per mode, as stage 2's), and an OCP's kernels get those columns (every entry for a model
    whose jacobian is not known)."""
    from chddp_opt.models import build_models, jacobian_columns

    x, u, r = ca.SX.sym("x", 3), ca.SX.sym("u", 2), ca.SX.sym("r", 0)
    fs = [ca.vertcat(x[0] + u[0], x[1], x[2] * x[0]), ca.vertcat(x[0], x[1] + u[1] * x[2], x[2])]
    family = build_models("pattern_probe", x, u, r, fs, {"u": ca.sumsqr(u)}, ca.SX.sym("rT", 0), {})
    fx = np.zeros((3, 3), bool)
    fx[[0, 1, 2, 2, 1], [0, 1, 2, 0, 2]] = True  # union of the two modes' d f / d x
    fw = np.zeros((3, 2), bool)
    fw[[0, 1], [0, 1]] = True
    assert all(md.jacobian == (tuple(np.flatnonzero(fx)), tuple(np.flatnonzero(fw))) for md in family)
    fxs, fws = jacobian_columns(3, 2, family)
    for cols, mask in ((fxs, fx), (fws, fw)):
        c = mask.shape[1]
        ptr, rows = cols[:c + 1], cols[c + 1:]
        assert [list(rows[ptr[j]:ptr[j + 1]]) for j in range(c)] == [list(np.flatnonzero(mask[:, j])) for j in range(c)]
    ocp = OCP(family[0], np.zeros(3), np.zeros((4, 0)), np.zeros(0), -np.ones((4, 2)), np.ones((4, 2)),
              models=family, model_index=np.array([0, 1, 0, 1]))
    data = ocp.create_data()
    assert np.array_equal(data.fxs, fxs) and np.array_equal(data.fws, fws)
    dense = jacobian_columns(3, 2, [family[0], replace(family[1], jacobian=None)])
    assert np.array_equal(dense[0], jacobian_columns(3, 2)[0]) and len(dense[0]) == 4 + 9


def test_gains_are_computed_on_the_returned_trajectory():
    """Cut after 2 iterations: the returned (k, K) equal a fresh backward pass about (xs, ws)."""
    from chddp_opt.ddp import final_gains

    s = make_system("box_pushing")
    T = 60
    ocp = fixed_mode_ocp(s, np.zeros(3), np.array([1.0, 0.5, 0.3]), np.full(3, 0.1), np.zeros(T, int))
    res = solve_ddp(ocp, np.tile([0.25, 0.0], (T, 1)), DDPOptions(max_iter=2))
    assert res.status is Status.MAX_ITERATIONS and res.iterations == 2 and res.reason
    k, K, free = final_gains(ocp.create_data(), res.xs, res.ws, np.zeros(2), DDPOptions().mu_min, DDPOptions())
    np.testing.assert_allclose(res.K, K, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(res.free, free)
    assert np.any(res.K != 0)


def test_one_ocp_solved_by_two_threads_at_once():
    """Work arrays belong to the solve (OCP.create_data): concurrent solves of one OCP agree with
    a sequential solve."""
    from concurrent.futures import ThreadPoolExecutor

    s = make_system("box_pushing")
    T = 120
    ocp = fixed_mode_ocp(s, np.zeros(3), np.array([2.0, 1.0, 0.5]), np.full(3, 0.1), np.zeros(T, int))
    ws0 = np.tile([0.25, 0.0], (T, 1))
    ref = solve_ddp(ocp, ws0)
    with ThreadPoolExecutor(4) as pool:
        outs = list(pool.map(lambda _: solve_ddp(ocp, ws0), range(4)))
    for r in outs:
        assert r.cost == ref.cost
        np.testing.assert_array_equal(r.ws, ref.ws)


def test_models_are_cached_by_system_structure():
    """Two systems with equal values share one compiled model and its parameters; another value
    of a run-time parameter shares the compiled model and binds its own values."""
    from chddp_opt.objective import fixed_mode_model
    from chddp_opt.systems.box_pushing import box_pushing

    a, b = box_pushing(width=0.5), box_pushing(width=0.5)  # two objects, one value
    assert a is not b and a == b and hash(a) == hash(b)
    ma, mb = fixed_mode_model(a), fixed_mode_model(b)
    assert ma.library is mb.library and ma.theta == mb.theta
    c = box_pushing(width=0.6)
    mc = fixed_mode_model(c)
    assert c != a and mc.library is ma.library and mc.theta != ma.theta
    assert make_system("box_pushing", {"width": 0.5}) is make_system("box_pushing", {"width": 0.5})


def test_control_cost_is_continuous_in_the_bounds():
    """Bounds [0, 1] and [1e-6, 1] give (nearly) the same objective; SPEC 4's one objective."""
    import casadi as ca

    from chddp_opt.objective import control_scale
    from chddp_opt.systems import HybridSystem

    def system(lo):
        x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
        return HybridSystem("line", x, u, [u], lower=[lo], upper=[1.0], pose=(0, 0, None))

    values = []
    for lo in (0.0, 1e-6, -1e-6, -1.0, 0.3):
        c, sc = control_scale(system(lo))
        values.append(((0.7 - c[0]) / sc[0]) ** 2)
    assert abs(values[0] - values[1]) < 1e-5 and abs(values[0] - values[2]) < 1e-5
    assert values[3] == pytest.approx(0.49)  # symmetric box: |u / 1|^2
    assert values[4] == pytest.approx((0.4 / 0.7) ** 2)  # least-effort point 0.3, scale 0.7


# ---------------------------------------------------------------------------------------------
# native knot calls, stopping rules


def _solve_both_paths(monkeypatch, solve):
    """solve() once with the compiled functions called knot by knot from numba and once through
    CasADi's mapped functions (models.FORCE_CASADI_MAPS)."""
    from chddp_opt import models

    native = solve()
    monkeypatch.setattr(models, "FORCE_CASADI_MAPS", True)
    mapped = solve()
    return native, mapped


def test_native_calls_are_used_and_match_casadi_maps():
    """Derivatives and rollouts through the C entry points equal CasADi's own mapped evaluation."""
    import os

    from chddp_opt import models

    if os.environ.get("CHDDP_NO_COMPILE"):
        pytest.skip("no compiled code in this run")
    _, ocp = unicycle_ocp(40, bound=0.4)
    data = ocp.create_data()
    assert data.native, "compiled models must be evaluated natively (the speed depends on it)"
    rng = np.random.default_rng(3)
    xs, ws = rng.normal(size=(41, 3)), rng.uniform(-0.4, 0.4, (40, 2))
    k, K = rng.normal(size=(40, 2)), rng.normal(size=(40, 2, 3))
    D, DT = (a.copy() for a in data.derivatives(xs, ws))
    roll = data.rollout(xs, ws, k, K, 0.3)
    models.FORCE_CASADI_MAPS = True
    try:
        ref = ocp.create_data()
    finally:
        models.FORCE_CASADI_MAPS = False
    assert not ref.native
    D_ref, DT_ref = ref.derivatives(xs, ws)
    np.testing.assert_allclose(D, D_ref, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(DT, DT_ref, rtol=1e-14, atol=1e-14)
    roll_ref = ref.rollout(xs, ws, k, K, 0.3)
    np.testing.assert_allclose(roll[0], roll_ref[0], rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(roll[1], roll_ref[1], rtol=1e-14, atol=1e-14)
    assert roll[2] == pytest.approx(roll_ref[2], rel=1e-13)


def test_stage1_iterates_do_not_depend_on_the_evaluation_path(monkeypatch):
    """Stage 1 (simplex QP, mu retries after non-convex knots) takes the same iterates whether the
    derivatives come from the fused native backward pass or from CasADi's maps."""
    from chddp_opt.stage1 import reference_states, solve_stage1

    s = make_system("box_pushing")
    x0, goal, tol = np.zeros(3), np.array([-2.0, 0.0, np.pi / 2]), np.array([0.1, 0.1, 0.2])
    ref = reference_states(s, np.array([x0[:2], goal[:2]]), x0, goal, 120)
    a, b = _solve_both_paths(monkeypatch, lambda: solve_stage1(s, x0, goal, tol, ref))
    assert a.iterations == b.iterations
    np.testing.assert_allclose(a.us, b.us, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.p, b.p, rtol=0, atol=1e-12)


def test_stop_rule_is_validated():
    with pytest.raises(ValueError, match="stop"):
        DDPOptions(stop="gradient")
    with pytest.raises(ValueError, match="tol_expected"):
        DDPOptions(stop="expected", tol_expected=0.0)


@pytest.mark.parametrize("T", [100, 200])
def test_expected_improvement_rule_reaches_crocoddyls_cost_in_fewer_iterations(T):
    """At BoxFDDP's threshold (5e-5) our cost agrees with Crocoddyl's BoxFDDP at the same threshold
    to 1e-6 relative, in fewer iterations than the relative rule; at 1e-9 it is Crocoddyl's
    converged value (SPEC 8)."""
    crocoddyl = pytest.importorskip("crocoddyl")
    _, ocp = unicycle_ocp(T)
    model = crocoddyl.ActionModelUnicycle()
    model.costWeights = np.array([1.0, 1.0])
    problem = crocoddyl.ShootingProblem(np.array([-1.0, -1.0, 1.0]), [model] * T, model)
    problem.nthreads = 1
    croc = crocoddyl.SolverBoxFDDP(problem)
    croc.solve([], [], 100)
    fast = solve_ddp(ocp, np.zeros((T, 2)), DDPOptions(stop="expected", mu_init=1e-9))
    slow = solve_ddp(ocp, np.zeros((T, 2)), DDPOptions(stop="relative", mu_init=1e-9))
    assert fast.status is Status.CONVERGED and slow.status is Status.CONVERGED
    assert fast.cost == pytest.approx(croc.cost, rel=1e-6)
    assert fast.iterations < slow.iterations
    tight = solve_ddp(ocp, np.zeros((T, 2)), DDPOptions(stop="expected", tol_expected=1e-9, mu_init=1e-9))
    assert tight.cost == pytest.approx({100: 17.238749, 200: 17.507575}[T], abs=1e-6)
    # it stopped after a full step predicted to gain less than the threshold
    last = tight.history[-1]
    assert last.accepted and last.alpha == 1.0 and last.expected < 1e-9


def test_expected_rule_stops_at_an_optimum_even_when_no_step_is_accepted():
    """Started at the optimum the model predicts no decrease: the expected rule converges after one
    iteration whether or not rounding lets the line search accept a step."""
    _, ocp = unicycle_ocp(60)
    opt = solve_ddp(ocp, np.zeros((60, 2)), TIGHT)
    again = solve_ddp(ocp, opt.ws, DDPOptions(stop="expected", tol_expected=1e-9))
    assert again.status is Status.CONVERGED and again.iterations == 1
    assert again.cost <= opt.cost + 1e-12


def test_gains_are_made_on_first_access_about_the_returned_trajectory():
    """DDPResult.K is computed lazily (a solve whose gains are never read does not pay for them),
    and equals a fresh backward pass about the returned (xs, ws)."""
    from chddp_opt.ddp import final_gains

    _, ocp = unicycle_ocp(50, bound=0.4)
    res = solve_ddp(ocp, np.zeros((50, 2)), DDPOptions(stop="expected"))
    assert "_gains" not in res.__dict__  # not made yet
    k, K, free = final_gains(ocp.create_data(), res.xs, res.ws, np.zeros(2), DDPOptions().mu_min, DDPOptions())
    np.testing.assert_array_equal(res.K, K)
    np.testing.assert_array_equal(res.k, k)
    np.testing.assert_array_equal(res.free, free)
    assert res.cost_terms["terminal"] > 0 and sum(res.cost_terms.values()) == pytest.approx(res.cost, rel=1e-12)


def test_warm_up_compiles_exactly_what_a_solve_uses():
    """On numba (the kernels' fallback), after warm_up((n, m)) a solve of that size adds no numba
    signature (so a warm-up at install time leaves nothing for the first solve to compile)."""
    from chddp_opt import ddp, kernels, models

    kernels.use_jit()  # the module names are numba's dispatchers from here on
    ddp.warm_up(((3, 2),))
    kernels = (ddp._backward, ddp._interior_newton, ddp._qp_ws, ddp._linear_rollout, models.native_rollout,
               models.knot_diff, models.terminal_diff, models.native_terms)
    before = {k: set(k.signatures) for k in kernels}
    _, ocp = unicycle_ocp(30, bound=0.3)  # bounds bind: the active-set QP runs too
    ocp = OCP(ocp.model, ocp.x0, ocp.params, ocp.terminal_params, ocp.lower, ocp.upper,
              slack=lambda xs: 3.0 - xs[:, 0])  # the fraction-to-boundary rule runs too
    res = solve_ddp(ocp, np.zeros((30, 2)), DDPOptions(stop="expected", fraction_to_boundary=0.9))
    assert res.K is not None and np.any(~res.free) and res.cost_terms["state"] > 0
    for k in kernels:
        assert set(k.signatures) == before[k], f"{k.__name__} compiled a new signature"


def test_result_pickles_with_its_gains():
    """Results cross process boundaries (batch studies): pickling makes the lazy gains and terms."""
    import pickle

    _, ocp = unicycle_ocp(30, bound=0.4)
    res = solve_ddp(ocp, np.zeros((30, 2)), DDPOptions(stop="expected"))
    back = pickle.loads(pickle.dumps(res))
    np.testing.assert_array_equal(back.K, res.K)
    np.testing.assert_array_equal(back.ws, res.ws)
    assert back.cost_terms == res.cost_terms and back.status is res.status


def test_line_search_options_are_validated():
    with pytest.raises(ValueError, match="alpha_start"):
        DDPOptions(alpha_start="half")
    with pytest.raises(ValueError, match="fraction_to_boundary"):
        DDPOptions(fraction_to_boundary=-0.5)
    with pytest.raises(ValueError, match="fraction_to_boundary"):
        DDPOptions(fraction_to_boundary=float("nan"))


def _wall_ocp(T: int = 40, mu: float = 1e-2):
    """1-D point x' = x + 0.1 u pulled towards x = 2 by its cost, a log barrier keeping x < 1:
    the full DDP step from x = 0 crosses the wall (infinite cost)."""
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
    track = ca.sumsqr(x - 2) + 0.01 * ca.sumsqr(u)
    model = build_model("wall_probe", x, u, ca.SX.sym("r", 0), x + 0.1 * u,
                        {"track": track, "barrier": -mu * ca.log(1 - x[0])},
                        ca.SX.sym("rT", 0), {"end": 10 * ca.sumsqr(x - 2) - mu * ca.log(1 - x[0])})
    inf = np.full((T, 1), np.inf)
    return OCP(model, np.zeros(1), np.zeros((T, 0)), np.zeros(0), -inf, inf, slack=lambda xs: 1.0 - xs[:, 0])


def test_linearised_rollout_is_the_derivative_of_the_rollout_in_alpha():
    """The fraction-to-boundary rule's first-order rollout equals d x(alpha) / d alpha at 0 of the
    real (nonlinear) forward pass, by central differences."""
    from chddp_opt.ddp import _dims, _linear_rollout

    _, ocp = unicycle_ocp(30)
    data = ocp.create_data()
    rng = np.random.default_rng(0)
    ws = rng.normal(size=(30, 2)) * 0.3
    xs, _, _ = data.simulate(ws)
    data.derivatives(xs, ws)
    k, K = rng.normal(size=(30, 2)), rng.normal(size=(30, 2, 3)) * 0.2
    dx = np.empty_like(xs)
    _linear_rollout(data.D, k, K, *_dims(3, 2), dx)
    h = 1e-6
    plus, minus = data.rollout(xs, ws, k, K, h)[0], data.rollout(xs, ws, k, K, -h)[0]
    np.testing.assert_allclose(dx, (plus - minus) / (2 * h), rtol=1e-6, atol=1e-7)


def test_cheaper_line_searches_reach_the_same_optimum_with_fewer_rollouts():
    """Adaptive first step and fraction to the boundary: the same optimum of a barrier problem
    (x stays below the wall at every accepted iterate), with fewer line-search rollouts."""
    ocp = _wall_ocp()
    T = ocp.T
    runs = {}
    for name, extra in (("tassa", {}), ("adaptive", dict(alpha_start="adaptive")),
                        ("boundary", dict(fraction_to_boundary=0.995)),
                        ("both", dict(alpha_start="adaptive", fraction_to_boundary=0.995))):
        seen = []
        opts = DDPOptions(max_iter=300, stop="expected", tol_expected=1e-10, mu_init=1e-6, **extra)
        res = solve_ddp(ocp, np.zeros((T, 1)), opts, accept=lambda xn, wn: seen.append(xn) or True)
        assert res.status is Status.CONVERGED, name
        assert all(np.all(x[:, 0] < 1.0) for x in seen)
        assert res.rollouts == sum(h.trials for h in res.history)
        runs[name] = res
    ref = runs["tassa"]
    for name, res in runs.items():
        assert res.cost == pytest.approx(ref.cost, rel=1e-7), name
        np.testing.assert_allclose(res.xs, ref.xs, atol=1e-4)
    # the default search starts every iteration at alpha = 1, outside the barrier's domain
    assert ref.history[0].trials > 1
    for name in ("adaptive", "boundary", "both"):
        assert runs[name].rollouts < ref.rollouts, (name, runs[name].rollouts, ref.rollouts)
    # the boundary rule's first trial stays inside to first order: the first iteration is accepted
    # at its first trial
    assert runs["boundary"].history[0].trials == 1 and runs["boundary"].history[0].accepted
