"""Control-limited DDP (Tassa, Mansard, Todorov, ICRA 2014), shared by both CHDDP stages.

The backward pass is compiled with numba and written with small explicit loops (the matrices are
at most ~10 x 10, where BLAS calls cost more than the arithmetic). At each knot the control step
solves a small QP over box bounds on ``w`` and, when the model has relaxed modes, the equality
``sum(dp) = 0`` that keeps ``p`` on the simplex. Feedback gains act only on the free directions: the
rows of clamped controls are zero and the simplex part lies in the null space of the equality.

Dynamics are treated to first order (iLQG / Gauss-Newton, as in Tassa's iLQG and Crocoddyl's
BoxFDDP); cost Hessians are exact.

Speed (``chddp bench speed``): per iteration the Python loop makes one call of the backward
kernel, which also evaluates each knot's derivatives (the model's compiled C function, called
from numba: :mod:`chddp_opt.models`) just before using it, and one rollout call per line-search
trial. The kernels get the state and control sizes as compile-time constants (``_dims``). The
policy's gains and the named cost terms of a result are computed when first read. Two stopping
rules (:class:`DDPOptions` ``stop``): Tassa's relative cost change, and Crocoddyl's expected
improvement.
"""

from __future__ import annotations

import enum
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .kernels import kernel, prepare
from .models import KERNEL, OCP, OCPData, knot_diff, terminal_diff
from .threads import lazy

_GAINS_LOCK = threading.Lock()  # see DDPResult._gains

# ----------------------------------------------------------------------------------------------
# numba kernels

QP_OK, QP_NOT_PD, QP_MAX_ITER = 0, 1, 2  # return codes of the knot QP and the backward pass


@kernel(cache=True, nogil=True, inline="always")
def _cholesky(A, L, nf):
    """In-place lower Cholesky of A[:nf, :nf] into L; False if not positive definite."""
    for i in range(nf):
        for j in range(i + 1):
            s = A[i, j]
            for q in range(j):
                s -= L[i, q] * L[j, q]
            if i == j:
                if s <= 1e-12:
                    return False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    return True


@kernel(cache=True, nogil=True, inline="always")
def _chol_solve(L, b, nf):
    """Solve (L L^T) y = b for the first nf entries, in place on b."""
    for i in range(nf):
        s = b[i]
        for q in range(i):
            s -= L[i, q] * b[q]
        b[i] = s / L[i, i]
    for i in range(nf - 1, -1, -1):
        s = b[i]
        for q in range(i + 1, nf):
            s -= L[q, i] * b[q]
        b[i] = s / L[i, i]


@kernel(cache=True, nogil=True, inline="always")
def _chol_solve_columns(L, B, nf, nc):
    """:func:`_chol_solve` on each of the columns B[:nf, :nc], in place, a row of all columns
    at a time: the columns' divisions are independent and overlap, where one column after
    another waits on each division in turn (the same operations per entry, so the same bits)."""
    for i in range(nf):
        for c in range(nc):
            s = B[i, c]
            for q in range(i):
                s -= L[i, q] * B[q, c]
            B[i, c] = s / L[i, i]
    for i in range(nf - 1, -1, -1):
        for c in range(nc):
            s = B[i, c]
            for q in range(i + 1, nf):
                s -= L[q, i] * B[q, c]
            B[i, c] = s / L[i, i]


def _dims(n: int, m: int) -> tuple[tuple, tuple]:
    """The state and control sizes passed to the kernels as the lengths of tuples: a tuple's
    length is part of its numba type, so n and m are compile-time constants inside the backward
    pass (its 2-10 trip loops unroll and the small matrices stay in registers: the knot algebra
    runs about 3x faster than with run-time sizes, 0.18 against 0.57 us per knot on the
    unicycle; with n alone constant 0.35). Each (n, m) is compiled once per machine (3-4 s), into
    the kernels' extension module and numba's on-disk cache (:mod:`chddp_opt.kernels`, for the
    sizes :func:`warm_up` lists; any other size compiles on first use). The
    active-set QP, which runs only at knots with a bound or the simplex in play, gets the same
    sizes (its loops over the free set keep run-time lengths)."""
    return (0,) * n, (0,) * m


