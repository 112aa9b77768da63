"""chddp_opt: trajectory optimisation for hybrid systems in clutter (CHDDP)."""

from .systems import HybridSystem, available_systems, make_system, register_system

__version__ = "0.1.0"
__all__ = ["HybridSystem", "available_systems", "make_system", "register_system"]
