"""Dubins car whose modes are gears with fixed signed speeds; control = curvature (SPEC 3.2)."""

from __future__ import annotations

import casadi as ca
import numpy as np

from . import register_system
from .hybrid_system import HybridSystem


def dubins_gears(dt: float = 0.1, gears=(1.0, 0.5, -0.5), max_curvature: float = 1.0,
                 length: float = 0.6, width: float = 0.3) -> HybridSystem:
    gears = [float(g) for g in gears]
    if not gears or any(g == 0 for g in gears):
        raise ValueError("gears: need a non-empty list of non-zero speeds")
    if not max_curvature > 0 or not length > 0 or not width > 0:
        raise ValueError("max_curvature, length and width must be positive")
    x = ca.SX.sym("x", 3)
    k = ca.SX.sym("k", 1)
    speed = ca.SX.sym("gear", len(gears))  # run-time parameters: one compiled model per gear count
    modes = [ca.vertcat(g * ca.cos(x[2]), g * ca.sin(x[2]), g * k) for g in ca.vertsplit(speed)]
    hl, hw = length / 2, width / 2
    footprint = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    labels = tuple(f"gear {g:+g} m/s" for g in gears)
    return HybridSystem("dubins_gears", x, k, modes, lower=[-max_curvature], upper=[max_curvature],
                        dt=dt, footprint=footprint, pose=(0, 1, 2), mode_labels=labels,
                        state_labels=("x", "y", "theta"), control_labels=("curvature",),
                        params=dict(gears=gears, max_curvature=max_curvature, length=length, width=width),
                        mode_switch_cost=gear_change_costs(gears), symbols=speed, values=gears)


def gear_change_costs(gears) -> np.ndarray:
    """(N, N) default cost of changing gear: 10 for a reversal (stop and drive off the other way,
    about 1 s = 10 steps of full-curvature effort), 1 between gears of one direction (a shift).
    Measured on random problems (README): a single number cannot tell the two apart; at 3 the
    parking problem kept 4 reversals, at 10 a slalom lost its slow-gear stretch."""
    s = np.sign(np.asarray(gears, float))
    return np.where(s[:, None] == s[None, :], 1.0, 10.0)


register_system("dubins_gears", dubins_gears,
                dict(gears=[1.0, 0.5, -0.5], max_curvature=1.0, length=0.6, width=0.3))
