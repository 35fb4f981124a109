"""One closed-loop merging scenario: the EV plans with the MPC at 5 Hz while the others replay.

At every step the EV perceives the vehicles within ``perception_range`` (centre distance), predicts
the nearest ones with a :class:`~povl.plan.forecast.Forecaster` from the frames it has observed of
each (at most 15, as many as it has seen since the vehicle came into range or appeared), plans,
applies the first input for one step on the bicycle model (RK4) and is scored against the recorded
positions of the others at the next step.

Planning frame: the main carriageway's Frenet frame taken as a straight road (``x = s``, ``y = d``);
the sites' curvature (radius >= 650 m) is neglected over the 5-s horizon.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from povl.models.baselines import V_D, V_S
from povl.plan.forecast import Forecaster
from povl.plan.metrics import inverse_ttc
from povl.plan.mpc import MPCParams, MPCPlanner
from povl.plan.scenarios import RecordingScene, Scenario
from povl.plan.vehicle import rk4_step

SIM_SUBSTEPS = 20  # RK4 sub-steps of 10 ms per 0.2-s control step (stiff tyre dynamics at low speed)


@dataclass(frozen=True)
class ClosedLoopParams:
    """Scenario settings.

    Attributes:
        steps: closed-loop steps (25 at 0.2 s: 5 s).
        max_observation: most frames a prediction uses.
        perception_range: centre distance [m] within which the EV observes a vehicle.
        obstacle_range: centre distance [m] within which a vehicle enters the planner's cost.
        ittc_range: centre distance [m] within which a vehicle counts for the step's iTTC.
        lane_speed_window: |s| distance [m] of main-lane-1 vehicles whose mean speed is the target speed.
        speed_bounds: target speed clipped to this range [m/s].
        gap_check_steps, gap_time, gap_min: gap acceptance for the merge (see ``_target_lane_centre``).
        mpc: the planner's parameters.
    """

    steps: int = 25
    max_observation: int = 15
    perception_range: float = 150.0
    obstacle_range: float = 80.0
    ittc_range: float = 50.0
    lane_speed_window: float = 60.0
    speed_bounds: tuple[float, float] = (8.0, 33.0)
    gap_check_steps: int = 10
    gap_time: float = 0.3
    gap_min: float = 4.0
    mpc: MPCParams = field(default_factory=MPCParams)


@dataclass
class ScenarioTrace:
    """What happened in one scenario; per-step arrays have one entry per closed-loop step ``k``.

    Attributes:
        states: ``(K + 1, 6)`` EV states ``[s, u, d, v, psi, psi_dot]`` from the start [m, m/s, rad].
        controls: ``(K, 2)`` applied force [N] and steering [rad].
        solved: ``(K,)`` whether the MPC converged; solve_time_s: ``(K,)``.
        clearance: ``(K,)`` smallest bounding-box gap [m] to another vehicle after the step (inf: none).
        ittc: ``(K,)`` largest iTTC [1/s] over vehicles within ``ittc_range`` after the step.
        jerk: ``(K,)`` |longitudinal jerk| [m/s^3] (NaN at ``k = 0``).
        collision: ``(K,)`` bounding boxes overlap after the step.
        struck_from_behind: ``(K,)`` every overlapping vehicle is behind the EV's centre: a replayed
            follower that cannot react to the EV drove into it.
        off_road: ``(K,)`` EV centre right of the road's right boundary after the step.
        merged: EV ends in a main lane.
        plans, predictions, predicted_rows: per step, the planned states ``(H + 1, 6)``, the
            obstacles' predictions ``(M, H, 2)`` and their rows (kept when ``record`` is set).
    """

    scenario: Scenario
    forecaster: str
    states: NDArray[np.float64]
    controls: NDArray[np.float64]
    solved: NDArray[np.bool_]
    solve_time_s: NDArray[np.float64]
    clearance: NDArray[np.float64]
    ittc: NDArray[np.float64]
    jerk: NDArray[np.float64]
    collision: NDArray[np.bool_]
    struck_from_behind: NDArray[np.bool_]
    off_road: NDArray[np.bool_]
    merged: bool
    plans: list[NDArray[np.float64]] = field(default_factory=list)
    predictions: list[NDArray[np.float64]] = field(default_factory=list)
    predicted_rows: list[NDArray[np.int64]] = field(default_factory=list)


def initial_state(scene: RecordingScene, row: int) -> NDArray[np.float64]:
    """EV state at a recorded row: position, speed along its path, heading relative to the road."""
    features = scene.arrays["features"][row]
    v_s, v_d = float(features[V_S]), float(features[V_D])
    return np.array([scene.s[row], v_s, scene.d[row], 0.0, np.arctan2(v_d, max(v_s, 0.1)), 0.0])


def ego_velocity(state: NDArray[np.float64]) -> NDArray[np.float64]:
    """Planning-frame velocity ``(..., 2)`` [m/s] of EV states ``(..., 6)``."""
    u, v, psi = state[..., 1], state[..., 3], state[..., 4]
    return np.stack([u * np.cos(psi) - v * np.sin(psi), u * np.sin(psi) + v * np.cos(psi)], axis=-1)


def _gaps(scene: RecordingScene, rows: NDArray[np.int64], state: NDArray[np.float64],
          ev_size: tuple[float, float]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Bounding-box clearance [m] (axis-aligned in the road frame) and overlap to the vehicles at ``rows``."""
    gap_s = np.abs(scene.s[rows] - state[0]) - 0.5 * (scene.length[rows] + ev_size[0])
    gap_d = np.abs(scene.d[rows] - state[2]) - 0.5 * (scene.width[rows] + ev_size[1])
    return np.hypot(np.maximum(gap_s, 0.0), np.maximum(gap_d, 0.0)), (gap_s < 0) & (gap_d < 0)


