"""The contingency merge: a lag vehicle that may or may not yield, on real IPOPT solves."""

from __future__ import annotations

import numpy as np

from povl.closed_loop.ego_motion import EgoMotion
from povl.plan import MergePlanner, PlannerInput
from povl.plan.contingency import SHARED_STEPS, ModeForecast, moment_matched, split_lag, yields_along
from povl.road import MERGE_SLOT
from tests.test_merge_planner import LANE, straight_road_with_acceleration_lane

DT, H = 0.2, 25
T = DT * np.arange(1, H + 1)


def _keeps(s0: float, d: float, speed: float, t0: float) -> np.ndarray:
    """``(H, 2)`` the future from ``t0`` [s] of a car at ``speed`` from ``s0``."""
    return np.stack([s0 + speed * (t0 + T), np.full(H, d)], axis=1)


def _brakes(s0: float, d: float, speed: float, decel: float, t0: float) -> np.ndarray:
    """``(H, 2)`` the future from ``t0`` [s] of a car at ``speed`` from ``s0`` that would brake at
    ``decel`` from then on."""
    t = np.minimum(T, speed / decel)
    return np.stack([s0 + speed * t0 + speed * t - 0.5 * decel * t**2, np.full(H, d)], axis=1)


def _input(state: np.ndarray, control: np.ndarray, t0: float, lag_yields: bool, with_modes: bool) -> PlannerInput:
    """The EV among a lane-1 leader (60 m ahead at the start, 23 m/s) and a lane-1 lag vehicle (20 m
    behind, 23 m/s) whose two modes are "brakes at 2 m/s^2" (60 %) and "keeps its speed" (40 %) — or,
    with ``lag_yields`` off, two modes that both keep it."""
    leader = _keeps(110.0, LANE / 2, 23.0, t0)
    keep = _keeps(30.0, LANE / 2, 23.0, t0)
    brake = _brakes(30.0, LANE / 2, 23.0, 2.0, t0) if lag_yields else keep
    now = np.array([[110.0 + 23.0 * t0, LANE / 2], [30.0 + 23.0 * t0, LANE / 2]])
    modes = np.stack([np.stack([leader, leader]), np.stack([brake, keep])])  # (M, K, H, 2)
    sigma = np.full_like(modes, 0.3)
    probability = np.array([[0.5, 0.5], [0.6, 0.4]])
    mean = np.stack([moment_matched(modes[i], sigma[i], probability[i])[0] for i in range(2)])
    std = np.stack([moment_matched(modes[i], sigma[i], probability[i])[1] for i in range(2)])
    return PlannerInput(state, control, now[:, 0], now[:, 1], np.full(2, 4.5), np.full(2, 1.8), mean, std,
                        modes=ModeForecast(modes, sigma, probability) if with_modes else None)


def _loop(with_modes: bool, lag_yields: bool, steps: int) -> tuple[list, np.ndarray]:
    road = straight_road_with_acceleration_lane(lane_end=400.0)
    planner = MergePlanner()
    planner.reset(road, "entry-1")
    motion = EgoMotion(planner.params.mpc)
    x, u = np.array([50.0, 22.0, -LANE / 2, 0.0, 0.0, 0.0]), np.zeros(2)
    outputs, states = [], [x]
    for k in range(steps):
        out = planner.plan(_input(x, u, k * DT, lag_yields, with_modes))
        outputs.append(out)
        u = out.result.control
        x = motion.advance(x, u, 0.0)
        states.append(x)
    return outputs, np.array(states)


def test_the_split_follows_each_modes_speed_drop() -> None:
    modes = ModeForecast(np.stack([np.stack([_brakes(0.0, 0.0, 20.0, 2.0, 0.0), _keeps(0.0, 0.0, 20.0, 0.0)])]),
                         np.full((1, 2, H, 2), 0.5), np.array([[0.3, 0.7]]))
    split = split_lag(modes, 0, 0.0, 20.0, DT)
    assert split is not None and split.yield_probability == 0.3 and split.other_probability == 0.7
    np.testing.assert_allclose(split.yield_positions, modes.positions[0, 0])
    assert yields_along(split.yield_positions[None, :, 0], np.array(20.0), DT).all()
    rare = ModeForecast(modes.positions, modes.sigma, np.array([[0.02, 0.98]]))
    assert split_lag(rare, 0, 0.0, 20.0, DT) is None, "an outcome under 5 % gets no branch"


def test_with_one_outcome_the_contingency_planner_is_the_single_planner() -> None:
    """Modes that all keep their speed: no branch, the same plans to the last digit as without modes."""
    with_modes, states_with = _loop(True, False, 12)
    without, states_without = _loop(False, False, 12)
    np.testing.assert_array_equal(states_with, states_without)
    assert all(out.way_out is None and out.branch_plan is None for out in with_modes)
    assert [o.committed for o in with_modes] == [o.committed for o in without]


def test_a_lane_change_keeps_a_way_out_while_the_lag_vehicle_may_not_yield() -> None:
    """While the EV's centre is still on the acceleration lane, each lane-change plan has two branches
    sharing their first inputs: the merge (into lane 1) and the way out (back to its lane's centre),
    and the way out holds; once the centre is in lane 1 there is one plan again."""
    outputs, states = _loop(True, True, 30)
    branched = [out for out in outputs if out.branch_plan is not None]
    assert branched, "the EV committed to the gap and planned contingencies"
    for out in branched:
        assert out.changing and out.ev_slot == MERGE_SLOT and out.way_out
        merge, escape = out.branch_plan.states
        inputs = out.branch_plan.inputs
        np.testing.assert_allclose(inputs[0][:SHARED_STEPS], inputs[1][:SHARED_STEPS], atol=1e-6)
        assert merge[-1, 2] > 0.0, "the merge branch ends in lane 1"
        assert escape[-1, 2] < 0.0, "the way out ends on the acceleration lane"
    assert states[-1, 2] > 0.0, "the EV merged"
    assert outputs[-1].branch_plan is None, "in lane 1 there is no way out to keep"
    assert not any(out.result.failsafe for out in outputs)
