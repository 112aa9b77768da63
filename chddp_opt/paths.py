"""Planar polylines: length, arc-length resampling, densification (used by seeds, regions, stage 1)."""

from __future__ import annotations

import numpy as np

__all__ = ["polyline_length", "resample", "densify"]


def polyline_length(points: np.ndarray) -> float:
    """Euclidean length of the polyline points (N, 2)."""
    points = np.asarray(points, float).reshape(-1, 2)
    return float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1))) if len(points) > 1 else 0.0


def resample(points: np.ndarray, n: int) -> np.ndarray:
    """Resample the polyline points (N, 2) at n points (n, 2) equally spaced in arc length
    (end points kept). A zero-length polyline gives n copies of its first point."""
    pts = np.asarray(points, float).reshape(-1, 2)
    if n <= 0:
        return np.zeros((0, 2))
    if len(pts) == 1 or n == 1:
        return np.repeat(pts[:1], n, axis=0)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0.0:
        return np.repeat(pts[:1], n, axis=0)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1)


def densify(points: np.ndarray, step: float) -> np.ndarray:
    """The polyline points (N, 2) with extra points so that no segment is longer than ``step``."""
    points = np.asarray(points, float).reshape(-1, 2)
    if step <= 0:
        raise ValueError(f"step: must be positive, got {step}")
    out = [points[:1]]
    for a, b in zip(points[:-1], points[1:]):
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + (b - a) * np.linspace(0, 1, k + 1)[1:, None])
    return np.vstack(out)