@kernel(sizes=("nshape", "mshape"), **KERNEL)
def _qp_ws(H, g, lo, hi, a, Qux, d, K, free, L, HF, y, z, W, state, idx, max_iter, nshape, mshape):
    """min 0.5 d'Hd + g'd  s.t. lo <= d <= hi, a'd = 0 (a: 0/1 simplex indicator).

    Primal active set from d = 0 (feasible: the nominal control satisfies the bounds).
    Writes d (m,), gains K (m, n) = 0 on clamped rows, free mask (W (m, n): work). The gains
    reuse the factor of the last working set (the final free set). Returns QP_OK, QP_NOT_PD if H
    is not positive definite on the free set, or QP_MAX_ITER if the active set did not settle
    within max_iter changes (the caller raises the regularisation in both cases).
    """
    n, m = len(nshape), len(mshape)  # compile-time constants (see _dims)
    # state: 0 free, -1 at lower, +1 at upper, 2 fixed (lo == hi); idx: free indices
    for i in range(m):
        d[i] = 0.0
        state[i] = 0
        if hi[i] - lo[i] <= 1e-12:
            state[i] = 2
        elif lo[i] >= -1e-12:
            state[i] = -1
        elif hi[i] <= 1e-12:
            state[i] = 1
    nu, az = 0.0, 0.0
    settled = False
    eq_present = False
    for i in range(m):
        if a[i] != 0.0:
            eq_present = True
    for _ in range(max_iter):
        nf = 0
        for i in range(m):
            if state[i] == 0:
                idx[nf] = i
                nf += 1
        has_eq = False
        for r in range(nf):
            i = idx[r]
            if a[i] != 0.0:
                has_eq = True
            for c in range(nf):
                HF[r, c] = H[i, idx[c]]
        if nf > 0 and not _cholesky(HF, L, nf):
            return QP_NOT_PD
        # equality-constrained Newton point on the free set
        for r in range(nf):
            i = idx[r]
            s = g[i]
            for j in range(m):
                if state[j] != 0:
                    s += H[i, j] * d[j]
            y[r] = -s
        _chol_solve(L, y, nf)
        nu = 0.0
        if has_eq:
            c0 = 0.0
            for j in range(m):
                if state[j] != 0:
                    c0 -= a[j] * d[j]
            for r in range(nf):
                z[r] = a[idx[r]]
            _chol_solve(L, z, nf)
            az, ay = 0.0, 0.0
            for r in range(nf):
                az += a[idx[r]] * z[r]
                ay += a[idx[r]] * y[r]
            nu = (ay - c0) / az
            for r in range(nf):
                y[r] -= nu * z[r]
        # step towards it, stopping at the first bound hit
        step, block, block_side = 1.0, -1, 0
        for r in range(nf):
            i = idx[r]
            p = y[r] - d[i]
            if p < -1e-14 and d[i] + p < lo[i]:
                s = (lo[i] - d[i]) / p
                if s < step:
                    step, block, block_side = s, i, -1
            elif p > 1e-14 and d[i] + p > hi[i]:
                s = (hi[i] - d[i]) / p
                if s < step:
                    step, block, block_side = s, i, 1
        for r in range(nf):
            i = idx[r]
            d[i] += step * (y[r] - d[i])
        if block >= 0:
            state[block] = block_side
            d[block] = lo[block] if block_side < 0 else hi[block]
            continue
        # optimal on the working set: release the bound with the most negative multiplier
        if not has_eq and eq_present:
            # every simplex entry sits at a bound, so the free set does not fix the equality's
            # multiplier nu: take the nu that makes the bound multipliers as non-negative as
            # possible (lower bounds need g_i + nu >= 0, upper bounds g_i + nu <= 0)
            nu_lo, nu_hi = -1e300, 1e300
            for i in range(m):
                if a[i] != 0.0 and (state[i] == -1 or state[i] == 1):
                    gi = g[i]
                    for j in range(m):
                        gi += H[i, j] * d[j]
                    if state[i] == -1:
                        nu_lo = max(nu_lo, -gi)
                    else:
                        nu_hi = min(nu_hi, -gi)
            if nu_lo <= nu_hi:
                nu = nu_lo if nu_lo > -1e300 else (nu_hi if nu_hi < 1e300 else 0.0)
            else:
                nu = 0.5 * (nu_lo + nu_hi)
        worst, worst_val = -1, -1e-10
        for i in range(m):
            if state[i] == -1 or state[i] == 1:
                gi = g[i] + nu * a[i]
                for j in range(m):
                    gi += H[i, j] * d[j]
                lam = gi if state[i] == -1 else -gi
                if lam < worst_val:
                    worst, worst_val = i, lam
        if worst < 0:
            settled = True
            break
        state[worst] = 0
    if not settled:
        return QP_MAX_ITER
    # gains on the free set, projected onto the null space of the equality
    nf = 0
    for i in range(m):
        free[i] = state[i] == 0
        if free[i]:
            idx[nf] = i
            nf += 1
        for c in range(n):
            K[i, c] = 0.0
    if nf == 0:
        return QP_OK
    # the last pass of the loop factored this free set into L and solved z = (L L')^-1 a there
    # (the same numbers a new factorisation would give)
    for r in range(nf):
        for c in range(n):
            W[r, c] = -Qux[idx[r], c]
    _chol_solve_columns(L, W, nf, n)
    for c in range(n):
        if has_eq:
            at = 0.0
            for r in range(nf):
                at += a[idx[r]] * W[r, c]
            for r in range(nf):
                W[r, c] -= z[r] * at / az
        for r in range(nf):
            K[idx[r], c] = W[r, c]
    return QP_OK


