"""The safe planner's rules on hand-made scenes: leader and lag limits, gap acceptance, target speed,
oriented-box collisions and whose fault they are."""

from __future__ import annotations

import numpy as np
import pytest

from povl.closed_loop.collisions import FaultRule, at_fault, box_corners, boxes_overlap
from povl.plan.mpc import FAR, SafetyParams
from povl.plan.safety import (
    GapRule,
    Others,
    gap_accepted,
    lag_limit,
    leader_limit,
    merge_profile,
    predicted_speed,
    target_speed,
)

DT, H = 0.2, 25
T = DT * np.arange(1, H + 1)
CAR = (4.7, 1.85)


def others_at(s0: list[float], d: list[float], speed: list[float], slot: list[int]) -> Others:
    """Vehicles driving at constant speed and lateral position."""
    s_now, d_now, v = np.array(s0), np.array(d), np.array(speed)
    positions = np.stack([s_now[:, None] + v[:, None] * T[None, :], np.repeat(d_now[:, None], H, axis=1)], axis=2)
    return Others(s_now, d_now, positions, np.zeros_like(positions), predicted_speed(s_now, positions, DT),
                  np.full(len(s0), CAR[0]), np.full(len(s0), CAR[1]), np.repeat(np.array(slot)[:, None], H, axis=1))


def test_leader_limit_is_the_nearest_vehicle_ahead_in_the_corridor() -> None:
    safety = SafetyParams()
    scene = others_at([40.0, 25.0, 60.0, -10.0], [1.75, 5.25, 1.9, 1.75], [10.0, 10.0, 10.0, 30.0], [1, 2, 1, 1])
    limit = leader_limit(scene, 0.0, CAR[0], (0.5, 3.0), safety, 1.0)
    # vehicle 0 (40 m ahead, same lane) binds; 1 is in the next lane, 3 is behind
    np.testing.assert_allclose(limit, 40.0 + 10.0 * T - CAR[0] - safety.standstill_gap)
    assert (leader_limit(scene, 0.0, CAR[0], (-3.0, -1.0), safety, 1.0) == FAR).all()
    spread = others_at([40.0], [1.75], [10.0], [1])
    spread.sigma[..., 0] = 2.0
    assert leader_limit(spread, 0.0, CAR[0], (0.5, 3.0), safety, 1.5)[0] == pytest.approx(limit[0] - 3.0)


def test_lag_limit_keeps_the_ev_ahead_of_the_target_lanes_follower() -> None:
    safety = SafetyParams()
    scene = others_at([-20.0, 30.0], [5.25, 5.25], [20.0, 20.0], [2, 2])
    limit = lag_limit(scene, 0.0, CAR[0], 2, safety, 0.0)
    np.testing.assert_allclose(limit, -20.0 + 20.0 * T + CAR[0] + safety.standstill_gap + safety.lag_time_gap * 20.0)
    assert (lag_limit(scene, 0.0, CAR[0], 1, safety, 0.0) == -FAR).all()


def test_gap_acceptance_over_the_whole_manoeuvre() -> None:
    rule, safety = GapRule(), SafetyParams()
    ev = merge_profile(0.0, 20.0, 20.0, rule.merge_accel, DT, H)
    np.testing.assert_allclose(ev, 20.0 * T)
    wide = others_at([40.0, -40.0], [5.25, 5.25], [20.0, 20.0], [1, 1])
    assert gap_accepted(wide, 0.0, ev, CAR[0], 1, rule, safety, 0.0, DT)
    # a follower 30 m behind closing at 10 m/s reaches the EV within the 5 s: rejected
    closing = others_at([40.0, -30.0], [5.25, 5.25], [20.0, 30.0], [1, 1])
    assert not gap_accepted(closing, 0.0, ev, CAR[0], 1, rule, safety, 0.0, DT)
    # a leader 14 m ahead at the EV's speed: 9.3 m of bumper gap, less than d_0 + h u = 11 m
    assert not gap_accepted(others_at([14.0], [5.25], [20.0], [1]), 0.0, ev, CAR[0], 1, rule, safety, 0.0, DT)
    assert gap_accepted(others_at([17.0], [5.25], [20.0], [1]), 0.0, ev, CAR[0], 1, rule, safety, 0.0, DT)
    # the same follower in another lane does not matter
    assert gap_accepted(others_at([-30.0], [8.75], [30.0], [2]), 0.0, ev, CAR[0], 1, rule, safety, 0.0, DT)


def test_target_speed_from_the_lane_the_leader_and_the_lane_end() -> None:
    rule = GapRule()
    lane = others_at([-30.0, 30.0], [5.25, 5.25], [22.0, 24.0], [1, 1])
    assert target_speed(lane, 0.0, 20.0, CAR[0], (0.5, 3.0), 1, None, rule) == pytest.approx(23.0)
    queued = others_at([-30.0, 30.0, 20.0], [5.25, 5.25, 1.75], [22.0, 24.0, 3.0], [1, 1, 0])
    assert target_speed(queued, 0.0, 20.0, CAR[0], (0.5, 3.0), 1, None, rule) == pytest.approx(3.0)
    end = target_speed(lane, 0.0, 20.0, CAR[0], (0.5, 3.0), 1, 50.0, rule)
    assert end == pytest.approx(np.sqrt(2 * rule.end_decel * (50.0 - rule.end_margin - CAR[0] / 2)))
    assert target_speed(lane, 0.0, 20.0, CAR[0], (0.5, 3.0), 1, 1.0, rule) == 0.0, "no floor"


