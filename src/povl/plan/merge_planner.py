"""The merge planner: from what the EV perceives and forecasts to the decision and the MPC's plan.

One :class:`MergePlanner` drives one EV through one merge at a time (:meth:`MergePlanner.reset` per
scenario, then one :meth:`MergePlanner.plan` per 0.2-s step); it needs no world, only a
:class:`PlannerInput` per step. Each step it

1. decides whether the EV is committed to the target lane (main lane 1): committed once its centre
   is there; given up while still in its own lane when the previous plan needed more lag slack than
   ``gap.abort_lag_slack`` (the gap closed); otherwise the gap acceptance decides
   (:func:`~povl.plan.safety.gap_accepted`, along the 5-s merge profile). In the paper's mode it is
   always committed: the paper's planner tracks the target lane's centre from the start, with no
   gap acceptance (and so no lane end as an obstacle). While the gap is refused, the gap choice
   (:mod:`povl.plan.gap_choice`) picks from the forecasts the gap of the target lane and the commit
   time the EV goes for, and its approach speed becomes the target speed;
2. picks the target slot and its centre line, the EV's lateral corridor, and during a lane change
   (and for ``cut_in_s`` after its centre enters the target lane) the lag limit, capped at the
   farthest the EV can reach (:func:`reachable_s`): a lag vehicle that closes in faster than the EV
   can accelerate made the limit unreachable by metres, and the soft constraint's slack (cost
   ``w (e + e^2)``, some 10^5 at 10 m) swamped the rest of the cost, so that the plans' lateral
   part swung from step to step and the EV drifted back out of the lane it had entered; the
   shortfall still counts as the slack that gives a merge up;
3. treats the acceleration lane's end as a standing obstacle while the EV is on it and not committed;
4. hands the ``mpc.max_obstacles`` nearest vehicles within ``obstacle_range`` to the MPC's field (in
   the safe mode only those ahead of the EV or alongside it: some part of them level with or ahead
   of its rear bumper) and every perceived vehicle to the leader and lag limits, and plans.

Why the safe mode's field leaves out the vehicles behind: the field is a soft cost, and a follower
forecast to close in sweeps its field over the EV's position, so the cheapest plan was to brake and
let it pass through (one step at the field's peak instead of many at its flank), with a wide σ all
the more; the lag limit (a hard constraint with slack) is what keeps the EV clear of a vehicle
behind it during a lane change, and in its own lane the vehicle behind is the one that must keep
its distance. The paper's mode keeps the paper's field of every nearby vehicle.

All in the main carriageway's Frenet frame (``s`` along, ``d`` to the left [m]).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from povl.plan.contingency import SHARED_STEPS, WAY_OUT_WEIGHT, LagSplit, ModeForecast, split_lag
from povl.plan.gap_choice import GapPlan, later_commits
from povl.plan.mpc import Branch, BranchPlan, MPCParams, MPCPlanner, PlanResult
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
from povl.road import MERGE_SLOT, RoadModel

LANE_END_RESOLUTION_M = 0.5  # [m] sampling of the acceleration lane's width


@dataclass(frozen=True)
class MergePlannerParams:
    """The merge planner's settings.

    Attributes:
        obstacle_range: centre distance [m] within which a vehicle enters the MPC's field (the
            ``mpc.max_obstacles`` nearest of them).
        cut_in_s: [s] after the EV's centre enters the target lane its lane change still counts (the
            lag limit holds).
        field_sigma_cap: [m] with calibrated margins, the most the field's reach grows by a forecast's σ
            (the margins keep the EV clear; the field keeps to the mean).
        gap: gap acceptance and target speed; mpc: the MPC's parameters.
    """

    obstacle_range: float = 80.0
    cut_in_s: float = 2.0
    field_sigma_cap: float = 2.0
    gap: GapRule = field(default_factory=GapRule)
    mpc: MPCParams = field(default_factory=MPCParams)


@dataclass(frozen=True)
class PlannerInput:
    """What the planner is given at one step; ``M`` perceived vehicles, nearest first.

    Attributes:
        state: ``(6,)`` EV state ``[s, u, d, v, psi, psi_dot]`` [m, m/s, rad, rad/s].
        previous_control: ``(2,)`` the input applied over the last step: force [N], steering [rad].
        s, d: ``(M,)`` the perceived vehicles' positions now [m].
        length, width: ``(M,)`` their size [m].
        positions: ``(M, H, 2)`` their forecast ``(s, d)`` [m] at horizon steps 1..H.
        sigma: ``(M, H, 2)`` the forecast's standard deviations [m].
        margin: ``(M, H, 2)`` calibrated safety margins [m] (:mod:`povl.closed_loop.margins`): the
            constraints and the gap acceptance keep ``kappa * margin`` and the field's reach grows by
            ``kappa * sigma`` capped at ``field_sigma_cap``; ``None``: both take ``kappa * sigma``.
        modes: a K-mode forecast of the same vehicles (``positions`` and ``sigma`` are then its
            moment-matched forecast): the planner keeps a way out of a lane change against the lag
            vehicle's non-yielding modes (:mod:`povl.plan.contingency`); ``None``: one forecast.
    """

    state: NDArray[np.float64]
    previous_control: NDArray[np.float64]
    s: NDArray[np.float64]
    d: NDArray[np.float64]
    length: NDArray[np.float64]
    width: NDArray[np.float64]
    positions: NDArray[np.float64]
    sigma: NDArray[np.float64]
    margin: NDArray[np.float64] | None = None
    modes: ModeForecast | None = None


@dataclass(frozen=True)
class PlannerOutput:
    """The planner's decision and plan at one step.

    Attributes:
        result: the MPC's result (its ``control`` is the input to apply now).
        committed: the EV goes for the target lane; changing: it is changing lanes (the lag limit holds).
        target_slot: the lane slot it keeps to or changes into; ev_slot: the slot of its centre now.
        signal_left: its left blinker is on (changing lanes, centre still in its own lane).
        gap_checked: the gap acceptance decided this step's ``committed`` (the EV in its own lane, not
            committed before, not just given up).
        commit_in_s: [s] when the gap choice plans to commit (0: now; NaN: no gap was checked, or no
            feasible manoeuvre).
        way_out: whether the contingency plan kept a way out of the lane change (``None``: no
            contingency was planned this step); branch_plan: that plan's branches (the merge, the way
            out), or ``None``.
    """

    result: PlanResult
    committed: bool
    changing: bool
    target_slot: int
    ev_slot: int
    signal_left: bool
    gap_checked: bool = False
    commit_in_s: float = float("nan")
    way_out: bool | None = None
    branch_plan: BranchPlan | None = None


def lane_end_s(road: RoadModel, ramp: str, ev_width: float, margin: float) -> float:
    """``s`` [m] where the acceleration lane of ``ramp`` stops being wide enough for the EV: its last
    point at least the EV's width plus ``margin`` on each side wide (a lane that tapers to nothing
    ends, for the EV, where its body would start to stick out). A ramp without a lane range of that
    name: the first joining ramp with one."""
    ramps = [r for r in road.ramps if r.name == ramp and r.lane_range is not None]
    if not ramps:
        ramps = [r for r in road.ramps if r.joins and r.lane_range is not None]
    start, end = ramps[0].lane_range  # type: ignore[misc]
    s = np.linspace(start, end, max(int((end - start) / LANE_END_RESOLUTION_M), 2))
    width = road.boundary_d(MERGE_SLOT + 1, s) - road.boundary_d(MERGE_SLOT, s)
    wide = np.flatnonzero(width >= ev_width + 2.0 * margin)
    return float(s[wide[-1]]) if len(wide) else float(end)


class MergePlanner:
    """The EV's merge decision and MPC, with the state they carry from step to step."""

    def __init__(self, params: MergePlannerParams | None = None) -> None:
        self.params = params or MergePlannerParams()
        self.mpc = MPCPlanner(self.params.mpc)
        self._road: RoadModel | None = None
        self.lane_end = np.inf
        self._slots: list[int] = []
        self._committed = False
        self._last: PlanResult | None = None
        self._lag_short = 0.0
        self._branching: MPCPlanner | None = None  # the two-branch problem, built when first needed
        self._branched = False  # the last plan was a contingency plan

    def reset(self, road: RoadModel, ramp: str) -> None:
        """Start a new merge on ``road`` from the acceleration lane of ``ramp``."""
        self._road = road
        self.lane_end = lane_end_s(road, ramp, self.params.mpc.vehicle.width, self.params.gap.corridor_margin)
        self.mpc.reset()
        if self._branching is not None:
            self._branching.reset()
        self._slots, self._committed, self._last = [], False, None
        self._lag_short = 0.0  # [m] how far the last plan fell short of the lag limit
        self._branched = False

    def others(self, given: PlannerInput) -> Others:
        """The perceived vehicles as the safety rules take them."""
        return others_of(self._require_road(), given, self.params.mpc.dt)

    def time_in_lane_s(self) -> float:
        """Seconds since the EV's centre last changed slot (inf when it has not since :meth:`reset`)."""
        return time_in_lane_s(self._slots, self.params.mpc.dt)

    def plan(self, given: PlannerInput) -> PlannerOutput:
        """Decide and plan one step from ``given``; the result's ``plan_time_s`` is this whole call's wall
        time (decision, gap choice, limits and the MPC). With a K-mode forecast a lane change still
        on the EV's own lane is planned with a way out (:mod:`povl.plan.contingency`)."""
        start = time.perf_counter()
        p, road = self.params, self._require_road()
        mpc, vehicle, x = p.mpc, p.mpc.vehicle, given.state
        self._slots.append(int(road.slot_of(x[:1], x[2:3])[0]))
        others = self.others(given)
        field_sigma = given.sigma
        if given.margin is not None:  # the margins replace sigma in the constraints; the field's reach is capped
            others = replace(others, sigma=given.margin)
            field_sigma = np.minimum(given.sigma, p.field_sigma_cap / max(mpc.sigma_factor, 1e-9))
        s_ahead = self.mpc.expected_longitudinal(x)
        ev_slot = self._slots[-1]
        aborted = False
        if ev_slot > MERGE_SLOT:
            self._committed = True
        elif self._committed and self._lag_short > p.gap.abort_lag_slack:
            self._committed, aborted = False, True  # the gap closed before the EV's centre left its lane
        gap_checked = mpc.safe and not self._committed and not aborted and ev_slot <= MERGE_SLOT
        if not mpc.safe:  # the paper's planner has no gap acceptance: it always heads for the target lane
            self._committed = True
        elif gap_checked:
            self._committed = accepts_gap(others, x, p, mpc.sigma_factor, road)
        committed = self._committed
        target_slot = MERGE_SLOT + 1 if committed else MERGE_SLOT
        s0 = np.array([x[0]])
        target_y = float(0.5 * (road.boundary_d(target_slot, s0) + road.boundary_d(target_slot + 1, s0))[0])
        corridor = corridor_of(float(x[2]), target_y, vehicle.width, p.gap.corridor_margin)
        before_end = self.lane_end if (ev_slot == MERGE_SLOT and not committed) else None
        lead = leader_limit(others, x[0], vehicle.length, corridor, mpc.safety, mpc.sigma_factor)
        if before_end is not None:  # the lane's end is a standing obstacle
            lead = np.minimum(lead, before_end - p.gap.end_margin - 0.5 * vehicle.length)
        changing = committed and (ev_slot == MERGE_SLOT or self.time_in_lane_s() < p.cut_in_s)
        band = target_band(road, float(x[0]))
        lag = (lag_limit(others, x[0], vehicle.length, target_slot, mpc.safety, mpc.sigma_factor, band,
                         p.gap.corridor_margin) if changing else None)
        lag_short = 0.0
        if lag is not None:  # a bound beyond the EV's reach is its reach: the shortfall stays known
            reach = reachable_s(x, given.previous_control, mpc)
            lag_short = float(np.max(lag - reach, initial=0.0))
            lag = np.minimum(lag, reach)
        held_speed = target_speed(others, x[0], float(x[1]), vehicle.length, corridor, target_slot, before_end, p.gap)
        approach: GapPlan | None = None
        if gap_checked and not committed and p.gap.choose_gap:
            approach = later_commits(others, x, self._lane_speed(others, x), lead, p.gap, mpc, mpc.sigma_factor,
                                     MERGE_SLOT + 1, band, held_speed)
        speed: float | NDArray[np.float64] = held_speed
        if approach is not None and approach.feasible and not approach.holds_speed:
            # follow the approach, capped by the leader and the lane's end
            cap = target_speed(others, x[0], float(x[1]), vehicle.length, corridor, target_slot, before_end, p.gap,
                               np.inf)
            speed = np.minimum(approach.profile, cap)
        commit_in_s = (0.0 if committed else approach.commit_step * mpc.dt
                       if approach is not None and approach.feasible else np.nan) if gap_checked else np.nan
        near = np.hypot(others.s_now - x[0], others.d_now - x[2]) <= p.obstacle_range
        if mpc.safe:  # a vehicle behind is held off by the lag limit; its field only drew the EV back
            near &= others.s_now + 0.5 * others.length >= x[0] - 0.5 * vehicle.length
        field_rows = np.flatnonzero(near)[: mpc.max_obstacles]
        bounds = np.stack([road.boundary_d(0, s_ahead), road.boundary_d(road.n_slots, s_ahead)], axis=1)
        # the EV keeps to its lane, and during a lane change to its lane and the target lane
        low, high = (MERGE_SLOT, max(ev_slot, target_slot)) if changing else (ev_slot, ev_slot)
        low, high = max(low, 0), min(high, road.n_slots - 1)
        lanes = np.stack([road.boundary_d(low, s_ahead), road.boundary_d(high + 1, s_ahead)], axis=1)
        markings = [float(road.boundary_d(i, s0)[0]) for i in range(1, road.n_slots)]
        merge = Branch(given.positions[field_rows], target_y, speed,
                       np.stack([others.length, others.width], axis=1)[field_rows], field_sigma[field_rows],
                       lead, lag, changing, lanes)
        split = (self._lag_split(given.modes, others, x) if given.modes is not None and mpc.safe and changing
                 and ev_slot == MERGE_SLOT else None)
        way_out: bool | None = None
        plan: BranchPlan | None = None
        if split is None:
            if self._branched:  # back to one forecast: continue along the plan being executed
                self.mpc.take_warm_start(self._require_branching())
                self._branched = False
            result = self.mpc.plan_branches(x, given.previous_control, [merge], markings, bounds,
                                            road.main_path.curvature_at).result
        else:
            branching = self._require_branching()
            if not self._branched:
                branching.take_warm_start(self.mpc)
                self._branched = True
            yields, escape, uncapped_lag = self._contingency(split, merge, others, x, given.previous_control, road)
            plan = branching.plan_branches(x, given.previous_control, [yields, escape], markings, bounds,
                                           road.main_path.curvature_at)
            result = plan.result
            escape_slack = plan.stopping_leader_slack_m[1]
            way_out = bool(np.isfinite(escape_slack) and escape_slack <= mpc.safety.failsafe_slack)
            # the merge is planned for the yielding modes: their lag limit is the one that can close the gap
            lag_short = self._lag_shortfall(uncapped_lag, x, given.previous_control)
        result = replace(result, plan_time_s=time.perf_counter() - start)
        self._last = result
        self._lag_short = max(lag_short, float(result.slack_m[1]))
        return PlannerOutput(result, committed, changing, target_slot, ev_slot,
                             bool(changing and ev_slot <= MERGE_SLOT), gap_checked, float(commit_in_s), way_out,
                             plan)

    @property
    def contingency_ready(self) -> bool:
        """Whether the two-branch problem is built (:meth:`prepare_contingency`)."""
        return self._branching is not None

    def prepare_contingency(self) -> None:
        """Build the two-branch problem now (about a second), not at the first contingency step, so
        that no planning step pays for it and a forked copy of this process inherits it."""
        self._require_branching()

    def _require_branching(self) -> MPCPlanner:
        if self._branching is None:
            self._branching = MPCPlanner(self.params.mpc, branches=2, shared_steps=SHARED_STEPS)
        return self._branching

    def _lag_split(self, modes: ModeForecast, others: Others, state: NDArray[np.float64]) -> LagSplit | None:
        """The target lane's lag vehicle's modes split by outcome (:func:`~povl.plan.contingency.split_lag`),
        or ``None`` (no lag vehicle, or one outcome too unlikely)."""
        now = self._require_road().slot_of(others.s_now, others.d_now)
        behind = np.flatnonzero((now == MERGE_SLOT + 1) & (others.s_now < state[0]))
        if len(behind) == 0:
            return None
        lag = int(behind[np.argmax(others.s_now[behind])])
        return split_lag(modes, lag, float(others.s_now[lag]), float(others.speed[lag, 0]), self.params.mpc.dt)

    def _lag_shortfall(self, lag: NDArray[np.float64] | None, state: NDArray[np.float64],
                       previous_control: NDArray[np.float64]) -> float:
        """[m] how far the lag limit lies beyond the EV's reach (0 without one)."""
        if lag is None:
            return 0.0
        return float(np.max(lag - reachable_s(state, previous_control, self.params.mpc), initial=0.0))

    def _contingency(self, split: LagSplit, merge: Branch, others: Others, x: NDArray[np.float64],
                     previous_control: NDArray[np.float64], road: RoadModel
                     ) -> tuple[Branch, Branch, NDArray[np.float64]]:
        """The two branches: the merge against the lag vehicle's yielding modes, and the way out — back
        to its own lane's centre, the lane's end ahead, no lag limit — against the others; and the
        merge's lag limit ``(H,)`` [m] before it was capped at the EV's reach."""
        p, mpc, vehicle = self.params, self.params.mpc, self.params.mpc.vehicle
        lagging = replace(others, positions=others.positions.copy(), sigma=others.sigma.copy())
        lagging.positions[split.lag] = split.yield_positions
        lagging.sigma[split.lag] = split.yield_sigma
        lagging = replace(lagging, speed=predicted_speed(lagging.s_now, lagging.positions, mpc.dt),
                          slot=road.slot_of(lagging.positions[..., 0], lagging.positions[..., 1]))
        lag = lag_limit(lagging, x[0], vehicle.length, MERGE_SLOT + 1, mpc.safety, mpc.sigma_factor,
                        target_band(road, float(x[0])), p.gap.corridor_margin)
        capped = np.minimum(lag, reachable_s(x, previous_control, mpc))
        way_out_weight = WAY_OUT_WEIGHT * split.other_probability
        yields = replace(merge, lag_limit=capped, weight=1.0 - way_out_weight)
        s0 = np.array([x[0]])
        own_y = float(0.5 * (road.boundary_d(MERGE_SLOT, s0) + road.boundary_d(MERGE_SLOT + 1, s0))[0])
        corridor = corridor_of(float(x[2]), own_y, vehicle.width, p.gap.corridor_margin)
        lead = np.minimum(leader_limit(others, x[0], vehicle.length, corridor, mpc.safety, mpc.sigma_factor),
                          self.lane_end - p.gap.end_margin - 0.5 * vehicle.length)
        speed = target_speed(others, x[0], float(x[1]), vehicle.length, corridor, MERGE_SLOT, self.lane_end, p.gap)
        escape = replace(merge, target_y=own_y, target_speed=speed, leader_limit=lead, lag_limit=None,
                         changing_lane=False, weight=way_out_weight, guards_failsafe=False)
        return yields, escape, lag

    def _lane_speed(self, others: Others, state: NDArray[np.float64]) -> float:
        """[m/s] the target lane's speed the merge moves towards (as the gap acceptance's)."""
        gap = self.params.gap
        return target_speed(others, float(state[0]), float(state[1]), self.params.mpc.vehicle.length, None,
                            MERGE_SLOT + 1, None, gap)

    def _require_road(self) -> RoadModel:
        if self._road is None:
            raise RuntimeError("reset() the planner before planning")
        return self._road