@kernel(sizes=("nshape", "mshape"), **KERNEL)
def _interior_newton(H, g, lo, hi, Qux, d, K, free, L, y, no_eq, nshape, mshape) -> bool:
    """The knot QP's answer when it is the unconstrained Newton step (most knots): no equality,
    no bound active at d = 0 and the Newton point inside the bounds. Same arithmetic as _qp_ws
    on that path (its first working set is then all-free and it stops at the Newton point), so
    the iterates do not depend on which one ran. False when it does not apply (or H is not
    positive definite): the caller runs _qp_ws."""
    n, m = len(nshape), len(mshape)  # compile-time constants (see _dims)
    if not no_eq:
        return False
    for i in range(m):
        if hi[i] - lo[i] <= 1e-12 or lo[i] >= -1e-12 or hi[i] <= 1e-12:
            return False
    if not _cholesky(H, L, m):
        return False
    for i in range(m):
        y[i] = -g[i]
    _chol_solve(L, y, m)
    for i in range(m):
        if y[i] < lo[i] or y[i] > hi[i]:
            return False
    for i in range(m):
        d[i] = y[i]
        free[i] = True
        for c in range(n):
            K[i, c] = -Qux[i, c]
    _chol_solve_columns(L, K, m, n)
    return True


@kernel(cache=True, nogil=True, inline="always")
def _times_sparse(V, row, off, cols, out, nshape, cshape):
    """out (n, C) = V (n, n) F, F (n, C) row-major at row[off:], over F's declared nonzeros
    only: column c's rows cols[C + 1 + p], p in [cols[c], cols[c + 1]), ascending
    (:func:`chddp_opt.models.jacobian_columns`). Each entry's sum is taken in the dense order
    and the skipped terms are exactly 0, so it is the dense product's bits; the inner loop
    keeps its compile-time length n."""
    n, C = len(nshape), len(cshape)
    for i in range(n):
        for c in range(C):
            out[i, c] = 0.0
    for c in range(C):
        for p in range(cols[c], cols[c + 1]):
            q = cols[C + 1 + p]
            f = row[off + q * C + c]
            for i in range(n):
                out[i, c] += V[i, q] * f


@kernel(cache=True, nogil=True, inline="always")
def _value_update(Qxx, Quu, Qux, K, rows, nk, QK, Vxx, nshape):
    """Vxx = Qxx + sum over the rows r in rows[:nk] of K_r' (Quu K + Qux)_r + Qux_r' K_r (Quu K
    once per knot; the other rows of K are exactly 0): each entry's sum in the order of r, so
    the dense sums' bits. The loop over r (a run-time count) is outermost so that the n x n
    entries accumulate side by side (independent additions) rather than one after another:
    0.84-0.95x the backward pass's algebra for the stage-1 sizes of box pushing (7 x 6) and
    the integrator (10 x 9); where every row is free, the caller's unrolled chains are faster."""
    n = len(nshape)
    for p in range(nk):
        r = rows[p]
        for j in range(n):
            QK[r, j] = 0.0
        for pc in range(nk):
            c = rows[pc]
            q = Quu[r, c]
            for j in range(n):
                QK[r, j] += q * K[c, j]
    for i in range(n):
        for j in range(i, n):
            Vxx[i, j] = Qxx[i, j]
    for p in range(nk):
        r = rows[p]
        for i in range(n):
            kri, qri = K[r, i], Qux[r, i]
            for j in range(i, n):
                Vxx[i, j] += kri * (QK[r, j] + Qux[r, j]) + qri * K[r, j]
    for i in range(n):
        for j in range(i + 1, n):
            Vxx[j, i] = Vxx[i, j]


