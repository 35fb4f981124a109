"""The merge planner on its own: one step planned from a hand-built input, without any world."""

from __future__ import annotations

import numpy as np

from povl.plan import MergePlanner, PlannerInput
from povl.road import MERGE_SLOT
from povl.road.frenet import ReferencePath
from povl.road.model import Ramp, RoadModel

LANE = 3.5
HORIZON = 25


def straight_road_with_acceleration_lane(lane_end: float = 250.0) -> RoadModel:
    """A straight two-lane carriageway with a 3.5-m acceleration lane (slot 0) from s = 0 to ``lane_end``
    that tapers to nothing over 50 m."""
    main = ReferencePath(np.array([[-300.0, 0.0], [900.0, 0.0]]), s_origin=300.0)
    grid = np.linspace(-300.0, 900.0, 1201)
    aux_right = np.interp(grid, [-300.0, 0.0, lane_end, lane_end + 50.0, 900.0], [0.0, -LANE, -LANE, 0.0, 0.0])
    boundaries = np.stack([aux_right, np.zeros_like(grid), np.full_like(grid, LANE), np.full_like(grid, 2 * LANE)])
    ramp_path = ReferencePath(np.array([[-100.0, -LANE / 2], [900.0, -LANE / 2]]), s_origin=100.0)
    ramp = Ramp("entry-1", "entry", ramp_path, (0.0, lane_end + 50.0), (-100.0, lane_end + 50.0), LANE)
    return RoadModel(main, grid, boundaries, [ramp])


def vehicles(s: list[float], d: list[float], speed: float) -> tuple[np.ndarray, ...]:
    """``M`` vehicles at ``(s, d)`` driving straight at ``speed``: positions now, forecast, its sigma."""
    s_now, d_now = np.array(s), np.array(d)
    t = 0.2 * np.arange(1, HORIZON + 1)
    forecast = np.stack([s_now[:, None] + speed * t, np.repeat(d_now[:, None], HORIZON, axis=1)], axis=-1)
    return s_now, d_now, forecast, np.full_like(forecast, 0.3)


def planner_input(state: np.ndarray, s: list[float], d: list[float], speed: float) -> PlannerInput:
    s_now, d_now, forecast, sigma = vehicles(s, d, speed)
    m = len(s)
    return PlannerInput(state, np.zeros(2), s_now, d_now, np.full(m, 4.5), np.full(m, 1.8), forecast, sigma)


def test_an_empty_target_lane_is_accepted_and_the_plan_heads_for_it() -> None:
    road = straight_road_with_acceleration_lane()
    planner = MergePlanner()
    planner.reset(road, "entry-1")
    assert 150.0 < planner.lane_end <= 300.0
    state = np.array([50.0, 25.0, -LANE / 2, 0.0, 0.0, 0.0])
    out = planner.plan(planner_input(state, [], [], 25.0))
    assert out.ev_slot == MERGE_SLOT and out.committed and out.changing and out.signal_left
    assert out.target_slot == MERGE_SLOT + 1
    assert out.result.solved and not out.result.failsafe
    assert out.result.states.shape == (HORIZON + 1, 6)
    assert out.result.states[-1, 2] > out.result.states[0, 2] + 1.0, "the plan moves left, into main lane 1"


def test_a_vehicle_beside_the_ev_in_the_target_lane_keeps_it_in_its_lane() -> None:
    road = straight_road_with_acceleration_lane()
    planner = MergePlanner()
    planner.reset(road, "entry-1")
    state = np.array([50.0, 25.0, -LANE / 2, 0.0, 0.0, 0.0])
    out = planner.plan(planner_input(state, [52.0, 30.0], [LANE / 2, LANE / 2], 25.0))
    assert not out.committed and not out.changing and not out.signal_left
    assert out.target_slot == MERGE_SLOT
    assert out.result.solved
    assert np.abs(out.result.states[:, 2] + LANE / 2).max() < 0.6, "the plan keeps to the acceleration lane"


