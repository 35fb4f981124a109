"""Physics baselines in the path's Frenet frame: constant velocity and constant acceleration."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from povl.features.config import A_D, A_S, V_D, V_S


def constant_velocity(observation: NDArray[np.float32], horizon: int, dt: float) -> NDArray[np.float64]:
    """``(B, H, 2)`` displacements ``(ds, dd)`` [m] at the last observed velocity."""
    last = observation[:, -1].astype(np.float64)
    t = dt * np.arange(1, horizon + 1)[None, :]
    return np.stack([last[:, V_S, None] * t, last[:, V_D, None] * t], axis=2)


def constant_acceleration(observation: NDArray[np.float32], horizon: int, dt: float) -> NDArray[np.float64]:
    """``(B, H, 2)`` displacements [m] at the last observed velocity and acceleration.

    A vehicle does not reverse: once its longitudinal speed would reach zero it stays put.
    """
    last = observation[:, -1].astype(np.float64)
    t = dt * np.arange(1, horizon + 1)[None, :]
    v, a = last[:, V_S, None], last[:, A_S, None]
    stop = np.where(a < 0, -v / np.minimum(a, -1e-9), np.inf)
    tt = np.minimum(t, stop)
    ds = v * tt + 0.5 * a * tt**2
    dd = last[:, V_D, None] * t + 0.5 * last[:, A_D, None] * t**2
    return np.stack([ds, dd], axis=2)