@kernel(sizes=("nshape", "mshape"), cache=True, nogil=True)
def _backward(ctx, index, iw, w, argv, resv, xs, ws, params, rT, D, DT, fxs, fws, recompute, mu, lower, upper,
              a, k, K, free, qp_iter, nshape, mshape):
    """Riccati sweep about (xs (T+1, n), ws (T, m)), fused with the derivatives.

    With ``recompute`` and a native model (ctx[0, 0] != 0, see :class:`~chddp_opt.models.OCPData`)
    each knot's derivatives D[t] (row layout of :mod:`chddp_opt.models`) are evaluated just
    before the knot is used (they stay in D for a retry with a larger mu); otherwise D (T, S)
    and DT (1 + n + n*n,) must hold them already. fxs, fws: where f_x and f_w can be nonzero
    (:func:`chddp_opt.models.jacobian_columns`). The products skip terms that are exactly 0:
    the structural zeros of f_x and f_w (stage 1's box pushing: 44 of f_x's 49 entries, 20 of
    f_w's 42) and, in the value function's update, the rows of K of clamped controls (3.4 of 6
    per knot in box pushing's stage 1). They add the other terms in the dense order, so the
    sums are the same bits. Step bounds are lower - ws, upper - ws.
    Writes k (T, m), K (T, m, n), free (T, m). Returns (code, dV1, dV2, step_norm): code QP_OK or
    the failing knot QP's code; expected cost change alpha dV1 + alpha^2 dV2;
    step_norm = mean_t max_i |k_ti| / (|w_ti| + 1).
    """
    n, m = len(nshape), len(mshape)  # compile-time constants (see _dims)
    T = D.shape[0]
    native = recompute and ctx[0, 0] != 0
    if native:
        terminal_diff(ctx, iw, w, argv, resv, xs, rT, DT)
    o_fx = n
    o_fw = o_fx + n * n
    o_lx = o_fw + n * m + 1
    o_lw = o_lx + n
    o_lxx = o_lw + m
    o_lwx = o_lxx + n * n
    o_lww = o_lwx + m * n
    Vx = np.empty(n)
    Vxx = np.empty((n, n))
    for i in range(n):
        Vx[i] = DT[1 + i]
        for j in range(n):
            Vxx[i, j] = DT[1 + n + i * n + j]
    Qx = np.empty(n)
    Qu = np.empty(m)
    Qxx = np.empty((n, n))
    Qux = np.empty((m, n))
    Quu = np.empty((m, m))
    Huu = np.empty((m, m))
    VF = np.empty((n, n))  # Vxx fx
    VW = np.empty((n, m))  # Vxx fw
    L = np.zeros((m, m))
    HF = np.zeros((m, m))
    y = np.empty(m)
    z = np.empty(m)
    d = np.empty(m)
    lo = np.empty(m)
    hi = np.empty(m)
    qd = np.empty(m)  # Quu d
    QK = np.empty((m, n))  # Quu K
    W = np.empty((m, n))  # the QP's gains before they are scattered to the free rows
    state = np.empty(m, np.int64)
    idx = np.empty(m, np.int64)
    no_eq = True
    for i in range(m):
        if a[i] != 0.0:
            no_eq = False
    dV1, dV2, step_sum = 0.0, 0.0, 0.0
    for t in range(T - 1, -1, -1):
        if native:
            knot_diff(ctx, index, iw, w, argv, resv, xs, ws, params, D, t)
        row = D[t]
        # the products over f_x's and f_w's declared nonzeros (see _times_sparse), each sum in
        # the dense order; Qxx, Qux, Quu likewise accumulate over the rows of f_x's or f_w's column
        _times_sparse(Vxx, row, o_fx, fxs, VF, nshape, nshape)
        _times_sparse(Vxx, row, o_fw, fws, VW, nshape, mshape)
        for i in range(n):
            for j in range(n):
                Qxx[i, j] = row[o_lxx + i * n + j]
        for i in range(n):
            s = row[o_lx + i]
            for p in range(fxs[i], fxs[i + 1]):
                q = fxs[n + 1 + p]
                f = row[o_fx + q * n + i]
                s += f * Vx[q]
                for j in range(n):
                    Qxx[i, j] += f * VF[q, j]
            Qx[i] = s
        for i in range(n):  # symmetric: the upper triangle's sums, as the dense pass took
            for j in range(i + 1, n):
                Qxx[j, i] = Qxx[i, j]
        for i in range(m):
            s = row[o_lw + i]
            for j in range(n):
                Qux[i, j] = row[o_lwx + i * n + j]
            for j in range(m):
                Quu[i, j] = row[o_lww + i * m + j]
            for p in range(fws[i], fws[i + 1]):
                q = fws[m + 1 + p]
                f = row[o_fw + q * m + i]
                s += f * Vx[q]
                for j in range(n):
                    Qux[i, j] += f * VF[q, j]
                for j in range(m):
                    Quu[i, j] += f * VW[q, j]
            Qu[i] = s
        for i in range(m):
            for j in range(m):
                Huu[i, j] = 0.5 * (Quu[i, j] + Quu[j, i])
            Huu[i, i] += mu
            lo[i] = lower[t, i] - ws[t, i]
            hi[i] = upper[t, i] - ws[t, i]
        Kt = K[t]
        if _interior_newton(Huu, Qu, lo, hi, Qux, d, Kt, free[t], L, y, no_eq, nshape, mshape):
            code = QP_OK
        else:
            code = _qp_ws(Huu, Qu, lo, hi, a, Qux, d, Kt, free[t], L, HF, y, z, W, state, idx, qp_iter,
                          nshape, mshape)
        if code != QP_OK:
            if native:  # a retry with a larger mu reuses D: fill the knots not reached
                for tt in range(t):
                    knot_diff(ctx, index, iw, w, argv, resv, xs, ws, params, D, tt)
            return code, 0.0, 0.0, 0.0
        big = 0.0
        for i in range(m):
            k[t, i] = d[i]
            r = abs(d[i]) / (abs(ws[t, i]) + 1.0)
            if r > big:
                big = r
        step_sum += big
        # expected improvement and value function (Tassa's formulas, with unregularised Quu)
        for i in range(m):
            s = 0.0
            for j in range(m):
                s += Quu[i, j] * d[j]
            qd[i] = s
            dV1 += d[i] * Qu[i]
            dV2 += 0.5 * d[i] * s
        for i in range(n):
            s = Qx[i]
            for r in range(m):
                s += Kt[r, i] * (qd[r] + Qu[r]) + Qux[r, i] * d[r]
            Vx[i] = s
        nk = 0  # the rows of K that can be nonzero (a clamped control's row is exactly 0)
        for r in range(m):
            if free[t, r]:
                idx[nk] = r
                nk += 1
        if nk == m:
            for r in range(m):  # Quu K, once per knot (the same sums as inline, so the same bits)
                for j in range(n):
                    qk = 0.0
                    for c in range(m):
                        qk += Quu[r, c] * Kt[c, j]
                    QK[r, j] = qk
            for i in range(n):
                for j in range(i, n):
                    s = Qxx[i, j]
                    for r in range(m):
                        s += Kt[r, i] * (QK[r, j] + Qux[r, j]) + Qux[r, i] * Kt[r, j]
                    Vxx[i, j] = s
                    Vxx[j, i] = s
        else:  # the same sums without the zero rows' terms (each exactly 0), in the same order
            _value_update(Qxx, Quu, Qux, Kt, idx, nk, QK, Vxx, nshape)
    return QP_OK, dV1, dV2, step_sum / T if T else 0.0


