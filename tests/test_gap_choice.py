"""The gap choice: which gap of the target lane the EV approaches, and when it commits."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from povl.plan import MergePlanner, MergePlannerParams
from povl.plan.gap_choice import approach_profiles, continued, later_commits
from povl.plan.merge_planner import accepts_gap, others_of, target_band
from povl.plan.mpc import FAR
from povl.plan.safety import merge_profile
from povl.road import MERGE_SLOT
from tests.test_merge_planner import LANE, planner_input, straight_road_with_acceleration_lane

PARAMS = MergePlannerParams()
ROAD = straight_road_with_acceleration_lane()
NO_LEADER = np.full(PARAMS.mpc.horizon, FAR)


def choose(state: np.ndarray, s: list[float], speed: float, lead: np.ndarray = NO_LEADER):
    others = others_of(ROAD, planner_input(state, s, [LANE / 2] * len(s), speed), PARAMS.mpc.dt)
    return later_commits(others, state, speed, lead, PARAMS.gap, PARAMS.mpc, 1.0, MERGE_SLOT + 1,
                         target_band(ROAD, float(state[0])))


def test_committing_at_once_is_the_gap_acceptance_s_merge_profile() -> None:
    s, v = approach_profiles(10.0, 18.0, 25.0, np.array([-2.0, 2.0]), np.array([0, 0]), 1.5, 36.0, 0.2, 25)
    expected = merge_profile(10.0, 18.0, 25.0, 1.5, 0.2, 25)
    np.testing.assert_allclose(s, np.stack([expected, expected]))
    s, v = approach_profiles(0.0, 20.0, 20.0, np.array([-2.0]), np.array([5]), 1.5, 36.0, 0.2, 25)
    assert v[0, 4] == 18.0, "-2 m/s^2 for 1 s"
    assert v[0, 5] > v[0, 4] and v[0, -1] == 20.0, "then back to the lane's speed at 1.5 m/s^2"


def test_a_car_beside_the_ev_with_room_behind_it_makes_the_ev_drop_back() -> None:
    state = np.array([60.0, 22.0, -LANE / 2, 0.0, 0.0, 0.0])
    plan = choose(state, [62.0, -20.0], 22.0)
    assert plan.feasible and plan.commit_step > 0
    assert plan.accel < 0.0 and plan.speed < 22.0


def test_a_slower_car_beside_the_ev_with_room_ahead_makes_it_move_ahead() -> None:
    state = np.array([60.0, 22.0, -LANE / 2, 0.0, 0.0, 0.0])
    plan = choose(state, [58.0, 0.0], 18.0)  # lane 1 at 18 m/s; nothing ahead
    assert plan.feasible and plan.accel > 0.0 and plan.speed > 22.0


def test_a_slow_leader_on_the_ev_s_own_lane_rules_out_moving_ahead() -> None:
    state = np.array([60.0, 22.0, -LANE / 2, 0.0, 0.0, 0.0])
    dt, horizon = PARAMS.mpc.dt, PARAMS.mpc.horizon
    lead = 80.0 + 15.0 * dt * np.arange(1, horizon + 1)  # its rear 20 m ahead, at 15 m/s
    plan = choose(state, [58.0, 0.0], 18.0, lead=lead)
    assert not plan.feasible or plan.accel <= 0.0


def test_a_car_close_behind_on_the_ev_s_own_lane_rules_out_dropping_back() -> None:
    state = np.array([60.0, 22.0, -LANE / 2, 0.0, 0.0, 0.0])
    assert choose(state, [62.0, -20.0], 22.0).accel < 0.0, "alone on its lane it drops back"
    dt = PARAMS.mpc.dt
    others = others_of(ROAD, planner_input(state, [62.0, -20.0, 45.0], [LANE / 2, LANE / 2, -LANE / 2], 22.0), dt)
    plan = later_commits(others, state, 22.0, NO_LEADER, PARAMS.gap, PARAMS.mpc, 1.0, MERGE_SLOT + 1,
                         target_band(ROAD, float(state[0])))
    assert not plan.feasible or plan.accel >= 0.0, "a car 15 m behind it on the acceleration lane"


def test_a_platoon_with_no_gap_leaves_no_manoeuvre() -> None:
    state = np.array([60.0, 22.0, -LANE / 2, 0.0, 0.0, 0.0])
    plan = choose(state, [float(s) for s in np.arange(-140.0, 260.0, 14.0)], 22.0)
    assert not plan.feasible and plan.commit_step == -1


def test_the_planner_reports_when_it_plans_to_commit() -> None:
    planner = MergePlanner(PARAMS)
    planner.reset(ROAD, "entry-1")
    state = np.array([60.0, 22.0, -LANE / 2, 0.0, 0.0, 0.0])
    waiting = planner.plan(planner_input(state, [62.0, -20.0], [LANE / 2] * 2, 22.0))
    assert waiting.gap_checked and not waiting.committed and waiting.commit_in_s > 0.0
    assert waiting.result.control[0] < 0.0, "it brakes towards the gap behind"
    planner.reset(ROAD, "entry-1")
    now = planner.plan(planner_input(state, [], [], 22.0))
    assert now.committed and now.commit_in_s == 0.0


def test_forecasts_are_continued_on_their_last_velocity_with_a_growing_sigma() -> None:
    state = np.array([60.0, 22.0, -LANE / 2, 0.0, 0.0, 0.0])
    others = others_of(ROAD, planner_input(state, [30.0, 90.0], [LANE / 2] * 2, 15.0), PARAMS.mpc.dt)
    others.sigma[:] = 0.1 * np.arange(1, PARAMS.mpc.horizon + 1)[None, :, None]
    longer = continued(others, 10)
    assert longer.positions.shape[1] == PARAMS.mpc.horizon + 10
    steps = np.arange(1, PARAMS.mpc.horizon + 11) * PARAMS.mpc.dt
    np.testing.assert_allclose(longer.positions[..., 0], np.array([[30.0], [90.0]]) + 15.0 * steps[None, :])
    np.testing.assert_allclose(longer.sigma[0, :, 0], 0.1 * np.arange(1, PARAMS.mpc.horizon + 11))
    assert (longer.slot[:, -1] == others.slot[:, -1]).all() and (longer.speed[:, -1] == others.speed[:, -1]).all()


def test_a_later_commit_is_accepted_when_it_comes_if_the_forecasts_were_right() -> None:
    """A slow EV beside a faster platoon: a commit planned for later must pass the gap acceptance when
    the EV and the platoon have driven to it as forecast (the lag vehicle's closing in after the
    horizon's end included), or the EV brakes for a commit that recedes as the horizon moves on (on
    this grid planner version 12 planned 71 later commits and 41 were refused on arrival). Values off
    round numbers: no exact ties."""
    dt, gap = PARAMS.mpc.dt, PARAMS.gap
    later = 0
    for ev_speed, lane_speed in ((4.113, 13.427), (6.313, 15.219), (9.137, 17.843)):
        for spacing in (33.149, 38.971, 45.29):
            for offset in np.arange(0.123, spacing, 2.937):
                state = np.array([60.0, ev_speed, -LANE / 2, 0.0, 0.0, 0.0])
                cars = [60.0 + offset + spacing * i for i in range(-10, 10)]
                plan = choose(state, cars, lane_speed)
                if not plan.feasible:
                    continue
                later += 1
                c = plan.commit_step
                s, v = approach_profiles(60.0, ev_speed, lane_speed, np.array([plan.accel]), np.array([c]),
                                         gap.merge_accel, gap.max_approach_speed, dt, c,
                                         np.array([plan.holds_speed]))
                at_commit = np.array([s[0, -1], v[0, -1], -LANE / 2, 0.0, 0.0, 0.0])
                moved = [x + lane_speed * c * dt for x in cars]
                others = others_of(ROAD, planner_input(at_commit, moved, [LANE / 2] * len(moved), lane_speed), dt)
                assert accepts_gap(others, at_commit, PARAMS, 1.0, ROAD), (ev_speed, spacing, offset, plan)
    assert later >= 20, "most platoons leave a gap for a later commit"


def test_where_keeping_its_speed_reaches_a_gap_first_the_ev_plans_as_without_the_gap_choice() -> None:
    """A slow EV beside a faster platoon whose gap it reaches soonest at the speed it keeps without the
    gap choice: the gap choice keeps that speed (the fixed rule's plan, control for control) instead of
    an approach that the MPC follows only loosely (planner version 13 had no such candidate)."""
    state = np.array([60.0, 4.113, -LANE / 2, 0.0, 0.0, 0.0])
    cars = [60.0 + 32.43 + 38.971 * i for i in range(-10, 10)]
    plan = choose(state, cars, 13.427)
    assert plan.feasible and plan.holds_speed and plan.commit_step > 0
    controls = []
    for choose_gap in (True, False):
        params = replace(PARAMS, gap=replace(PARAMS.gap, choose_gap=choose_gap))
        planner = MergePlanner(params)
        planner.reset(ROAD, "entry-1")
        out = planner.plan(planner_input(state, cars, [LANE / 2] * len(cars), 13.427))
        assert out.gap_checked and not out.committed
        controls.append(out.result.control)
    np.testing.assert_allclose(controls[0], controls[1])
