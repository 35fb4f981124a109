"""The planner's parts on real solves: bicycle model against closed forms (straight and curved frames),
the field, MPC behaviour in both modes, the safe mode's guarantees, the fail-safe, iTTC."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from povl.closed_loop.safety_measures import inverse_ttc
from povl.closed_loop.scenario_runner import ClosedLoop
from povl.plan import (
    FieldParams,
    MPCParams,
    MPCPlanner,
    VehicleParams,
    dynamics,
    lane_field,
    linearised,
    rk4_step,
    road_field,
    simulate,
    vehicle_field,
)
from povl.plan.mpc import paper_objective
from povl.plan.safety import Others, leader_limit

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
        x = np.asarray(step(x, [-P.mass * x[3] * x[5], delta], 0.0)).ravel()
    expected = speed * delta / (P.wheelbase + P.understeer_gradient * speed**2)
    assert x[5] == pytest.approx(expected, rel=1e-4)
    assert x[1] == pytest.approx(speed, abs=1e-3)


def test_linearisation_is_exact_to_first_order_and_stable_at_low_speed() -> None:
    lin = linearised(P, 0.05)
    x0, u0 = np.array([0.0, 25.0, 1.0, 0.3, 0.05, 0.02]), np.array([500.0, 0.01])
    a, b, c = lin(x0, u0)
    # at the operating point the discrete model is the exact flow of the affine model: close to RK4
    exact = np.asarray(rk4_step(P, 0.05, substeps=50)(x0, u0, 0.0)).ravel()
    np.testing.assert_allclose(a @ x0 + b @ u0 + c, exact, atol=2e-4)
    # the first-order term: A_d ~ I + A dt for a small step
    a_small, _, _ = linearised(P, 1e-5)(x0, u0)
    jac = np.asarray(ca.Function("j", [X := ca.SX.sym("x", 6)], [ca.jacobian(dynamics(P)(X, u0, 0.0), X)])(x0))
    np.testing.assert_allclose((a_small - np.eye(6)) / 1e-5, jac, rtol=1e-3, atol=1e-3)
    # at 4 m/s the 0.2-s step stays stable (Euler would have an eigenvalue beyond the unit circle)
    a_slow, _, _ = linearised(P, 0.2)(np.array([0.0, 4.0, 0.0, 0.0, 0.0, 0.0]), np.zeros(2))
    assert np.abs(np.linalg.eigvals(a_slow)).max() <= 1.0 + 1e-9
    # the batched linearisation along a plan equals one at a time, curvature included
    xs, us, kappas = np.tile(x0, (4, 1)), np.tile(u0, (4, 1)), np.array([0.0, 1e-3, -2e-3, 5e-3])
    many = lin.along(xs, us, kappas)
    for k in range(4):
        for batched, single in zip(many, lin(xs[k], us[k], kappas[k]), strict=True):
            np.testing.assert_allclose(batched[k], single, rtol=1e-12, atol=1e-12)


def test_batched_matrix_exponential_matches_scipy_on_the_models_linearisations() -> None:
    from scipy.linalg import expm

    from povl.plan.vehicle import expm_batch

    lin = linearised(P, 0.2)
    speeds = np.linspace(0.0, 40.0, 25)  # below U_MIN the tyres are stiffest: the most squarings
    xs = np.column_stack([np.zeros(25), speeds, np.full(25, 0.5), 0.05 * speeds / 40, np.full(25, 0.02),
                          np.full(25, 0.01)])
    us, kappas = np.tile([800.0, 0.01], (25, 1)), np.full(25, 2e-3)
    continuous = lin.continuous(xs, us, kappas)
    assert np.abs(continuous * 0.2).sum(axis=-2).max() > 4.0  # the scaling and squaring is exercised
    reference = np.stack([expm(m * 0.2) for m in continuous])
    np.testing.assert_allclose(expm_batch(continuous * 0.2), reference, rtol=1e-11, atol=1e-11)
    a, b, c = lin.along(xs, us, kappas)
    np.testing.assert_allclose(np.concatenate([a, b, c[..., None]], axis=-1), reference[:, :6], rtol=1e-11,
                               atol=1e-11)


def test_frenet_model_follows_a_curve_at_its_steady_state_steering() -> None:
    """On a 250-m left bend the steady-state steering angle keeps the car on the path (d, psi ~ 0)."""
    radius, speed = 250.0, 20.0
    kappa = 1.0 / radius
    delta = (P.wheelbase + P.understeer_gradient * speed**2) * kappa
    step = rk4_step(P, 0.01)
    x = np.array([0.0, speed, 0.0, 0.0, 0.0, 0.0])
    for _ in range(2000):  # settle the body's sideslip and yaw rate at this steering angle
        x = np.asarray(step(x, [-P.mass * x[3] * x[5], delta], 0.0)).ravel()
    assert x[5] == pytest.approx(speed * kappa, rel=1e-3)
    x = np.array([0.0, x[1], 0.0, x[3], -np.arctan2(x[3], x[1]), x[5]])  # on the path, moving along it
    for _ in range(1000):  # 10 s, 200 m along the bend
        x = np.asarray(step(x, [-P.mass * x[3] * x[5], delta], kappa)).ravel()
    assert x[0] == pytest.approx(speed * 10.0, rel=0.01)
    assert abs(x[2]) < 0.05 and abs(x[4] + np.arctan2(x[3], x[1])) < 1e-3
    straight = simulate(P, np.array([0.0, speed, 0.0, 0.0, 0.0, speed * kappa]), np.tile([0.0, delta], (100, 1)),
                        0.1, substeps=10)
    assert straight[-1, 2] > 20.0, "the same steering on a straight frame turns away from the axis"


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
        times.append(result.plan_time_s)
        u = result.control
        x = np.asarray(step(x, u, 0.0)).ravel()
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
    assert np.isfinite(times).all()  # speed is measured by benchmarks/mpc_solve.py, not here


@pytest.mark.parametrize("speed", [5.0, 10.0, 15.0, 20.0, 25.0, 30.0])
def test_safe_mode_never_hits_a_stopped_vehicle_at_braking_distance_and_never_reverses(speed: float) -> None:
    """A stopped car in the EV's lane at v^2 / (2 * 4.5 m/s^2) + 10 m (centre to centre) is never hit."""
    loop = ClosedLoop()
    planner = loop.planner
    distance = speed**2 / (2 * 4.5) + 10.0
    others = Others(np.array([distance]), np.array([1.75]), np.tile([[distance, 1.75]], (25, 1))[None],
                    np.zeros((1, 25, 2)), np.zeros((1, 25)), np.array([P.length]), np.array([P.width]),
                    np.ones((1, 25), np.int64))
    x, u = np.array([0.0, speed, 1.75, 0.0, 0.0, 0.0]), np.zeros(2)
    trace = [x]
    for _ in range(60):
        lead = leader_limit(others, x[0], P.length, (1.75 - 1.2, 1.75 + 1.2), planner.params.safety, 1.0)
        result = planner.plan(x, u, others.positions, [0.0, 3.5], (-1.75, 5.25), 1.75, speed,
                              leader_limit=lead)
        u = result.control
        x = loop.advance(x, u, 0.0)
        trace.append(x)
    states = np.array(trace)
    gap = distance - states[:, 0] - P.length
    assert gap.min() > 0.5, f"bumper gap {gap.min():.2f} m"
    assert states[-1, 1] < 1.0, "(nearly) stopped behind it after 12 s"
    assert (states[:, 1] >= 0.0).all(), "never reverses"
    # at walking pace the tyre model lets the body slip sideways by millimetres; it does not back up
    assert (np.maximum.accumulate(states[:, 0]) - states[:, 0]).max() < 0.01


