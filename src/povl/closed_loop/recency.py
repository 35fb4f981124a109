"""The "recently observed" stratum, from perception alone: the same for every forecaster and world.

A scenario is *recently observed* when, during the replaced vehicle's own decision window — its
recorded drive from the scenario's start to its recorded merge (without one: the scenario's steps) —
the study's perception (range, occlusion; :mod:`povl.closed_loop.perception`) seen from its recorded
position had a relevant vehicle within ``recent_within_m`` observed for less than ``recent_s``:
the own lane's leader, or main lane 1's leader or lag vehicle (the nearest ahead and behind along
the road). Only the recording and the perception model decide it, never a forecaster's run, so the
stratum holds the same scenarios for every forecaster and every world.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from povl.closed_loop.perception import kinematics_of
from povl.closed_loop.scenario_runner import ClosedLoop
from povl.closed_loop.scenarios import RecordingScene, Scenario
from povl.closed_loop.world import ReplayWorld, Snapshot
from povl.road import MERGE_SLOT


def relevant_rows(road_slot: NDArray[np.int64], s: NDArray[np.float64], s_ev: float, ev_slot: int
                  ) -> NDArray[np.int64]:
    """Indices of the relevant vehicles among ``M`` perceived ones (lane slots ``road_slot`` and road
    positions ``s`` [m], both ``(M,)``) for an EV at ``s_ev`` in ``ev_slot``: its own lane's leader and
    main lane 1's leader and lag vehicle, each the nearest along the road (absent ones left out)."""
    picks = []
    ahead, behind = s > s_ev, s <= s_ev
    for lane, side in ((ev_slot, ahead), (MERGE_SLOT + 1, ahead), (MERGE_SLOT + 1, behind)):
        rows = np.flatnonzero((road_slot == lane) & side)
        if len(rows):
            picks.append(int(rows[np.argmin(np.abs(s[rows] - s_ev))]))
    return np.array(sorted(set(picks)), np.int64)


def decision_window(scene: RecordingScene, scenario: Scenario) -> int:
    """Steps from the scenario's start to the replaced vehicle's recorded merge (its ``steps`` without
    one), within its recorded track."""
    wanted = scenario.steps
    if scenario.recorded_merge_step >= scenario.start_step:
        wanted = scenario.recorded_merge_step - scenario.start_step
    rows = np.arange(scenario.start_row, min(scenario.start_row + wanted + 1, len(scene.segment)))
    same = scene.segment[rows] == scene.segment[scenario.start_row]
    return (len(rows) if same.all() else int(np.argmin(same))) - 1


def recently_observed(loop: ClosedLoop, scene: RecordingScene, scenario: Scenario) -> bool:
    """Whether ``scenario`` is recently observed (module docstring) with ``loop``'s perception settings:
    its perception follows the replaced vehicle's recording through the closed loop's own warm-up
    (:meth:`~povl.closed_loop.scenario_runner.ClosedLoop.warm_perception`), then its decision window."""
    params = loop.params
    world = ReplayWorld(scene)
    perception = loop.warm_perception(scene, scenario, world)
    recent_steps = round(params.recent_s / params.mpc.dt)
    for k in range(decision_window(scene, scenario) + 1):
        ego = world.replaced()
        seen = perception.observe(scenario.start_step + k, world.others(), kinematics_of(ego))
        if _has_recent(scene, seen.vehicles, seen.lengths, scene.s[scenario.start_row + k],
                       scene.d[scenario.start_row + k], ego, recent_steps, params.recent_within_m):
            return True
        world.advance(None)
    return False


def _has_recent(scene: RecordingScene, seen: Snapshot, observed: NDArray[np.int64], s_ev: float, d_ev: float,
                ego: NDArray[np.float64], recent_steps: int, within_m: float) -> bool:
    road = scene.road
    ev_slot = int(road.slot_of(np.array([s_ev]), np.array([d_ev]))[0])
    picks = relevant_rows(road.slot_of(seen.s, seen.d), seen.s, s_ev, ev_slot)
    if not len(picks):
        return False
    k = seen.kinematics[picks]
    near = np.hypot(k[:, 0] - ego[0], k[:, 1] - ego[1]) <= within_m
    return bool((near & (observed[picks] < recent_steps)).any())