def reachable_s(state: NDArray[np.float64], previous_control: NDArray[np.float64], mpc: MPCParams
                ) -> NDArray[np.float64]:
    """``(H,)`` the farthest ``s`` [m] the EV in ``state`` can reach at each horizon step: its force
    rising from the previous input at the rate bound to the upper force bound, on the mass alone
    (no resistance; an upper bound of what the plan can do)."""
    dt, n = mpc.dt, mpc.horizon
    force = np.minimum(max(float(previous_control[0]) / 1000.0, mpc.lower_force) + mpc.force_rate * dt
                       * np.arange(1, n + 1), mpc.force_bounds[1])
    speed = float(state[1]) + np.cumsum(force * 1000.0 / mpc.vehicle.mass * dt)
    return float(state[0]) + np.cumsum(speed * dt)


def others_of(road: RoadModel, given: PlannerInput, dt: float) -> Others:
    """The vehicles of ``given`` as the safety rules take them (their predicted speeds over steps of
    ``dt`` [s], their predicted lane slots on ``road``)."""
    return Others(given.s, given.d, given.positions, given.sigma, predicted_speed(given.s, given.positions, dt),
                  given.length, given.width, road.slot_of(given.positions[..., 0], given.positions[..., 1]))


def target_band(road: RoadModel, s: float) -> tuple[float, float]:
    """``(lo, hi)`` [m]: the lateral extent of the target lane (main lane 1) at ``s``."""
    at = np.array([s])
    return float(road.boundary_d(MERGE_SLOT + 1, at)[0]), float(road.boundary_d(MERGE_SLOT + 2, at)[0])