def test_a_solver_failure_or_unusable_input_yields_the_failsafe(monkeypatch: pytest.MonkeyPatch) -> None:
    planner = MPCPlanner()
    x = np.array([0.0, 20.0, 1.75, 0.0, 0.01, 0.0])

    def fail(*_: object) -> None:
        raise RuntimeError("Infeasible_Problem_Detected")

    monkeypatch.setattr(planner, "_solve", fail)
    result = planner.plan(x, np.zeros(2), np.zeros((0, 25, 2)), [0.0, 3.5], (-1.75, 5.25), 1.75, 20.0)
    assert not result.solved and result.failsafe
    np.testing.assert_array_equal(result.control, planner.failsafe_control(x, 0.0))
    assert result.control[0] == pytest.approx(-8.0 * P.mass)
    assert (np.diff(result.states[:, 1]) <= 1e-9).all() and result.states[-1, 1] == 0.0, "brakes to a stop"
    monkeypatch.undo()
    broken = planner.plan(x, np.zeros(2), np.full((1, 25, 2), np.nan), [0.0, 3.5], (-1.75, 5.25), 1.75, 20.0)
    assert broken.failsafe and np.isfinite(broken.control).all()


def test_a_solve_that_stops_short_of_convergence_yields_the_failsafe(monkeypatch: pytest.MonkeyPatch) -> None:
    """IPOPT stopped by its iteration limit reports no success (no exception): the plan is not used."""
    from povl.plan import mpc

    options = mpc._solver_options

    def one_iteration(solver: str) -> tuple[str, dict]:
        name, opts = options(solver)
        return name, {**opts, "ipopt.max_iter": 1}

    monkeypatch.setattr(mpc, "_solver_options", one_iteration)
    planner = MPCPlanner()
    x = np.array([0.0, 20.0, 1.75, 0.0, 0.01, 0.0])
    result = planner.plan(x, np.zeros(2), np.zeros((0, 25, 2)), [0.0, 3.5], (-1.75, 5.25), 1.75, 25.0)
    assert not result.solved and result.failsafe and planner.failures == 1
    assert np.isnan(result.cost) and np.isnan(result.slack_m).all()
    monkeypatch.undo()
    converged = MPCPlanner().plan(x, np.zeros(2), np.zeros((0, 25, 2)), [0.0, 3.5], (-1.75, 5.25), 1.75, 25.0)
    assert converged.solved and not converged.failsafe


