"""The lag vehicle's side of the merge, on real closed-loop runs of the short test recording."""

from __future__ import annotations

import numpy as np

from povl.closed_loop.forecasters import GroundTruthForecaster
from povl.closed_loop.merge_interaction import PET_CAP_S, _pet, merge_interaction
from povl.closed_loop.scenario_runner import ClosedLoop
from povl.closed_loop.scenarios import RecordingScene, find_scenarios
from povl.road import MERGE_SLOT


def test_the_post_encroachment_time_is_when_the_lag_front_reaches_the_ev_s_rear() -> None:
    s_lag = np.array([0.0, 10.0, 20.0, 30.0])  # its front at 2.25 m further
    assert _pet(s_lag, 17.25, 4.5, 0.2) == np.float64(0.2 * 1.5)
    assert _pet(s_lag, 100.0, 4.5, 0.2) == PET_CAP_S, "not reached in the run: the cap"
    assert _pet(s_lag, 1.0, 4.5, 0.2) == 0.0


def test_a_merge_in_front_of_a_lag_vehicle_is_measured_and_no_merge_is_not(test_scene: RecordingScene) -> None:
    loop = ClosedLoop()
    length, dt = loop.params.mpc.vehicle.length, loop.params.mpc.dt
    measured = 0
    for scenario in find_scenarios(test_scene, (0, 10))[:8]:
        log = loop.run_log(test_scene, scenario, GroundTruthForecaster(25))
        got = merge_interaction(log, test_scene.road, length, dt)
        states = np.asarray(log.states)[1:]
        if not (test_scene.road.slot_of(states[:, 0], states[:, 2]) > MERGE_SLOT).any():
            assert np.isnan(got.pet_s) and np.isnan(got.lag_drac_max)
        elif np.isfinite(got.pet_s):
            assert 0.0 <= got.pet_s <= PET_CAP_S
            assert got.lag_drac_max >= 0.0 and got.lag_decel_max >= 0.0
            measured += 1
    assert measured >= 1, "some EV merges in front of a lag vehicle"


def test_an_ev_that_never_merges_costs_more_than_one_that_does(test_scene: RecordingScene) -> None:
    from povl.closed_loop.executed_cost import executed_cost
    from tests.test_gap_decisions import DoubtfulGroundTruth

    loop = ClosedLoop()
    params = loop.params
    for scenario in find_scenarios(test_scene, (0,))[:6]:
        merged = loop.run_log(test_scene, scenario, GroundTruthForecaster(25))
        states = np.asarray(merged.states)[1:]
        if not (test_scene.road.slot_of(states[:, 0], states[:, 2]) > MERGE_SLOT).any():
            continue
        stayed = loop.run_log(test_scene, scenario, DoubtfulGroundTruth(25))
        costs = [executed_cost(log, test_scene, params.mpc, params.obstacle_range, params.gap.free_speed)
                 for log in (merged, stayed)]
        assert np.isfinite(costs).all() and costs[0] >= 0.0
        assert costs[1] > costs[0], "keeping off main lane 1 costs its tracking term"
        return
    raise AssertionError("no scenario in which GT merges")
