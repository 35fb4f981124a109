"""The log of a closed-loop scenario: what the world was, what was perceived, forecast, decided and planned.

:class:`ScenarioLog` holds one :class:`StepRecord` per step in memory, in float64 and with every
perceived vehicle and every vehicle of the world after the step; the closed-loop metrics
(:mod:`povl.closed_loop.scoring`) and the study's figures are computed from it after the run.

The archive a study writes with ``--log-steps`` is a float32 summary of it
(:mod:`povl.closed_loop.log_archive`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from povl.closed_loop.scenarios import Scenario
from povl.closed_loop.world import Snapshot
from povl.plan.merge_planner import PlannerOutput


@dataclass(frozen=True)
class StepRecord:
    """One closed-loop step: ``M`` perceived vehicles, nearest first.

    Attributes:
        perceived: the perceived vehicles as the world had them at the step.
        observed_steps: ``(M,)`` steps each had been observed (1..15).
        forecast: ``(M, H, 2)`` their forecast ``(s, d)`` [m]; sigma: ``(M, H, 2)`` its standard deviations.
        planned: the planner's decision and MPC result.
        after: every vehicle of the world after the step (the EV excluded).
        step_time_s: [s] wall time of the EV's whole step: perceiving, forecasting every perceived
            vehicle, planning (not the world's own motion).
    """

    perceived: Snapshot
    observed_steps: NDArray[np.int64]
    forecast: NDArray[np.float64]
    sigma: NDArray[np.float64]
    planned: PlannerOutput
    after: Snapshot
    step_time_s: float = np.nan


@dataclass
class ScenarioLog:
    """What happened in one scenario with one forecaster.

    Attributes:
        states: ``K + 1`` EV states ``[s, u, d, v, psi, psi_dot]`` from the start; steps: ``K`` records.
        world: the world's name (``replay``, ``sumo``).
    """

    scenario: Scenario
    forecaster: str
    world: str
    states: list[NDArray[np.float64]] = field(default_factory=list)
    steps: list[StepRecord] = field(default_factory=list)

    @property
    def controls(self) -> NDArray[np.float64]:
        """``(K, 2)`` the applied force [N] and steering [rad]."""
        return np.array([r.planned.result.control for r in self.steps]).reshape(-1, 2)


def log_name(scenario: Scenario) -> str:
    """The scenario's file name in a study's ``log/`` folder."""
    s = scenario
    return f"r{s.recording_id}_k{s.road_key}_t{s.track_id}_s{s.start_step}.npz"
