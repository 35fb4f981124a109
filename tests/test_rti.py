"""The real-time-iteration MPC (one Gauss-Newton QP per plan, PIQP): its plans against IPOPT's on
the same closed loops, the Gauss-Newton field's residuals, and IPOPT as the fallback."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from povl.plan import MPCParams, MPCPlanner
from povl.plan.field import (
    FieldParams,
    lane_field,
    lane_residual,
    road_field,
    road_residuals,
    scaled_vehicle_field,
    vehicle_residual,
)

N, DT = 25, 0.2
T = np.arange(1, N + 1) * DT


def test_the_field_residuals_square_to_the_field() -> None:
    f = FieldParams()
    y = np.linspace(-1.0, 8.0, 37)
    x = np.linspace(-20.0, 20.0, 37)
    np.testing.assert_allclose(np.asarray(lane_residual(f, y, 3.5)).ravel() ** 2,
                               np.asarray(lane_field(f, y, 3.5)).ravel(), rtol=1e-12)
    right, left = (np.asarray(r).ravel() for r in road_residuals(f, y, 0.0, 7.0))
    np.testing.assert_allclose(right**2 + left**2, np.asarray(road_field(f, y, 0.0, 7.0)).ravel(), atol=1e-12)
    np.testing.assert_allclose(np.asarray(vehicle_residual(f, x, y, 0.0, 1.75, 4.0, 1.0)).ravel() ** 2,
                               np.asarray(scaled_vehicle_field(f, x, y, 0.0, 1.75, 4.0, 1.0)).ravel(), rtol=1e-12)


def _loop(solver: str, leader_s0: float, leader_speed: float, target_y: float, steps: int = 25
          ) -> tuple[NDArray[np.float64], MPCPlanner]:
    """``(steps + 1, 6)`` the EV's states following each plan's first step behind a leader in its lane
    (safe mode: leader constraint, field) towards the lane centre ``target_y`` [m], from 25 m/s at
    ``s = 0`` in the lane centred at 1.75 m."""
    params = MPCParams(solver=solver)
    planner = MPCPlanner(params)
    x, u = np.array([0.0, 25.0, 1.75, 0.0, 0.0, 0.0]), np.zeros(2)
    states = [x]
    for k in range(steps):
        t = T + k * DT
        leader = np.stack([leader_s0 + leader_speed * t, np.full(N, 1.75)], axis=1)[None]
        lead = leader[0, :, 0] - 4.7 - 1.0
        result = planner.plan(x, u, leader, [3.5], (0.0, 7.0), target_y, 25.0, leader_limit=lead)
        assert result.solved and not result.failsafe
        x, u = result.states[1], result.control
        states.append(x)
    return np.array(states), planner


@pytest.mark.parametrize(("leader_s0", "leader_speed", "target_y"),
                         [(40.0, 18.0, 1.75), (200.0, 30.0, 1.75), (200.0, 30.0, 5.25)])
def test_the_real_time_iteration_drives_as_ipopt_does(leader_s0: float, leader_speed: float,
                                                      target_y: float) -> None:
    """Closing in on a slower leader (brake to its speed, keep the headway), an open road, and a lane
    change across the marking's field: over 5 s of plans the one-QP iterates stay within about 10 cm
    of IPOPT's converged plans, and no QP fails."""
    ipopt, _ = _loop("ipopt", leader_s0, leader_speed, target_y)
    rti, planner = _loop("rti", leader_s0, leader_speed, target_y)
    assert planner.rti_fallbacks == 0 and planner.failures == 0
    assert abs(ipopt[-1, 2] - ipopt[0, 2]) > 2.0 or target_y == ipopt[0, 2]  # the lane change happens
    assert np.abs(rti[:, 0] - ipopt[:, 0]).max() < 0.15  # position along [m]
    assert np.abs(rti[:, 1] - ipopt[:, 1]).max() < 0.1  # speed [m/s]
    assert np.abs(rti[:, 2] - ipopt[:, 2]).max() < 0.05  # lateral [m]


def test_a_failed_qp_falls_back_to_ipopt() -> None:
    params = MPCParams(solver="rti")
    planner = MPCPlanner(params)
    x = np.array([0.0, 25.0, 1.75, 0.0, 0.0, 0.0])
    leader = np.stack([40.0 + 18.0 * T, np.full(N, 1.75)], axis=1)[None]
    planner._rti.solve = lambda guess, parameters, iterations: None  # type: ignore[union-attr]  # the QP fails
    result = planner.plan(x, np.zeros(2), leader, [3.5], (0.0, 7.0), 1.75, 25.0,
                          leader_limit=leader[0, :, 0] - 5.7)
    reference = MPCPlanner(MPCParams()).plan(x, np.zeros(2), leader, [3.5], (0.0, 7.0), 1.75, 25.0,
                                             leader_limit=leader[0, :, 0] - 5.7)
    assert result.solved and planner.rti_fallbacks == 1
    np.testing.assert_allclose(result.control, reference.control)
