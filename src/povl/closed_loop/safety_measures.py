"""Planning metrics: inverse time-to-collision, jerk, force."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def inverse_ttc(ego_xy: NDArray[np.float64], ego_v: NDArray[np.float64], other_xy: NDArray[np.float64],
                other_v: NDArray[np.float64]) -> NDArray[np.float64]:
    """iTTC [1/s] between ego and others: closing speed over distance, 0 when not closing.

    Args:
        ego_xy, ego_v: ``(..., 2)`` ego position [m] and velocity [m/s].
        other_xy, other_v: ``(..., 2)`` the other vehicles' positions and velocities (broadcast).

    ``iTTC = max(0, -d(|p_o - p_e|)/dt) / |p_o - p_e|``, the rate at which the centre distance shrinks
    divided by that distance.
    """
    rel = np.asarray(other_xy, np.float64) - np.asarray(ego_xy, np.float64)
    rel_v = np.asarray(other_v, np.float64) - np.asarray(ego_v, np.float64)
    dist = np.maximum(np.linalg.norm(rel, axis=-1), 1e-6)
    closing = -np.sum(rel * rel_v, axis=-1) / dist
    return np.where(closing > 0, closing / dist, 0.0)


def jerk(acceleration: NDArray[np.float64], dt: float) -> NDArray[np.float64]:
    """Jerk [m/s^3] of an acceleration series ``(K,)`` [m/s^2] sampled every ``dt`` [s]."""
    return np.diff(np.asarray(acceleration, np.float64)) / dt


def time_to_collision(rel_s: NDArray[np.float64], rel_d: NDArray[np.float64], rel_vs: NDArray[np.float64],
                      rel_vd: NDArray[np.float64], reach_s: NDArray[np.float64], reach_d: NDArray[np.float64],
                      horizon_s: float) -> NDArray[np.float64]:
    """Time [s] until two boxes moving at constant velocity first touch (inf beyond ``horizon_s``).

    Boxes are aligned with the road frame: they touch while ``|rel_s + rel_vs t| < reach_s`` and
    ``|rel_d + rel_vd t| < reach_d`` (``reach``: the sums of the half lengths and half widths).
    Already touching: 0. All arguments broadcast: the other's position and velocity relative to the EV.
    """
    def interval(rel: np.ndarray, rate: np.ndarray, reach: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        still = np.abs(rate) < 1e-9
        safe_rate = np.where(still, 1.0, rate)
        a, b = (-reach - rel) / safe_rate, (reach - rel) / safe_rate
        inside = np.abs(rel) < reach
        lo = np.where(still, np.where(inside, -np.inf, np.inf), np.minimum(a, b))
        hi = np.where(still, np.where(inside, np.inf, -np.inf), np.maximum(a, b))
        return lo, hi

    lo_s, hi_s = interval(*np.broadcast_arrays(*(np.asarray(v, np.float64) for v in (rel_s, rel_vs, reach_s))))
    lo_d, hi_d = interval(*np.broadcast_arrays(*(np.asarray(v, np.float64) for v in (rel_d, rel_vd, reach_d))))
    start = np.maximum(np.maximum(lo_s, lo_d), 0.0)
    end = np.minimum(hi_s, hi_d)
    return np.where((start < end) & (start <= horizon_s), start, np.inf)


def distance_to_polyline(points: NDArray[np.float64], polyline: NDArray[np.float64]) -> NDArray[np.float64]:
    """Distance [m] of each of ``points`` ``(M, 2)`` to the polyline ``(P, 2)`` (P >= 1)."""
    pts = np.asarray(points, np.float64)[:, None, :]
    a, b = polyline[:-1][None], polyline[1:][None]
    if polyline.shape[0] == 1:
        return np.linalg.norm(pts[:, 0] - polyline[0], axis=-1)
    seg = b - a
    t = np.clip(np.sum((pts - a) * seg, axis=-1) / np.maximum(np.sum(seg * seg, axis=-1), 1e-12), 0.0, 1.0)
    foot = a + t[..., None] * seg
    return np.linalg.norm(pts - foot, axis=-1).min(axis=1)
