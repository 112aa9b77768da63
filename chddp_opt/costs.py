"""Cost functions as CasADi expressions (shared by stage 1, stage 2 and the baselines)."""

from __future__ import annotations

import casadi as ca


def pseudo_huber(r, delta: float = 1.0):
    """phi_delta(r) = delta^2 (sqrt(1 + (r / delta)^2) - 1), elementwise."""
    return delta**2 * (ca.sqrt(1 + (r / delta) ** 2) - 1)


def state_error(x, ref, angle_indices):
    """x - ref with angle entries replaced by 2 sin(d / 2): smooth, 2 pi periodic in its square,
    and equal to the wrapped difference to first order."""
    e = x - ref
    if not angle_indices:
        return e
    parts = [2 * ca.sin(e[i] / 2) if i in angle_indices else e[i] for i in range(x.numel())]
    return ca.vertcat(*parts)


def sparsity_tent(p, n_modes: int, delta: float = 1.0):
    """Continuous mode-sparsity penalty g(p) on [0, 1]: zero at 0 and 1, peak at p_th = 1 / N_a.

    With s the normalised distance to the nearer end (s = p / p_th below p_th and
    (1 - p) / (1 - p_th) above), g = phi(1) - phi(1 - s), phi the pseudo-Huber function.

    Why not the paper's formula: it prints phi((1-p)/(p_th (1-p_th))) above p_th, which jumps at
    p_th, and its pieces are convex, so sum_a g(p_a) has local minima at mixtures such as
    p = (0, 1/2, 1/2, 0) where stage 1 stalls (observed on box pushing). This tent is concave on each
    side and C^1 at the peak, so sum_a g(p_a) is concave on the simplex and its only local minima are
    the one-hot vertices; its slope at p = 0 and 1 is non-zero (an L1-like pull to exact zeros).
    """
    pth = 1.0 / n_modes
    s = ca.if_else(p <= pth, p / pth, (1 - p) / (1 - pth))
    return pseudo_huber(1.0, delta) - pseudo_huber(1 - s, delta)
