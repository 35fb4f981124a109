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