def _qp(H, g, lo, hi, a, Qux, d, K, free, max_iter) -> int:
    """The knot QP for H (m, m), Qux (m, n), with its own work arrays."""
    m, n = Qux.shape
    return _qp_ws(H, g, lo, hi, a, Qux, d, K, free, np.zeros((m, m)), np.zeros((m, m)), np.zeros(m), np.zeros(m),
                  np.zeros((m, n)), np.zeros(m, np.int64), np.empty(m, np.int64), max_iter, *_dims(n, m))


def warm_up(sizes=((3, 2),)) -> dict[tuple[int, int], float]:
    """Have the backward-pass kernels ready for each state and DDP control size (n, m) in
    ``sizes``, and the QP, rollout and derivative kernels (:func:`chddp_opt.kernels.prepare`:
    nothing when the kernels' extension module has them, else numba compiles them or loads them
    from its on-disk cache), without solving anything; returns seconds per size. ``make install``
    runs it, so that no first solve pays numba's compile (3-4 s per size and 5 s for the rest,
    more on a loaded machine). Stage 1 solves with m = controls + modes, stage 2 with m =
    controls."""
    from .models import jacobian_columns, kernel_arrays, warm_up as warm_models

    warm_models()
    out = {}
    for n, m in sizes:
        t = time.perf_counter()
        T = 2
        xs, ws = np.zeros((T + 1, n)), np.zeros((T, m))
        D = np.zeros((T, n + n * n + n * m + 1 + n + m + n * n + m * n + m * m))
        DT = np.zeros(1 + n + n * n)
        lo, hi = np.full((T, m), -1.0), np.full((T, m), 1.0)
        fxs, fws = jacobian_columns(n, m)
        prepare(_backward, *kernel_arrays(), xs, ws, np.zeros((T, 0)), np.zeros(0), D, DT, fxs, fws, False, 1.0,
                lo, hi, np.zeros(m), np.zeros((T, m)), np.zeros((T, m, n)), np.zeros((T, m), np.bool_), 5,
                *_dims(n, m))
        prepare(_linear_rollout, D, np.zeros((T, m)), np.zeros((T, m, n)), *_dims(n, m), np.zeros((T + 1, n)))
        out[(n, m)] = time.perf_counter() - t
    return out


# ----------------------------------------------------------------------------------------------
# solver


class Status(enum.Enum):
    CONVERGED = "converged"  # the stopping rule (DDPOptions.stop) held
    MAX_ITERATIONS = "max_iterations"
    REGULARISATION_LIMIT = "regularisation_limit"  # no convex knot QP even with mu_max
    NO_PROGRESS = "no_progress"  # line search failed at every regularisation

    @property
    def ok(self) -> bool:
        return self is Status.CONVERGED


REASONS = {
    Status.CONVERGED: "",
    Status.MAX_ITERATIONS: "iteration limit reached before the stopping rule held",
    Status.REGULARISATION_LIMIT: "a knot QP stayed non-convex (or its active set did not settle) up to mu_max",
    Status.NO_PROGRESS: "no line-search step was accepted up to mu_max",
}

#: stopping rules of :class:`DDPOptions`
STOP_RULES = ("relative", "expected")
#: first line-search step rules of :class:`DDPOptions`
ALPHA_STARTS = ("one", "adaptive")


