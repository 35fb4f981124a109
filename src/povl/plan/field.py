"""The potential field of the MPC cost: other vehicles, road boundaries and lane markings.

All in the road-aligned planning frame (``x`` along the road [m], ``y`` to the left [m]). Every
function works on CasADi symbols and on numpy arrays alike.

* vehicle field ``V_o = a_o / (((x - x_o) / X_c)^c_x + ((y - y_o) / Y_c)^c_y + eps)`` at the
  obstacle's predicted position for that horizon step; ``eps`` bounds the peak at ``a_o / eps``;
  ``X_c``, ``Y_c`` grow with the obstacle's length and width beyond a car's and, in the planner's
  safe mode, with the forecast's standard deviations (``X_c + kappa sigma_s``, ``Y_c + kappa sigma_d``);
* road boundary ``V_r = a_r (d_r - D_r)^2`` for a distance ``d_r <= D_r`` to the boundary, else 0;
* lane marking ``V_l = a_l exp(-b_l d_l^2)`` with ``a_l`` below ``a_o`` and ``a_r``, so crossing a
  marking is cheaper than approaching a vehicle or leaving the road.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np


@dataclass(frozen=True)
class FieldParams:
    """Weights and shapes of the potential field.

    Attributes:
        a_obstacle: height of the vehicle field.
        x_scale, y_scale: X_c, Y_c [m], the field's longitudinal and lateral reach.
        x_power, y_power: c_x, c_y (even).
        peak_guard: eps, keeps the field finite at the obstacle.
        a_road: weight of the road-boundary field.
        d_road: D_r [m], distance from a boundary at which its field starts.
        a_lane: height of the lane-marking field.
        b_lane: b_l [1/m^2], the marking field's sharpness.
        reference_length, reference_width: obstacle size [m] for which X_c, Y_c hold (a car).
    """

    a_obstacle: float = 100.0
    x_scale: float = 4.0
    y_scale: float = 1.0
    x_power: int = 2
    y_power: int = 2
    peak_guard: float = 0.02
    a_road: float = 30.0
    d_road: float = 1.5
    a_lane: float = 2.0
    b_lane: float = 2.0
    reference_length: float = 4.7
    reference_width: float = 1.85

    def __post_init__(self) -> None:
        if self.a_lane >= min(self.a_obstacle, self.a_road):
            raise ValueError("a lane marking must cost less than an obstacle and a road boundary")


def obstacle_scales(p: FieldParams, length: Any, width: Any, sigma_s: Any = 0.0, sigma_d: Any = 0.0,
                    sigma_factor: float = 0.0) -> tuple[Any, Any]:
    """``(X_c, Y_c)`` [m] of an obstacle of size ``length`` x ``width`` [m] predicted with standard
    deviations ``sigma_s``, ``sigma_d`` [m] (numpy, broadcast).

    ``X_c``, ``Y_c`` hold for a pair of reference-size cars (the EV is one); a longer or wider obstacle
    stretches them by half its excess, so a 16-m truck repels from its rear bumper as a car does from
    its own, and an uncertain forecast widens them by ``sigma_factor`` standard deviations.
    """
    x_scale = p.x_scale + 0.5 * np.maximum(np.asarray(length, np.float64) - p.reference_length, 0.0)
    y_scale = p.y_scale + 0.5 * np.maximum(np.asarray(width, np.float64) - p.reference_width, 0.0)
    return x_scale + sigma_factor * np.asarray(sigma_s), y_scale + sigma_factor * np.asarray(sigma_d)


def scaled_vehicle_field(p: FieldParams, x: Any, y: Any, x_obs: Any, y_obs: Any, x_scale: Any, y_scale: Any) -> Any:
    """``V_o`` of one obstacle at ``(x_obs, y_obs)`` with reach ``(X_c, Y_c)`` evaluated at ``(x, y)``."""
    return p.a_obstacle / (((x - x_obs) / x_scale) ** p.x_power + ((y - y_obs) / y_scale) ** p.y_power
                           + p.peak_guard)


def vehicle_field(p: FieldParams, x: Any, y: Any, x_obs: Any, y_obs: Any, length: Any = None,
                  width: Any = None) -> Any:
    """``V_o`` of one obstacle at ``(x_obs, y_obs)`` evaluated at ``(x, y)``, its reach from its size
    (:func:`obstacle_scales`; default: a reference car)."""
    x_scale, y_scale = obstacle_scales(p, p.reference_length if length is None else length,
                                       p.reference_width if width is None else width)
    return scaled_vehicle_field(p, x, y, x_obs, y_obs, x_scale, y_scale)


def road_field(p: FieldParams, y: Any, y_right: Any, y_left: Any) -> Any:
    """``V_r`` of both road boundaries (at lateral positions ``y_right < y_left``)."""
    below_right = ca.fmin(y - y_right - p.d_road, 0.0)
    below_left = ca.fmin(y_left - y - p.d_road, 0.0)
    return p.a_road * (below_right**2 + below_left**2)


def lane_field(p: FieldParams, y: Any, y_marking: Any) -> Any:
    """``V_l`` of one lane marking at lateral position ``y_marking``."""
    return p.a_lane * ca.exp(-p.b_lane * (y - y_marking) ** 2)


# The field as squared residuals, for the Gauss-Newton form of the real-time-iteration planner
# (:mod:`povl.plan.rti`): each residual's square is the field term of the same name above.


def vehicle_residual(p: FieldParams, x: Any, y: Any, x_obs: Any, y_obs: Any, x_scale: Any, y_scale: Any) -> Any:
    """``sqrt(V_o)`` (:func:`scaled_vehicle_field`)."""
    return ca.sqrt(scaled_vehicle_field(p, x, y, x_obs, y_obs, x_scale, y_scale))


def road_residuals(p: FieldParams, y: Any, y_right: Any, y_left: Any) -> tuple[Any, Any]:
    """The two residuals whose squares sum to ``V_r`` (:func:`road_field`): right and left boundary."""
    root = np.sqrt(p.a_road)
    return root * ca.fmin(y - y_right - p.d_road, 0.0), root * ca.fmin(y_left - y - p.d_road, 0.0)


def lane_residual(p: FieldParams, y: Any, y_marking: Any) -> Any:
    """``sqrt(V_l)`` (:func:`lane_field`)."""
    return np.sqrt(p.a_lane) * ca.exp(-0.5 * p.b_lane * (y - y_marking) ** 2)