def test_the_lane_end_is_a_standing_obstacle_when_the_gap_is_refused() -> None:
    road = straight_road_with_acceleration_lane(lane_end=120.0)
    planner = MergePlanner()
    planner.reset(road, "entry-1")
    state = np.array([60.0, 20.0, -LANE / 2, 0.0, 0.0, 0.0])
    # a platoon in main lane 1 alongside: no gap
    out = planner.plan(planner_input(state, [40.0, 55.0, 70.0, 85.0], [LANE / 2] * 4, 20.0))
    assert not out.committed
    front = out.result.states[:, 0] + 0.5 * planner.params.mpc.vehicle.length
    assert front.max() <= planner.lane_end + 0.5, "the plan stops before the lane's end"


def test_a_car_closing_in_from_behind_does_not_brake_the_ev() -> None:
    # EV in main lane 2 at 20 m/s, a car 10 m behind it at 22 m/s with CV's 5-s spread: before the
    # safe mode left vehicles behind out of the field, the EV braked to let the field pass through it
    road = straight_road_with_acceleration_lane(lane_end=600.0)
    planner = MergePlanner()
    planner.reset(road, "entry-1")
    state = np.array([100.0, 20.0, 1.5 * LANE, 0.0, 0.0, 0.0])
    s_now, d_now, forecast, _ = vehicles([90.0], [1.5 * LANE], 22.0)
    sigma = np.zeros_like(forecast)
    sigma[..., 0], sigma[..., 1] = np.linspace(0.2, 9.5, HORIZON)[None, :], 0.1
    given = PlannerInput(state, np.zeros(2), s_now, d_now, np.full(1, 4.5), np.full(1, 1.8), forecast, sigma)
    out = planner.plan(given)
    assert out.result.solved and not out.result.failsafe
    assert out.result.control[0] > 0.0, "the EV keeps accelerating towards the free lane's speed"
    assert out.result.states[-1, 1] > state[1]


def test_a_car_ahead_still_slows_the_ev() -> None:
    road = straight_road_with_acceleration_lane(lane_end=600.0)
    planner = MergePlanner()
    planner.reset(road, "entry-1")
    state = np.array([100.0, 20.0, 1.5 * LANE, 0.0, 0.0, 0.0])
    out = planner.plan(planner_input(state, [115.0], [1.5 * LANE], 14.0))
    assert out.result.solved
    assert out.result.control[0] < 0.0 and out.result.states[-1, 1] < state[1]


def test_calibrated_margins_replace_the_scaled_sigma_in_the_gap_acceptance() -> None:
    # a lane-1 car 25 m behind the EV at its speed: the gap is wide for an exact forecast, not for one
    # whose 8-m sigma is taken at face value; a calibrated margin of 0 accepts it
    road = straight_road_with_acceleration_lane()
    state = np.array([50.0, 25.0, -LANE / 2, 0.0, 0.0, 0.0])
    s_now, d_now, forecast, _ = vehicles([25.0], [LANE / 2], 25.0)
    sigma = np.full_like(forecast, 8.0)
    for margin, accepted in ((None, False), (np.zeros_like(forecast), True), (sigma, False)):
        planner = MergePlanner()
        planner.reset(road, "entry-1")
        given = PlannerInput(state, np.zeros(2), s_now, d_now, np.full(1, 4.5), np.full(1, 1.8), forecast, sigma,
                             margin)
        out = planner.plan(given)
        assert out.gap_checked and out.committed == accepted, margin
        assert out.result.solved


def test_the_paper_s_planner_heads_for_the_target_lane_without_a_gap_acceptance() -> None:
    from povl.plan.merge_planner import MergePlannerParams
    from povl.plan.mpc import MPCParams

    road = straight_road_with_acceleration_lane(lane_end=120.0)
    state = np.array([60.0, 20.0, -LANE / 2, 0.0, 0.0, 0.0])
    given = planner_input(state, [40.0, 55.0, 70.0, 85.0], [LANE / 2] * 4, 20.0)  # a platoon alongside
    safe, paper = MergePlanner(), MergePlanner(MergePlannerParams(mpc=MPCParams(mode="paper")))
    for planner in (safe, paper):
        planner.reset(road, "entry-1")
    kept, merging = safe.plan(given), paper.plan(given)
    assert kept.gap_checked and not kept.committed
    assert not merging.gap_checked and merging.committed and merging.target_slot == MERGE_SLOT + 1
