"""The closed-loop metrics of one scenario, computed after the run from its :class:`ScenarioLog`.

Per step, against the world's vehicles after the step: bounding-box clearance, contact (oriented
boxes) and whose fault it is (:mod:`povl.closed_loop.collisions`), the largest iTTC and the smallest
time to collision over the vehicles within ``ittc_range`` (and over those of them ahead of the EV or
in the target lane, for TET and TIT), the nearest such vehicle's distance to the step's planned
trajectory, whether the EV's centre left the road, and the step's gap decision beside an oracle's
given the true futures (:mod:`povl.closed_loop.decisions`). Per scenario: the merge and
its step, the commit step, the lag vehicle's time gap at the start, what the recorded driver did
in the same steps, the lag vehicle's side of the merge (:mod:`povl.closed_loop.merge_interaction`)
and the paper's objective of the executed run (:mod:`povl.closed_loop.executed_cost`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from povl.closed_loop.collisions import at_fault, box_corners, boxes_overlap
from povl.closed_loop.decisions import gap_decisions
from povl.closed_loop.executed_cost import executed_cost
from povl.closed_loop.merge_interaction import merge_interaction
from povl.closed_loop.params import ClosedLoopParams
from povl.closed_loop.safety_measures import distance_to_polyline, inverse_ttc, time_to_collision
from povl.closed_loop.scenario_log import ScenarioLog
from povl.closed_loop.scenarios import RecordingScene, Scenario
from povl.closed_loop.world import Snapshot
from povl.plan.merge_planner import time_in_lane_s
from povl.road import MERGE_SLOT, RoadModel

PLAN_SANE_M = 1e6  # [m] planned positions beyond this are a diverged solve's, not a trajectory
DENSITY_WINDOW_M = 100.0  # |s| window [m] around the EV's start in which main lane 1's density is counted


@dataclass
class ScenarioTrace:
    """What happened in one scenario; per-step arrays have one entry per closed-loop step ``k``.

    Attributes:
        states: ``(K + 1, 6)`` EV states ``[s, u, d, v, psi, psi_dot]`` from the start [m, m/s, rad].
        controls: ``(K, 2)`` applied force [N] and steering [rad].
        solved: ``(K,)`` whether the MPC converged; failsafe: ``(K,)`` whether the fail-safe acted.
        slack: ``(K, 3)`` largest leader, lag and road slack of the step's plan [m].
        solve_time_s, plan_time_s: ``(K,)`` wall time of the solver and of the whole ``plan()`` call;
        step_time_s (the last field): ``(K,)`` of the EV's whole step (perception, forecasts, plan);
        contingency: ``(K,)`` the step's plan had branches (:mod:`povl.plan.contingency`).
        clearance: ``(K,)`` smallest bounding-box gap [m] to another vehicle after the step (inf: none).
        ittc: ``(K,)`` largest iTTC [1/s] over vehicles within ``ittc_range`` after the step.
        jerk: ``(K,)`` |longitudinal jerk| [m/s^3] (NaN at ``k = 0``).
        collision: ``(K,)`` the EV's box overlaps another vehicle's after the step.
        at_fault: ``(K,)`` that contact is the EV's fault (:func:`~povl.closed_loop.collisions.at_fault`),
            judged per vehicle at the first step of its contact and kept while the contact lasts.
        off_road: ``(K,)`` EV centre beyond the road's right or left boundary after the step.
        merged: EV ends in a main lane; merge_step: first step after which it is there (-1: never).
        recorded_merged: the replaced vehicle was in a main lane within the same steps.
        density: main lane 1's vehicles per km within ``DENSITY_WINDOW_M`` of the EV at the start.
        plans, predictions, perceived: per step, the planned states ``(H + 1, 6)``, the perceived
            vehicles' predictions ``(M, H, 2)`` and the vehicles themselves (kept when ``record`` is set).
        ttc: ``(K,)`` smallest time to collision [s] after the step (inf: none within the bound).
        plan_distance: ``(K,)`` distance [m] of the nearest nearby vehicle to the step's planned trajectory.
        plan_distance_max: ``(K,)`` that of the farthest nearby vehicle (the paper's binning; inf: none).
        commit_step: the step at which the EV committed to the target lane (-1: never).
        lag_gap_s: time gap [s] of main lane 1's nearest vehicle behind the EV at the start (inf: none).
        world: the world's name (``replay``, ``sumo``).
        committed: ``(K,)`` the EV was committed to the target lane at the step.
        gap_checked, accepted, oracle_known, oracle_accepted: ``(K,)`` the step's gap decision and the
            oracle's on the same state (:class:`~povl.closed_loop.decisions.GapDecisions`).
        conflict_ttc: ``(K,)`` smallest time to collision [s] after the step over the nearby vehicles
            ahead of the EV or in the target lane (inf: none within the bound); TET and TIT count it.
        lag_decel_max, lag_drac_max, merge_pet_s: the lag vehicle's side of the merge, its largest
            deceleration and DRAC [m/s^2] and the post-encroachment time [s]
            (:mod:`povl.closed_loop.merge_interaction`; NaN: no merge, or no lag vehicle).
        executed_cost: the paper's objective of the executed trajectory against where the others
            really were, per step (:mod:`povl.closed_loop.executed_cost`; minus GT's: the regret).
    """

    scenario: Scenario
    forecaster: str
    states: NDArray[np.float64]
    controls: NDArray[np.float64]
    solved: NDArray[np.bool_]
    failsafe: NDArray[np.bool_]
    slack: NDArray[np.float64]
    solve_time_s: NDArray[np.float64]
    plan_time_s: NDArray[np.float64]
    clearance: NDArray[np.float64]
    ittc: NDArray[np.float64]
    jerk: NDArray[np.float64]
    collision: NDArray[np.bool_]
    at_fault: NDArray[np.bool_]
    off_road: NDArray[np.bool_]
    merged: bool
    merge_step: int
    recorded_merged: bool
    density: float
    plans: list[NDArray[np.float64]] = field(default_factory=list)
    predictions: list[NDArray[np.float64]] = field(default_factory=list)
    perceived: list[Snapshot] = field(default_factory=list)
    ttc: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    plan_distance: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    commit_step: int = -1
    lag_gap_s: float = np.inf
    world: str = "replay"
    committed: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))
    gap_checked: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))
    accepted: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))
    oracle_known: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))
    oracle_accepted: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))
    conflict_ttc: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    plan_distance_max: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    lag_decel_max: float = np.nan
    lag_drac_max: float = np.nan
    merge_pet_s: float = np.nan
    executed_cost: float = np.nan
    step_time_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    contingency: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))


def ego_velocity(state: NDArray[np.float64]) -> NDArray[np.float64]:
    """Planning-frame velocity ``(..., 2)`` [m/s] of EV states ``(..., 6)``."""
    u, v, psi = state[..., 1], state[..., 3], state[..., 4]
    return np.stack([u * np.cos(psi) - v * np.sin(psi), u * np.sin(psi) + v * np.cos(psi)], axis=-1)


def trace_of(log: ScenarioLog, scene: RecordingScene, params: ClosedLoopParams, record: bool = False
             ) -> ScenarioTrace:
    """The metrics of ``log`` (a run on ``scene`` with ``params``); with ``record`` the trace also keeps
    the per-step plans, forecasts and perceived vehicles."""
    dt, road = params.mpc.dt, scene.road
    states = np.array(log.states)
    slots = road.slot_of(states[:, 0], states[:, 2]).astype(int)
    results = [r.planned.result for r in log.steps]
    clearance, collision, fault, ittc, ttc, conflict_ttc, distance, off_road = [], [], [], [], [], [], [], []
    blamed: dict[int, bool] = {}  # the vehicles in contact at the previous step, and whose fault it was
    for k, record_k in enumerate(log.steps):
        x, after = states[k + 1], record_k.after
        gap, touching, blames = _contact(params, road, after, x, time_in_lane_s(slots[: k + 2], dt))
        # a contact keeps the fault of its first step: a replayed car that drives on through the EV
        # ends beside or ahead of it, which would read as the EV's fault
        blamed = {i: blamed.get(i, b) for i, b in zip(touching.tolist(), blames.tolist(), strict=True)}
        clearance.append(gap)
        collision.append(bool(blamed))
        fault.append(any(blamed.values()))
        close = after.take(np.flatnonzero(np.hypot(after.s - x[0], after.d - x[2]) <= params.ittc_range))
        ittc.append(_ittc(close, x))
        ttc.append(_ttc(params, close, x))
        conflicts = (close.s > x[0]) | (road.slot_of(close.s, close.d) == MERGE_SLOT + 1)
        conflict_ttc.append(_ttc(params, close.take(np.flatnonzero(conflicts)), x))
        distance.append(_plan_distances(close, x, record_k.planned.result.states))
        off_road.append(bool(x[2] < road.boundary_d(0, x[:1])[0] or x[2] > road.boundary_d(road.n_slots, x[:1])[0]))
    accel = np.diff(states[:, 1]) / dt
    jerk = np.concatenate([[np.nan], np.abs(np.diff(accel)) / dt]) if len(accel) else np.zeros(0)
    in_main = slots[1:] > MERGE_SLOT
    committed = [k for k, r in enumerate(log.steps) if r.planned.committed]
    commit_step = committed[0] if committed else -1
    first = log.steps[0] if log.steps else None
    lag_gap = np.inf if first is None else _lag_gap_s(road, first.perceived, float(states[0, 0]),
                                                      params.mpc.vehicle.length)
    decisions = gap_decisions(log, scene, params.planner())
    interaction = merge_interaction(log, road, params.mpc.vehicle.length, dt)
    return ScenarioTrace(
        log.scenario, log.forecaster, states, log.controls,
        np.array([r.solved for r in results], bool), np.array([r.failsafe for r in results], bool),
        np.array([r.slack_m for r in results]).reshape(-1, 3),
        np.array([r.solve_time_s for r in results]), np.array([r.plan_time_s for r in results]),
        np.array(clearance), np.array(ittc), jerk, np.array(collision, bool), np.array(fault, bool),
        np.array(off_road, bool), bool(slots[-1] > MERGE_SLOT), int(np.argmax(in_main)) if in_main.any() else -1,
        recorded_merge(scene, log.scenario, len(results)), density_at_start(scene, log.scenario),
        [r.planned.result.states for r in log.steps] if record else [],
        [r.forecast for r in log.steps] if record else [],
        [r.perceived for r in log.steps] if record else [],
        np.array(ttc), np.array([d[0] for d in distance]), commit_step, lag_gap, log.world,
        np.array([r.planned.committed for r in log.steps], bool), decisions.checked, decisions.accepted,
        decisions.oracle_known, decisions.oracle_accepted, np.array(conflict_ttc),
        np.array([d[1] for d in distance]), interaction.lag_decel_max, interaction.lag_drac_max, interaction.pet_s,
        executed_cost(log, scene, params.mpc, params.obstacle_range, params.gap.free_speed),
        np.array([r.step_time_s for r in log.steps], np.float64),
        np.array([r.planned.way_out is not None for r in log.steps], bool),
    )


def _contact(params: ClosedLoopParams, road: RoadModel, after: Snapshot, x: NDArray[np.float64], in_lane_s: float
             ) -> tuple[float, NDArray[np.int64], NDArray[np.bool_]]:
    """Clearance [m] after a step against the others ``after`` it, the ids ``(C,)`` of those whose box
    overlaps the EV's, and whether each contact would be the EV's fault ``(C,)``; the EV has kept its
    lane (a slot of ``road``) for ``in_lane_s`` [s]."""
    vehicle = params.mpc.vehicle
    none = np.zeros(0, np.int64), np.zeros(0, bool)
    if len(after) == 0:
        return np.inf, *none
    gap_s = np.abs(after.s - x[0]) - 0.5 * (after.length + vehicle.length)
    gap_d = np.abs(after.d - x[2]) - 0.5 * (after.width + vehicle.width)
    gap = np.hypot(np.maximum(gap_s, 0.0), np.maximum(gap_d, 0.0))  # boxes aligned with the road
    near = after.take(np.flatnonzero(gap < 1.0))
    if len(near) == 0:
        return float(gap.min()), *none
    ego = box_corners(x[:1], x[2:3], x[4:5], np.array([vehicle.length]), np.array([vehicle.width]))[0]
    hit = np.flatnonzero(boxes_overlap(ego, box_corners(near.s, near.d, near.heading, near.length, near.width)))
    lateral = float(ego_velocity(x)[1])
    same_lane = road.slot_of(near.s, near.d) == road.slot_of(x[:1], x[2:3])[0]
    blames = np.array([at_fault(params.fault, float(x[0]), float(x[2]), vehicle.length, float(x[1]), lateral,
                                in_lane_s, near.s[i:i + 1], near.d[i:i + 1], same_lane[i:i + 1]) for i in hit], bool)
    return float(gap.min()), near.track_id[hit], blames


def _ittc(close: Snapshot, x: NDArray[np.float64]) -> float:
    """Largest iTTC [1/s] over the nearby vehicles ``close`` (0 without any)."""
    if len(close) == 0:
        return 0.0
    itt = inverse_ttc(np.array([x[0], x[2]]), ego_velocity(x), np.stack([close.s, close.d], axis=1),
                      np.stack([close.vs, close.vd], axis=1))
    return float(itt.max())


def _ttc(params: ClosedLoopParams, close: Snapshot, x: NDArray[np.float64]) -> float:
    """Smallest time to collision [s] over the nearby vehicles ``close``: both at constant velocity,
    boxes aligned with the road (inf: no contact within ``ttc_horizon_s``)."""
    vehicle = params.mpc.vehicle
    if len(close) == 0:
        return np.inf
    v = ego_velocity(x)
    ttc = time_to_collision(close.s - x[0], close.d - x[2], close.vs - v[0], close.vd - v[1],
                            0.5 * (close.length + vehicle.length), 0.5 * (close.width + vehicle.width),
                            params.ttc_horizon_s)
    return float(ttc.min())


def _plan_distances(close: Snapshot, x: NDArray[np.float64], plan: NDArray[np.float64]) -> tuple[float, float]:
    """Distance [m] from the EV's planned trajectory ``(H + 1, 6)`` to the nearest and to the farthest
    of ``close`` (inf, inf: none)."""
    if len(close) == 0:
        return np.inf, np.inf
    points = np.stack([close.s, close.d], axis=1)
    path = plan[:, [0, 2]]
    path = path[(np.abs(path) < PLAN_SANE_M).all(axis=1)]  # a diverged solve's plan is no trajectory
    distance = distance_to_polyline(points, path if len(path) else x[None, [0, 2]])
    return float(distance.min()), float(distance.max())


def _lag_gap_s(road: RoadModel, seen: Snapshot, s_ev: float, ev_length: float) -> float:
    """Time gap [s] of main lane 1's nearest perceived vehicle behind the EV at its speed (inf: none)."""
    slot = road.slot_of(seen.s, seen.d)
    rows = np.flatnonzero((slot == MERGE_SLOT + 1) & (seen.s <= s_ev))
    if not len(rows):
        return np.inf
    lag = rows[np.argmax(seen.s[rows])]
    gap = s_ev - seen.s[lag] - 0.5 * (ev_length + seen.length[lag])
    return float(max(gap, 0.0) / max(float(seen.vs[lag]), 0.1))


def recorded_merge(scene: RecordingScene, scenario: Scenario, steps: int) -> bool:
    """Whether the recorded vehicle was in a main lane within ``steps`` steps of the start."""
    segment = scene.segment
    rows = np.arange(scenario.start_row + 1, min(scenario.start_row + steps + 1, len(segment)))
    rows = rows[segment[rows] == segment[scenario.start_row]]
    return bool((scene.road.slot_of(scene.s[rows], scene.d[rows]) > MERGE_SLOT).any())


def density_at_start(scene: RecordingScene, scenario: Scenario) -> float:
    """Main lane 1's vehicles per km within ``DENSITY_WINDOW_M`` of the EV at the start."""
    rows = scene.rows_at(scenario.start_step)
    s0 = scene.s[scenario.start_row]
    near = rows[np.abs(scene.s[rows] - s0) <= DENSITY_WINDOW_M]
    count = int((scene.road.slot_of(scene.s[near], scene.d[near]) == MERGE_SLOT + 1).sum())
    return count / (2.0 * DENSITY_WINDOW_M / 1000.0)