@dataclass(frozen=True)
class DDPOptions:
    """DDP settings (defaults: Tassa's iLQG).

    Attributes:
        max_iter: outer iterations, >= 1.
        stop: the stopping rule.
            ``"relative"`` (Tassa's iLQG): stop when an accepted step decreases the cost by less
            than ``tol_cost`` relative, or before the line search when the step norm
            mean_t max_i |k_ti| / (|w_ti| + 1) is below ``tol_step`` (and the model predicts no
            decrease).
            ``"expected"`` (Crocoddyl's DDP / BoxFDDP, ``stop_ = |d[0] + 0.5 d[1]|``): after the
            line search of an iteration, stop when that iteration's expected improvement of the
            full step, -(dV1 + dV2) from its backward pass, is below ``tol_expected`` (an absolute
            cost, as in Crocoddyl), whether or not a step was accepted. It does not wait for a
            step whose actual decrease is tiny, so it typically saves the last 2-6 iterations.
        tol_cost, tol_step: thresholds of the "relative" rule (1e-7, 1e-4).
        tol_expected: threshold of the "expected" rule (5e-5: BoxFDDP's ``th_stop``).
        alphas: line-search step sizes, tried in order (from the first one the two rules below
            allow).
        alpha_start: ``"one"`` (Tassa's iLQG): every line search starts at ``alphas[0]``;
            ``"adaptive"``: at the largest step not above min(1, 2 x the last accepted step),
            so that a solve whose steps stay small (a barrier near its walls) does not pay a
            rejected rollout for every larger step each iteration.
        fraction_to_boundary: 0 (off), or tau > 0: where the OCP declares slacks
            (:attr:`~chddp_opt.models.OCP.slack`, kept positive by a barrier in its cost), the
            line search starts at or below tau times the largest step that keeps every slack
            positive along the first-order (linearised) rollout; trials above it would mostly
            leave the barrier's domain. tau in (0, 1) is the fraction-to-boundary rule of
            interior-point methods; tau > 1 also tries steps somewhat beyond the linear
            prediction, which the closed-loop rollout often keeps inside (stage 2 uses 2: a
            step the rule skips would rarely have been accepted).
        mu_init, mu_factor, mu_min, mu_max: regularisation ``Quu + mu I`` and its schedule.
        armijo: accept a step when actual / expected decrease exceeds this.
        qp_iter: active-set changes allowed in the per-knot QP (more is a failure, which raises mu).
        callbacks: called with an :class:`IterationInfo` after every iteration.
    """

    max_iter: int = 200
    stop: str = "relative"
    tol_cost: float = 1e-7
    tol_step: float = 1e-4
    tol_expected: float = 5e-5
    alphas: tuple[float, ...] = tuple(10.0 ** np.linspace(0, -3, 11))
    alpha_start: str = "one"
    fraction_to_boundary: float = 0.0
    mu_init: float = 1.0
    mu_factor: float = 1.6
    mu_min: float = 1e-6
    mu_max: float = 1e10
    armijo: float = 1e-4
    qp_iter: int = 50
    callbacks: tuple[Callable, ...] = ()

    def __post_init__(self):
        if self.max_iter < 1:
            raise ValueError(f"max_iter: must be >= 1, got {self.max_iter}")
        if self.stop not in STOP_RULES:
            raise ValueError(f"stop: must be one of {', '.join(STOP_RULES)}, got {self.stop!r}")
        if not self.tol_expected > 0:
            raise ValueError(f"tol_expected: must be > 0, got {self.tol_expected}")
        if not (0 < self.mu_min <= self.mu_max and self.mu_factor > 1):
            raise ValueError("mu_min, mu_max, mu_factor: need 0 < mu_min <= mu_max and mu_factor > 1")
        if not self.alphas or any(not 0 < a <= 1 for a in self.alphas):
            raise ValueError("alphas: need a non-empty sequence of steps in (0, 1]")
        if self.alpha_start not in ALPHA_STARTS:
            raise ValueError(f"alpha_start: must be one of {', '.join(ALPHA_STARTS)}, got {self.alpha_start!r}")
        if not 0 <= self.fraction_to_boundary < np.inf:
            raise ValueError(f"fraction_to_boundary: must be 0 (off) or a finite tau > 0, got {self.fraction_to_boundary}")


@dataclass(frozen=True)
class IterationInfo:
    """One DDP iteration: cost after it, accepted step alpha (0 if none), mu after it, the
    backward pass's step norm, the expected decrease of the accepted step
    (-(alpha dV1 + alpha^2 dV2); 0 if none) and the line-search rollouts it made."""

    iteration: int
    cost: float
    alpha: float
    mu: float
    step_norm: float
    expected: float
    accepted: bool
    trials: int = 0


