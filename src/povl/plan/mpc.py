"""Model-predictive merging planner: bicycle model in the road's Frenet frame, linearised along the
shifted previous plan, potential-field cost, and (in the ``safe`` mode) headway, lag and road
constraints with penalised slack and a fail-safe braking fallback; solved through CasADi.

Horizon: 25 steps of 0.2 s (5 s at 5 Hz), the resolution of the predictions. Units: force in kN
inside the optimisation (the model takes N), steering in rad.

Modes:

* ``paper``: the paper's planner: its cost (inputs, input changes, tracking, potential field) and its
  input and rate bounds, nothing else; the field's reach does not depend on the forecast's
  uncertainty.
* ``safe`` (default): the same cost plus, at every horizon step, ``s_k + h u_k <= leader_k + e``
  (the predicted leader's rear less the gaps, see :mod:`povl.plan.safety`), ``s_k >= lag_k - e``
  (ahead of the target lane's lag vehicle during a lane change), both road edges with the EV's half
  width, ``u_k >= 0``; slacks ``e >= 0`` cost ``w (e + e^2)``; the brake may reach the physical limit;
  the field's reach grows with the forecast's standard deviations. A plan that needs more than
  ``failsafe_slack`` on a leader constraint within the EV's stopping time at ``failsafe_decel``
  (a conflict further ahead can still be braked for later), or a solve that fails, is replaced by
  the fail-safe: brake at ``failsafe_decel`` and hold the lane.

**Branches** (a contingency plan, :meth:`MPCPlanner.plan_branches`): built with ``branches`` B > 1,
the problem holds B plans from the same state, each with its own forecast of the others, target and
limits (:class:`Branch`), their first ``shared_steps`` inputs equal (the part executed before the
modes can be told apart), the cost their costs (inputs, field, tracking) weighted by the branches'
``weight`` plus every branch's slack penalty unweighted: each branch must hold its own constraints.
One branch is the single plan's problem exactly (same variables, constraints and parameters in the
same order: the same plans to the last digit).

In both modes the plan after a fail-safe starts from the applied input clipped to the mode's bounds,
and its first step's rate is not bound: the fail-safe's braking lies beyond the paper mode's force
bound and several rate steps from zero force, so without that the problem stayed infeasible
(paper mode at any speed, safe mode below about 4 m/s) and the fail-safe fired again and again.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from povl.plan.field import (
    FieldParams,
    lane_field,
    lane_residual,
    obstacle_scales,
    road_field,
    road_residuals,
    scaled_vehicle_field,
    vehicle_residual,
)
from povl.plan.rti import COLD_ITERATIONS, RealTimeIteration
from povl.plan.vehicle import VehicleParams, linearised, rk4_step

FAR = 1.0e4  # position of an absent obstacle or constraint [m]
PLANNER_VERSION = 14  # raised when the planner's behaviour changes, so that cached plans are redone
MODES = ("safe", "paper")
SOLVERS = ("ipopt", "sqp", "rti")


# the NLP's parameters in declaration order (MPCPlanner._<name>), the safe mode's after the others
PARAMETERS = ("x0", "u_prev", "first_rate", "a", "b", "c", "obs_x", "obs_y", "obs_sx", "obs_sy", "markings",
              "bounds", "ref_y", "ref_u", "q_lateral")
SAFE_PARAMETERS = ("lead", "lag", "lanes")
ROLLOUT_STANDSTILL_SPEED = 0.5  # [m/s] below which the fail-safe's braking rollout stands


@dataclass(frozen=True)
class SafetyParams:
    """The safe mode's constraints and fail-safe.

    Attributes:
        standstill_gap: d_0 [m], bumper gap to a leader or lag vehicle at standstill.
        time_headway: h [s]: the gap to the leader is at least ``d_0 + h u`` at every step.
        lag_time_gap: [s]: during a lane change, the gap ahead of the lag vehicle is at least
            ``d_0 + lag_time_gap * v_lag``.
        slack_weight: w, the cost of a slack [per m and per m^2].
        failsafe_slack: [m] leader slack, within the stopping time at ``failsafe_decel``, beyond which the plan
            is replaced by the fail-safe.
        failsafe_decel: [m/s^2] the fail-safe's braking, about a car's physical limit on dry asphalt.
        brake_force: [kN] the lower force bound in this mode (8 m/s^2 for the 1500-kg car).
        sigma_factor: kappa: obstacle fields and constraint margins grow by ``kappa sigma`` per step.
        lane_change_lateral_weight: Q3's lateral weight while a lane change is under way (the paper's
            1.5 lets a neighbour's field hold the EV on the marking).
    """

    standstill_gap: float = 1.0
    time_headway: float = 0.5
    lag_time_gap: float = 0.5
    slack_weight: float = 2000.0
    failsafe_slack: float = 0.5
    failsafe_decel: float = 8.0
    brake_force: float = -12.0
    sigma_factor: float = 1.0
    lane_change_lateral_weight: float = 8.0


@dataclass(frozen=True)
class MPCParams:
    """Horizon, bounds and weights.

    Attributes:
        horizon: steps; dt: step [s].
        max_obstacles: obstacles the field has room for (absent ones sit far away).
        max_markings: lane markings the problem has room for.
        force_bounds: (min, max) longitudinal force [kN] (the paper's); steer_bound: |delta_f| [rad].
        force_rate, steer_rate: bounds on the change per second [kN/s], [rad/s].
        q_force, q_steer: Q1 on the inputs; q_dforce, q_dsteer: Q2 on their changes per step.
        q_lateral, q_speed: Q3 on (y - y_des) and (u - u_des).
        mode: ``safe`` or ``paper`` (see the module).
        solver: ``ipopt`` (interior point), ``sqp`` (CasADi's ``sqpmethod`` with qpOASES, exact
            Hessian clipped to be convex, warm-started) or ``rti`` (one Gauss-Newton QP per plan along
            the shifted previous plan, :mod:`povl.plan.rti`; IPOPT when the QP fails).
        safety: the safe mode's settings.
    """

    horizon: int = 25
    dt: float = 0.2
    max_obstacles: int = 8
    max_markings: int = 4
    force_bounds: tuple[float, float] = (-7.0, 3.0)
    steer_bound: float = 0.08
    force_rate: float = 10.0
    steer_rate: float = 0.25
    q_force: float = 0.02
    q_steer: float = 20.0
    q_dforce: float = 0.5
    q_dsteer: float = 2000.0
    q_lateral: float = 1.5
    q_speed: float = 0.3
    mode: str = "safe"
    solver: str = "ipopt"
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    safety: SafetyParams = field(default_factory=SafetyParams)
    field: FieldParams = field(default_factory=FieldParams)  # shadows dataclasses.field below this line

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, not {self.mode!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, not {self.solver!r}")

    @property
    def safe(self) -> bool:
        return self.mode == "safe"

    @property
    def sigma_factor(self) -> float:
        """kappa of the field and the margins: 0 in the paper's mode."""
        return self.safety.sigma_factor if self.safe else 0.0

    @property
    def lower_force(self) -> float:
        """The lower force bound [kN] of this mode."""
        return min(self.force_bounds[0], self.safety.brake_force) if self.safe else self.force_bounds[0]


@dataclass
class PlanResult:
    """One planning step.

    Attributes:
        control: ``(2,)`` the input to apply now: force [N], steering [rad].
        states: ``(horizon + 1, 6)`` the planned states (the fail-safe's rollout when it acted).
        inputs: ``(horizon, 2)`` the planned inputs [N, rad].
        solved: whether the solver converged.
        failsafe: whether the fail-safe replaced the plan (a failed solve, or too much slack).
        slack_m: ``(3,)`` the largest slack on the leader, lag and road constraints [m] (0 in paper mode).
        cost: the objective at the solution (NaN when the solve failed).
        solve_time_s: wall time of the solver [s]; plan_time_s: of the whole call [s] (here the MPC's:
            linearisation, parameters, solve, fallback; from :meth:`MergePlanner.plan` the merge
            planner's whole step: decision, gap choice, limits and the MPC).
    """

    control: NDArray[np.float64]
    states: NDArray[np.float64]
    inputs: NDArray[np.float64]
    solved: bool
    failsafe: bool
    slack_m: NDArray[np.float64]
    cost: float
    solve_time_s: float
    plan_time_s: float


@dataclass(frozen=True)
class Branch:
    """One branch of a plan: a forecast of the others and what the EV is held to under it (the
    arguments of :meth:`MPCPlanner.plan`), with its probability ``weight``."""

    obstacles: NDArray[np.float64]
    target_y: float
    target_speed: float | NDArray[np.float64]
    obstacle_sizes: NDArray[np.float64] | None = None
    obstacle_sigma: NDArray[np.float64] | None = None
    leader_limit: NDArray[np.float64] | None = None
    lag_limit: NDArray[np.float64] | None = None
    changing_lane: bool = False
    lane_bounds: NDArray[np.float64] | None = None
    weight: float = 1.0
    guards_failsafe: bool = True  # its leader slack within the stopping time fires the fail-safe


@dataclass
class BranchPlan:
    """A plan of one or more branches: ``result`` is the first branch's (its first input is every
    branch's); ``states`` ``[(horizon + 1, 6)]``, ``inputs`` ``[(horizon, 2)]`` [N, rad] and ``slack_m``
    ``[(3,)]`` [m] per branch (the fail-safe's rollout for each when it acted), and each branch's
    largest leader slack within the stopping time [m] (NaN when the solve failed)."""

    result: PlanResult
    states: list[NDArray[np.float64]]
    inputs: list[NDArray[np.float64]]
    slack_m: list[NDArray[np.float64]]
    stopping_leader_slack_m: list[float] = field(default_factory=list)  # within the stopping time, per branch


def paper_objective(p: MPCParams, states: NDArray[np.float64], inputs: NDArray[np.float64],
                    previous_input: NDArray[np.float64], obstacles: NDArray[np.float64],
                    obstacle_sizes: NDArray[np.float64], markings: NDArray[np.float64],
                    road_bounds: NDArray[np.float64], target_y: float,
                    target_speed: float | NDArray[np.float64]) -> float:
    """The paper's cost of a plan, in numpy: ``sum_k Q1 u_k^2 + Q2 du_k^2 + V(x_{k+1}) + Q3 (y - y_des,
    u - u_des)^2`` with the field ``V`` of the road, the markings and the obstacles (their reach from
    their size only), forces in kN.

    Args:
        states: ``(H + 1, 6)``; inputs: ``(H, 2)`` [N, rad]; previous_input: ``(2,)`` [N, rad].
        obstacles: ``(M, H, 2)``; obstacle_sizes: ``(M, 2)``; markings: ``(L,)``; road_bounds: ``(H, 2)``.
    """
    f = p.field
    u = np.column_stack([inputs[:, 0] / 1000.0, inputs[:, 1]])
    du = np.diff(np.vstack([[previous_input[0] / 1000.0, previous_input[1]], u]), axis=0)
    x, speed, y = states[1:, 0], states[1:, 1], states[1:, 2]
    right, left = road_bounds[:, 0], road_bounds[:, 1]
    env = f.a_road * (np.minimum(y - right - f.d_road, 0.0) ** 2 + np.minimum(left - y - f.d_road, 0.0) ** 2)
    for marking in markings:
        env = env + f.a_lane * np.exp(-f.b_lane * (y - marking) ** 2)
    for obstacle, (length, width) in zip(obstacles, obstacle_sizes, strict=True):
        x_scale, y_scale = obstacle_scales(f, length, width)
        env = env + scaled_vehicle_field(f, x, y, obstacle[:, 0], obstacle[:, 1], x_scale, y_scale)
    inputs_cost = p.q_force * u[:, 0] ** 2 + p.q_steer * u[:, 1] ** 2 + p.q_dforce * du[:, 0] ** 2 \
        + p.q_dsteer * du[:, 1] ** 2
    tracking = p.q_lateral * (y - target_y) ** 2 + p.q_speed * (speed - target_speed) ** 2
    return float(np.sum(inputs_cost + env + tracking))


def _solver_options(solver: str) -> tuple[str, dict]:
    if solver == "ipopt":
        return "ipopt", {"expand": True, "print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
                         "ipopt.max_iter": 150, "ipopt.tol": 1e-4, "ipopt.acceptable_tol": 1e-3,
                         "ipopt.mu_strategy": "adaptive",
                         "ipopt.warm_start_init_point": "yes"}
    return "sqpmethod", {"expand": True, "qpsol": "qpoases",
                         "qpsol_options": {"printLevel": "none", "sparse": True, "error_on_fail": False},
                         "print_header": False, "print_iteration": False, "print_time": False, "print_status": False,
                         "max_iter": 8, "tol_pr": 1e-4, "tol_du": 1e-3, "convexify_strategy": "eigen-clip",
                         "error_on_fail": False}


class MPCPlanner:
    """Builds the optimisation once; :meth:`plan` fills in the parameters and solves."""

    def __init__(self, params: MPCParams | None = None, branches: int = 1, shared_steps: int = 1) -> None:
        """``branches`` > 1 builds the contingency problem (:meth:`plan_branches`): that many plans from
        the same state, each against its own forecast, sharing their first ``shared_steps`` inputs.
        One branch is the single-plan problem exactly (the same NLP)."""
        self.params = p = params or MPCParams()
        if branches < 1 or not 1 <= shared_steps <= p.horizon:
            raise ValueError(f"branches must be >= 1 and shared_steps in 1..{p.horizon}")
        self.branches, self.shared_steps = branches, shared_steps
        n = p.horizon
        self._lin = linearised(p.vehicle, p.dt)
        self._rollout_step = rk4_step(p.vehicle, p.dt, substeps=4)
        opti = ca.Opti()
        xs_b = [opti.variable(6, n + 1) for _ in range(branches)]
        us_b = [opti.variable(2, n) for _ in range(branches)]  # force [kN], steering [rad]
        self._x0 = opti.parameter(6)
        self._u_prev = opti.parameter(2)
        self._first_rate = opti.parameter(2)  # |first input - previous input| bound [kN, rad]
        self._a = opti.parameter(6, 6 * n)
        self._b = opti.parameter(6, 2 * n)
        self._c = opti.parameter(6, n)
        # a branch's own parameters: its block of n columns (or its column) of each
        self._obs_x = opti.parameter(p.max_obstacles, n * branches)
        self._obs_y = opti.parameter(p.max_obstacles, n * branches)
        self._obs_sx = opti.parameter(p.max_obstacles, n * branches)  # field reach X_c, Y_c [m] per obstacle and step
        self._obs_sy = opti.parameter(p.max_obstacles, n * branches)
        self._markings = opti.parameter(p.max_markings)
        self._bounds = opti.parameter(2, n)  # right and left road boundary y [m] at each horizon step
        self._ref_y = opti.parameter(branches)  # y_des [m]
        self._ref_u = opti.parameter(n, branches)  # u_des [m/s] per horizon step
        self._q_lateral = opti.parameter(branches)  # Q3's lateral weight of this plan
        parts = [self._branch_cost(opti, p, xs_b[b], us_b[b], b) for b in range(branches)]
        costs = [cost for cost, _, _ in parts]
        slacks, penalties = [], []
        if p.safe:
            self._lead = opti.parameter(n, branches)  # s_k + h u_k may not exceed this [m]
            self._lag = opti.parameter(n, branches)  # s_k may not fall below this [m]
            self._lanes = opti.parameter(2, n * branches)  # right and left edge [m] of the lanes the EV may use
            for b in range(branches):
                slack, penalty = self._safe_constraints(opti, p, xs_b[b], b)
                slacks.append(slack)
                penalties.append(penalty)
        for b in range(1, branches):  # non-anticipativity: what is executed first is the same plan
            opti.subject_to(ca.vec(us_b[b][:, :shared_steps]) == ca.vec(us_b[0][:, :shared_steps]))
        if branches == 1:
            cost = costs[0] + penalties[0] if penalties else costs[0]
        else:
            # the branches' preferences are weighted, their constraints' slacks are not: each branch must
            # hold its own constraints however unlikely its mode, so a way out constrains the shared
            # input rather than pulling it
            self._weight = opti.parameter(branches)
            cost = sum(self._weight[b] * costs[b] for b in range(branches)) + sum(penalties)
        # Opti only collects the problem: each plan calls the NLP solver directly with one parameter
        # and one initial-guess vector (Opti's per-call bookkeeping took ~3 ms a plan)
        names = [*PARAMETERS, *(SAFE_PARAMETERS if p.safe else ()), *(("weight",) if branches > 1 else ())]
        self._parameter_sizes = {name: getattr(self, f"_{name}").numel() for name in names}
        decisions = [v for b in range(branches) for v in (xs_b[b], us_b[b], *(slacks[b:b + 1] if p.safe else []))]
        parameters = ca.veccat(*(getattr(self, f"_{name}") for name in names))
        nlp = {"x": ca.veccat(*decisions), "p": parameters, "f": cost, "g": opti.g}
        plugin, options = _solver_options("ipopt" if p.solver == "rti" else p.solver)
        self._solver = ca.nlpsol("mpc", plugin, nlp, options)  # the real-time iteration's fallback
        self._rti: RealTimeIteration | None = None
        if p.solver == "rti":
            weights = [1.0] if branches == 1 else [self._weight[b] for b in range(branches)]
            quadratic = sum(w * q for w, (_, q, _) in zip(weights, parts, strict=True)) + sum(penalties)
            residuals = ca.vertcat(*(ca.vertcat(*r) if branches == 1 else ca.sqrt(w) * ca.vertcat(*r)
                                     for w, (_, _, r) in zip(weights, parts, strict=True)))
            self._rti = RealTimeIteration(nlp["x"], parameters, quadratic, residuals, cost, opti.g, opti.lbg, opti.ubg)
        self.rti_fallbacks = 0  # real-time iterations whose QP failed and IPOPT planned instead
        self._cold_guess = True  # the next guess is not this planner's previous plan (rti: iterate)
        self._constraint_bounds = ca.Function("constraint_bounds", [parameters], [opti.lbg, opti.ubg])
        self._warm: list[tuple[NDArray[np.float64], NDArray[np.float64]]] | None = None  # per branch
        self.failures = 0
        self.failsafes = 0
        self._after_failsafe = False

    def _branch_cost(self, opti: ca.Opti, p: MPCParams, x: ca.MX, u: ca.MX, b: int
                     ) -> tuple[ca.MX, ca.MX, list[ca.MX]]:
        """Dynamics, input bounds and rates of branch ``b`` (states ``x`` ``(6, n + 1)``, inputs ``u``
        ``(2, n)``) as constraints of ``opti``; returns its cost (inputs, field, tracking), the cost's
        quadratic part (inputs, tracking) and the field as residuals whose squares sum to the rest
        (the Gauss-Newton form, :mod:`povl.plan.rti`)."""
        n = p.horizon
        scale = ca.diag(ca.vertcat(1000.0, 1.0))
        cost = 0
        quadratic: ca.MX = 0
        residuals: list[ca.MX] = []
        opti.subject_to(x[:, 0] == self._x0)
        for k in range(n):
            uk = u[:, k]
            a_k, b_k = self._a[:, 6 * k : 6 * k + 6], self._b[:, 2 * k : 2 * k + 2]
            opti.subject_to(x[:, k + 1] == a_k @ x[:, k] + b_k @ (scale @ uk) + self._c[:, k])
            prev = self._u_prev if k == 0 else u[:, k - 1]
            du = uk - prev
            opti.subject_to(opti.bounded(p.lower_force, uk[0], p.force_bounds[1]))
            opti.subject_to(opti.bounded(-p.steer_bound, uk[1], p.steer_bound))
            if k == 0:  # the first step's rate bound is lifted right after a fail-safe (see plan())
                opti.subject_to(opti.bounded(-self._first_rate[0], du[0], self._first_rate[0]))
                opti.subject_to(opti.bounded(-self._first_rate[1], du[1], self._first_rate[1]))
            else:
                opti.subject_to(opti.bounded(-p.force_rate * p.dt, du[0], p.force_rate * p.dt))
                opti.subject_to(opti.bounded(-p.steer_rate * p.dt, du[1], p.steer_rate * p.dt))
            inputs = p.q_force * uk[0] ** 2 + p.q_steer * uk[1] ** 2 + p.q_dforce * du[0] ** 2 + p.q_dsteer * du[1] ** 2
            cost += inputs
            xk = x[:, k + 1]
            px, speed, py = xk[0], xk[1], xk[2]
            env = road_field(p.field, py, self._bounds[0, k], self._bounds[1, k])
            residuals += road_residuals(p.field, py, self._bounds[0, k], self._bounds[1, k])
            for j in range(p.max_markings):
                env += lane_field(p.field, py, self._markings[j])
                residuals.append(lane_residual(p.field, py, self._markings[j]))
            col = b * n + k
            for j in range(p.max_obstacles):
                obstacle = (self._obs_x[j, col], self._obs_y[j, col], self._obs_sx[j, col], self._obs_sy[j, col])
                env += scaled_vehicle_field(p.field, px, py, *obstacle)
                residuals.append(vehicle_residual(p.field, px, py, *obstacle))
            lateral = self._q_lateral[b] * (py - self._ref_y[b]) ** 2
            longitudinal = p.q_speed * (speed - self._ref_u[k, b]) ** 2
            cost += env + lateral + longitudinal
            quadratic += inputs + lateral + longitudinal
        return cost, quadratic, residuals

    def _safe_constraints(self, opti: ca.Opti, p: MPCParams, x: ca.MX, b: int) -> tuple[ca.MX, ca.MX]:
        """The safe mode's leader, lag, lane and speed constraints of branch ``b`` with their slack
        ``(3, n)`` (leader, lag, road [m]); returns the slack and its cost."""
        n = p.horizon
        slack = opti.variable(3, n)
        half_width = 0.5 * p.vehicle.width
        opti.subject_to(ca.vec(slack) >= 0)
        for k in range(n):
            xk = x[:, k + 1]
            col = b * n + k
            opti.subject_to(xk[0] + p.safety.time_headway * xk[1] - self._lead[k, b] <= slack[0, k])
            opti.subject_to(self._lag[k, b] - xk[0] <= slack[1, k])
            opti.subject_to(self._lanes[0, col] + half_width - xk[2] <= slack[2, k])
            opti.subject_to(xk[2] + half_width - self._lanes[1, col] <= slack[2, k])
            opti.subject_to(xk[1] >= 0)
        return slack, p.safety.slack_weight * (ca.sum1(ca.vec(slack)) + ca.sumsqr(slack))

    def reset(self) -> None:
        """Forget the previous solution (a new scenario starts); the counts stay."""
        self._warm = None
        self._after_failsafe = False
        self._cold_guess = True

    def take_warm_start(self, other: MPCPlanner) -> None:
        """Continue from ``other``'s last plan (its first branch for each of this planner's branches):
        a merge planner that switches between a one-branch and a several-branch problem keeps its
        linearisation along the plan it is executing."""
        self._warm = None if other._warm is None else [other._warm[0]] * self.branches
        self._after_failsafe = other._after_failsafe
        self._cold_guess = self.branches != other.branches or other._cold_guess

    @property
    def _warm_x(self) -> NDArray[np.float64] | None:
        """The previous plan's states ``(6, horizon + 1)`` (the first branch's), or ``None``."""
        return None if self._warm is None else self._warm[0][0]

    def linearisation_points(self, state: NDArray[np.float64], previous_input: NDArray[np.float64]
                             ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(horizon, 6)`` states and ``(horizon, 2)`` inputs [N, rad] the model is linearised at: the
        previous plan (its first branch's) shifted by one step (its first state replaced by
        ``state``), or constant speed and the previous input before the first plan."""
        p = self.params
        if self._warm is not None:
            warm_x, warm_u = self._warm[0]
            xs = np.hstack([warm_x[:, 1:], warm_x[:, -1:]])[:, : p.horizon].T.copy()
            us = np.hstack([warm_u[:, 1:], warm_u[:, -1:]]).T.copy()
            us[:, 0] *= 1000.0
            xs[0] = state
            return xs, us
        xs = np.tile(np.asarray(state, np.float64), (p.horizon, 1))
        xs[:, 0] = state[0] + max(float(state[1]), 0.0) * p.dt * np.arange(p.horizon)
        return xs, np.tile(np.asarray(previous_input, np.float64), (p.horizon, 1))

    def plan(
        self,
        state: NDArray[np.float64],
        previous_input: NDArray[np.float64],
        obstacles: NDArray[np.float64],
        markings: NDArray[np.float64],
        road_bounds: tuple[float, float] | NDArray[np.float64],
        target_y: float,
        target_speed: float | NDArray[np.float64],
        obstacle_sizes: NDArray[np.float64] | None = None,
        obstacle_sigma: NDArray[np.float64] | None = None,
        curvature: Callable[[NDArray[np.float64]], NDArray[np.float64]] | None = None,
        leader_limit: NDArray[np.float64] | None = None,
        lag_limit: NDArray[np.float64] | None = None,
        changing_lane: bool = False,
        lane_bounds: NDArray[np.float64] | None = None,
    ) -> PlanResult:
        """Plan from ``state`` ``(6,)`` [Frenet frame, see :mod:`povl.plan.vehicle`] (one branch).

        Args:
            previous_input: ``(2,)`` the input applied last [N, rad].
            obstacles: ``(M, horizon, 2)`` predicted obstacle positions [m] for each horizon step;
                the first ``max_obstacles`` enter the field.
            markings: lateral positions [m] of the lane markings.
            road_bounds: ``(y_right, y_left)`` [m], or ``(horizon, 2)`` of them, one per horizon step
                (a lane that ends within the horizon moves the right boundary there).
            target_y, target_speed: lane-centre position [m] and speed [m/s] to hold (the speed one
                for the whole horizon, or ``(horizon,)`` of them: a speed profile to follow).
            obstacle_sizes: ``(M, 2)`` length and width [m] of the obstacles (default: a car's).
            obstacle_sigma: ``(M, horizon, 2)`` the forecasts' standard deviations [m] (default 0).
            curvature: the reference path's curvature [1/m] as a function of ``s`` (default: straight).
            leader_limit, lag_limit: ``(horizon,)`` bounds of the safe mode's constraints [m]
                (:mod:`povl.plan.safety`; default: none).
            changing_lane: a lane change is under way; the safe mode then weighs the lateral target
                with ``safety.lane_change_lateral_weight`` so that the EV finishes it rather than
                hovering on the marking.
            lane_bounds: ``(horizon, 2)`` right and left edge [m] of the lanes the EV may use (its own
                and, during a lane change, the target lane); the safe mode keeps the EV's body inside
                them (with slack). Default: the road's edges.
        """
        branch = Branch(obstacles, target_y, target_speed, obstacle_sizes, obstacle_sigma, leader_limit, lag_limit,
                        changing_lane, lane_bounds)
        return self.plan_branches(state, previous_input, [branch], markings, road_bounds, curvature).result

    def plan_branches(
        self,
        state: NDArray[np.float64],
        previous_input: NDArray[np.float64],
        branches: Sequence[Branch],
        markings: NDArray[np.float64],
        road_bounds: tuple[float, float] | NDArray[np.float64],
        curvature: Callable[[NDArray[np.float64]], NDArray[np.float64]] | None = None,
    ) -> BranchPlan:
        """Plan one branch per forecast of ``branches`` (as many as the planner was built for) from
        ``state`` ``(6,)``, sharing their first ``shared_steps`` inputs, minimising the branches' costs
        weighted by their ``weight`` plus their slack penalties unweighted; the other arguments as
        :meth:`plan`. The result's plan is the first branch's (its first input is every branch's); the
        fail-safe replaces all of them when the solve fails or any branch needs more than
        ``failsafe_slack`` on its leader constraint within the stopping time."""
        started = time.perf_counter()
        p = self.params
        n = p.horizon
        if len(branches) != self.branches:
            raise ValueError(f"this planner plans {self.branches} branches, given {len(branches)}")
        state = np.asarray(state, dtype=np.float64)
        u_prev_si = np.asarray(previous_input, dtype=np.float64)
        given: list[ArrayLike] = [markings, road_bounds]
        for br in branches:
            given += [br.obstacles, [br.target_y], np.atleast_1d(br.target_speed), [br.weight]]
            given += [a for a in (br.obstacle_sigma, br.leader_limit, br.lag_limit, br.lane_bounds) if a is not None]
        if not all(np.isfinite(np.asarray(a, np.float64)).all() for a in given if np.size(a)):
            self.failures += 1  # nothing to plan with: brake
            return self._failsafe(state, u_prev_si, curvature, False, np.full(3, np.nan), np.nan, 0.0, started)
        first_rate = [p.force_rate * p.dt, p.steer_rate * p.dt]
        if self._after_failsafe:
            # the fail-safe brakes beyond this mode's force bound and jumps the rates: the plan starts
            # from that input clipped to the bounds, with the first step's rate free, or it could never
            # reach a feasible input again (paper mode) or not before the speed bound bites (safe mode)
            u_prev_si = np.array([np.clip(u_prev_si[0], p.lower_force * 1000.0, p.force_bounds[1] * 1000.0),
                                  np.clip(u_prev_si[1], -p.steer_bound, p.steer_bound)])
            first_rate = [p.force_bounds[1] - p.lower_force, 2.0 * p.steer_bound]
        xs_lin, us_lin = self.linearisation_points(state, u_prev_si)
        kappas = np.zeros(n) if curvature is None else np.asarray(curvature(xs_lin[:, 0]), np.float64)
        a, b, c = self._lin.along(xs_lin, us_lin, kappas)
        marks = np.full(p.max_markings, FAR)
        marks[: min(len(markings), p.max_markings)] = np.asarray(markings, dtype=np.float64)[: p.max_markings]
        bounds = np.asarray(road_bounds, dtype=np.float64)
        fields = [self._obstacle_values(br.obstacles, br.obstacle_sizes, br.obstacle_sigma) for br in branches]
        values: dict[str, ArrayLike] = {
            "x0": state, "u_prev": [u_prev_si[0] / 1000.0, u_prev_si[1]], "first_rate": first_rate,
            "a": np.concatenate(list(a), axis=1), "b": np.concatenate(list(b), axis=1), "c": c.T,
            **{name: np.concatenate([f[name] for f in fields], axis=1) for name in fields[0]},
            "markings": marks, "bounds": np.broadcast_to(bounds.reshape(-1, 2), (n, 2)).T,
            "ref_y": [br.target_y for br in branches],
            "ref_u": np.stack([np.broadcast_to(np.asarray(br.target_speed, np.float64), (n,)) for br in branches],
                              axis=1),
            "q_lateral": [p.safety.lane_change_lateral_weight if p.safe and br.changing_lane else p.q_lateral
                          for br in branches],
        }
        if p.safe:
            lanes = [bounds if br.lane_bounds is None else np.asarray(br.lane_bounds, dtype=np.float64)
                     for br in branches]
            values |= {
                "lead": np.stack([np.full(n, FAR) if br.leader_limit is None else np.minimum(br.leader_limit, FAR)
                                  for br in branches], axis=1),
                "lag": np.stack([np.full(n, -FAR) if br.lag_limit is None else np.maximum(br.lag_limit, -FAR)
                                 for br in branches], axis=1),
                "lanes": np.concatenate([np.broadcast_to(lane.reshape(-1, 2), (n, 2)).T for lane in lanes], axis=1)}
        if self.branches > 1:
            values["weight"] = [br.weight for br in branches]
        guess = []
        for index in range(self.branches):
            if self._warm is not None:
                warm_x, warm_u = self._warm[index]
                guess += [np.hstack([warm_x[:, 1:], warm_x[:, -1:]]), np.hstack([warm_u[:, 1:], warm_u[:, -1:]])]
            else:
                guess += [np.tile(state[:, None], (1, n + 1)), np.zeros((2, n))]  # not through what lies ahead
            if p.safe:
                guess.append(np.zeros((3, n)))
        start = time.perf_counter()
        try:
            solutions, cost, solved = self._solve(self._pack(values),
                                                  np.concatenate([g.ravel(order="F") for g in guess]))
            solved = solved and all(bool(np.isfinite(us).all()) for _, us, _ in solutions)
        except RuntimeError:
            solved = False
        elapsed = time.perf_counter() - start
        if not solved:
            self.failures += 1
            return self._failsafe(state, u_prev_si, curvature, False, np.full(3, np.nan), np.nan, elapsed, started)
        slacks = [slack_k.max(axis=1) for _, _, slack_k in solutions]
        stopping = self.stopping_steps(state)
        stopping_slack = [float(slack_k[0, :stopping].max()) for _, _, slack_k in solutions]
        guarded = [s for s, br in zip(stopping_slack, branches, strict=True) if br.guards_failsafe]
        if p.safe and max(guarded, default=0.0) > p.safety.failsafe_slack:
            failed = self._failsafe(state, u_prev_si, curvature, True, slacks[0], cost, elapsed, started)
            failed.stopping_leader_slack_m = stopping_slack
            return failed
        self._warm = [(xs, us) for xs, us, _ in solutions]
        self._after_failsafe = False
        self._cold_guess = False
        plans = [(xs.T.copy(), np.stack([us[0] * 1000.0, us[1]], axis=1)) for xs, us, _ in solutions]
        first_states, first_inputs = plans[0]
        result = PlanResult(first_inputs[0].copy(), first_states, first_inputs, True, False,
                            np.maximum(slacks[0], 0.0), cost, elapsed, time.perf_counter() - started)
        return BranchPlan(result, [s for s, _ in plans], [i for _, i in plans], [np.maximum(s, 0.0) for s in slacks],
                          stopping_slack)

    def _obstacle_values(self, obstacles: NDArray[np.float64], sizes: NDArray[np.float64] | None,
                         sigma: NDArray[np.float64] | None) -> dict[str, NDArray[np.float64]]:
        """``(max_obstacles, horizon)`` positions and field reach of the first ``max_obstacles``
        obstacles, by parameter name; the rest sit far away."""
        p = self.params
        n, m = p.horizon, p.max_obstacles
        obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, n, 2)[:m]
        count = len(obstacles)
        ox, oy = np.full((m, n), FAR), np.full((m, n), FAR)
        ox[:count], oy[:count] = obstacles[..., 0], obstacles[..., 1]
        size = np.tile([p.field.reference_length, p.field.reference_width], (m, 1))
        if sizes is not None and count:
            size[:count] = np.asarray(sizes, dtype=np.float64).reshape(-1, 2)[:count]
        spread = np.zeros((m, n, 2))
        if sigma is not None and count:
            spread[:count] = np.asarray(sigma, dtype=np.float64).reshape(-1, n, 2)[:count]
        sx, sy = obstacle_scales(p.field, size[:, :1], size[:, 1:], spread[..., 0], spread[..., 1], p.sigma_factor)
        return {"obs_x": ox, "obs_y": oy, "obs_sx": sx, "obs_sy": sy}

    def _pack(self, values: dict[str, ArrayLike]) -> NDArray[np.float64]:
        """The NLP's parameter vector: each parameter column-major, in declaration order."""
        parts = []
        for name, size in self._parameter_sizes.items():
            part = np.asarray(values[name], dtype=np.float64).ravel(order="F")
            if part.size != size:
                raise ValueError(f"MPC parameter {name}: {part.size} values, expected {size}")
            parts.append(part)
        return np.concatenate(parts)

    def _solve(self, parameters: NDArray[np.float64], guess: NDArray[np.float64]
               ) -> tuple[list[tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]], float, bool]:
        """Solve from the initial ``guess``: per branch its states ``(6, horizon + 1)``, inputs
        ``(2, horizon)`` [kN, rad] and slacks ``(3, horizon)`` [m] (zeros in paper mode); the cost; and
        whether the solver succeeded. The real-time iteration falls back to IPOPT when its QP fails."""
        n = self.params.horizon
        iterate = None if self._rti is None else self._rti.solve(
            guess, parameters, COLD_ITERATIONS if self._cold_guess else 1)
        if iterate is not None:
            optimum, cost, success = iterate[0], iterate[1], True
        else:
            self.rti_fallbacks += self._rti is not None
            lbg, ubg = self._constraint_bounds(parameters)
            solution = self._solver(x0=guess, p=parameters, lbg=lbg, ubg=ubg)
            optimum = np.asarray(solution["x"], dtype=np.float64).ravel()
            cost, success = float(solution["f"]), bool(self._solver.stats().get("success", False))
        size = 6 * (n + 1) + 2 * n + (3 * n if self.params.safe else 0)
        out = []
        for block in optimum.reshape(self.branches, size):
            xs = block[: 6 * (n + 1)].reshape((6, n + 1), order="F")
            us = block[6 * (n + 1): 6 * (n + 1) + 2 * n].reshape((2, n), order="F")
            slack = block[6 * (n + 1) + 2 * n:].reshape((3, n), order="F") if self.params.safe else np.zeros((3, n))
            out.append((xs, us, slack))
        return out, cost, success

    def expected_longitudinal(self, state: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(horizon,)`` longitudinal positions [m] the next plan will likely reach at steps 1..horizon.

        The previous plan shifted by one step, or constant speed from ``state`` before the first plan;
        used to place boundaries that change along the road (a merge lane's end) in the horizon.
        """
        p = self.params
        warm_x = self._warm_x
        if warm_x is not None:
            shifted = np.concatenate([warm_x[0, 2:], warm_x[0, -1:]])
            return shifted + (state[0] - warm_x[0, 1])
        return state[0] + max(float(state[1]), 0.0) * p.dt * np.arange(1, p.horizon + 1)

    def stopping_steps(self, state: NDArray[np.float64]) -> int:
        """Horizon steps within which the EV at ``state`` stops braking at ``failsafe_decel`` (at least 1):
        a leader conflict beyond them can still be braked for later, so it does not fire the fail-safe."""
        p = self.params
        seconds = max(float(state[1]), 0.0) / p.safety.failsafe_decel
        return int(min(p.horizon, max(1, np.ceil(seconds / p.dt - 1e-9))))

    def failsafe_control(self, state: NDArray[np.float64], kappa: float) -> NDArray[np.float64]:
        """``(2,)`` the fail-safe input [N, rad]: brake at ``failsafe_decel`` and steer along the lane
        (the steady-state angle of the path's curvature, less half the heading error)."""
        p = self.params
        speed = max(float(state[1]), 0.0)
        steer = (p.vehicle.wheelbase + p.vehicle.understeer_gradient * speed**2) * kappa - 0.5 * float(state[4])
        return np.array([-p.safety.failsafe_decel * p.vehicle.mass, float(np.clip(steer, -p.steer_bound,
                                                                                     p.steer_bound))])

    def _failsafe(self, state: NDArray[np.float64], u_prev: NDArray[np.float64],
                  curvature: Callable[[NDArray[np.float64]], NDArray[np.float64]] | None, solved: bool,
                  slack: NDArray[np.float64], cost: float, elapsed: float, started: float) -> BranchPlan:
        """Replace the plan by the fail-safe and forget the warm start (the next plan starts afresh)."""
        p = self.params
        self.failsafes += 1
        self.reset()
        self._after_failsafe = True
        kappa = 0.0 if curvature is None else float(np.asarray(curvature(np.array([state[0]])))[0])
        control = self.failsafe_control(state, kappa)
        states = [state]
        for _ in range(p.horizon):  # the braking rollout, for the record (brakes hold at standstill)
            nxt = np.asarray(self._rollout_step(states[-1], control, kappa)).ravel()
            # near standstill the tyre model is stiff at this step: the braked car stands where it is
            if nxt[1] < ROLLOUT_STANDSTILL_SPEED or not np.isfinite(nxt).all():
                nxt = states[-1].copy()
                nxt[1] = nxt[3] = nxt[5] = 0.0
            states.append(nxt)
        inputs = np.tile(control, (p.horizon, 1))
        rollout = np.array(states)
        result = PlanResult(control, rollout, inputs, solved, True, slack, cost, elapsed, time.perf_counter() - started)
        return BranchPlan(result, [rollout] * self.branches, [inputs] * self.branches, [slack] * self.branches,
                          [float("nan")] * self.branches)
