"""Stress scenarios as regression tests: the merge planner closed over a scripted world.

The other vehicles follow scripts (their futures known exactly, so the EV plans with GT forecasts),
the EV moves on the bicycle model, and every step is checked for contact (oriented boxes). Each
scenario asserts no contact at the EV's fault and a sane decision.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from povl.closed_loop.collisions import FaultRule, at_fault, box_corners, boxes_overlap
from povl.closed_loop.ego_motion import EgoMotion
from povl.plan import MergePlanner, MergePlannerParams, PlannerInput
from povl.road import MERGE_SLOT
from tests.test_merge_planner import LANE, straight_road_with_acceleration_lane

DT, HORIZON = 0.2, 25
CAR = (4.5, 1.8)


@dataclass
class Script:
    """One scripted vehicle: ``motion(t) -> (s, d)`` [m] at time ``t`` [s] (any shape), perceived from
    ``seen_from`` [s] on."""

    motion: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
    seen_from: float = 0.0


def constant(s0: float, d: float, speed: float) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    return lambda t: (s0 + speed * t, np.full_like(t, d))


def braking(s0: float, d: float, speed: float, decel: float, from_s: float) -> Callable[
        [np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """At ``speed`` until ``from_s`` [s], then braking at ``decel`` [m/s^2] to a stop."""
    def motion(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t, np.float64)
        braking_t = np.clip(t - from_s, 0.0, speed / decel)
        s = s0 + speed * np.minimum(t, from_s) + speed * braking_t - 0.5 * decel * braking_t**2
        return s, np.full_like(t, d)
    return motion


@dataclass
class Outcome:
    states: np.ndarray
    committed: list[bool]
    contact: bool
    ev_fault: bool


def close_the_loop(state: np.ndarray, scripts: list[Script], steps: int, lane_end: float = 400.0,
                   params: MergePlannerParams | None = None) -> Outcome:
    """The EV from ``state`` among ``scripts`` for ``steps`` steps of 0.2 s, planning with their exact futures."""
    road = straight_road_with_acceleration_lane(lane_end=lane_end)
    planner = MergePlanner(params)
    planner.reset(road, "entry-1")
    motion, vehicle, rule = EgoMotion(planner.params.mpc), planner.params.mpc.vehicle, FaultRule()
    x, u = state.astype(np.float64), np.zeros(2)
    states, committed, contact, fault = [x], [], False, False
    ahead = DT * np.arange(1, HORIZON + 1)
    slots = [int(road.slot_of(x[:1], x[2:3])[0])]
    for k in range(steps):
        t = k * DT
        seen = [sc for sc in scripts if t >= sc.seen_from]
        now = np.array([sc.motion(np.array([t])) for sc in seen]).reshape(-1, 2)
        future = np.array([np.stack(sc.motion(t + ahead), axis=1) for sc in seen]).reshape(-1, HORIZON, 2)
        m = len(seen)
        out = planner.plan(PlannerInput(x, u, now[:, 0], now[:, 1], np.full(m, CAR[0]), np.full(m, CAR[1]), future,
                                        np.zeros_like(future)))
        committed.append(out.committed)
        u = out.result.control
        x = motion.advance(x, u, 0.0)
        states.append(x)
        slots.append(int(road.slot_of(x[:1], x[2:3])[0]))
        others = np.array([sc.motion(np.array([t + DT])) for sc in scripts]).reshape(-1, 2)
        ego = box_corners(x[:1], x[2:3], x[4:5], np.array([vehicle.length]), np.array([vehicle.width]))[0]
        boxes = box_corners(others[:, 0], others[:, 1], np.zeros(len(others)), np.full(len(others), CAR[0]),
                            np.full(len(others), CAR[1]))
        hit = boxes_overlap(ego, boxes)
        if hit.any():
            changes = np.flatnonzero(np.diff(slots) != 0)
            in_lane = (len(slots) - 2 - int(changes[-1])) * DT if len(changes) else np.inf
            lateral = float(x[1] * np.sin(x[4]) + x[3] * np.cos(x[4]))
            contact = True
            same_lane = road.slot_of(others[hit, 0], others[hit, 1]) == slots[-1]
            fault |= at_fault(rule, float(x[0]), float(x[2]), vehicle.length, float(x[1]), lateral, in_lane,
                              others[hit, 0], others[hit, 1], same_lane)
    return Outcome(np.array(states), committed, contact, fault)


def test_a_lag_vehicle_closing_the_gap_is_let_past_before_the_ev_merges_behind_it() -> None:
    # EV at 20 m/s on the acceleration lane; a lane-1 car 25 m behind it at 30 m/s closes the gap
    lag = Script(constant(25.0, LANE / 2, 30.0))
    out = close_the_loop(np.array([50.0, 20.0, -LANE / 2, 0.0, 0.0, 0.0]), [lag], 60)
    assert not out.ev_fault and not out.contact
    assert not out.committed[0], "the closing gap is refused"
    assert any(out.committed), "and the EV merges once it has passed"
    first = out.committed.index(True)
    lag_s = lag.motion(np.array([first * DT]))[0][0]
    assert out.states[first, 0] < lag_s, "behind the lag vehicle, not in front of it"
    assert out.states[-1, 2] > 0.5, "in main lane 1 at the end"


def test_a_leader_braking_hard_is_not_run_into() -> None:
    # EV in main lane 1 at 25 m/s, a leader 35 m ahead at 25 m/s brakes at 7 m/s^2 to a stop after 1 s
    leader = Script(braking(85.0, LANE / 2, 25.0, 7.0, 1.0))
    out = close_the_loop(np.array([50.0, 25.0, LANE / 2, 0.0, 0.0, 0.0]), [leader], 40)
    assert not out.contact
    stop_s = leader.motion(np.array([10.0]))[0][0]
    assert out.states[-1, 1] < 0.5 and out.states[-1, 0] < stop_s - 0.5 * (CAR[0] + 4.7), "stopped behind it"


def test_a_vehicle_detected_late_in_the_target_lane_is_not_merged_into() -> None:
    # the EV runs beside an empty-looking lane 1; a car there, 12 m behind the EV and 4 m/s faster, is
    # perceived only after 1 s (occluded until then)
    late = Script(constant(38.0, LANE / 2, 26.0), seen_from=1.0)
    out = close_the_loop(np.array([50.0, 22.0, -LANE / 2, 0.0, 0.0, 0.0]), [late], 50)
    assert not out.ev_fault
    assert out.committed[0], "with an empty-looking lane the EV commits at once"
    assert out.states[-1, 2] > 0.5, "and ends in main lane 1"
    slot = np.array([1 if d > 0.0 else MERGE_SLOT for d in out.states[:, 2]])
    t_in = np.flatnonzero(slot == 1)
    car_s = late.motion(t_in * DT)[0]
    overlap = np.abs(out.states[t_in, 0] - car_s) < 0.5 * (CAR[0] + 4.7)
    assert not overlap.any(), "never level with the late car once in its lane"


def test_the_ev_drops_back_into_the_gap_behind_a_car_beside_it() -> None:
    # lane 1 at 22 m/s: a car level with the EV, the next one 80 m behind it, a third 48 m ahead; the
    # gap behind the car beside is the one the forecasts open, and the EV slows down into it
    cars = [Script(constant(s, LANE / 2, 22.0)) for s in (-20.0, 62.0, 110.0)]
    start = np.array([60.0, 22.0, -LANE / 2, 0.0, 0.0, 0.0])
    chosen = close_the_loop(start, cars, 60, lane_end=250.0)
    params = MergePlannerParams()
    held = close_the_loop(start, cars, 60, lane_end=250.0,
                          params=replace(params, gap=replace(params.gap, choose_gap=False)))
    assert not chosen.contact and not held.contact
    assert not chosen.committed[0], "the gap beside the EV is closed"
    assert chosen.states[5, 1] < start[1] - 1.0, "the EV slows down towards the gap behind"
    first = chosen.committed.index(True)
    beside, behind = (cars[i].motion(np.array([first * DT]))[0][0] for i in (1, 0))
    assert behind < chosen.states[first, 0] < beside, "it commits into that gap"
    assert chosen.states[-1, 2] > 0.5, "and ends in main lane 1"
    assert first < (held.committed.index(True) if any(held.committed) else len(held.committed)), \
        "earlier than holding the lane's speed beside the car"
