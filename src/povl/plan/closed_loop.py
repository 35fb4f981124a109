"""One closed-loop merging scenario: the EV plans with the MPC at 5 Hz in a world (:mod:`povl.plan.world`).

At every step the EV perceives the vehicles within ``perception_range`` (centre distance), predicts
each with a :class:`~povl.plan.forecast.Forecaster` from the frames it has observed of it (at most
15, as many as it has seen since the vehicle came into range or appeared), decides its target lane
(gap acceptance), sets the safe mode's leader and lag limits from the forecasts
(:mod:`povl.plan.safety`), plans, applies the first input for one step on the bicycle model, hands
that motion to the world (which moves the others: replayed, or SUMO's reacting drivers) and is
scored against the others' positions at the next step (oriented boxes, nuPlan-like fault rule,
:mod:`povl.plan.collisions`).

Planning frame: the main carriageway's Frenet frame with its curvature (``s`` along the reference
path, ``d`` to the left); the EV moves on the Frenet-frame bicycle model with the path's curvature at
its position, in 10-ms RK4 sub-steps; its brakes hold it at standstill (it never reverses).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from povl.features.config import FeatureConfig
from povl.plan.collisions import FaultRule, at_fault, box_corners, boxes_overlap
from povl.plan.forecast import Forecaster
from povl.plan.metrics import distance_to_polyline, inverse_ttc, time_to_collision
from povl.plan.mpc import MPCParams, MPCPlanner, PlanResult
from povl.plan.perception import Perception, ego_kinematics, kinematics_of
from povl.plan.safety import (
    GapRule,
    Others,
    corridor_of,
    gap_accepted,
    lag_limit,
    leader_limit,
    merge_profile,
    predicted_speed,
    target_speed,
)
from povl.plan.scenarios import RecordingScene, Scenario
from povl.plan.vehicle import rk4_step
from povl.plan.world import BLINKER_LEFT, ReplayWorld, Snapshot, World
from povl.road import MERGE_SLOT

SIM_SUBSTEPS = 20  # RK4 sub-steps of 10 ms per 0.2-s control step (stiff tyre dynamics at low speed)
WORLD_POINTS = 5  # EV states handed to the world per control step (SUMO's 0.04-s steps)
STANDSTILL_SPEED = 0.05  # [m/s] below which a braking EV stands (the tyre model does not hold at rest)
LANE_END_RESOLUTION_M = 0.5  # [m] sampling of the acceleration lane's width
PLAN_SANE_M = 1e6  # [m] planned positions beyond this are a diverged solve's, not a trajectory
DENSITY_WINDOW_M = 100.0  # |s| window [m] around the EV's start in which main lane 1's density is counted


@dataclass(frozen=True)
class ClosedLoopParams:
    """Scenario settings.

    Attributes:
        max_observation: most frames a prediction uses.
        perception_range: centre distance [m] within which the EV observes (and forecasts) a vehicle;
            every one of them enters the gap acceptance and the safe mode's limits.
        obstacle_range: centre distance [m] within which a vehicle enters the planner's field (the
            ``mpc.max_obstacles`` nearest).
        ittc_range: centre distance [m] within which a vehicle is nearby: it counts for the step's iTTC,
            TTC and distance to the planned trajectory.
        ttc_horizon_s: how far ahead [s] a time to collision is looked for.
        recent_s: a relevant vehicle observed for less than this [s] at the EV's commit is recent.
        occlusion: the EV does not perceive vehicles hidden behind others (:mod:`povl.plan.occlusion`).
        gap: gap acceptance and target speed; fault: the collision fault rule.
        mpc: the planner's parameters.
    """

    max_observation: int = 15
    perception_range: float = 150.0
    obstacle_range: float = 80.0
    ittc_range: float = 50.0
    ttc_horizon_s: float = 5.0
    recent_s: float = 2.0
    occlusion: bool = False
    gap: GapRule = field(default_factory=GapRule)
    fault: FaultRule = field(default_factory=FaultRule)
    mpc: MPCParams = field(default_factory=MPCParams)


@dataclass
class ScenarioTrace:
    """What happened in one scenario; per-step arrays have one entry per closed-loop step ``k``.

    Attributes:
        states: ``(K + 1, 6)`` EV states ``[s, u, d, v, psi, psi_dot]`` from the start [m, m/s, rad].
        controls: ``(K, 2)`` applied force [N] and steering [rad].
        solved: ``(K,)`` whether the MPC converged; failsafe: ``(K,)`` whether the fail-safe acted.
        slack: ``(K, 3)`` largest leader, lag and road slack of the step's plan [m].
        solve_time_s, plan_time_s: ``(K,)`` wall time of the solver and of the whole ``plan()`` call.
        clearance: ``(K,)`` smallest bounding-box gap [m] to another vehicle after the step (inf: none).
        ittc: ``(K,)`` largest iTTC [1/s] over vehicles within ``ittc_range`` after the step.
        jerk: ``(K,)`` |longitudinal jerk| [m/s^3] (NaN at ``k = 0``).
        collision: ``(K,)`` the EV's box overlaps another vehicle's after the step.
        at_fault: ``(K,)`` that contact is the EV's fault (:func:`~povl.plan.collisions.at_fault`).
        off_road: ``(K,)`` EV centre beyond the road's right or left boundary after the step.
        merged: EV ends in a main lane; merge_step: first step after which it is there (-1: never).
        recorded_merged: the replaced vehicle was in a main lane within the same steps.
        density: main lane 1's vehicles per km within ``DENSITY_WINDOW_M`` of the EV at the start.
        plans, predictions, perceived: per step, the planned states ``(H + 1, 6)``, the perceived
            vehicles' predictions ``(M, H, 2)`` and the vehicles themselves (kept when ``record`` is set).
        ttc: ``(K,)`` smallest time to collision [s] after the step (inf: none within the bound).
        plan_distance: ``(K,)`` distance [m] of the nearest nearby vehicle to the step's planned trajectory.
        commit_step: the step at which the EV committed to the target lane (-1: never).
        recently_observed: at that step a relevant vehicle (own-lane leader, target-lane leader or lag
            vehicle) had been observed for less than ``recent_s``.
        lag_gap_s: time gap [s] of main lane 1's nearest vehicle behind the EV at the start (inf: none).
        world: the world's name (``replay``, ``sumo``).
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
    recently_observed: bool = False
    lag_gap_s: float = np.inf
    world: str = "replay"