def test_paper_mode_minimises_the_papers_cost() -> None:
    params = MPCParams(mode="paper")
    planner = MPCPlanner(params)
    horizon = 0.2 * np.arange(1, 26)
    obstacles = np.stack([np.stack([30.0 + 18.0 * horizon, np.full(25, 1.75)], axis=1),
                          np.stack([-20.0 + 22.0 * horizon, np.full(25, 5.25)], axis=1)])
    sizes = np.array([[4.7, 1.85], [12.0, 2.5]])
    bounds = np.tile([-1.75, 7.0], (25, 1))
    x, u_prev = np.array([0.0, 20.0, 1.2, 0.0, 0.0, 0.0]), np.array([200.0, 0.001])
    result = planner.plan(x, u_prev, obstacles, [0.0, 3.5], bounds, 1.75, 20.0, sizes)
    assert result.solved and not result.failsafe
    expected = paper_objective(params, result.states, result.inputs, u_prev, obstacles, sizes, np.array([0.0, 3.5]),
                               bounds, 1.75, 20.0)
    assert result.cost == pytest.approx(expected, rel=1e-6)
    # the safe mode adds to it (slack and the forecast's spread); with neither, its cost is the paper's too
    safe = MPCPlanner(MPCParams()).plan(x, u_prev, obstacles, [0.0, 3.5], bounds, 1.75, 20.0, sizes)
    assert safe.cost == pytest.approx(paper_objective(params, safe.states, safe.inputs, u_prev, obstacles, sizes,
                                                      np.array([0.0, 3.5]), bounds, 1.75, 20.0), rel=1e-4)


def test_inverse_ttc() -> None:
    # diverging: the leader is faster
    assert inverse_ttc([0.0, 0.0], [20.0, 0.0], [30.0, 0.0], [25.0, 0.0]) == 0.0
    # closing at 5 m/s from 30 m: 1/6 per second
    assert inverse_ttc([0.0, 0.0], [25.0, 0.0], [30.0, 0.0], [20.0, 0.0]) == pytest.approx(5.0 / 30.0)


@pytest.mark.parametrize("mode", ["safe", "paper"])
@pytest.mark.parametrize("speed", [0.0, 2.0, 10.0])
def test_the_planner_leaves_the_fail_safe_on_a_free_road(mode: str, speed: float) -> None:
    """After a fail-safe the applied braking (beyond the paper mode's force bound, and more than one
    rate step from a feasible input) is no trap: the next plan on a free road solves."""
    planner = MPCPlanner(MPCParams(mode=mode))
    x = np.array([0.0, speed, 1.75, 0.0, 0.0, 0.0])
    free = np.full((0, 25, 2), 0.0)
    broken = planner.plan(x, np.zeros(2), np.full((1, 25, 2), np.nan), [3.5], (0.0, 7.0), 1.75, 20.0)
    assert broken.failsafe and broken.control[0] < -10_000.0, "the fail-safe brakes at 8 m/s^2"
    result = planner.plan(x, broken.control, free, [3.5], (0.0, 7.0), 1.75, 20.0)
    assert result.solved and not result.failsafe, "the plan after the fail-safe solves"
    lower = planner.params.lower_force * 1000.0
    assert lower - 1.0 <= result.control[0] <= planner.params.force_bounds[1] * 1000.0 + 1.0
    again = planner.plan(x, result.control, free, [3.5], (0.0, 7.0), 1.75, 20.0)
    assert again.solved and abs(again.control[0] - result.control[0]) <= planner.params.force_rate * 200.0 + 1.0, \
        "from then on the rate bound holds again"


def test_a_leader_conflict_beyond_the_stopping_time_does_not_fire_the_fail_safe() -> None:
    """An infeasible leader limit 4 s ahead, where the EV at 20 m/s stops within 2.5 s at 8 m/s^2, is
    planned for (the plan brakes), not met with fail-safe braking now; the same conflict within the
    stopping time still fires it."""
    planner = MPCPlanner(MPCParams())
    x = np.array([0.0, 20.0, 1.75, 0.0, 0.0, 0.0])
    free = np.full((0, 25, 2), 0.0)
    far_conflict = np.full(25, 1e4)
    far_conflict[19:] = 10.0  # from step 20 (4 s) on: s + h u <= 10 m, impossible from 20 m/s
    result = planner.plan(x, np.zeros(2), free, [3.5], (0.0, 7.0), 1.75, 20.0, leader_limit=far_conflict)
    assert result.solved and not result.failsafe
    assert result.slack_m[0] > planner.params.safety.failsafe_slack, "the far conflict is reported"
    assert result.control[0] < 0.0, "the plan brakes for it"
    planner.reset()
    near_conflict = np.full(25, 10.0)  # from the first step on
    result = planner.plan(x, np.zeros(2), free, [3.5], (0.0, 7.0), 1.75, 20.0, leader_limit=near_conflict)
    assert result.failsafe
