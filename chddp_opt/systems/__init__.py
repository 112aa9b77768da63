"""Hybrid systems and their registry.

>>> sys = make_system("box_pushing", {"width": 0.4}, dt=0.1)
"""

from __future__ import annotations

import json
from collections.abc import Callable

from .hybrid_system import HybridSystem, rk4

Factory = Callable[..., HybridSystem]
_REGISTRY: dict[str, tuple[Factory, dict]] = {}
_BUILT: dict[tuple, HybridSystem] = {}


def register_system(name: str, factory: Factory, defaults: dict | None = None) -> None:
    """Register ``factory(dt=..., **params) -> HybridSystem`` under ``name``.

    ``defaults`` lists the accepted ``system_params`` with their default values; names outside it
    are rejected by :func:`make_system`.
    """
    _REGISTRY[name] = (factory, dict(defaults or {}))
    for k in [k for k in _BUILT if k[0] == name]:  # a re-registered name builds afresh
        del _BUILT[k]


def available_systems() -> list[str]:
    return sorted(_REGISTRY)


def system_defaults(name: str) -> dict:
    return dict(_REGISTRY[name][1])


def make_system(name: str, params: dict | None = None, dt: float = 0.1) -> HybridSystem:
    """Build a registered system; ``ValueError`` with a one-line reason on bad names or values."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown system {name!r} (known: {', '.join(available_systems())})")
    factory, defaults = _REGISTRY[name]
    params = dict(params or {})
    unknown = sorted(set(params) - set(defaults))
    if unknown:
        raise ValueError(f"unknown parameter {unknown[0]!r} for {name} (known: {', '.join(sorted(defaults))})")
    merged = {**defaults, **params}
    try:
        key = (name, json.dumps(merged, sort_keys=True), float(dt))
    except (TypeError, ValueError):  # unhashable parameter values: build without memo
        return factory(dt=dt, **merged)
    if key not in _BUILT:  # one object per value: building derives CasADi expressions
        _BUILT[key] = factory(dt=dt, **merged)
    return _BUILT[key]


from . import box_pushing, dubins_gears, hybrid_integrator, unicycle  # noqa: E402,F401  (register)

__all__ = ["HybridSystem", "rk4", "register_system", "make_system", "available_systems", "system_defaults"]