def accepts_gap(others: Others, state: NDArray[np.float64], params: MergePlannerParams, sigma_factor: float,
                road: RoadModel) -> bool:
    """The gap acceptance of an EV in state ``state`` ``(6,)`` on its own lane of ``road``: does main lane
    1 (every vehicle reaching into it) leave it the leader and lag gaps, widened by ``sigma_factor``
    standard deviations, along the 5-s merge profile towards the lane's speed
    (:func:`~povl.plan.safety.gap_accepted`)? The planner's rule, and the closed loop's oracle given the
    true futures with ``sigma_factor`` 0."""
    mpc, gap, length = params.mpc, params.gap, params.mpc.vehicle.length
    s, speed = float(state[0]), float(state[1])
    lane_speed = target_speed(others, s, speed, length, None, MERGE_SLOT + 1, None, gap)
    manoeuvre = merge_profile(s, speed, lane_speed, gap.merge_accel, mpc.dt, mpc.horizon)
    return gap_accepted(others, s, manoeuvre, length, MERGE_SLOT + 1, gap, mpc.safety, sigma_factor, mpc.dt,
                        target_band(road, s))


def time_in_lane_s(slots: list[int] | NDArray[np.int64], dt: float) -> float:
    """Seconds since the last change of ``slots`` (one lane slot per step, the last one now; inf when
    they never change)."""
    changes = np.flatnonzero(np.diff(slots) != 0)
    return (len(slots) - 2 - int(changes[-1])) * dt if len(changes) else np.inf
