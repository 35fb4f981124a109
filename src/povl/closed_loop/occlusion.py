"""Occlusion: which vehicles the EV's sensor can see past the others.

A sensor at the EV's position looks out in every direction. Each vehicle, a box, covers an interval
of bearings as seen from the sensor; ``RAYS`` bearings spread over that interval (its edges and
between them) are its lines of sight, each reaching it at the distance of its box there. A line of
sight is blocked when it passes through a nearer vehicle's interval of bearings (that vehicle's
nearest corner being nearer than the line's end); a vehicle is hidden when every one of its lines
of sight is blocked, as a lidar or camera would lose it behind a truck or a queue. Trees, the
ground and the sensor's own body are not modelled, so this is the least occlusion a real sensor has.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

RAYS = 7  # lines of sight per vehicle, across the bearings its box covers


def box_corners_xy(x: NDArray[np.float64], y: NDArray[np.float64], heading: NDArray[np.float64],
                   length: NDArray[np.float64], width: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(M, 4, 2)`` corners [m] of boxes centred at ``x, y`` ``(M,)`` with ``heading`` [rad] and size [m]."""
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    along = 0.5 * length[:, None] * np.array([1.0, 1.0, -1.0, -1.0])
    across = 0.5 * width[:, None] * np.array([1.0, -1.0, -1.0, 1.0])
    return np.stack([x[:, None] + along * c - across * s, y[:, None] + along * s + across * c], axis=2)


def visible(sensor: tuple[float, float], x: NDArray[np.float64], y: NDArray[np.float64],
            heading: NDArray[np.float64], length: NDArray[np.float64], width: NDArray[np.float64]) -> NDArray[np.bool_]:
    """``(M,)`` whether each of ``M`` vehicles (centres ``x, y`` [m], ``heading`` [rad], size [m]) has a
    line of sight from ``sensor`` ``(x, y)`` [m] that no other vehicle blocks."""
    n = len(x)
    if n <= 1:
        return np.ones(n, bool)
    corners = box_corners_xy(x, y, heading, length, width) - np.asarray(sensor)[None, None, :]
    centre = np.arctan2(y - sensor[1], x - sensor[0])  # (M,)
    bearing = np.arctan2(corners[..., 1], corners[..., 0])  # (M, 4)
    relative = np.angle(np.exp(1j * (bearing - centre[:, None])))  # about each box's own centre: no wrap
    low, high = relative.min(axis=1), relative.max(axis=1)
    near = np.hypot(corners[..., 0], corners[..., 1]).min(axis=1)  # (M,) nearest corner
    far = np.hypot(x - sensor[0], y - sensor[1])  # a line of sight ends about the box's centre
    rays = centre[:, None] + low[:, None] + (high - low)[:, None] * np.linspace(0.0, 1.0, RAYS)[None, :]  # (M, R)
    # each ray of vehicle i against each vehicle j's interval of bearings, about j's centre
    offset = np.angle(np.exp(1j * (rays[:, :, None] - centre[None, None, :])))  # (M, R, M)
    inside = (offset >= low[None, None, :]) & (offset <= high[None, None, :])
    nearer = near[None, :] < far[:, None]  # (M, M): j's nearest corner before i's centre
    blocked = inside & nearer[:, None, :] & ~np.eye(n, dtype=bool)[:, None, :]
    return ~blocked.any(axis=2).all(axis=1)
