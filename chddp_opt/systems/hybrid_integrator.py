"""A point in 2-D moving along one of N_a fixed directions per step (SPEC 3.3); linear per mode."""

from __future__ import annotations

import math

import casadi as ca

from . import register_system
from .hybrid_system import HybridSystem


def hybrid_integrator(dt: float = 0.1, modes: int = 8, max_speed: float = 1.0) -> HybridSystem:
    if int(modes) != modes or modes < 2:
        raise ValueError(f"modes: need an integer >= 2, got {modes}")
    if not max_speed > 0:
        raise ValueError(f"max_speed: must be positive, got {max_speed}")
    modes = int(modes)
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    dirs = [(math.cos(2 * math.pi * a / modes), math.sin(2 * math.pi * a / modes)) for a in range(modes)]
    step = ca.SX.sym("dt")  # a run-time parameter (the class integrates only continuous systems)
    exprs = [x + step * u[0] * ca.DM(d) for d in dirs]
    return HybridSystem("hybrid_integrator", x, u, exprs, lower=[0.0], upper=[max_speed], dt=dt,
                        continuous=False, footprint=None, pose=(0, 1, None),
                        mode_labels=tuple(f"{round(360 * a / modes)} deg" for a in range(modes)),
                        state_labels=("x", "y"), control_labels=("speed",),
                        params=dict(modes=modes, max_speed=max_speed),
                        mode_switch_cost=1.0,  # a change of direction: one step of full effort
                        symbols=step, values=[dt])


register_system("hybrid_integrator", hybrid_integrator, dict(modes=8, max_speed=1.0))
