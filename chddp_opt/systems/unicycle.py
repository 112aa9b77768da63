"""Single-mode unicycle, the same discretisation as Crocoddyl's ``ActionModelUnicycle``.

x+ = x + dt (v cos theta, v sin theta, w): explicit Euler, unbounded controls (u = [v, w]).
"""

from __future__ import annotations

import casadi as ca

from . import register_system
from .hybrid_system import HybridSystem


def unicycle(dt: float = 0.1) -> HybridSystem:
    x = ca.SX.sym("x", 3)
    u = ca.SX.sym("u", 2)
    xdot = ca.vertcat(u[0] * ca.cos(x[2]), u[0] * ca.sin(x[2]), u[1])
    inf = float("inf")
    return HybridSystem("unicycle", x, u, [xdot], lower=[-inf, -inf], upper=[inf, inf], dt=dt,
                        integrator="euler", footprint=None, pose=(0, 1, 2), mode_labels=("drive",),
                        state_labels=("x", "y", "theta"), control_labels=("v", "w"))


register_system("unicycle", unicycle, {})
