"""The closed loop's settings: what the EV perceives, what counts as nearby, and its planner's."""

from __future__ import annotations

from dataclasses import dataclass, field

from povl.closed_loop.collisions import FaultRule
from povl.plan.merge_planner import MergePlannerParams
from povl.plan.mpc import MPCParams
from povl.plan.safety import GapRule


@dataclass(frozen=True)
class ClosedLoopParams:
    """Scenario settings (their field names and values make the study's store key: keep them).

    Attributes:
        max_observation: most frames a prediction uses.
        perception_range: centre distance [m] within which the EV observes (and forecasts) a vehicle;
            every one of them enters the gap acceptance and the safe mode's limits.
        obstacle_range: centre distance [m] within which a vehicle enters the planner's field (the
            ``mpc.max_obstacles`` nearest).
        ittc_range: centre distance [m] within which a vehicle is nearby: it counts for the step's iTTC,
            TTC and distance to the planned trajectory.
        ttc_horizon_s: how far ahead [s] a time to collision is looked for.
        recent_s, recent_within_m: a scenario is recently observed when, in the replaced vehicle's
            recorded decision window, a relevant vehicle within ``recent_within_m`` [m] had been
            perceived for less than ``recent_s`` [s] (:mod:`povl.closed_loop.recency`).
        occlusion: the EV does not perceive vehicles hidden behind others (:mod:`povl.closed_loop.occlusion`).
        gap: gap acceptance and target speed; fault: the collision fault rule (its ``cut_in_s`` is
            also how long after entering the target lane the planner keeps the lag limit).
        mpc: the planner's parameters.
    """

    max_observation: int = 15
    perception_range: float = 150.0
    obstacle_range: float = 80.0
    ittc_range: float = 50.0
    ttc_horizon_s: float = 5.0
    recent_s: float = 3.0
    recent_within_m: float = 40.0
    occlusion: bool = False
    gap: GapRule = field(default_factory=GapRule)
    fault: FaultRule = field(default_factory=FaultRule)
    mpc: MPCParams = field(default_factory=MPCParams)

    def planner(self) -> MergePlannerParams:
        """The merge planner's share of these settings."""
        return MergePlannerParams(obstacle_range=self.obstacle_range, cut_in_s=self.fault.cut_in_s, gap=self.gap,
                                  mpc=self.mpc)
