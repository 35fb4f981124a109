"""What the EV's run cost under what really happened: the paper's objective of the executed trajectory.

The MPC judges each plan against forecasts; this judges the trajectory the EV drove (its states and
applied inputs over the run) against the vehicles where they really were after each step (in the
replay their recorded positions: the true futures), with the paper's objective
(:func:`~povl.plan.mpc.paper_objective`: inputs, input rates, the field of the road, the markings and
every vehicle within ``obstacle_range`` [m] of the EV, and the tracking of main lane 1's centre and
a target speed). The target speed is the same for every forecaster of a scenario: main lane 1's
mean recorded speed within ``LANE_SPEED_WINDOW_M`` of the EV's start (``free_speed`` if empty).
Reported per step, since runs end at different steps (5 s after the EV's merge).

The **regret** of a forecaster is its executed cost minus GT's in the same scenario (replay); the
paired difference of two forecasters' executed costs is the difference of their regrets.
"""

from __future__ import annotations

import numpy as np

from povl.closed_loop.scenario_log import ScenarioLog
from povl.closed_loop.scenarios import RecordingScene
from povl.plan.mpc import MPCParams, paper_objective
from povl.road import MERGE_SLOT

LANE_SPEED_WINDOW_M = 60.0  # [m] |s| window of main lane 1's vehicles whose mean speed is the target
FAR_M = 1e4  # [m] where a vehicle absent at a step is put (its field is then nil)


def executed_cost(log: ScenarioLog, scene: RecordingScene, mpc: MPCParams, obstacle_range: float,
                  free_speed: float) -> float:
    """The paper's objective of the run in ``log`` per step (module docstring); NaN for an empty run."""
    if not log.steps:
        return float("nan")
    road = scene.road
    states = np.asarray(log.states)
    inputs = np.asarray(log.controls)
    k_steps = len(log.steps)
    ids = np.unique(np.concatenate([r.after.track_id for r in log.steps]))
    positions = np.full((len(ids), k_steps, 2), FAR_M)
    sizes = np.zeros((len(ids), 2))
    for k, record in enumerate(log.steps):
        after = record.after
        near = np.hypot(after.s - states[k + 1, 0], after.d - states[k + 1, 2]) <= obstacle_range
        cols = np.searchsorted(ids, after.track_id[near])
        positions[cols, k] = np.stack([after.s[near], after.d[near]], axis=1)
        sizes[cols] = np.stack([after.length[near], after.width[near]], axis=1)
    seen = (positions[..., 0] < FAR_M).any(axis=1)
    s_ahead = states[1:, 0]
    bounds = np.stack([road.boundary_d(0, s_ahead), road.boundary_d(road.n_slots, s_ahead)], axis=1)
    s0 = states[:1, 0]
    markings = np.array([float(road.boundary_d(i, s0)[0]) for i in range(1, road.n_slots)])
    target_y = float(0.5 * (road.boundary_d(MERGE_SLOT + 1, s0) + road.boundary_d(MERGE_SLOT + 2, s0))[0])
    cost = paper_objective(mpc, states, inputs, np.zeros(2), positions[seen], sizes[seen], markings, bounds,
                           target_y, _lane_speed(scene, log, free_speed))
    return cost / k_steps


def _lane_speed(scene: RecordingScene, log: ScenarioLog, free_speed: float) -> float:
    """[m/s] main lane 1's mean recorded speed within ``LANE_SPEED_WINDOW_M`` of the EV's start."""
    scenario = log.scenario
    rows = scene.rows_at(scenario.start_step)
    rows = rows[scene.track_id[rows] != scenario.track_id]
    s0 = scene.s[scenario.start_row]
    lane = scene.road.slot_of(scene.s[rows], scene.d[rows]) == MERGE_SLOT + 1
    near = rows[lane & (np.abs(scene.s[rows] - s0) <= LANE_SPEED_WINDOW_M)]
    return float(scene.vs[near].mean()) if len(near) else free_speed