def ego_velocity(state: NDArray[np.float64]) -> NDArray[np.float64]:
    """Planning-frame velocity ``(..., 2)`` [m/s] of EV states ``(..., 6)``."""
    u, v, psi = state[..., 1], state[..., 3], state[..., 4]
    return np.stack([u * np.cos(psi) - v * np.sin(psi), u * np.sin(psi) + v * np.cos(psi)], axis=-1)


def _gaps(others: Snapshot, state: NDArray[np.float64], ev_size: tuple[float, float]) -> NDArray[np.float64]:
    """Bounding-box clearance [m] (axis-aligned in the road frame) to ``others``."""
    gap_s = np.abs(others.s - state[0]) - 0.5 * (others.length + ev_size[0])
    gap_d = np.abs(others.d - state[2]) - 0.5 * (others.width + ev_size[1])
    return np.hypot(np.maximum(gap_s, 0.0), np.maximum(gap_d, 0.0))


class ClosedLoop:
    """Runs scenarios of one recording with one planner (reset between scenarios)."""

    def __init__(self, params: ClosedLoopParams | None = None, features: FeatureConfig | None = None) -> None:
        self.params = params or ClosedLoopParams()
        self.features = features or FeatureConfig(max_observation=self.params.max_observation)
        self.planner = MPCPlanner(self.params.mpc)
        self._substep = rk4_step(self.params.mpc.vehicle, self.params.mpc.dt / SIM_SUBSTEPS)

    def advance(self, x: NDArray[np.float64], control: NDArray[np.float64], kappa: float) -> NDArray[np.float64]:
        """The EV's state after one control step under ``control`` on a path of curvature ``kappa``;
        the brakes hold it at standstill instead of driving it backwards."""
        return self.advance_path(x, control, kappa, 1)[-1]

    def advance_path(self, x: NDArray[np.float64], control: NDArray[np.float64], kappa: float,
                     points: int) -> NDArray[np.float64]:
        """The EV's states ``(points, 6)`` at ``points`` even instants of one control step (the last at
        its end), as :meth:`advance` moves it."""
        out = []
        every = SIM_SUBSTEPS // points
        for i in range(SIM_SUBSTEPS):
            if x[1] < STANDSTILL_SPEED and control[0] <= 0.0:  # (nearly) standing, brakes on: it holds
                x = x.copy()
                x[1] = x[3] = x[5] = 0.0
            else:
                nxt = np.asarray(self._substep(x, control, kappa)).ravel()
                if nxt[1] <= 0.0:  # comes to a stop within the sub-step: it stays where it was
                    nxt = x.copy()
                    nxt[1] = nxt[3] = nxt[5] = 0.0
                x = nxt
            if (i + 1) % every == 0:
                out.append(x)
        return np.array(out)

    def run(self, scene: RecordingScene, scenario: Scenario, forecaster: Forecaster,
            record: bool = False, world: World | None = None) -> ScenarioTrace:
        """Close the loop from the scenario's start for its ``steps`` steps (fewer if the recording ends),
        until ``after_merge`` steps after the EV's merge where set, or until the EV reaches the lane's end.

        ``world`` moves the others (default: a :class:`~povl.plan.world.ReplayWorld` of ``scene``).
        """
        p, road = self.params, scene.road
        self._road = road
        world = world or ReplayWorld(scene)
        mpc = p.mpc
        vehicle = mpc.vehicle
        curvature = road.main_path.curvature_at
        lane_end = self._lane_end(scene, scenario)
        self.planner.reset()
        perception = self._warm_perception(scene, scenario, world)
        ego = kinematics_of(world.replaced())
        x = world.ev_start()
        u = np.zeros(2)
        steps = min(scenario.steps, scene.last_step - scenario.start_step)
        states, controls, results = [x], [], []
        clearance, ittc, collision, fault, off_road = [], [], [], [], []
        trace_plans, trace_preds, trace_seen = [], [], []
        committed, slots = False, [int(road.slot_of(x[:1], x[2:3])[0])]
        merged_at = commit_step = -1
        recent, lag_gap = False, np.inf
        ttc, plan_distance = [], []
        for k in range(steps):
            t = scenario.start_step + k
            seen = perception.observe(t, world.others(), ego)
            near = seen.vehicles
            forecast = forecaster.forecast(scene, seen)
            others = Others(
                near.s, near.d, forecast.positions, forecast.sigma, predicted_speed(near.s, forecast.positions, mpc.dt),
                near.length, near.width, road.slot_of(forecast.positions[..., 0], forecast.positions[..., 1]),
            )
            s_ahead = self.planner.expected_longitudinal(x)
            ev_slot = slots[-1]
            aborted = False
            if ev_slot > MERGE_SLOT:
                committed = True
            elif committed and results and results[-1].slack_m[1] > p.gap.abort_lag_slack:
                committed, aborted = False, True  # the gap closed before the EV's centre left its lane
            if not committed and not aborted and ev_slot <= MERGE_SLOT:
                lane_speed = target_speed(others, x[0], float(x[1]), vehicle.length, None, MERGE_SLOT + 1, None,
                                          p.gap)
                manoeuvre = merge_profile(float(x[0]), float(x[1]), lane_speed, p.gap.merge_accel, mpc.dt,
                                          mpc.horizon)
                committed = gap_accepted(others, x[0], manoeuvre, vehicle.length, MERGE_SLOT + 1, p.gap,
                                         mpc.safety, mpc.sigma_factor, mpc.dt)
            if committed and commit_step < 0:
                commit_step = k
                recent = self._recently_observed(others, seen.lengths, float(x[0]), ev_slot)
            if k == 0:
                lag_gap = self._lag_gap_s(others, near.vs, float(x[0]), vehicle.length)
            target_slot = MERGE_SLOT + 1 if committed else MERGE_SLOT
            s0 = np.array([x[0]])
            target_y = float(0.5 * (road.boundary_d(target_slot, s0) + road.boundary_d(target_slot + 1, s0))[0])
            corridor = corridor_of(float(x[2]), target_y, vehicle.width, p.gap.corridor_margin)
            before_end = lane_end if (ev_slot == MERGE_SLOT and not committed) else None
            lead = leader_limit(others, x[0], vehicle.length, corridor, mpc.safety, mpc.sigma_factor)
            if before_end is not None:  # the lane's end is a standing obstacle
                lead = np.minimum(lead, before_end - p.gap.end_margin - 0.5 * vehicle.length)
            changing = committed and (ev_slot == MERGE_SLOT or self._time_in_lane_s(slots) < p.fault.cut_in_s)
            lag = lag_limit(others, x[0], vehicle.length, target_slot, mpc.safety, mpc.sigma_factor) \
                if changing else None
            speed = target_speed(others, x[0], float(x[1]), vehicle.length, corridor, target_slot, before_end, p.gap)
            field_rows = np.flatnonzero(np.hypot(others.s_now - x[0], others.d_now - x[2]) <= p.obstacle_range)
            field_rows = field_rows[: mpc.max_obstacles]
            bounds = np.stack([road.boundary_d(0, s_ahead), road.boundary_d(road.n_slots, s_ahead)], axis=1)
            # the EV keeps to its lane, and during a lane change to its lane and the target lane
            low, high = (MERGE_SLOT, max(ev_slot, target_slot)) if changing else (ev_slot, ev_slot)
            low, high = max(low, 0), min(high, road.n_slots - 1)
            lanes = np.stack([road.boundary_d(low, s_ahead), road.boundary_d(high + 1, s_ahead)], axis=1)
            markings = [float(road.boundary_d(i, s0)[0]) for i in range(1, road.n_slots)]
            result = self.planner.plan(
                x, u, forecast.positions[field_rows], markings, bounds, target_y, speed,
                np.stack([others.length, others.width], axis=1)[field_rows], forecast.sigma[field_rows],
                curvature, lead, lag, changing, lanes,
            )
            u = result.control
            path = self.advance_path(x, u, float(curvature(np.array([x[0] + 0.5 * x[1] * mpc.dt]))[0]),
                                     WORLD_POINTS)
            x = path[-1]
            world.advance(path, BLINKER_LEFT if changing and ev_slot <= MERGE_SLOT else 0)
            ego = ego_kinematics(scene, x, ego)
            states.append(x)
            controls.append(u)
            results.append(result)
            slots.append(int(road.slot_of(x[:1], x[2:3])[0]))
            after = world.others()
            gap, hit, blame = self._score(after, x, slots)
            clearance.append(gap)
            collision.append(hit)
            fault.append(blame)
            ittc.append(self._ittc(after, x))
            ttc.append(self._ttc(after, x))
            plan_distance.append(self._plan_distance(after, x, result.states))
            off_road.append(bool(x[2] < road.boundary_d(0, x[:1])[0] or x[2] > road.boundary_d(road.n_slots, x[:1])[0]))
            if record:
                trace_plans.append(result.states)
                trace_preds.append(forecast.positions)
                trace_seen.append(near)
            if merged_at < 0 and slots[-1] > MERGE_SLOT:
                merged_at = k
            if scenario.after_merge is not None and merged_at >= 0 and k - merged_at >= scenario.after_merge:
                break
            if slots[-1] == MERGE_SLOT and x[0] >= lane_end:
                break
        trace = self._trace(scene, scenario, forecaster.name, states, controls, results, clearance, ittc, collision,
                            fault, off_road, slots, (trace_plans, trace_preds, trace_seen))
        trace.world = world.name
        trace.ttc, trace.plan_distance = np.array(ttc), np.array(plan_distance)
        trace.commit_step, trace.recently_observed, trace.lag_gap_s = commit_step, recent, lag_gap
        return trace

    def _trace(self, scene: RecordingScene, scenario: Scenario, name: str, states: list, controls: list,
               results: list[PlanResult], clearance: list, ittc: list, collision: list, fault: list,
               off_road: list, slots: list[int], recorded: tuple[list, list, list]) -> ScenarioTrace:
        """Pack one run's per-step lists into a :class:`ScenarioTrace`."""
        dt = self.params.mpc.dt
        states_arr = np.array(states)
        accel = np.diff(states_arr[:, 1]) / dt
        jerk = np.concatenate([[np.nan], np.abs(np.diff(accel)) / dt]) if len(accel) else np.zeros(0)
        in_main = np.array(slots[1:]) > MERGE_SLOT
        merge_step = int(np.argmax(in_main)) if in_main.any() else -1
        return ScenarioTrace(
            scenario, name, states_arr, np.array(controls).reshape(-1, 2),
            np.array([r.solved for r in results], bool), np.array([r.failsafe for r in results], bool),
            np.array([r.slack_m for r in results]).reshape(-1, 3),
            np.array([r.solve_time_s for r in results]), np.array([r.plan_time_s for r in results]),
            np.array(clearance), np.array(ittc), jerk, np.array(collision, bool), np.array(fault, bool),
            np.array(off_road, bool), bool(slots[-1] > MERGE_SLOT), merge_step,
            self._recorded_merge(scene, scenario, len(results)), self._density(scene, scenario), *recorded,
        )

    def _score(self, after: Snapshot, x: NDArray[np.float64], slots: list[int]) -> tuple[float, bool, bool]:
        """Clearance [m], contact and the EV's fault after a step, against the others ``after`` it."""
        vehicle = self.params.mpc.vehicle
        if len(after) == 0:
            return np.inf, False, False
        gap = _gaps(after, x, (vehicle.length, vehicle.width))
        near = after.take(np.flatnonzero(gap < 1.0))
        if len(near) == 0:
            return float(gap.min()), False, False
        ego = box_corners(x[:1], x[2:3], x[4:5], np.array([vehicle.length]), np.array([vehicle.width]))[0]
        hit = boxes_overlap(ego, box_corners(near.s, near.d, near.heading, near.length, near.width))
        if not hit.any():
            return float(gap.min()), False, False
        lateral = float(ego_velocity(x)[1])
        blame = at_fault(self.params.fault, float(x[0]), float(x[2]), vehicle.length, float(x[1]), lateral,
                         self._time_in_lane_s(slots), near.s[hit], near.d[hit])
        return float(gap.min()), True, blame

    def _nearby(self, after: Snapshot, x: NDArray[np.float64]) -> Snapshot:
        """The vehicles of ``after`` within ``ittc_range`` (centre distance) of the EV at ``x``."""
        return after.take(np.flatnonzero(np.hypot(after.s - x[0], after.d - x[2]) <= self.params.ittc_range))

    def _ittc(self, after: Snapshot, x: NDArray[np.float64]) -> float:
        """Largest iTTC [1/s] after a step over the vehicles ``after`` it within ``ittc_range``."""
        close = self._nearby(after, x)
        if len(close) == 0:
            return 0.0
        itt = inverse_ttc(np.array([x[0], x[2]]), ego_velocity(x), np.stack([close.s, close.d], axis=1),
                          np.stack([close.vs, close.vd], axis=1))
        return float(itt.max())

    def _ttc(self, after: Snapshot, x: NDArray[np.float64]) -> float:
        """Smallest time to collision [s] after a step over the vehicles ``after`` it within ``ittc_range``:
        both at constant velocity, boxes aligned with the road (inf: no contact within ``ttc_horizon_s``)."""
        p, vehicle = self.params, self.params.mpc.vehicle
        close = self._nearby(after, x)
        if len(close) == 0:
            return np.inf
        v = ego_velocity(x)
        ttc = time_to_collision(close.s - x[0], close.d - x[2], close.vs - v[0], close.vd - v[1],
                                0.5 * (close.length + vehicle.length), 0.5 * (close.width + vehicle.width),
                                p.ttc_horizon_s)
        return float(ttc.min())

    def _plan_distance(self, after: Snapshot, x: NDArray[np.float64], plan: NDArray[np.float64]) -> float:
        """Distance [m] from the EV's planned trajectory to the nearest vehicle within ``ittc_range`` (inf: none)."""
        close = self._nearby(after, x)
        if len(close) == 0:
            return np.inf
        points = np.stack([close.s, close.d], axis=1)
        path = plan[:, [0, 2]]
        path = path[(np.abs(path) < PLAN_SANE_M).all(axis=1)]  # a diverged solve's plan is no trajectory
        return float(distance_to_polyline(points, path if len(path) else x[None, [0, 2]]).min())

    def _recently_observed(self, others: Others, lengths: NDArray[np.int64], s_ev: float, ev_slot: int) -> bool:
        """Whether the own-lane leader, the target lane's leader or its lag vehicle has been observed for
        less than ``recent_s`` [s]."""
        slot = self.planner_road_slot(others)
        recent = lengths < round(self.params.recent_s / self.params.mpc.dt)
        ahead, behind = others.s_now > s_ev, others.s_now <= s_ev
        picks = []
        for lane, side in ((ev_slot, ahead), (MERGE_SLOT + 1, ahead), (MERGE_SLOT + 1, behind)):
            rows = np.flatnonzero((slot == lane) & side)
            if len(rows):
                picks.append(rows[np.argmin(np.abs(others.s_now[rows] - s_ev))])
        return bool(len(picks) and recent[picks].any())

    def _lag_gap_s(self, others: Others, speed: NDArray[np.float64], s_ev: float, ev_length: float) -> float:
        """Time gap [s] of main lane 1's nearest vehicle behind the EV at its recorded ``speed`` ``(M,)``
        [m/s] (inf: none perceived)."""
        slot = self.planner_road_slot(others)
        rows = np.flatnonzero((slot == MERGE_SLOT + 1) & (others.s_now <= s_ev))
        if not len(rows):
            return np.inf
        lag = rows[np.argmax(others.s_now[rows])]
        gap = s_ev - others.s_now[lag] - 0.5 * (ev_length + others.length[lag])
        return float(max(gap, 0.0) / max(float(speed[lag]), 0.1))

    def planner_road_slot(self, others: Others) -> NDArray[np.int64]:
        """Current lane slot of every perceived vehicle."""
        return self._road.slot_of(others.s_now, others.d_now)

    def _time_in_lane_s(self, slots: list[int]) -> float:
        """Seconds since the EV's centre last changed slot (inf when it has not in this scenario)."""
        changes = np.flatnonzero(np.diff(slots) != 0)
        return (len(slots) - 2 - int(changes[-1])) * self.params.mpc.dt if len(changes) else np.inf

    def _lane_end(self, scene: RecordingScene, scenario: Scenario) -> float:
        """``s`` [m] where the scenario's acceleration lane stops being wide enough for the EV: its
        last point at least the EV's width plus ``gap.corridor_margin`` on each side wide (a lane
        that tapers to nothing ends, for the EV, where its body would start to stick out)."""
        ramps = [r for r in scene.road.ramps if r.name == scenario.ramp and r.lane_range is not None]
        if not ramps:
            ramps = [r for r in scene.road.ramps if r.joins and r.lane_range is not None]
        start, end = ramps[0].lane_range  # type: ignore[misc]
        s = np.linspace(start, end, max(int((end - start) / LANE_END_RESOLUTION_M), 2))
        width = scene.road.boundary_d(MERGE_SLOT + 1, s) - scene.road.boundary_d(MERGE_SLOT, s)
        wide = np.flatnonzero(width >= self.params.mpc.vehicle.width + 2.0 * self.params.gap.corridor_margin)
        return float(s[wide[-1]]) if len(wide) else float(end)

    def _recorded_merge(self, scene: RecordingScene, scenario: Scenario, steps: int) -> bool:
        """Whether the recorded vehicle was in a main lane within ``steps`` steps of the start."""
        segment = np.asarray(scene.arrays["segment"])
        rows = np.arange(scenario.start_row + 1, min(scenario.start_row + steps + 1, len(segment)))
        rows = rows[segment[rows] == segment[scenario.start_row]]
        return bool((scene.road.slot_of(scene.s[rows], scene.d[rows]) > MERGE_SLOT).any())

    def _density(self, scene: RecordingScene, scenario: Scenario) -> float:
        """Main lane 1's vehicles per km within ``DENSITY_WINDOW_M`` of the EV at the start."""
        rows = scene.rows_at(scenario.start_step)
        s0 = scene.s[scenario.start_row]
        near = rows[np.abs(scene.s[rows] - s0) <= DENSITY_WINDOW_M]
        count = int((scene.road.slot_of(scene.s[near], scene.d[near]) == MERGE_SLOT + 1).sum())
        return count / (2.0 * DENSITY_WINDOW_M / 1000.0)

    def _warm_perception(self, scene: RecordingScene, scenario: Scenario, world: World) -> Perception:
        """The EV's perception, fed the replaced vehicle's view of the world in the steps before the
        start (as many as a prediction uses, or since it appeared); leaves ``world`` at the start."""
        vehicle = self.params.mpc.vehicle
        perception = Perception(scene, self.features, scenario.track_id, (vehicle.length, vehicle.width),
                                self.params.perception_range, self.params.occlusion)
        history = min(self.features.max_observation - 1, int(scene.segment_position[scenario.start_row]))
        world.reset(scenario, history)
        for back in range(history, 0, -1):
            perception.observe(scenario.start_step - back, world.others(), kinematics_of(world.replaced()))
            world.advance(None)
        return perception
