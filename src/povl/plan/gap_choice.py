"""Which gap of the target lane the EV goes for, and when it commits: chosen from the forecasts.

While the EV is on its own lane and not committed, every candidate manoeuvre is checked against the
forecasts over the horizon: keep a constant acceleration ``a`` (one of ``GapRule.approach_accels``)
for ``c`` steps, then commit and move the speed towards the target lane's at ``merge_accel`` (for
``c = 0`` that is the 5-s merge profile of the gap acceptance). The vehicles of the target lane the
EV is behind at the commit are its leaders and the others its lag vehicles, so each manoeuvre picks
one gap; it is feasible when, from the commit on, every target-lane vehicle leaves the gap
acceptance's leader and lag gaps (widened by ``kappa sigma``), and, until its centre has crossed into
the target lane (``cross_s`` after the commit), the EV keeps the headway to its own lane's leader and
stops short of the lane's end. Of the feasible ones the cheapest is chosen: ``t_c + accel_cost a^2``
[s] — the earliest commit, a hard speed change costing like a wait.

* ``c = 0`` feasible is exactly the gap acceptance (:func:`~povl.plan.merge_planner.accepts_gap`):
  the EV commits now, and the oracle of :mod:`povl.closed_loop.decisions` stays the planner's rule;
* otherwise the chosen manoeuvre's speed at its commit becomes the MPC's target speed, so that the
  EV drops back behind a vehicle beside it or moves ahead of one, towards the gap the forecasts say
  will open, instead of holding the lane's speed alongside a closed one;
* no feasible manoeuvre: the EV keeps the target speed it has without the gap choice (the mean
  speed of its own lane's vehicles nearby, ``free_speed`` with none, capped by its leader and the
  lane's end) and waits.

The candidates' commit steps stop where less than ``cross_s`` of the horizon would be left to check
them; a commit planned later is re-chosen as the horizon moves on.

All in the main carriageway's Frenet frame (``s`` along the road [m]).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from povl.plan.mpc import MPCParams
from povl.plan.safety import GapRule, Others, in_lane


@dataclass(frozen=True)
class GapPlan:
    """The chosen manoeuvre.

    Attributes:
        commit_step: horizon steps until the EV commits (0: now; -1: no feasible manoeuvre).
        accel: [m/s^2] its acceleration until the commit.
        speed: [m/s] its speed at the commit (the approach's target speed).
        cost: ``t_c + accel_cost a^2`` [s] (inf when none is feasible).
    """

    commit_step: int
    accel: float
    speed: float
    cost: float

    @property
    def feasible(self) -> bool:
        """A manoeuvre was found."""
        return self.commit_step >= 0


def approach_profiles(ev_s: float, ev_speed: float, lane_speed: float, accels: NDArray[np.float64],
                      commit_steps: NDArray[np.int64], merge_accel: float, max_speed: float, dt: float,
                      horizon: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(N, horizon)`` positions [m] and speeds [m/s] of the ``N`` candidates (``accels`` and
    ``commit_steps``, both ``(N,)``) at horizon steps 1..``horizon``: acceleration ``a`` (speed within
    ``[0, max_speed]``) until step ``c``, then the speed moves towards ``lane_speed`` at ``merge_accel``."""
    t = dt * np.arange(1, horizon + 1)[None, :]
    t_commit = dt * commit_steps[:, None]
    approach = np.clip(ev_speed + accels[:, None] * np.minimum(t, t_commit), 0.0, max_speed)
    at_commit = np.clip(ev_speed + accels[:, None] * t_commit, 0.0, max_speed)
    after = np.maximum(t - t_commit, 0.0)
    change = np.clip(lane_speed - at_commit, -merge_accel * after, merge_accel * after)
    speeds = np.where(t <= t_commit, approach, np.maximum(at_commit + change, 0.0))
    return ev_s + np.cumsum(speeds, axis=1) * dt, speeds


def later_commits(others: Others, state: NDArray[np.float64], lane_speed: float, lead: NDArray[np.float64],
                  rule: GapRule, mpc: MPCParams, sigma_factor: float, target_slot: int,
                  band: tuple[float, float] | None) -> GapPlan:
    """The cheapest feasible manoeuvre that commits 1 or more steps from now (module docstring), for an
    EV in ``state`` ``(6,)``; ``lead`` ``(H,)`` bounds ``s_k + h u_k`` in its own lane (its leader and the
    lane's end, :func:`~povl.plan.safety.leader_limit`)."""
    dt, horizon, safety, length = mpc.dt, mpc.horizon, mpc.safety, mpc.vehicle.length
    cross = round(rule.cross_s / dt)
    steps = np.arange(1, max(horizon - cross, 1) + 1)
    accels = np.asarray(rule.approach_accels, float)
    a = np.repeat(accels, len(steps))
    c = np.tile(steps, len(accels))
    s_ev, v_ev = approach_profiles(float(state[0]), float(state[1]), lane_speed, a, c, rule.merge_accel,
                                   rule.max_approach_speed, dt, horizon)
    k = np.arange(horizon)[None, :]
    cols = np.arange(len(c))
    # until the centre has crossed: the own lane's leader and the lane's end
    before_cross = k < (c + cross)[:, None]
    own_lane_ok = ~(before_cross & (s_ev + safety.time_headway * v_ev > lead[None, :])).any(axis=1)
    ok = own_lane_ok
    if len(others.s_now):
        inside = in_lane(others, target_slot, band, rule.corridor_margin)  # (M, H)
        s_other = others.positions[..., 0]
        ahead = s_other[:, c - 1] > s_ev[cols, c - 1][None, :]  # (M, N): leaders of each candidate's gap
        half = 0.5 * (others.length[:, None] + length)
        margin = sigma_factor * others.sigma[..., 0]
        gap_ahead = (s_other - margin - half)[:, None, :] - s_ev[None]  # (M, N, H)
        gap_behind = s_ev[None] - (s_other + margin + half)[:, None, :]
        need_ahead = (safety.standstill_gap + safety.time_headway * v_ev)[None]
        need_behind = (safety.standstill_gap + safety.lag_time_gap * np.maximum(others.speed, 0.0))[:, None, :]
        short = np.where(ahead[..., None], gap_ahead < need_ahead, gap_behind < need_behind)
        checked = (k >= c[:, None]) & (k < (c + rule.check_steps)[:, None])  # (N, H)
        ok = ok & ~(short & inside[:, None, :] & checked[None]).any(axis=(0, 2))
    cost = c * dt + rule.accel_cost * a**2
    if not ok.any():
        return GapPlan(-1, 0.0, float(state[1]), np.inf)
    best = int(np.flatnonzero(ok)[np.argmin(cost[ok])])
    speed = float(np.clip(state[1] + a[best] * c[best] * dt, 0.0, rule.max_approach_speed))
    return GapPlan(int(c[best]), float(a[best]), speed, float(cost[best]))
