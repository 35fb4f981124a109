"""How the EV's merge bore on the vehicle it merged in front of: the lag vehicle's side of the merge.

The lag vehicle is main lane 1's nearest vehicle behind the EV's centre after the step at which the
EV's centre entered that lane (the merge), followed by its id through the log. Three measures, the
ones a reactive world (SUMO's drivers, the IDM world) answers; in the replay the lag vehicle does not
react, so they say only how close the EV cut in:

* **largest deceleration** [m/s^2]: of the lag vehicle's speed along the road, from
  ``BEFORE_MERGE_S`` before the merge to the end of the run;
* **largest DRAC** [m/s^2] (deceleration rate to avoid a crash): ``(v_lag - v_EV)^2 / (2 gap)`` over the
  steps from the merge on at which the lag vehicle closes in (bumper gap ``gap`` > 0);
* **PET at the merge** [s] (post-encroachment time): from the merge, when the EV's rear was at
  ``s_rear``, until the lag vehicle's front reaches ``s_rear`` (linear between steps), capped at
  ``PET_CAP_S`` (not reached within the run counts as the cap).

No merge, or no vehicle behind in lane 1 at the merge: NaN for all three.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from povl.closed_loop.scenario_log import ScenarioLog
from povl.road import MERGE_SLOT, RoadModel

BEFORE_MERGE_S = 3.0  # [s] the lag vehicle's deceleration counts from this long before the merge
PET_CAP_S = 5.0  # [s] a post-encroachment time beyond this (or not reached in the run) counts as this


@dataclass(frozen=True)
class MergeInteraction:
    """The lag vehicle's side of the merge (module docstring); NaN where there is none.

    Attributes:
        lag_decel_max: [m/s^2] its largest deceleration (0 when it never slows).
        lag_drac_max: [m/s^2] its largest DRAC (0 when it never closes in).
        pet_s: [s] the post-encroachment time at the merge, at most ``PET_CAP_S``.
    """

    lag_decel_max: float = np.nan
    lag_drac_max: float = np.nan
    pet_s: float = np.nan


def merge_interaction(log: ScenarioLog, road: RoadModel, ev_length: float, dt: float) -> MergeInteraction:
    """The lag vehicle's side of the EV's merge in ``log`` (steps of ``dt`` [s], the EV ``ev_length`` [m] long)."""
    states = np.asarray(log.states)
    if len(log.steps) == 0:
        return MergeInteraction()
    in_lane = road.slot_of(states[1:, 0], states[1:, 2]) > MERGE_SLOT
    if not in_lane.any():
        return MergeInteraction()
    merge = int(np.argmax(in_lane))
    after = log.steps[merge].after
    s_ev = float(states[merge + 1, 0])
    behind = np.flatnonzero((road.slot_of(after.s, after.d) == MERGE_SLOT + 1) & (after.s < s_ev))
    if not len(behind):
        return MergeInteraction()
    lag = behind[np.argmax(after.s[behind])]
    track, lag_length = int(after.track_id[lag]), float(after.length[lag])
    s_lag, v_lag = _follow(log, track)
    first = max(merge - round(BEFORE_MERGE_S / dt), 0)
    decel = -np.diff(v_lag[first:]) / dt
    lag_decel = float(np.nanmax(decel, initial=0.0)) if np.isfinite(decel).any() else 0.0
    after_step = states[1:]  # (K, 6): the EV after each step, when the lag vehicle's speed is read too
    ev_speed = after_step[:, 1] * np.cos(after_step[:, 4]) - after_step[:, 3] * np.sin(after_step[:, 4])
    gap = states[1:, 0] - s_lag - 0.5 * (ev_length + lag_length)
    closing = v_lag - ev_speed
    mask = (np.arange(len(gap)) >= merge) & (gap > 0) & (closing > 0) & np.isfinite(gap)
    drac = float((closing[mask] ** 2 / (2.0 * gap[mask])).max(initial=0.0))
    return MergeInteraction(max(lag_decel, 0.0), drac, _pet(s_lag[merge:], s_ev - 0.5 * ev_length,
                                                            lag_length, dt))


def _follow(log: ScenarioLog, track: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(K,)`` the position ``s`` [m] and speed [m/s] of vehicle ``track`` after each step (NaN: absent)."""
    s, v = np.full(len(log.steps), np.nan), np.full(len(log.steps), np.nan)
    for k, record in enumerate(log.steps):
        hit = np.flatnonzero(record.after.track_id == track)
        if len(hit):
            s[k], v[k] = record.after.s[hit[0]], record.after.vs[hit[0]]
    return s, v


def _pet(s_lag: NDArray[np.float64], s_rear: float, lag_length: float, dt: float) -> float:
    """[s] from the first of ``s_lag`` ``(n,)`` (the merge) until the lag vehicle's front reaches ``s_rear``,
    capped at ``PET_CAP_S``."""
    front = s_lag + 0.5 * lag_length
    reached = np.flatnonzero(np.isfinite(front) & (front >= s_rear))
    if not len(reached):
        return PET_CAP_S
    j = int(reached[0])
    if j == 0:
        return 0.0
    before, at = front[j - 1], front[j]
    w = (s_rear - before) / (at - before) if np.isfinite(before) and at > before else 1.0
    return float(min((j - 1 + w) * dt, PET_CAP_S))
