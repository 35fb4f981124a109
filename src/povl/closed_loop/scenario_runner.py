"""One closed-loop merging scenario: the EV plans with the MPC at 5 Hz in a world (:mod:`povl.closed_loop.world`).

At every step the EV perceives the vehicles within ``perception_range`` (centre distance), predicts
each with a :class:`~povl.closed_loop.forecasters.Forecaster` from the frames it has observed of it (at most
15, as many as it has seen since the vehicle came into range or appeared), decides its target lane
(gap acceptance), sets the safe mode's leader and lag limits from the forecasts
(:mod:`povl.plan.safety`), plans, applies the first input for one step on the bicycle model, hands
that motion to the world (which moves the others: replayed, or SUMO's reacting drivers) and is
scored against the others' positions at the next step (oriented boxes, nuPlan-like fault rule,
:mod:`povl.closed_loop.collisions`).

Planning frame: the main carriageway's Frenet frame with its curvature (``s`` along the reference
path, ``d`` to the left); the EV moves on the Frenet-frame bicycle model with the path's curvature at
its position, in 10-ms RK4 sub-steps; its brakes hold it at standstill (it never reverses).
"""

from __future__ import annotations

import time

import numpy as np
from numpy.typing import NDArray

from povl.closed_loop.ego_motion import EgoMotion
from povl.closed_loop.forecasters import Forecaster
from povl.closed_loop.params import ClosedLoopParams
from povl.closed_loop.perception import Perception, ego_kinematics, kinematics_of
from povl.closed_loop.scenario_log import ScenarioLog, StepRecord
from povl.closed_loop.scenarios import RecordingScene, Scenario
from povl.closed_loop.scoring import ScenarioTrace, trace_of
from povl.closed_loop.world import BLINKER_LEFT, ReplayWorld, World
from povl.features.config import FeatureConfig
from povl.plan.merge_planner import MergePlanner, PlannerInput
from povl.plan.mpc import MPCPlanner
from povl.road import MERGE_SLOT

WORLD_POINTS = 5  # EV states handed to the world per control step (SUMO's 0.04-s steps)

__all__ = ["WORLD_POINTS", "ClosedLoop", "ClosedLoopParams", "ScenarioTrace"]


class ClosedLoop:
    """Runs scenarios of one recording with one planner (reset between scenarios): world ->
    perception -> forecaster -> merge planner -> EV motion -> world, one :class:`StepRecord` per step."""

    def __init__(self, params: ClosedLoopParams | None = None, features: FeatureConfig | None = None) -> None:
        self.params = params or ClosedLoopParams()
        self.features = features or FeatureConfig(max_observation=self.params.max_observation)
        self.merge_planner = MergePlanner(self.params.planner())
        self.motion = EgoMotion(self.params.mpc)

    @property
    def planner(self) -> MPCPlanner:
        """The merge planner's MPC."""
        return self.merge_planner.mpc

    def advance(self, x: NDArray[np.float64], control: NDArray[np.float64], kappa: float) -> NDArray[np.float64]:
        """The EV's state after one control step (:meth:`EgoMotion.advance`)."""
        return self.motion.advance(x, control, kappa)

    def run(self, scene: RecordingScene, scenario: Scenario, forecaster: Forecaster,
            record: bool = False, world: World | None = None) -> ScenarioTrace:
        """:meth:`run_log` and its metrics (:func:`~povl.closed_loop.scoring.trace_of`); with ``record``
        the trace keeps the per-step plans, forecasts and perceived vehicles."""
        return trace_of(self.run_log(scene, scenario, forecaster, world), scene, self.params, record)

    def run_log(self, scene: RecordingScene, scenario: Scenario, forecaster: Forecaster,
                world: World | None = None) -> ScenarioLog:
        """Close the loop from the scenario's start for its ``steps`` steps (fewer if the recording ends),
        until ``after_merge`` steps after the EV's merge where set, or until the EV reaches the lane's end.

        ``world`` moves the others (default: a :class:`~povl.closed_loop.world.ReplayWorld` of ``scene``).
        """
        road, dt = scene.road, self.params.mpc.dt
        world = world or ReplayWorld(scene)
        curvature = road.main_path.curvature_at
        planner = self.merge_planner
        planner.reset(road, scenario.ramp)
        forecaster.begin(scenario)
        perception = self.warm_perception(scene, scenario, world)
        ego = kinematics_of(world.replaced())
        x = world.ev_start()
        u = np.zeros(2)
        log = ScenarioLog(scenario, forecaster.name, world.name, [x])
        merged_at = -1
        for k in range(min(scenario.steps, scene.last_step - scenario.start_step)):
            step_start = time.perf_counter()
            seen = perception.observe(scenario.start_step + k, world.others(), ego)
            near = seen.vehicles
            forecast = forecaster.forecast(scene, seen)
            planned = planner.plan(PlannerInput(x, u, near.s, near.d, near.length, near.width, forecast.positions,
                                                forecast.sigma, forecast.margin, forecast.modes))
            step_time = time.perf_counter() - step_start
            u = planned.result.control
            path = self.motion.path(x, u, float(curvature(np.array([x[0] + 0.5 * x[1] * dt]))[0]), WORLD_POINTS)
            x = path[-1]
            world.advance(path, BLINKER_LEFT if planned.signal_left else 0)
            ego = ego_kinematics(scene, x, ego)
            log.states.append(x)
            log.steps.append(StepRecord(near, seen.lengths, forecast.positions, forecast.sigma, planned,
                                        world.others(), step_time))
            slot = int(road.slot_of(x[:1], x[2:3])[0])
            if merged_at < 0 and slot > MERGE_SLOT:
                merged_at = k
            if scenario.after_merge is not None and merged_at >= 0 and k - merged_at >= scenario.after_merge:
                break
            if slot == MERGE_SLOT and x[0] >= planner.lane_end:
                break
        return log

    def warm_up_steps(self, scene: RecordingScene, scenario: Scenario) -> int:
        """Steps before the scenario's start in which the EV's perception observes (as many as a
        prediction uses, or since the replaced vehicle appeared)."""
        return min(self.features.max_observation - 1, int(scene.segment_position[scenario.start_row]))

    def warm_perception(self, scene: RecordingScene, scenario: Scenario, world: World) -> Perception:
        """The EV's perception, fed the replaced vehicle's view of the world in the :meth:`warm_up_steps`
        before the start; leaves ``world`` at the start."""
        vehicle = self.params.mpc.vehicle
        perception = Perception(scene, self.features, scenario.track_id, (vehicle.length, vehicle.width),
                                self.params.perception_range, self.params.occlusion)
        history = self.warm_up_steps(scene, scenario)
        world.reset(scenario, history)
        for back in range(history, 0, -1):
            perception.observe(scenario.start_step - back, world.others(), kinematics_of(world.replaced()))
            world.advance(None)
        return perception
