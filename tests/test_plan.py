"""The planner's parts on real solves: bicycle model against closed forms, the field, MPC behaviour, iTTC."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from povl.plan import (
    FieldParams,
    MPCPlanner,
    VehicleParams,
    dynamics,
    inverse_ttc,
    lane_field,
    linearised,
    rk4_step,
    road_field,
    simulate,
    vehicle_field,
)

P = VehicleParams()


def test_constant_force_straight_run_matches_the_closed_form() -> None:
    states = simulate(P, [0.0, 20.0, 0.0, 0.0, 0.0, 0.0], np.tile([3000.0, 0.0], (500, 1)), 0.01)
    t, a = 5.0, 3000.0 / P.mass
    np.testing.assert_allclose(states[-1, :2], [20.0 * t + 0.5 * a * t**2, 20.0 + a * t], rtol=1e-9)
    np.testing.assert_allclose(states[-1, 2:], 0.0, atol=1e-12)


def test_steady_state_cornering_matches_the_bicycle_yaw_rate() -> None:
    step = rk4_step(P, 0.01)
    x, delta, speed = np.array([0.0, 20.0, 0.0, 0.0, 0.0, 0.0]), 0.02, 20.0
    for _ in range(3000):  # hold the speed: the force cancels the v*r term
        x = np.asarray(step(x, [-P.mass * x[3] * x[5], delta])).ravel()
    expected = speed * delta / (P.wheelbase + P.understeer_gradient * speed**2)
    assert x[5] == pytest.approx(expected, rel=1e-4)
    assert x[1] == pytest.approx(speed, abs=1e-3)


def test_linearisation_is_exact_to_first_order_and_stable_at_low_speed() -> None:
    lin = linearised(P, 0.05)
    x0, u0 = np.array([0.0, 25.0, 1.0, 0.3, 0.05, 0.02]), np.array([500.0, 0.01])
    a, b, c = lin(x0, u0)
    # at the operating point the discrete model is the exact flow of the affine model: close to RK4
    exact = np.asarray(rk4_step(P, 0.05, substeps=50)(x0, u0)).ravel()
    np.testing.assert_allclose(a @ x0 + b @ u0 + c, exact, atol=2e-4)
    # the first-order term: A_d ~ I + A dt for a small step
    a_small, _, _ = linearised(P, 1e-5)(x0, u0)
    jac = np.asarray(ca.Function("j", [X := ca.SX.sym("x", 6)], [ca.jacobian(dynamics(P)(X, u0), X)])(x0))
    np.testing.assert_allclose((a_small - np.eye(6)) / 1e-5, jac, rtol=1e-3, atol=1e-3)
    # at 4 m/s the 0.2-s step stays stable (Euler would have an eigenvalue beyond the unit circle)
    a_slow, _, _ = linearised(P, 0.2)(np.array([0.0, 4.0, 0.0, 0.0, 0.0, 0.0]), np.zeros(2))
    assert np.abs(np.linalg.eigvals(a_slow)).max() <= 1.0 + 1e-9


def test_field_peaks_at_the_obstacle_and_vanishes_beyond_the_boundary_reach() -> None:
    f = FieldParams()
    xs = np.linspace(-30, 30, 601)
    v = np.array([float(vehicle_field(f, x, 0.3, 0.0, 0.3)) for x in xs])
    assert xs[np.argmax(v)] == pytest.approx(0.0) and v.max() == pytest.approx(f.a_obstacle / f.peak_guard)
    assert float(road_field(f, 0.0, -1.75 - f.d_road - 0.01, 10.0)) == 0.0  # farther than D_r
    assert float(road_field(f, 0.0, -1.0, 10.0)) == pytest.approx(f.a_road * (1.0 - f.d_road) ** 2)
    assert float(lane_field(f, 0.0, 0.0)) == pytest.approx(f.a_lane)
    assert f.a_lane < min(f.a_obstacle, f.a_road)


def _closed_loop(planner: MPCPlanner, x: np.ndarray, obstacles, steps: int, speed: float,
                 markings=(0.0, 3.5), bounds=(-1.75, 5.25), target_y: float = 1.75):
    """Closed loop at 5 Hz; ``obstacles`` is an array (static plan) or a function of the step."""
    step = rk4_step(P, planner.params.dt)
    u = np.zeros(2)
    trace, times = [x], []
    for k in range(steps):
        obs = obstacles(k) if callable(obstacles) else obstacles
        result = planner.plan(x, u, obs, list(markings), bounds, target_y, speed)
        times.append(result.solve_time_s)
        u = result.control
        x = np.asarray(step(x, u)).ravel()
        trace.append(x)
    return np.array(trace), times


def test_mpc_keeps_lane_centre_and_speed_on_an_empty_road() -> None:
    planner = MPCPlanner()
    trace, _ = _closed_loop(planner, np.array([0.0, 23.0, 1.2, 0.0, 0.0, 0.0]), np.zeros((0, 25, 2)), 25, 25.0)
    assert planner.failures == 0
    assert abs(trace[-1, 2] - 1.75) < 0.1 and abs(trace[-1, 1] - 25.0) < 0.5
    assert np.abs(trace[:, 4]).max() < 0.05  # no weaving


def test_mpc_brakes_or_swerves_for_a_stopped_vehicle_ahead() -> None:
    planner = MPCPlanner()
    stopped = np.tile([[80.0, 1.75]], (25, 1))[None]
    trace, _ = _closed_loop(planner, np.array([0.0, 20.0, 1.75, 0.0, 0.0, 0.0]), stopped, 40, 20.0)
    assert planner.failures == 0
    lateral_gap = np.abs(trace[:, 2] - 1.75)
    passing = np.abs(trace[:, 0] - 80.0) < P.length
    assert (lateral_gap[passing] > P.width).all() or trace[:, 0].max() < 80.0 - P.length


def test_mpc_merges_into_a_gap_on_a_two_lane_scene() -> None:
    """The ego starts in the right (merge) lane; the left lane has one car 30 m ahead, one 30 m behind."""
    dt, speed = 0.2, 22.0
    horizon_t = dt * np.arange(1, 26)

    def others(k: int) -> np.ndarray:  # both cars at constant speed: their predicted futures
        t0 = k * dt
        lead = np.stack([30.0 + speed * (t0 + horizon_t), np.full(25, 1.75)], axis=1)
        lag = np.stack([-30.0 + speed * (t0 + horizon_t), np.full(25, 1.75)], axis=1)
        return np.stack([lead, lag])

    planner = MPCPlanner()
    trace, times = _closed_loop(planner, np.array([0.0, speed, -1.75, 0.0, 0.0, 0.0]), others, 30, speed,
                                markings=(0.0,), bounds=(-3.5, 3.5), target_y=1.75)
    assert planner.failures == 0
    assert abs(trace[-1, 2] - 1.75) < 0.3, "ends in the target lane"
    t = np.arange(len(trace)) * dt
    for offset in (30.0, -30.0):
        gap = np.abs(offset + speed * t - trace[:, 0])
        assert (gap > P.length + 2.0).all(), "never closer than a car length plus 2 m to either car"
    assert np.median(times) < 0.2


def test_inverse_ttc() -> None:
    # diverging: the leader is faster
    assert inverse_ttc([0.0, 0.0], [20.0, 0.0], [30.0, 0.0], [25.0, 0.0]) == 0.0
    # closing at 5 m/s from 30 m: 1/6 per second
    assert inverse_ttc([0.0, 0.0], [25.0, 0.0], [30.0, 0.0], [20.0, 0.0]) == pytest.approx(5.0 / 30.0)
