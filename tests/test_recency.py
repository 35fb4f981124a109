"""The recently-observed stratum, from perception alone, on a real simulated recording."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from povl.closed_loop.params import ClosedLoopParams
from povl.closed_loop.recency import decision_window, recently_observed, relevant_rows
from povl.closed_loop.scenario_runner import ClosedLoop
from povl.closed_loop.scenarios import find_merge_scenarios
from povl.road import MERGE_SLOT


def test_the_relevant_vehicles_are_the_own_leader_and_lane_1s_leader_and_lag() -> None:
    lane1 = MERGE_SLOT + 1
    slots = np.array([MERGE_SLOT, MERGE_SLOT, lane1, lane1, lane1, lane1 + 1])
    s = np.array([130.0, 160.0, 90.0, 115.0, 140.0, 101.0])
    # the EV at 100 m on the acceleration lane: own leader 130 m, lane 1's leader 115 m and lag 90 m
    assert relevant_rows(slots, s, 100.0, MERGE_SLOT).tolist() == [0, 2, 3]
    assert relevant_rows(slots[:2], s[:2], 200.0, MERGE_SLOT).tolist() == []


def test_a_shorter_perception_range_makes_more_scenarios_recently_observed(test_scene) -> None:
    scenarios = find_merge_scenarios(test_scene)
    assert scenarios
    far, near = ClosedLoop(ClosedLoopParams()), ClosedLoop(ClosedLoopParams(perception_range=20.0))
    late_far = [recently_observed(far, test_scene, s) for s in scenarios]
    late_near = [recently_observed(near, test_scene, s) for s in scenarios]
    # a shorter range starts every vehicle's observation later (or again after a gap): it keeps every
    # scenario the 150-m range had and adds those whose relevant vehicles come within 20 m late
    # (in this dense 60-s recording they stay near for long: only a 20-m range finds some)
    assert all(n for f, n in zip(late_far, late_near, strict=True) if f)
    assert sum(late_near) > sum(late_far)
    # the decision window ends at the recorded merge
    for s in scenarios:
        window = decision_window(test_scene, s)
        assert 0 <= window <= s.recorded_merge_step - s.start_step
    # nothing is recent when no relevant vehicle can be near enough to count
    none_near = ClosedLoop(replace(near.params, recent_within_m=0.0))
    assert not any(recently_observed(none_near, test_scene, s) for s in scenarios[:5])
