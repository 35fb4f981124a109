"""Small geometry of polylines and lanelets: points, lengths, resampling, widths."""

from __future__ import annotations

from typing import Any

import numpy as np


def line_points(line: Any) -> np.ndarray:
    """``(K, 2)`` ``x, y`` [m] of a lanelet2 linestring (a bound or a centre line)."""
    return np.array([[p.x, p.y] for p in line], dtype=np.float64)


def polyline_length(points: np.ndarray) -> float:
    """Length [m] of a polyline ``(K, 2)`` (0 for fewer than two points)."""
    return float(np.sum(np.hypot(*np.diff(points, axis=0).T))) if len(points) > 1 else 0.0


def resample(points: np.ndarray, spacing: float) -> np.ndarray:
    """A polyline ``(K, 2)`` resampled every ``spacing`` [m] along its arc length (at least its two ends)."""
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
    at = np.linspace(0.0, arc[-1], max(2, int(np.ceil(arc[-1] / spacing)) + 1))
    return np.stack([np.interp(at, arc, points[:, 0]), np.interp(at, arc, points[:, 1])], axis=1)


def midpoint(points: np.ndarray) -> np.ndarray:
    """The point halfway along a polyline ``(K, 2)`` by arc length."""
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
    return np.array([np.interp(0.5 * arc[-1], arc, points[:, 0]), np.interp(0.5 * arc[-1], arc, points[:, 1])])


def lanelet_width(lanelet: Any) -> float:
    """Width [m] of a lanelet: the distance between its bounds' midpoints."""
    return float(np.hypot(*(midpoint(line_points(lanelet.leftBound)) - midpoint(line_points(lanelet.rightBound)))))
