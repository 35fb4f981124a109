"""Which gap of the target lane the EV goes for, and when it commits: chosen from the forecasts.

While the EV is on its own lane and not committed, every candidate manoeuvre is checked against the
forecasts over the horizon: keep a constant acceleration ``a`` (one of ``GapRule.approach_accels``)
for ``c`` steps, then commit and move the speed towards the target lane's at ``merge_accel`` (for
``c = 0`` that is the 5-s merge profile of the gap acceptance); or keep to the target speed the EV
has without the gap choice (moving towards it at ``merge_accel``) and commit after ``c`` steps. The
vehicles of the target lane the EV is behind at the commit are its leaders and the others its lag
vehicles, so each manoeuvre picks one gap; it is feasible when, from the commit on, every
target-lane vehicle leaves the gap acceptance's leader and lag gaps (widened by ``kappa sigma``),
and, until its centre has crossed into the target lane (``cross_s`` after the commit), the EV keeps
the headway to its own lane's leader, stops short of the lane's end and leaves its own lane's
followers the lag gap (an approach that brakes in front of a car on the acceleration lane is no way
to a gap: planner version 12 braked to 3 m/s there and a replayed car ran into it). Of the feasible
ones the cheapest is chosen: ``t_c + accel_cost a^2`` [s] — the earliest commit, a hard speed change
costing like a wait; keeping to the speed it has without the gap choice costs its wait alone and
wins a tie, so the EV leaves that speed only for a commit that is earlier by more than the speed
change costs (planner version 13 had no such candidate: its approaches left that speed for commits
that the MPC, following their profiles loosely, did not reach, and on the default scenarios it
merged less than the fixed rule with every forecaster).

* ``c = 0`` feasible is exactly the gap acceptance (:func:`~povl.plan.merge_planner.accepts_gap`):
  the EV commits now, and the oracle of :mod:`povl.closed_loop.decisions` stays the planner's rule;
* keeping to that speed: the MPC is given the target speed it has without the gap choice;
* otherwise the MPC follows the chosen manoeuvre's speeds over the horizon (its approach, then the
  merge's speed change), so that the EV drops back behind a vehicle beside it or moves ahead of one,
  towards the gap the forecasts say will open, instead of holding the lane's speed alongside a
  closed one (planner version 12 gave the MPC the speed at the commit alone, which it approached
  at its own pace: the EV missed the state the commit was checked for);
* no feasible manoeuvre: the EV keeps the target speed it has without the gap choice (the mean
  speed of its own lane's vehicles nearby, ``free_speed`` with none, capped by its leader and the
  lane's end) and waits.

Every candidate's gap is checked for the gap acceptance's ``check_steps`` from its commit, as the
commit itself will be: beyond the forecasts' horizon they are continued at their last step's velocity
(σ growing at its last step's rate, :func:`continued`). Checked only to the horizon's end, a late
commit looked feasible because the lag vehicle closing in after it was never looked at; the EV
braked towards it, the commit receded as the horizon moved on, and it ended standing at the lane's
end (planner version 12). The candidates' commit steps stop where less than ``cross_s`` of the
horizon would be left for the own-lane check; a commit planned later is re-chosen as the horizon
moves on.

All in the main carriageway's Frenet frame (``s`` along the road [m]).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from povl.plan.mpc import MPCParams
from povl.plan.safety import GapRule, Others, in_lane, speed_towards


@dataclass(frozen=True)
class GapPlan:
    """The chosen manoeuvre.

    Attributes:
        commit_step: horizon steps until the EV commits (0: now; -1: no feasible manoeuvre).
        accel: [m/s^2] its acceleration until the commit.
        speed: [m/s] its speed at the commit (the approach's target speed).
        cost: ``t_c + accel_cost a^2`` [s] (inf when none is feasible).
        profile: ``(H,)`` [m/s] its speeds at horizon steps 1..H (the approach, then the merge's speed
            change), which the MPC follows; empty when none is feasible.
        holds_speed: the EV keeps to the target speed it has without the gap choice until the commit
            (``accel`` unused): it plans as without the gap choice.
    """

    commit_step: int
    accel: float
    speed: float
    cost: float
    profile: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    holds_speed: bool = False

    @property
    def feasible(self) -> bool:
        """A manoeuvre was found."""
        return self.commit_step >= 0


def approach_profiles(ev_s: float, ev_speed: float, lane_speed: float, accels: NDArray[np.float64],
                      commit_steps: NDArray[np.int64], merge_accel: float, max_speed: float, dt: float,
                      horizon: int, follows: NDArray[np.bool_] | None = None, hold_speed: float | None = None
                      ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(N, horizon)`` positions [m] and speeds [m/s] of the ``N`` candidates (``accels`` and
    ``commit_steps``, both ``(N,)``) at horizon steps 1..``horizon``: acceleration ``a`` (speed within
    ``[0, max_speed]``) until step ``c``, then the speed moves towards ``lane_speed`` at ``merge_accel``.
    A candidate with ``follows`` ``(N,)`` set moves its speed towards ``hold_speed`` (default
    ``lane_speed``) at ``merge_accel`` until it commits (its ``a`` unused), then as the others."""
    t = dt * np.arange(1, horizon + 1)[None, :]
    t_commit = dt * commit_steps[:, None]
    # a constant acceleration a kept within [0, max_speed] is a speed change at |a| towards max_speed or 0
    target = np.where(accels > 0.0, max_speed, 0.0)
    rate = np.abs(accels)
    if follows is not None:
        target = np.where(follows, lane_speed if hold_speed is None else hold_speed, target)
        rate = np.where(follows, merge_accel, rate)
    target, rate = target[:, None], rate[:, None]
    approach = speed_towards(ev_speed, target, rate, np.minimum(t, t_commit))
    at_commit = speed_towards(ev_speed, target, rate, t_commit)
    after = speed_towards(at_commit, lane_speed, merge_accel, np.maximum(t - t_commit, 0.0))
    speeds = np.where(t <= t_commit, approach, after)
    return ev_s + np.cumsum(speeds, axis=1) * dt, speeds


def continued(others: Others, steps: int) -> Others:
    """``others`` with their forecasts ``(M, H, ...)`` continued for ``steps`` more steps: positions at
    the last step's velocity, speeds and lane slots held, σ growing at its last step's rate."""
    if steps <= 0 or others.positions.shape[1] < 2:
        return others
    j = np.arange(1, steps + 1)[None, :, None]
    last, before = others.positions[:, -1:], others.positions[:, -2:-1]
    sigma_last = others.sigma[:, -1:]
    growth = np.maximum(sigma_last - others.sigma[:, -2:-1], 0.0)
    return replace(others, positions=np.concatenate([others.positions, last + (last - before) * j], axis=1),
                   sigma=np.concatenate([others.sigma, sigma_last + growth * j], axis=1),
                   speed=np.concatenate([others.speed, np.repeat(others.speed[:, -1:], steps, axis=1)], axis=1),
                   slot=np.concatenate([others.slot, np.repeat(others.slot[:, -1:], steps, axis=1)], axis=1))


def later_commits(others: Others, state: NDArray[np.float64], lane_speed: float, lead: NDArray[np.float64],
                  rule: GapRule, mpc: MPCParams, sigma_factor: float, target_slot: int,
                  band: tuple[float, float] | None, hold_speed: float | None = None) -> GapPlan:
    """The cheapest feasible manoeuvre that commits 1 or more steps from now (module docstring), for an
    EV in ``state`` ``(6,)`` on the lane right of ``target_slot``; ``lead`` ``(H,)`` bounds ``s_k + h u_k``
    in that lane (its leader and the lane's end, :func:`~povl.plan.safety.leader_limit`); ``hold_speed``
    [m/s] is the target speed the EV keeps without the gap choice (default ``lane_speed``), which the
    first candidates keep to until their commit."""
    dt, horizon, safety, length = mpc.dt, mpc.horizon, mpc.safety, mpc.vehicle.length
    cross = round(rule.cross_s / dt)
    steps = np.arange(1, max(horizon - cross, 1) + 1)
    # the first candidates keep to the speed the EV keeps without the gap choice: on an equal cost
    # they win, so that the EV leaves that speed only for an earlier commit
    accels = np.concatenate([[0.0], np.asarray(rule.approach_accels, float)])
    a = np.repeat(accels, len(steps))
    c = np.tile(steps, len(accels))
    follows = np.arange(len(c)) < len(steps)
    checked_to = max(int(steps[-1]) + rule.check_steps, horizon)  # the last candidate's gap checked as a commit's
    s_ev, v_ev = approach_profiles(float(state[0]), float(state[1]), lane_speed, a, c, rule.merge_accel,
                                   rule.max_approach_speed, dt, checked_to, follows, hold_speed)
    k = np.arange(checked_to)[None, :]
    cols = np.arange(len(c))
    # until the centre has crossed (within the horizon): the own lane's leader and the lane's end
    before_cross = k[:, :horizon] < (c + cross)[:, None]
    too_close = s_ev[:, :horizon] + safety.time_headway * v_ev[:, :horizon] > lead[None, :]
    ok = ~(before_cross & too_close).any(axis=1)
    if len(others.s_now):
        others = continued(others, checked_to - others.positions.shape[1])
        inside = in_lane(others, target_slot, band, rule.corridor_margin)  # (M, checked_to)
        follower = ((others.slot == target_slot - 1) & (others.s_now < float(state[0]))[:, None])[:, :horizon]
        # only the target lane's vehicles and the own lane's followers can rule a candidate out
        relevant = inside.any(axis=1) | follower.any(axis=1)
        others, inside, follower = others.take(relevant), inside[relevant], follower[relevant]
        s_other = others.positions[..., 0]
        half = 0.5 * (others.length[:, None] + length)
        margin = sigma_factor * others.sigma[..., 0]
        need_behind = (safety.standstill_gap + safety.lag_time_gap * np.maximum(others.speed, 0.0))[:, None, :]
        # until the centre has crossed: the own lane's followers keep the lag gap behind the EV
        gap_follower = s_ev[None, :, :horizon] - (s_other + margin + half)[:, None, :horizon]
        tailgated = (gap_follower < need_behind[..., :horizon]) & follower[:, None, :] & before_cross[None]
        ok = ok & ~tailgated.any(axis=(0, 2))
        ahead = s_other[:, c - 1] > s_ev[cols, c - 1][None, :]  # (M, N): leaders of each candidate's gap
        gap_ahead = (s_other - margin - half)[:, None, :] - s_ev[None]  # (M, N, checked_to)
        gap_behind = s_ev[None] - (s_other + margin + half)[:, None, :]
        need_ahead = (safety.standstill_gap + safety.time_headway * v_ev)[None]
        short = np.where(ahead[..., None], gap_ahead < need_ahead, gap_behind < need_behind)
        checked = (k >= c[:, None]) & (k < (c + rule.check_steps)[:, None])  # (N, checked_to)
        ok = ok & ~(short & inside[:, None, :] & checked[None]).any(axis=(0, 2))
    cost = c * dt + rule.accel_cost * a**2
    if not ok.any():
        return GapPlan(-1, 0.0, float(state[1]), np.inf)
    best = int(np.flatnonzero(ok)[np.argmin(cost[ok])])
    speed = float(v_ev[best, c[best] - 1])
    return GapPlan(int(c[best]), float(a[best]), speed, float(cost[best]), v_ev[best, :horizon].copy(),
                   bool(follows[best]))