class ClosedLoop:
    """Runs scenarios of one recording with one planner (reset between scenarios)."""

    def __init__(self, params: ClosedLoopParams | None = None) -> None:
        self.params = params or ClosedLoopParams()
        self.planner = MPCPlanner(self.params.mpc)
        self._step = rk4_step(self.params.mpc.vehicle, self.params.mpc.dt, substeps=SIM_SUBSTEPS)

    def run(self, scene: RecordingScene, scenario: Scenario, forecaster: Forecaster,
            record: bool = False) -> ScenarioTrace:
        """Close the loop for ``params.steps`` steps from the scenario's start (fewer if the recording ends)."""
        p, road = self.params, scene.road
        vehicle = p.mpc.vehicle
        ev_size = (vehicle.length, vehicle.width)
        self.planner.reset()
        track_id = np.asarray(scene.arrays["track_id"])
        first_seen = self._seen_before(scene, scenario)
        x = initial_state(scene, scenario.start_row)
        u = np.zeros(2)
        steps = min(p.steps, scene.last_step - scenario.start_step)
        states, controls = [x], []
        solved, times, clearance, ittc, collision, behind, off_road = [], [], [], [], [], [], []
        trace_plans, trace_preds, trace_rows = [], [], []
        for k in range(steps):
            t = scenario.start_step + k
            rows = scene.rows_at(t)
            rows = rows[track_id[rows] != scenario.track_id]
            dist = np.hypot(scene.s[rows] - x[0], scene.d[rows] - x[2])
            for tid in track_id[rows[dist <= p.perception_range]]:
                first_seen.setdefault(int(tid), t)
            near = rows[dist <= p.obstacle_range]
            near = near[np.argsort(np.hypot(scene.s[near] - x[0], scene.d[near] - x[2]))][: p.mpc.max_obstacles]
            seen = np.array([first_seen.get(int(tid), t) for tid in track_id[near]], np.int64)
            lengths = np.minimum.reduce([np.full(len(near), p.max_observation), scene.segment_position[near] + 1,
                                         t - seen + 1]).astype(np.int64)
            predicted = forecaster.forecast(scene, near, lengths)
            s_ahead = self.planner.expected_longitudinal(x)
            bounds = np.stack([road.boundary_d(0, s_ahead), road.boundary_d(road.n_slots, s_ahead)], axis=1)
            markings = [float(road.boundary_d(i, x[0])) for i in range(1, road.n_slots)]
            target_y = self._target_lane_centre(scene, x, s_ahead, predicted, near)
            sizes = np.stack([scene.length[near], scene.width[near]], axis=1)
            result = self.planner.plan(x, u, predicted, markings, bounds, target_y, self._lane_speed(scene, rows, x),
                                       sizes)
            u = result.control
            x = np.asarray(self._step(x, u)).ravel()
            states.append(x)
            controls.append(u)
            solved.append(result.solved)
            times.append(result.solve_time_s)
            after = scene.rows_at(t + 1)
            after = after[track_id[after] != scenario.track_id]
            gap, overlap = _gaps(scene, after, x, ev_size)
            clearance.append(gap.min() if len(gap) else np.inf)
            collision.append(bool(overlap.any()))
            behind.append(bool(overlap.any() and (scene.s[after][overlap] < x[0]).all()))
            close = np.hypot(scene.s[after] - x[0], scene.d[after] - x[2]) <= p.ittc_range
            others_xy = np.stack([scene.s[after][close], scene.d[after][close]], axis=1)
            others_v = np.stack([scene.vs[after][close], scene.vd[after][close]], axis=1)
            itt = inverse_ttc(np.array([x[0], x[2]]), ego_velocity(x), others_xy, others_v)
            ittc.append(float(itt.max()) if len(itt) else 0.0)
            off_road.append(bool(x[2] < road.boundary_d(0, np.array([x[0]]))[0]))
            if record:
                trace_plans.append(result.states)
                trace_preds.append(predicted)
                trace_rows.append(near)
        states_arr = np.array(states)
        accel = np.diff(states_arr[:, 1]) / p.mpc.dt
        jerk = np.concatenate([[np.nan], np.abs(np.diff(accel)) / p.mpc.dt]) if len(accel) else np.zeros(0)
        final_slot = road.slot_of(states_arr[-1:, 0], states_arr[-1:, 2])[0]
        return ScenarioTrace(
            scenario, forecaster.name, states_arr, np.array(controls).reshape(-1, 2), np.array(solved, bool),
            np.array(times), np.array(clearance), np.array(ittc), jerk, np.array(collision, bool),
            np.array(behind, bool), np.array(off_road, bool), bool(final_slot >= 1),
            trace_plans, trace_preds, trace_rows,
        )

    def _target_lane_centre(self, scene: RecordingScene, x: NDArray[np.float64], s_ahead: NDArray[np.float64],
                            predicted: NDArray[np.float64], near: NDArray[np.int64]) -> float:
        """Gap acceptance: main lane 1's centre [m] if the predicted gap there is wide enough, else the merge lane's.

        The gap is checked over the first ``gap_check_steps`` horizon steps between the EV's expected
        positions and every obstacle predicted in lane 1: it must leave ``gap_time`` [s] of the EV's
        speed (at least ``gap_min`` [m]) between the bumpers ahead and behind. Once the EV's centre is
        in lane 1, it stays the target.
        """
        p, road = self.params, scene.road
        s0 = np.array([x[0]])
        lane1 = float(0.5 * (road.boundary_d(1, s0) + road.boundary_d(2, s0))[0])
        if x[2] >= road.boundary_d(1, s0)[0] or road.slot_width(np.array([0]), s0)[0] < 0.5:
            return lane1
        k = min(p.gap_check_steps, predicted.shape[1]) if len(near) else 0
        in_lane1 = road.slot_of(predicted[:, :k, 0].ravel(), predicted[:, :k, 1].ravel()).reshape(len(near), k) == 1
        gap = np.abs(predicted[:, :k, 0] - s_ahead[None, :k]) - 0.5 * (scene.length[near][:, None]
                                                                      + p.mpc.vehicle.length)
        needed = max(p.gap_min, p.gap_time * float(x[1]))
        if (in_lane1 & (gap < needed)).any():
            return float(0.5 * (road.boundary_d(0, s0) + road.boundary_d(1, s0))[0])
        return lane1

    def _lane_speed(self, scene: RecordingScene, rows: NDArray[np.int64], x: NDArray[np.float64]) -> float:
        """Mean speed [m/s] of main-lane-1 vehicles near the EV; the EV's own speed if there are none."""
        p = self.params
        slot = scene.road.slot_of(scene.s[rows], scene.d[rows])
        near = rows[(slot == 1) & (np.abs(scene.s[rows] - x[0]) <= p.lane_speed_window)]
        speed = float(scene.vs[near].mean()) if len(near) else float(x[1])
        return float(np.clip(speed, *p.speed_bounds))

    def _seen_before(self, scene: RecordingScene, scenario: Scenario) -> dict[int, int]:
        """First step each vehicle was within perception range of the replaced vehicle before the start."""
        p = self.params
        track_id = np.asarray(scene.arrays["track_id"])
        history = min(p.max_observation - 1, int(scene.segment_position[scenario.start_row]))
        first_seen: dict[int, int] = {}
        for back in range(history, 0, -1):
            ev_row = scenario.start_row - back
            rows = scene.rows_at(scenario.start_step - back)
            dist = np.hypot(scene.s[rows] - scene.s[ev_row], scene.d[rows] - scene.d[ev_row])
            for tid in track_id[rows[dist <= p.perception_range]]:
                first_seen.setdefault(int(tid), scenario.start_step - back)
        return first_seen
