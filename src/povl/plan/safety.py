"""What the safe planner is held to, from the forecasts: the leader and lag limits of the MPC's
constraints, gap acceptance and the target speed.

All in the main carriageway's Frenet frame (``s`` along, ``d`` to the left [m]). Forecasts are
``(M, H, 2)`` positions with ``(M, H, 2)`` standard deviations; ``s_expected`` ``(H,)`` is where the
EV will likely be at each horizon step (the shifted previous plan).

* **Leader**: every vehicle whose centre is ahead of the EV's now and whose predicted footprint
  overlaps, at step ``k``, the EV's lateral corridor (its own footprint, and during a lane change the
  band up to the target lane's centre). The limit of ``s_k + h u_k`` is the nearest such vehicle's rear
  less half the EV's length, the standstill gap and ``kappa sigma_s``.
* **Lag**: during a lane change (and for 2 s after the EV's centre enters the target lane), every
  target-lane vehicle whose centre is behind the EV's now: ``s_k`` must stay ahead of its front by the
  standstill gap, ``lag_time_gap`` times its predicted speed and ``kappa sigma_s``.
* **Gap acceptance** (a time-gap rule, not MOBIL's safe deceleration): the EV may change into the
  target lane when, at every horizon step at which a target-lane vehicle is predicted in that lane,
  the bumper gap ahead of the EV is at least ``d_0 + h u`` and the gap behind it at least
  ``d_0 + lag_time_gap * v_lag`` (the leader and lag constraints' own gaps, so that an accepted gap
  is one the constrained plan can keep), widened by ``kappa sigma_s``: the whole 5-s manoeuvre (the
  EV moving its speed towards the lane's at ``merge_accel``, :func:`merge_profile`), every vehicle of
  the lane in perception range.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from povl.plan.mpc import FAR, SafetyParams


@dataclass(frozen=True)
class GapRule:
    """Gap acceptance and target speed.

    Attributes:
        merge_accel: [m/s^2] the speed change towards the target lane's speed the gap is checked with.
        check_steps: horizon steps the gap is checked over (the manoeuvre's duration).
        corridor_margin: [m] added on both sides of the EV's lateral corridor.
        lane_speed_window: |s| distance [m] of target-lane vehicles whose mean speed is the target speed.
        free_speed: [m/s] target speed when the target lane is empty.
        leader_window: [m] bumper gap within which the own-lane leader caps the target speed.
        end_decel: [m/s^2] comfortable braking towards the end of the acceleration lane.
        end_margin: [m] the EV's front stops this far before the lane's end.
        abort_lag_slack: [m] a lane change whose plan needs more lag slack than this while the EV's
            centre is still in its own lane is given up (the gap has closed); the gap acceptance then
            decides afresh.
        choose_gap: while the gap is refused, choose the gap and commit time from the forecasts
            (:mod:`povl.plan.gap_choice`) and approach it; False: keep the target speed of its lane.
        approach_accels: [m/s^2] the accelerations of the approach manoeuvres the gap choice checks.
        accel_cost: [s/(m/s^2)^2] an approach acceleration ``a`` costs like a wait of ``accel_cost a^2``.
        cross_s: [s] from the commit until the EV's centre is in the target lane (its own lane's
            leader and end hold until then).
        max_approach_speed: [m/s] the fastest approach.
    """

    merge_accel: float = 1.5
    check_steps: int = 25
    corridor_margin: float = 0.3
    lane_speed_window: float = 60.0
    free_speed: float = 25.0
    leader_window: float = 50.0
    end_decel: float = 2.0
    end_margin: float = 2.0
    abort_lag_slack: float = 0.5
    choose_gap: bool = True
    approach_accels: tuple[float, ...] = (-3.0, -2.0, -1.0, 0.0, 1.0, 2.0)
    accel_cost: float = 0.5
    cross_s: float = 2.0
    max_approach_speed: float = 36.0


@dataclass
class Others:
    """The forecast vehicles as the safety rules see them.

    Attributes:
        s_now, d_now: ``(M,)`` current position [m].
        positions: ``(M, H, 2)`` predicted ``(s, d)`` [m]; sigma: ``(M, H, 2)`` standard deviations [m].
        speed: ``(M, H)`` predicted speed along the road [m/s].
        length, width: ``(M,)`` [m].
        slot: ``(M, H)`` predicted slot (lane) of each vehicle's centre.
    """

    s_now: NDArray[np.float64]
    d_now: NDArray[np.float64]
    positions: NDArray[np.float64]
    sigma: NDArray[np.float64]
    speed: NDArray[np.float64]
    length: NDArray[np.float64]
    width: NDArray[np.float64]
    slot: NDArray[np.int64]

    def take(self, rows: NDArray[np.bool_] | NDArray[np.int64]) -> Others:
        """The vehicles at ``rows`` (a boolean mask or indices over ``M``)."""
        return Others(self.s_now[rows], self.d_now[rows], self.positions[rows], self.sigma[rows], self.speed[rows],
                      self.length[rows], self.width[rows], self.slot[rows])


def predicted_speed(s_now: NDArray[np.float64], positions: NDArray[np.float64], dt: float) -> NDArray[np.float64]:
    """``(M, H)`` speed along the road [m/s] over each horizon step of ``positions`` ``(M, H, 2)``."""
    s = np.concatenate([s_now[:, None], positions[..., 0]], axis=1)
    return np.diff(s, axis=1) / dt


def leader_limit(others: Others, ev_s: float, ev_length: float, corridor: tuple[float, float],
                 safety: SafetyParams, sigma_factor: float) -> NDArray[np.float64]:
    """``(H,)`` the bound of ``s_k + h u_k`` [m] set by the nearest leader in the corridor ``(lo, hi)`` [m]
    (``FAR`` where there is none)."""
    lo, hi = corridor
    d = others.positions[..., 1]
    half_w = 0.5 * others.width[:, None]
    inside = (d + half_w > lo) & (d - half_w < hi) & (others.s_now > ev_s)[:, None]
    limit = (others.positions[..., 0] - 0.5 * (others.length[:, None] + ev_length) - safety.standstill_gap
             - sigma_factor * others.sigma[..., 0])
    return np.where(inside, limit, FAR).min(axis=0, initial=FAR)


def in_lane(others: Others, target_slot: int, band: tuple[float, float] | None, overlap: float) -> NDArray[np.bool_]:
    """``(M, H)`` whether each vehicle is predicted in the target lane at each step: its centre in
    ``target_slot``, or (given the lane's lateral ``band`` ``(lo, hi)`` [m]) its footprint reaching more
    than ``overlap`` [m] into it — a vehicle straddling the marking, changing into the lane, is in it."""
    inside = others.slot == target_slot
    if band is None:
        return inside
    lo, hi = band
    d, half = others.positions[..., 1], 0.5 * others.width[:, None]
    return inside | ((d - half < hi - overlap) & (d + half > lo + overlap))


def lag_limit(others: Others, ev_s: float, ev_length: float, target_slot: int, safety: SafetyParams,
              sigma_factor: float, band: tuple[float, float] | None = None, overlap: float = 0.3
              ) -> NDArray[np.float64]:
    """``(H,)`` the lower bound of ``s_k`` [m] set by the target lane's lag vehicles (``-FAR``: none); with
    the lane's ``band``, a vehicle straddling into it counts (:func:`in_lane`)."""
    behind = in_lane(others, target_slot, band, overlap) & (others.s_now < ev_s)[:, None]
    limit = (others.positions[..., 0] + 0.5 * (others.length[:, None] + ev_length) + safety.standstill_gap
             + safety.lag_time_gap * np.maximum(others.speed, 0.0) + sigma_factor * others.sigma[..., 0])
    return np.where(behind, limit, -FAR).max(axis=0, initial=-FAR)


def gap_accepted(others: Others, ev_s: float, s_expected: NDArray[np.float64], ev_length: float,
                 target_slot: int, rule: GapRule, safety: SafetyParams, sigma_factor: float, dt: float,
                 band: tuple[float, float] | None = None) -> bool:
    """Whether every target-lane vehicle (with the lane's ``band``: every one reaching into it,
    :func:`in_lane`) leaves the gaps of the leader and lag constraints over ``rule.check_steps`` steps
    of the manoeuvre ``s_expected`` ``(H,)``."""
    if len(others.s_now) == 0:
        return True
    inside = in_lane(others, target_slot, band, rule.corridor_margin)
    inside[:, rule.check_steps:] = False
    ev_speed = np.diff(np.concatenate([[ev_s], s_expected])) / dt
    half = 0.5 * (others.length[:, None] + ev_length)
    margin = sigma_factor * others.sigma[..., 0]
    s_other = others.positions[..., 0]
    ahead = (others.s_now > ev_s)[:, None]
    gap_ahead = s_other - s_expected[None, :] - half - margin
    gap_behind = s_expected[None, :] - s_other - half - margin
    need_ahead = (safety.standstill_gap + safety.time_headway * np.maximum(ev_speed, 0.0))[None, :]
    need_behind = safety.standstill_gap + safety.lag_time_gap * np.maximum(others.speed, 0.0)
    short = np.where(ahead, gap_ahead < need_ahead, gap_behind < need_behind)
    return not bool((inside & short).any())


def target_speed(others: Others, ev_s: float, ev_speed: float, ev_length: float,
                 corridor: tuple[float, float] | None, target_slot: int, lane_end: float | None,
                 rule: GapRule, desired: float | None = None) -> float:
    """Target speed [m/s]: ``desired``, or (``None``) the target lane's mean speed nearby (``free_speed``
    if empty), capped by the speed of the leader in ``corridor`` when it is within ``leader_window``
    (``None``: no cap) and, while the EV must stay on the acceleration lane, by the speed from which it
    stops at ``end_decel`` before the lane's end."""
    near = (others.slot[:, 0] == target_slot) & (np.abs(others.s_now - ev_s) <= rule.lane_speed_window)
    speed = float(others.speed[near, 0].mean()) if near.any() else rule.free_speed
    if desired is not None:
        speed = desired
    if corridor is None:
        return max(speed if lane_end is None else min(speed, _stopping_speed(ev_s, ev_length, lane_end, rule)), 0.0)
    lo, hi = corridor
    d = others.d_now
    in_corridor = (d + 0.5 * others.width > lo) & (d - 0.5 * others.width < hi)
    gap = others.s_now - ev_s - 0.5 * (others.length + ev_length)
    leaders = in_corridor & (others.s_now > ev_s) & (gap <= rule.leader_window)
    if leaders.any():
        speed = min(speed, float(others.speed[leaders, :5].mean(axis=1)[np.argmin(gap[leaders])]))
    if lane_end is not None:
        speed = min(speed, _stopping_speed(ev_s, ev_length, lane_end, rule))
    return max(speed, 0.0)


def _stopping_speed(ev_s: float, ev_length: float, lane_end: float, rule: GapRule) -> float:
    """The speed [m/s] from which the EV stops at ``end_decel`` with its front ``end_margin`` before ``lane_end``."""
    room = max(lane_end - rule.end_margin - ev_s - 0.5 * ev_length, 0.0)
    return float(np.sqrt(2.0 * rule.end_decel * room))


def speed_towards(speed: float | NDArray[np.float64], target: float | NDArray[np.float64],
                  rate: float | NDArray[np.float64], t: float | NDArray[np.float64]) -> NDArray[np.float64]:
    """[m/s] ``speed`` moved towards ``target`` at ``rate`` [m/s^2] for ``t`` [s], never below 0
    (broadcast over all four)."""
    return np.maximum(speed + np.clip(np.subtract(target, speed), -np.multiply(rate, t), np.multiply(rate, t)), 0.0)


def merge_profile(ev_s: float, ev_speed: float, lane_speed: float, accel: float, dt: float,
                  horizon: int) -> NDArray[np.float64]:
    """``(horizon,)`` positions [m] of a merge that moves the EV's speed towards ``lane_speed`` at
    ``accel`` [m/s^2] (the manoeuvre the gap is checked for)."""
    speeds = speed_towards(ev_speed, lane_speed, accel, dt * np.arange(1, horizon + 1))
    return ev_s + np.cumsum(speeds) * dt


def corridor_of(ev_d: float, target_y: float, ev_width: float, margin: float) -> tuple[float, float]:
    """``(lo, hi)`` [m]: the lateral band from the EV's footprint to its target's, with ``margin``."""
    return min(ev_d, target_y) - 0.5 * ev_width - margin, max(ev_d, target_y) + 0.5 * ev_width + margin
