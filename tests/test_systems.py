"""Every registered system: compiled derivatives against central finite differences."""

import numpy as np
import pytest

from chddp_opt.objective import fixed_mode_model
from chddp_opt.regions import RegionSet
from chddp_opt.stage1 import Stage1Options, relaxed_model
from chddp_opt.stage2 import stage2_model
from chddp_opt.systems import available_systems, make_system
from chddp_opt.systems.box_pushing import limit_surface_c


def _split(model, row):
    n, m, o = model.n, model.m, model.offsets
    get = lambda k, size, shape: row[o[k]:o[k] + size].reshape(shape)
    return dict(f=get("f", n, (n,)), fx=get("fx", n * n, (n, n)), fw=get("fw", n * m, (n, m)),
                l=row[o["l"]], lx=get("lx", n, (n,)), lw=get("lw", m, (m,)), lxx=get("lxx", n * n, (n, n)),
                lwx=get("lwx", m * n, (m, n)), lww=get("lww", m * m, (m, m)))


def _eval(model, x, w, r):
    return _split(model, np.asarray(model.diff(x, w, model.knot_params(r))).ravel())


def _fd_check(model, x, w, r, second=True, h=1e-6):
    d = _eval(model, x, w, r)
    n, m = len(x), len(w)
    fx, fw = np.zeros((n, n)), np.zeros((n, m))
    gx, gw = np.zeros(n), np.zeros(m)
    lxx, lwx, lww = np.zeros((n, n)), np.zeros((m, n)), np.zeros((m, m))
    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        dp, dm = _eval(model, x + e, w, r), _eval(model, x - e, w, r)
        fx[:, i] = (dp["f"] - dm["f"]) / (2 * h)
        gx[i] = (dp["l"] - dm["l"]) / (2 * h)
        lxx[:, i] = (dp["lx"] - dm["lx"]) / (2 * h)
        lwx[:, i] = (dp["lw"] - dm["lw"]) / (2 * h)
    for j in range(m):
        e = np.zeros(m)
        e[j] = h
        dp, dm = _eval(model, x, w + e, r), _eval(model, x, w - e, r)
        fw[:, j] = (dp["f"] - dm["f"]) / (2 * h)
        gw[j] = (dp["l"] - dm["l"]) / (2 * h)
        lww[:, j] = (dp["lw"] - dm["lw"]) / (2 * h)
    tol = dict(rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(d["fx"], fx, **tol)
    np.testing.assert_allclose(d["fw"], fw, **tol)
    np.testing.assert_allclose(d["lx"], gx, **tol)
    np.testing.assert_allclose(d["lw"], gw, **tol)
    if second:
        np.testing.assert_allclose(d["lxx"], lxx, **tol)
        np.testing.assert_allclose(d["lwx"], lwx, **tol)
        np.testing.assert_allclose(d["lww"], lww, **tol)


def _random_point(system, rng):
    x = rng.uniform(-2, 2, system.n)
    lo, hi = np.max(system.lower, 0), np.min(system.upper, 0)
    lo, hi = np.where(np.isfinite(lo), lo, -1.0), np.where(np.isfinite(hi), hi, 1.0)
    u = lo + (hi - lo) * rng.uniform(0.1, 0.9, system.m)
    return x, u


@pytest.mark.parametrize("name", available_systems())
def test_fixed_mode_derivatives_match_finite_differences(name):
    system = make_system(name)
    model = fixed_mode_model(system)
    rng = np.random.default_rng(0)
    for a in range(system.n_modes):
        x, u = _random_point(system, rng)
        p = np.eye(system.n_modes)[a]
        goal = rng.uniform(-1, 1, system.n)
        d = np.asarray(model.terminal_diff(x, model.knot_params(np.concatenate([goal, np.full(system.n, 0.3)])))).ravel()
        assert np.all(np.isfinite(d))
        _fd_check(model, x, u, p)


def _relaxed_point(system, rng, c_st: float, c_sw: float):
    """A random point of the stage-1 model: state z = (x, previous p) (x alone for one mode),
    control w = (u, p), parameters r = (reference, tracking weights, C_ST, switching weight)."""
    n, na = system.n, system.n_modes
    x, u = _random_point(system, rng)
    p = rng.dirichlet(np.ones(na))
    p = np.where(np.abs(p - 1 / na) < 1e-3, p + 2e-3, p)  # away from the tent's peak
    z = np.concatenate([x, rng.dirichlet(np.ones(na))]) if na > 1 else x
    r = np.concatenate([rng.uniform(-1, 1, n), rng.uniform(0.1, 1, n), [c_st, c_sw]])
    return z, np.concatenate([u, p]), r


@pytest.mark.parametrize("name", available_systems())
def test_relaxed_derivatives_match_finite_differences(name):
    system = make_system(name)
    model = relaxed_model(system, Stage1Options())
    rng = np.random.default_rng(1)
    for _ in range(3):
        z, w, r = _relaxed_point(system, rng, 0.5, 2.0)
        # the sparsity term is linearised by design: only first derivatives of l are exact
        _fd_check(model, z, w, r, second=False)


def _fd_terminal(model, x, rT, h=1e-6):
    d = np.asarray(model.terminal_diff(x, model.knot_params(rT))).ravel()
    n = len(x)
    lT, gx, H = d[0], d[1:1 + n], d[1 + n:].reshape(n, n)
    fd_g, fd_H = np.zeros(n), np.zeros((n, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        dp, dm = (np.asarray(model.terminal_diff(x + s * e, model.knot_params(rT))).ravel() for s in (1, -1))
        fd_g[i] = (dp[0] - dm[0]) / (2 * h)
        fd_H[:, i] = (dp[1:1 + n] - dm[1:1 + n]) / (2 * h)
    np.testing.assert_allclose(gx, fd_g, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(H, fd_H, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(H, H.T, atol=1e-12)
    return lT


def _region_around(system, x, rng, faces: int, slack: float) -> np.ndarray:
    """Padded rows of a random convex region holding the footprint at x with at least ``slack``."""
    V = np.asarray(system.footprint_world(x), float).reshape(-1, 2)  # (k, 2)
    k = int(rng.integers(3, faces + 1))
    ang = np.sort(rng.uniform(0, 2 * np.pi, k))
    A = np.column_stack([np.cos(ang), np.sin(ang)])
    b = np.max(V @ A.T, axis=0) + slack + rng.uniform(0, 0.5, k)
    return RegionSet(A=(A,), b=(b,), coverage=1.0, seconds=0.0, inflation=0.0).padded(np.array([0]), faces)[0]


@pytest.mark.parametrize("name", available_systems())
def test_terminal_cost_derivatives_match_finite_differences(name):
    system = make_system(name)
    rng = np.random.default_rng(4)
    n, na = system.n, system.n_modes
    for _ in range(3):
        x, goal = rng.uniform(-2, 2, n), rng.uniform(-2, 2, n)
        tol = rng.uniform(0.05, 0.5, n)
        assert _fd_terminal(fixed_mode_model(system), x, np.concatenate([goal, tol])) >= 0
        z = np.concatenate([x, rng.dirichlet(np.ones(na))]) if na > 1 else x
        assert _fd_terminal(relaxed_model(system, Stage1Options()), z, np.concatenate([goal, tol])) >= 0
        # stage 2: the goal term plus the barrier of the last segment's region (mu > 0)
        rT = np.concatenate([goal, tol, _region_around(system, x, rng, 8, 0.05), [0.3]])
        _fd_terminal(stage2_model(system, faces=8), x, rT)


@pytest.mark.parametrize("name", available_systems())
def test_relaxed_second_derivatives_without_sparsity(name):
    """With C_ST = 0 the stage-1 model's Hessians (tracking, control and the smoothed
    total-variation switching term) are exact."""
    system = make_system(name)
    model = relaxed_model(system, Stage1Options())
    rng = np.random.default_rng(5)
    for _ in range(3):
        z, w, r = _relaxed_point(system, rng, 0.0, 3.0)
        _fd_check(model, z, w, r, second=True)


def _random_regions(rng, faces: int) -> np.ndarray:
    """Two random convex regions as stage-2 parameters (2 x [A row-major | b]), each with
    ``faces`` or fewer active rows, placed so that some footprint vertices violate them."""
    out = []
    for _ in range(2):
        k = int(rng.integers(3, faces + 1))
        ang = np.sort(rng.uniform(0, 2 * np.pi, k))
        A = np.column_stack([np.cos(ang), np.sin(ang)])
        b = rng.uniform(0.2, 1.5, k)
        reg = RegionSet(A=(A,), b=(b,), coverage=1.0, seconds=0.0, inflation=0.0)
        out.append(reg.padded(np.array([0]), faces)[0])
    return np.concatenate(out)


@pytest.mark.parametrize("name", available_systems())
def test_stage2_model_with_region_terms_matches_finite_differences(name):
    """Stage 2's knot model: the quadratic penalty (restoration: weight w > 0, mu = 0, footprints
    partly outside) and the log barrier (mu > 0, footprints strictly inside both regions)."""
    system = make_system(name)
    faces = 8
    model = stage2_model(system, faces=faces)
    names = list(model.term_names)
    rng = np.random.default_rng(6)
    penalised = 0
    for a in range(system.n_modes):
        for _ in range(3):
            x, u = _random_point(system, rng)
            p = np.eye(system.n_modes)[a]
            r = np.concatenate([p, _random_regions(rng, faces), [50.0, 0.0]])
            terms = np.asarray(model.terms(x, u, model.knot_params(r))).ravel()
            penalised += terms[names.index("regions")] > 0
            assert terms[names.index("barrier")] == 0.0
            _fd_check(model, x, u, r, second=True, h=1e-6)
            inside = np.concatenate([_region_around(system, x, rng, faces, 0.05) for _ in range(2)])
            r = np.concatenate([p, inside, [0.0, 0.2]])
            terms = np.asarray(model.terms(x, u, model.knot_params(r))).ravel()
            assert np.isfinite(terms[names.index("barrier")]) and terms[names.index("regions")] == 0.0
            _fd_check(model, x, u, r, second=True, h=1e-6)  # smooth: a larger step, less round-off
    assert penalised >= 1  # the penalty was active at some of the points


@pytest.mark.parametrize("name", available_systems())
def test_relaxed_dynamics_are_the_mode_mixture(name):
    system = make_system(name)
    rng = np.random.default_rng(2)
    x, u = _random_point(system, rng)
    p = rng.dirichlet(np.ones(system.n_modes))
    nxt = system.next_states(x[None], u[None])[0]
    mixed = np.asarray(system._step_fn(x, u, p)).ravel()
    np.testing.assert_allclose(mixed, p @ nxt, rtol=1e-12, atol=1e-12)


def test_limit_surface_constant_of_a_square():
    assert limit_surface_c(1.0, 1.0) == pytest.approx(0.3826, abs=5e-5)
    assert limit_surface_c(0.5, 0.5) == pytest.approx(0.5 * 0.3826, abs=5e-5)


def test_box_pushing_face_centre_is_a_dubins_car():
    """At a face centre: forward speed v cos(phi), turn rate -d v sin(phi) / (c^2 + d^2) (SPEC 3.1)."""
    s = make_system("box_pushing", dt=1e-4)
    c, d = limit_surface_c(0.5, 0.5), 0.25
    v, phi = 0.4, 0.5
    for a in range(4):
        x0 = np.array([0.0, 0.0, 0.3])
        dx = (s.step(x0, np.array([v, phi]), a) - x0) / 1e-4
        heading = 0.3 + a * np.pi / 2  # face a pushes along its inward normal n_a
        np.testing.assert_allclose(dx[0] * np.cos(heading) + dx[1] * np.sin(heading), v * np.cos(phi), rtol=1e-3)
        np.testing.assert_allclose(dx[2], -d * v * np.sin(phi) / (c**2 + d**2), rtol=1e-3)


def test_unicycle_matches_crocoddyl_model():
    crocoddyl = pytest.importorskip("crocoddyl")
    m = crocoddyl.ActionModelUnicycle()
    data = m.createData()
    s = make_system("unicycle", dt=m.dt)
    rng = np.random.default_rng(3)
    for _ in range(5):
        x, u = rng.normal(size=3), rng.normal(size=2)
        m.calc(data, x, u)
        np.testing.assert_allclose(s.step(x, u, 0), data.xnext, rtol=1e-12, atol=1e-14)


def test_make_system_rejects_unknown_parameters():
    with pytest.raises(ValueError, match="unknown parameter 'wheels'"):
        make_system("box_pushing", {"wheels": 4})
    with pytest.raises(ValueError, match="unknown system"):
        make_system("hovercraft")
    with pytest.raises(ValueError, match="width"):
        make_system("box_pushing", {"width": -1.0})


@pytest.mark.parametrize("footprint", [[[0.2, 0.0], [-0.2, 0.0]], [[0.2, 0.1], [-0.2, 0.1], [0.0, float("nan")]]])
def test_a_footprint_that_is_no_polygon_is_refused(footprint):
    """The exact check and the regions need a polygon (or None for a point)."""
    import casadi as ca

    from chddp_opt.systems import HybridSystem

    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
    with pytest.raises(ValueError, match=r"^footprint: need at least 3 finite vertices"):
        HybridSystem("bar", x, u, [ca.vertcat(u[0], u[1], 0)], lower=[-1, -1], upper=[1, 1], footprint=footprint)
