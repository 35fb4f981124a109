"""The EV's gap decisions judged against an oracle that knows the others' true futures.

At every step at which the planner's gap acceptance decided (:attr:`PlannerOutput.gap_checked`), the
oracle takes the **same** state and the same perceived vehicles, replaces their forecast by what
they really did and their standard deviations by 0, and applies the same rule
(:func:`~povl.plan.merge_planner.accepts_gap`). Two errors:

* **unsafe accept**: the EV accepted a gap the true futures do not leave;
* **lost chance**: it refused a gap the true futures leave.

The true futures: in the replay world the recorded ones (the others do not react, so what they do
in the run is what they did; past the end of a track its last velocity continues, as the GT
forecaster has it); in a reactive world the ones realised in the same run, read from the log's
vehicles after each step. There a step whose horizon of ``gap.check_steps`` reaches past the log's
end has no oracle; a vehicle that leaves the world within the horizon keeps its last velocity.

With the GT forecaster in the replay world the EV and the oracle decide alike at every step: a test.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from povl.closed_loop.forecasters import recorded_future
from povl.closed_loop.scenario_log import ScenarioLog
from povl.closed_loop.scenarios import RecordingScene
from povl.closed_loop.world import NO_ROW
from povl.plan.merge_planner import MergePlannerParams, PlannerInput, accepts_gap, others_of


@dataclass(frozen=True)
class GapDecisions:
    """Per closed-loop step ``k`` (``K`` of them).

    Attributes:
        checked: ``(K,)`` the gap acceptance decided this step.
        accepted: ``(K,)`` it accepted (False where not checked).
        oracle_known: ``(K,)`` checked, and the true futures cover the gap check's horizon.
        oracle_accepted: ``(K,)`` the oracle accepted (False where not known).
    """

    checked: NDArray[np.bool_]
    accepted: NDArray[np.bool_]
    oracle_known: NDArray[np.bool_]
    oracle_accepted: NDArray[np.bool_]

    @property
    def unsafe_accepts(self) -> int:
        """Steps at which the EV accepted a gap the true futures do not leave."""
        return int((self.oracle_known & self.accepted & ~self.oracle_accepted).sum())

    @property
    def lost_chances(self) -> int:
        """Steps at which the EV refused a gap the true futures leave."""
        return int((self.oracle_known & ~self.accepted & self.oracle_accepted).sum())


def gap_decisions(log: ScenarioLog, scene: RecordingScene, params: MergePlannerParams) -> GapDecisions:
    """The EV's gap decisions in ``log`` and the oracle's on the same states (module docstring)."""
    horizon, dt = params.mpc.horizon, params.mpc.dt
    k_steps = len(log.steps)
    checked = np.array([r.planned.gap_checked for r in log.steps], bool)
    accepted = checked & np.array([r.planned.committed for r in log.steps], bool)
    known = np.zeros(k_steps, bool)
    oracle = np.zeros(k_steps, bool)
    realised = None if log.world == "replay" else _RealisedFutures(log, horizon, dt)
    for k in np.flatnonzero(checked):
        seen = log.steps[k].perceived
        if realised is None:
            if (seen.rows == NO_ROW).any():
                continue
            future = recorded_future(scene, seen.rows, horizon)
        else:
            if k + params.gap.check_steps > k_steps:
                continue
            future = realised.after(k, seen.track_id, np.stack([seen.s, seen.d], axis=1),
                                    np.stack([seen.vs, seen.vd], axis=1))
        given = PlannerInput(log.states[k], np.zeros(2), seen.s, seen.d, seen.length, seen.width, future,
                             np.zeros_like(future))
        known[k] = True
        oracle[k] = accepts_gap(others_of(scene.road, given, dt), log.states[k], params, 0.0, scene.road)
    return GapDecisions(checked, accepted, known, oracle)


class _RealisedFutures:
    """Where every vehicle of a run was after each step, as dense ``(K, U, 2)`` arrays over the ``U``
    vehicles the world ever held (NaN: absent)."""

    def __init__(self, log: ScenarioLog, horizon: int, dt: float) -> None:
        self.horizon, self.dt = horizon, dt
        self.ids = np.unique(np.concatenate([r.after.track_id for r in log.steps] or [np.zeros(0, np.int64)]))
        k_steps = len(log.steps)
        self.position = np.full((k_steps, len(self.ids), 2), np.nan)
        self.velocity = np.full_like(self.position, np.nan)
        for j, record in enumerate(log.steps):
            cols = np.searchsorted(self.ids, record.after.track_id)
            self.position[j, cols] = np.stack([record.after.s, record.after.d], axis=1)
            self.velocity[j, cols] = np.stack([record.after.vs, record.after.vd], axis=1)

    def after(self, k: int, track_id: NDArray[np.int64], now: NDArray[np.float64], velocity: NDArray[np.float64]
              ) -> NDArray[np.float64]:
        """``(M, horizon, 2)`` the positions [m] of vehicles ``track_id`` ``(M,)`` at the ``horizon`` steps
        after step ``k``; from the last step a vehicle is seen, its velocity then continues (from
        ``now`` ``(M, 2)`` at ``velocity`` ``(M, 2)`` [m/s] if it is never seen again)."""
        m = len(track_id)
        cols = np.searchsorted(self.ids, track_id)
        present = (cols < len(self.ids)) & (self.ids[np.minimum(cols, len(self.ids) - 1)] == track_id)
        rows = k + np.arange(self.horizon)
        in_log = rows < len(self.position)
        seen = np.zeros((m, self.horizon), bool)
        pos = np.zeros((m, self.horizon, 2))
        vel = np.zeros_like(pos)
        safe_cols = np.where(present, cols, 0)
        picked = self.position[rows[in_log]][:, safe_cols].transpose(1, 0, 2)  # (M, H', 2)
        seen[:, in_log] = present[:, None] & np.isfinite(picked[..., 0])
        pos[:, in_log] = np.nan_to_num(picked)
        vel[:, in_log] = np.nan_to_num(self.velocity[rows[in_log]][:, safe_cols].transpose(1, 0, 2))
        known = np.cumprod(seen, axis=1).sum(axis=1)  # steps seen without a break
        h = np.arange(1, self.horizon + 1)[None, :]
        last = np.maximum(known - 1, 0)
        base = np.where((known > 0)[:, None], pos[np.arange(m), last], now)
        rate = np.where((known > 0)[:, None], vel[np.arange(m), last], velocity)
        beyond = (h - known[:, None]) * self.dt
        extrapolated = base[:, None, :] + rate[:, None, :] * beyond[..., None]
        return np.where((h <= known[:, None])[..., None], pos, extrapolated)