@dataclass(frozen=True, eq=False)
class DDPResult:
    """Outcome of one DDP solve.

    Attributes:
        status, reason: why it stopped (reason is "" when converged).
        xs: (T+1, n) states; ws: (T, m) controls.
        k: (T, m) feedforward; K: (T, m, n) gains (zero on clamped directions); free: (T, m) bool,
            controls not at a bound. All three come from one backward pass about the returned
            (xs, ws), made on first access (a solve whose gains are never read does not pay for
            that pass); they are None when that pass failed (no gains are ever mixed from two
            trajectories).
        cost: total cost; cost_terms: per named term (also computed on first access);
        iterations: outer iterations (backward passes, not counting mu retries); history;
        rollouts: line-search rollouts (trials) over the whole solve.
    """

    status: Status
    xs: np.ndarray
    ws: np.ndarray
    cost: float
    iterations: int
    seconds: float
    reason: str = ""
    history: tuple[IterationInfo, ...] = field(repr=False, default=())
    rollouts: int = 0
    _gains_fn: Callable | None = field(repr=False, default=None)
    _terms_fn: Callable | None = field(repr=False, default=None)

    @lazy(lock=_GAINS_LOCK)  # final_gains writes the solve's derivative buffers: one thread at a time
    def _gains(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        return self._gains_fn() if self._gains_fn is not None else None

    @property
    def k(self) -> np.ndarray | None:
        g = self._gains
        return None if g is None else g[0]

    @property
    def K(self) -> np.ndarray | None:
        g = self._gains
        return None if g is None else g[1]

    @property
    def free(self) -> np.ndarray | None:
        g = self._gains
        return None if g is None else g[2]

    @lazy
    def cost_terms(self) -> dict:
        return self._terms_fn() if self._terms_fn is not None else {}

    def __getstate__(self) -> dict:
        # pickling (batch studies across processes) makes the lazy parts and drops the closures
        state = dict(self.__dict__)
        state["_gains"], state["cost_terms"] = self._gains, self.cost_terms
        state["_gains_fn"] = state["_terms_fn"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)

    def policy(self, t: int, x: np.ndarray) -> np.ndarray:
        """Feedback control at knot t: w_t + K_t (x - x_t), clamped by the caller's bounds."""
        if self.K is None:
            raise ValueError("no feedback gains: the final backward pass failed")
        return self.ws[t] + self.K[t] @ (np.asarray(x) - self.xs[t])

    def __str__(self) -> str:
        terms = ", ".join(f"{k}={v:.4g}" for k, v in self.cost_terms.items())
        return (f"DDPResult(status={self.status.value}, cost={self.cost:.6g} [{terms}], "
                f"iterations={self.iterations}, T={len(self.ws)}, {self.seconds * 1e3:.1f} ms)")


class VerboseCallback:
    """Prints one line per iteration."""

    def __call__(self, info: IterationInfo) -> None:
        flag = "" if info.accepted else "  (rejected)"
        print(f"iter {info.iteration:4d}  cost {info.cost:.8g}  alpha {info.alpha:.3g}  "
              f"mu {info.mu:.2g}  |k| {info.step_norm:.2e}{flag}")


class HistoryCallback:
    """Keeps every :class:`IterationInfo` (for plots)."""

    def __init__(self):
        self.history: list[IterationInfo] = []

    def __call__(self, info: IterationInfo) -> None:
        self.history.append(info)


def _backward_pass(data: OCPData, xs: np.ndarray, ws: np.ndarray, recompute: bool, mu: float,
                   a: np.ndarray, k: np.ndarray, K: np.ndarray, free: np.ndarray, qp_iter: int):
    """One backward pass about (xs, ws) (derivatives too when ``recompute``); see _backward."""
    if recompute and not data.native:
        data.derivatives(xs, ws)
    return _backward(data.ctx, data.index, data.iw, data.w, data.argv, data.resv, xs, ws, data.params,
                     data.terminal_params, data.D, data.DT, data.fxs, data.fws, recompute, mu, data.lower,
                     data.upper, a, k, K, free, qp_iter, *_dims(data.ocp.model.n, data.ocp.model.m))


def _steps(alphas: tuple[float, ...], limit: float) -> tuple[float, ...]:
    """The line search's steps not above ``limit`` (the smallest step when none is)."""
    out = tuple(a for a in alphas if a <= limit * (1 + 1e-12))
    return out or (alphas[-1],)


@kernel(sizes=("nshape", "mshape"), cache=True, nogil=True)
def _linear_rollout(D, k, K, nshape, mshape, dx):
    """First-order change of the states per unit step: dx[0] = 0, dw_t = k_t + K_t dx_t,
    dx_{t+1} = f_x dx_t + f_w dw_t (D: knot derivatives, module layout of chddp_opt.models; the
    forward pass is x(alpha) = x + alpha dx + O(alpha^2), clamping ignored). dx (T+1, n)."""
    n, m = len(nshape), len(mshape)
    T = D.shape[0]
    o_fx = n
    o_fw = o_fx + n * n
    dw = np.empty(m)
    for i in range(n):
        dx[0, i] = 0.0
    for t in range(T):
        row = D[t]
        for r in range(m):
            s = k[t, r]
            for c in range(n):
                s += K[t, r, c] * dx[t, c]
            dw[r] = s
        for i in range(n):
            s = 0.0
            for j in range(n):
                s += row[o_fx + i * n + j] * dx[t, j]
            for j in range(m):
                s += row[o_fw + i * m + j] * dw[j]
            dx[t + 1, i] = s


def _boundary_step(data: OCPData, xs: np.ndarray, k: np.ndarray, K: np.ndarray, tau: float) -> float:
    """tau times the largest step alpha with slack(xs + alpha dx) > 0 to first order (dx: the
    linearised rollout; the slacks' directional derivatives from their ``max_step(xs, dx, tau)``
    where the slack function has one, else by a forward difference), or 1.

    D must hold the derivatives about xs (the backward pass just made them)."""
    ocp = data.ocp
    n, m = ocp.model.n, ocp.model.m
    dx = np.empty_like(xs)
    _linear_rollout(data.D, k, K, *_dims(n, m), dx)
    size = float(np.max(np.abs(dx))) if dx.size else 0.0
    if not np.isfinite(size) or size == 0.0:
        return 1.0
    exact = getattr(ocp.slack, "max_step", None)  # the slacks' own first-order bound, if they give one
    if exact is not None:
        return exact(xs, dx, tau)
    eps = 1e-7 / size * max(1.0, float(np.max(np.abs(xs))))
    s0 = np.asarray(ocp.slack(xs), float)
    ds = (np.asarray(ocp.slack(xs + eps * dx), float) - s0) / eps
    shrinking = (ds < 0) & (s0 > 0)
    if not shrinking.any():
        return 1.0
    return float(min(1.0, tau * np.min(s0[shrinking] / -ds[shrinking])))


def solve_ddp(ocp: OCP, ws_init: np.ndarray, options: DDPOptions = DDPOptions(),
              accept: Callable[[np.ndarray, np.ndarray], bool] | None = None) -> DDPResult:
    """Minimise the OCP's cost from the initial controls ws_init (T, m).

    ``accept(xs, ws)``, if given, must hold for a line-search trial to be accepted (stage 2 uses it
    to keep every iterate inside the free-space regions); it is assumed to hold for the initial
    rollout. Work arrays belong to this call (``ocp.create_data()``), so one OCP may be solved by
    several threads at once.
    """
    t0 = time.perf_counter()
    model = ocp.model
    data = ocp.create_data()
    T, n, m = ocp.T, model.n, model.m
    a = np.zeros(m)
    if model.simplex is not None:
        a[model.simplex[0]:model.simplex[1]] = 1.0
    xs, ws, cost = data.simulate(np.clip(np.asarray(ws_init, float), data.lower, data.upper))
    k = np.zeros((T, m))
    K = np.zeros((T, m, n))
    free = np.zeros((T, m), np.bool_)
    mu, dmu = options.mu_init, 1.0
    expected_rule = options.stop == "expected"
    adaptive = options.alpha_start == "adaptive"
    last_alpha, rollouts = 1.0, 0
    history: list[IterationInfo] = []
    status = Status.MAX_ITERATIONS
    it = 0
    moved = True  # (xs, ws) changed since the derivatives in data were made
    for it in range(1, options.max_iter + 1):
        recompute, moved = moved, False
        while True:  # backward pass, raising mu until every knot QP is convex and settles
            code, dV1, dV2, step_norm = _backward_pass(data, xs, ws, recompute, mu, a, k, K, free,
                                                        options.qp_iter)
            recompute = False
            if code == QP_OK:
                break
            dmu = max(dmu * options.mu_factor, options.mu_factor)
            mu = max(mu * dmu, options.mu_min)
            if mu > options.mu_max:
                break
        if code != QP_OK:
            status = Status.REGULARISATION_LIMIT
            break
        if (not expected_rule and step_norm < options.tol_step
                and dV1 > -1e-12 * max(1.0, abs(cost))):
            status = Status.CONVERGED
            _notify(options, history, IterationInfo(it, cost, 0.0, mu, step_norm, 0.0, False))
            break
        accepted = False
        limit = 1.0
        if adaptive:
            limit = min(1.0, 2.0 * last_alpha)
        if options.fraction_to_boundary > 0 and ocp.slack is not None:
            limit = min(limit, _boundary_step(data, xs, k, K, options.fraction_to_boundary))
        trials = 0
        for alpha in _steps(options.alphas, limit):
            xn, wn, cn = data.rollout(xs, ws, k, K, alpha)
            trials += 1
            expected = -(alpha * dV1 + alpha * alpha * dV2)
            if not np.isfinite(cn):
                continue
            ratio = (cost - cn) / expected if expected > 0 else np.sign(cost - cn)
            if ratio > options.armijo and (accept is None or accept(xn, wn)):
                accepted = True
                break
        rollouts += trials
        if accepted:
            improvement = cost - cn
            xs, ws, moved = xn, wn, True
            prev, cost = cost, cn
            dmu = min(dmu / options.mu_factor, 1.0 / options.mu_factor)
            mu = mu * dmu if mu * dmu > options.mu_min else 0.0
            last_alpha = alpha
            _notify(options, history, IterationInfo(it, cost, alpha, mu, step_norm, expected, True, trials))
            if not expected_rule and improvement < options.tol_cost * max(abs(prev), 1e-12):
                status = Status.CONVERGED
                break
        else:
            dmu = max(dmu * options.mu_factor, options.mu_factor)
            mu = max(mu * dmu, options.mu_min)
            _notify(options, history, IterationInfo(it, cost, 0.0, mu, step_norm, 0.0, False, trials))
        if expected_rule and -(dV1 + dV2) < options.tol_expected:
            status = Status.CONVERGED
            break
        if not accepted and mu > options.mu_max:
            status = Status.NO_PROGRESS
            break
    # the policy's gains: the least-regularised backward pass about the returned trajectory,
    # made when first read (DDPResult.K)
    mu_min = options.mu_min
    return DDPResult(status=status, xs=xs, ws=ws, cost=cost, iterations=it,
                     seconds=time.perf_counter() - t0, reason=REASONS[status], history=tuple(history),
                     rollouts=rollouts,
                     _gains_fn=lambda: final_gains(data, xs, ws, a, mu_min, options),
                     _terms_fn=lambda: ocp.cost_terms(xs, ws))


def final_gains(data: OCPData, xs: np.ndarray, ws: np.ndarray, a: np.ndarray, mu: float,
                options: DDPOptions):
    """(k, K, free) from a backward pass about exactly (xs, ws), raising mu until it succeeds;
    None if it never does. Fresh arrays, so a failed pass leaves nothing half-written behind.

    ``data`` may be the solve's own: its derivative buffers are overwritten here.
    """
    ocp = data.ocp
    T, n, m = ocp.T, ocp.model.n, ocp.model.m
    xs, ws = np.array(xs, float, order="C"), np.array(ws, float, order="C")  # writable: one signature
    recompute = True
    while mu <= options.mu_max:
        k, K, free = np.zeros((T, m)), np.zeros((T, m, n)), np.zeros((T, m), np.bool_)
        code, _, _, _ = _backward_pass(data, xs, ws, recompute, mu, a, k, K, free, options.qp_iter)
        recompute = False
        if code == QP_OK:
            return k, K, free
        mu = max(mu * options.mu_factor, options.mu_min)
    return None


def _notify(options: DDPOptions, history: list, info: IterationInfo) -> None:
    history.append(info)
    for cb in options.callbacks:
        cb(info)
