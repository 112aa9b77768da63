"""Quasi-static planar pushing of a box on one of its four faces (SPEC 3.1)."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from . import register_system
from .hybrid_system import HybridSystem


def limit_surface_c(width: float, length: float, n: int = 400) -> float:
    """Mean distance of a uniform w x l rectangle's points from its centre (tau_max / f_max).

    Midpoint rule on an n x n grid (0.3826 s for a square of side s, to 4 digits).
    """
    gx = (np.arange(n) + 0.5) / n - 0.5
    X, Y = np.meshgrid(gx * width, gx * length)
    return float(np.mean(np.hypot(X, Y)))


def box_pushing(dt: float = 0.1, width: float = 0.5, length: float = 0.5, max_speed: float = 0.5,
                motion_cone_deg: float = 70.0) -> HybridSystem:
    for key, val in (("width", width), ("length", length), ("max_speed", max_speed)):
        if not val > 0:
            raise ValueError(f"{key}: must be positive, got {val}")
    if not 0 < motion_cone_deg < 90:
        raise ValueError(f"motion_cone_deg: must be in (0, 90), got {motion_cone_deg}")
    c = limit_surface_c(width, length)
    x = ca.SX.sym("x", 3)  # px, py, theta
    u = ca.SX.sym("u", 2)  # v, phi
    v, phi = u[0], u[1]
    # run-time parameters (HybridSystem symbols), so that one compiled model serves every box
    # size: per face the quasi-static map's coefficients, computed here as numbers (the
    # compiled code then does the arithmetic it did with them written in as constants)
    sym = ca.SX.sym("face", 6 * 4 + 1)
    values, c2 = [], sym[24]
    modes = []
    for a in range(4):
        ang = a * math.pi / 2
        nx, ny = math.cos(ang), math.sin(ang)
        d = width / 2 if a % 2 == 0 else length / 2
        rx, ry = -d * nx, -d * ny  # contact at the face centre
        values += [c**2 + rx**2, rx * ry, c**2 + ry**2, c**2 + rx**2 + ry**2, rx, ry]
        kxx, kxy, kyy, den, rx_s, ry_s = (sym[6 * a + i] for i in range(6))
        vpx = v * (nx * ca.cos(phi) - ny * ca.sin(phi))  # v R(a pi/2) (cos phi, sin phi)
        vpy = v * (ny * ca.cos(phi) + nx * ca.sin(phi))
        Vx = (kxx * vpx + kxy * vpy) / den
        Vy = (kxy * vpx + kyy * vpy) / den
        w = (rx_s * Vy - ry_s * Vx) / c2
        th = x[2]
        modes.append(ca.vertcat(ca.cos(th) * Vx - ca.sin(th) * Vy, ca.sin(th) * Vx + ca.cos(th) * Vy, w))
    values.append(c**2)
    cone = math.radians(motion_cone_deg)
    half = np.array([width, length]) / 2
    footprint = np.array([[half[0], half[1]], [-half[0], half[1]], [-half[0], -half[1]], [half[0], -half[1]]])

    def contact(xv: np.ndarray, mode: int) -> np.ndarray:
        ang = mode * math.pi / 2
        d = width / 2 if mode % 2 == 0 else length / 2
        r = -d * np.array([math.cos(ang), math.sin(ang)])
        cth, sth = math.cos(xv[2]), math.sin(xv[2])
        return xv[:2] + np.array([cth * r[0] - sth * r[1], sth * r[0] + cth * r[1]])

    return HybridSystem(
        "box_pushing", x, u, modes, lower=[0.0, -cone], upper=[max_speed, cone], dt=dt,
        footprint=footprint, pose=(0, 1, 2),
        mode_labels=("push -x face", "push -y face", "push +x face", "push +y face"),
        state_labels=("px", "py", "theta"), control_labels=("v", "phi"), contact=contact,
        params=dict(width=width, length=length, max_speed=max_speed, motion_cone_deg=motion_cone_deg),
        # a face change: the pusher walks to the next face, about 0.5 s = 5 steps of full-effort
        # pushing (measured, README: objective flat in 1..10 on random problems; at 10 a
        # shipped problem trades 8 % of objective for one switch fewer)
        mode_switch_cost=5.0, symbols=sym, values=values)


register_system("box_pushing", box_pushing,
                dict(width=0.5, length=0.5, max_speed=0.5, motion_cone_deg=70.0))