def test_oriented_boxes_overlap_only_when_they_touch() -> None:
    ego = box_corners(np.array([0.0]), np.array([0.0]), np.array([0.0]), np.array([4.7]), np.array([1.85]))[0]
    s = np.array([4.6, 4.8, 0.0, 0.0, 3.6])
    d = np.array([0.0, 0.0, 1.8, 1.9, 1.6])
    heading = np.array([0.0, 0.0, 0.0, 0.0, 0.6])
    hit = boxes_overlap(ego, box_corners(s, d, heading, np.full(5, 4.7), np.full(5, 1.85)))
    # bumper to bumper 10 cm overlap / 10 cm apart; side by side 5 cm overlap / 5 cm apart; a rotated car's
    # corner reaching into the ego box although its axis-aligned footprint would not
    assert hit.tolist() == [True, False, True, False, True]


def test_fault_rule() -> None:
    rule = FaultRule()
    same, other = np.array([True]), np.array([False])
    # hitting what is ahead is always the EV's fault
    car = CAR[0]
    assert at_fault(rule, 0.0, 0.0, car, 10.0, 0.0, 100.0, np.array([4.0]), np.array([0.0]), same)
    # struck from behind while keeping the lane, or standing: not the EV's fault
    assert not at_fault(rule, 0.0, 0.0, car, 10.0, 0.0, 100.0, np.array([-4.0]), np.array([0.0]), same)
    assert not at_fault(rule, 0.0, 0.0, car, 0.0, 0.0, 0.2, np.array([-4.0]), np.array([0.0]), same)
    # struck from behind within 2 s of entering the lane (a cut-in)
    assert at_fault(rule, 0.0, 0.0, car, 10.0, 0.0, 1.0, np.array([-4.0]), np.array([0.0]), same)
    # moving sideways into a vehicle beside it is a side swipe; settling in its lane in front of a
    # truck that runs into its rear is not
    assert at_fault(rule, 0.0, 0.0, car, 10.0, 0.5, 100.0, np.array([-2.0]), np.array([1.5]), other)
    assert not at_fault(rule, 0.0, 0.0, car, 10.0, -0.5, 100.0, np.array([-10.0]), np.array([-0.2]), same)


def test_a_follower_in_the_lane_the_ev_left_is_not_cut_in_on() -> None:
    """Recording 17, track 381 of the weaving interchange: 0.2 s after the EV's centre crossed into
    lane 1 (heading 0.18 rad, moving left), the car that followed it 0.3 m behind on the lane it left
    (centre 4.2 m behind and 2.1 m to its right) grazed its rear corner. The EV entered lane 1, not
    that car's lane: no cut-in, and it is behind the EV's rear bumper, so no side swipe either. The
    same strike by a car of lane 1 is a cut-in."""
    rule = FaultRule()
    car = CAR[0]
    behind_s, behind_d = np.array([-4.2]), np.array([-2.07])
    assert not at_fault(rule, 0.0, 0.0, car, 18.4, 3.3, 0.2, behind_s, behind_d, np.array([False]))
    assert at_fault(rule, 0.0, 0.0, car, 18.4, 3.3, 0.2, behind_s, behind_d, np.array([True]))
    # beside it, moving towards it, the EV's side swipe whatever lane the other is in
    assert at_fault(rule, 0.0, 0.0, car, 18.4, -0.5, 0.2, np.array([-1.0]), np.array([-1.9]), np.array([False]))


def test_a_standing_ev_is_not_at_fault_when_a_replayed_car_drives_through_it() -> None:
    """A replayed car that drives into a standing EV ends with its centre ahead of the EV's: still not
    the EV's fault (the step-level rule would otherwise read it as the EV hitting what is ahead)."""
    rule = FaultRule()
    car = CAR[0]
    same = np.array([True])
    assert not at_fault(rule, 0.0, 0.0, car, 0.0, 0.0, 100.0, np.array([1.0]), np.array([0.0]), same)
    assert not at_fault(rule, 0.0, 0.0, car, 0.3, 0.0, 0.5, np.array([2.0]), np.array([0.3]), same)
    assert at_fault(rule, 0.0, 0.0, car, 1.0, 0.0, 100.0, np.array([2.0]), np.array([0.0]), same), "moving into it is"


def test_a_vehicle_straddling_into_the_target_lane_is_one_of_its_vehicles() -> None:
    """A car 8 m behind with its centre at d = 3.76 m (lane 2's side of the marking at 3.5 m) reaches
    0.66 m into lane 1: it is a lag vehicle and the gap in front of it is refused (recording 5, track
    87 of the default benchmark: the EV cut in ahead of such a car and was struck)."""
    rule, safety = GapRule(), SafetyParams()
    straddling = others_at([-8.0], [3.76], [26.0], [2])
    ev = merge_profile(0.0, 20.0, 26.0, rule.merge_accel, DT, H)
    assert gap_accepted(straddling, 0.0, ev, CAR[0], 1, rule, safety, 0.0, DT), "by its centre alone, not in lane 1"
    assert not gap_accepted(straddling, 0.0, ev, CAR[0], 1, rule, safety, 0.0, DT, band=(0.0, 3.5))
    assert (lag_limit(straddling, 0.0, CAR[0], 1, safety, 0.0) == -FAR).all()
    assert (lag_limit(straddling, 0.0, CAR[0], 1, safety, 0.0, band=(0.0, 3.5)) > -FAR).all()
    in_lane_2 = others_at([-8.0], [5.25], [26.0], [2])  # its right edge 0.9 m beyond the marking
    assert gap_accepted(in_lane_2, 0.0, ev, CAR[0], 1, rule, safety, 0.0, DT, band=(0.0, 3.5))
