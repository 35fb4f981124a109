"""Model-predictive merging planner: bicycle model linearised at the operating point, potential-field
cost, input and rate bounds, solved with IPOPT through CasADi and warm-started from the shifted
previous solution.

Horizon: 25 steps of 0.2 s (5 s at 5 Hz), the resolution of the predictions. Units: force in kN
inside the optimisation (the model takes N), steering in rad.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from povl.plan.field import FieldParams, lane_field, road_field, vehicle_field
from povl.plan.vehicle import VehicleParams, linearised

FAR = 1.0e4  # position of an absent obstacle [m]


@dataclass(frozen=True)
class MPCParams:
    """Horizon, bounds and weights.

    Attributes:
        horizon: steps; dt: step [s].
        max_obstacles: obstacles the problem has room for (absent ones sit far away).
        max_markings: lane markings the problem has room for.
        force_bounds: (min, max) longitudinal force [kN]; steer_bound: |delta_f| [rad].
        force_rate, steer_rate: bounds on the change per second [kN/s], [rad/s].
        q_force, q_steer: Q1 on the inputs; q_dforce, q_dsteer: Q2 on their changes per step.
        q_lateral, q_speed: Q3 on (y - y_des) and (u - u_des).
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
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    field: FieldParams = field(default_factory=FieldParams)


@dataclass
class PlanResult:
    """One planning step.

    Attributes:
        control: ``(2,)`` the input to apply now: force [N], steering [rad].
        states: ``(horizon + 1, 6)`` the planned states.
        inputs: ``(horizon, 2)`` the planned inputs [N, rad].
        solved: whether the solver converged; if not, ``control`` is the fallback.
        solve_time_s: wall time of the solver [s].
    """

    control: NDArray[np.float64]
    states: NDArray[np.float64]
    inputs: NDArray[np.float64]
    solved: bool
    solve_time_s: float


class MPCPlanner:
    """Builds the optimisation once; :meth:`plan` fills in the parameters and solves."""

    def __init__(self, params: MPCParams | None = None) -> None:
        self.params = p = params or MPCParams()
        n = p.horizon
        self._lin = linearised(p.vehicle, p.dt)
        opti = ca.Opti()
        self._x = opti.variable(6, n + 1)
        self._u = opti.variable(2, n)  # force [kN], steering [rad]
        self._x0 = opti.parameter(6)
        self._u_prev = opti.parameter(2)
        self._a = opti.parameter(6, 6)
        self._b = opti.parameter(6, 2)
        self._c = opti.parameter(6)
        self._obs_x = opti.parameter(p.max_obstacles, n)
        self._obs_y = opti.parameter(p.max_obstacles, n)
        self._obs_size = opti.parameter(p.max_obstacles, 2)  # length, width [m]
        self._markings = opti.parameter(p.max_markings)
        self._bounds = opti.parameter(2, n)  # right and left road boundary y [m] at each horizon step
        self._ref = opti.parameter(2)  # y_des [m], u_des [m/s]
        scale = ca.diag(ca.vertcat(1000.0, 1.0))
        cost = 0
        opti.subject_to(self._x[:, 0] == self._x0)
        for k in range(n):
            uk = self._u[:, k]
            opti.subject_to(self._x[:, k + 1] == self._a @ self._x[:, k] + self._b @ (scale @ uk) + self._c)
            prev = self._u_prev if k == 0 else self._u[:, k - 1]
            du = uk - prev
            opti.subject_to(opti.bounded(p.force_bounds[0], uk[0], p.force_bounds[1]))
            opti.subject_to(opti.bounded(-p.steer_bound, uk[1], p.steer_bound))
            opti.subject_to(opti.bounded(-p.force_rate * p.dt, du[0], p.force_rate * p.dt))
            opti.subject_to(opti.bounded(-p.steer_rate * p.dt, du[1], p.steer_rate * p.dt))
            cost += p.q_force * uk[0] ** 2 + p.q_steer * uk[1] ** 2 + p.q_dforce * du[0] ** 2 + p.q_dsteer * du[1] ** 2
            xk = self._x[:, k + 1]
            px, speed, py = xk[0], xk[1], xk[2]
            env = road_field(p.field, py, self._bounds[0, k], self._bounds[1, k])
            for j in range(p.max_markings):
                env += lane_field(p.field, py, self._markings[j])
            for j in range(p.max_obstacles):
                env += vehicle_field(p.field, px, py, self._obs_x[j, k], self._obs_y[j, k],
                                     self._obs_size[j, 0], self._obs_size[j, 1])
            cost += env + p.q_lateral * (py - self._ref[0]) ** 2 + p.q_speed * (speed - self._ref[1]) ** 2
        opti.minimize(cost)
        opti.solver("ipopt", {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
                              "ipopt.max_iter": 60, "ipopt.tol": 1e-4, "ipopt.acceptable_tol": 1e-3,
                              "ipopt.warm_start_init_point": "yes"})
        self._opti = opti
        self._warm_x: NDArray[np.float64] | None = None
        self._warm_u: NDArray[np.float64] | None = None
        self.failures = 0

    def reset(self) -> None:
        """Forget the previous solution (a new scenario starts); the failure count stays."""
        self._warm_x = self._warm_u = None

    def plan(
        self,
        state: NDArray[np.float64],
        previous_input: NDArray[np.float64],
        obstacles: NDArray[np.float64],
        markings: NDArray[np.float64],
        road_bounds: tuple[float, float] | NDArray[np.float64],
        target_y: float,
        target_speed: float,
        obstacle_sizes: NDArray[np.float64] | None = None,
    ) -> PlanResult:
        """Plan from ``state`` ``(6,)`` [planning frame].

        Args:
            previous_input: ``(2,)`` the input applied last [N, rad].
            obstacles: ``(M, horizon, 2)`` predicted obstacle positions [m] for each horizon step.
            markings: lateral positions [m] of the lane markings.
            road_bounds: ``(y_right, y_left)`` [m], or ``(horizon, 2)`` of them, one per horizon step
                (a lane that ends within the horizon moves the right boundary there).
            target_y, target_speed: lane-centre position [m] and speed [m/s] to hold.
            obstacle_sizes: ``(M, 2)`` length and width [m] of the obstacles (default: a car's).
        """
        p = self.params
        n = p.horizon
        opti = self._opti
        u_prev_si = np.asarray(previous_input, dtype=np.float64)
        a, b, c = self._lin(state, u_prev_si)
        opti.set_value(self._x0, state)
        opti.set_value(self._u_prev, [u_prev_si[0] / 1000.0, u_prev_si[1]])
        opti.set_value(self._a, a)
        opti.set_value(self._b, b)
        opti.set_value(self._c, c)
        ox = np.full((p.max_obstacles, n), FAR)
        oy = np.full((p.max_obstacles, n), FAR)
        obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, n, 2)[: p.max_obstacles]
        ox[: len(obstacles)], oy[: len(obstacles)] = obstacles[..., 0], obstacles[..., 1]
        opti.set_value(self._obs_x, ox)
        opti.set_value(self._obs_y, oy)
        sizes = np.tile([p.field.reference_length, p.field.reference_width], (p.max_obstacles, 1))
        if obstacle_sizes is not None and len(obstacles):
            sizes[: len(obstacles)] = np.asarray(obstacle_sizes, dtype=np.float64).reshape(-1, 2)[: len(obstacles)]
        opti.set_value(self._obs_size, sizes)
        marks = np.full(p.max_markings, FAR)
        marks[: min(len(markings), p.max_markings)] = np.asarray(markings, dtype=np.float64)[: p.max_markings]
        opti.set_value(self._markings, marks)
        bounds = np.asarray(road_bounds, dtype=np.float64)
        opti.set_value(self._bounds, np.broadcast_to(bounds.reshape(-1, 2), (n, 2)).T)
        opti.set_value(self._ref, [target_y, target_speed])
        if self._warm_x is not None and self._warm_u is not None:
            opti.set_initial(self._x, np.hstack([self._warm_x[:, 1:], self._warm_x[:, -1:]]))
            opti.set_initial(self._u, np.hstack([self._warm_u[:, 1:], self._warm_u[:, -1:]]))
        else:
            opti.set_initial(self._x, np.tile(np.asarray(state)[:, None], (1, n + 1)))
            opti.set_initial(self._u, np.zeros((2, n)))
        start = time.perf_counter()
        try:
            solution = opti.solve()
            xs, us = np.asarray(solution.value(self._x)), np.asarray(solution.value(self._u)).reshape(2, n)
            stats = opti.stats()
            solved = bool(stats.get("success", False)) and np.isfinite(us).all()
        except RuntimeError:
            stats = opti.stats()
            xs, us, solved = None, None, False
        elapsed = time.perf_counter() - start
        if not solved or xs is None or us is None:
            self.failures += 1
            return self._fallback(state, u_prev_si, elapsed)
        self._warm_x, self._warm_u = xs, us
        inputs = np.stack([us[0] * 1000.0, us[1]], axis=1)
        return PlanResult(inputs[0].copy(), xs.T.copy(), inputs, True, elapsed)

    def expected_longitudinal(self, state: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(horizon,)`` longitudinal positions [m] the next plan will likely reach at steps 1..horizon.

        The previous plan shifted by one step, or constant speed from ``state`` before the first plan;
        used to place boundaries that change along the road (a merge lane's end) in the horizon.
        """
        p = self.params
        if self._warm_x is not None:
            shifted = np.concatenate([self._warm_x[0, 2:], self._warm_x[0, -1:]])
            return shifted + (state[0] - self._warm_x[0, 1])
        return state[0] + state[1] * p.dt * np.arange(1, p.horizon + 1)

    def _fallback(self, state: NDArray[np.float64], u_prev: NDArray[np.float64], elapsed: float) -> PlanResult:
        """The next input of the previous plan if there is one, else brake gently and hold the wheel."""
        p = self.params
        if self._warm_u is not None:
            self._warm_u = np.hstack([self._warm_u[:, 1:], self._warm_u[:, -1:]])
            assert self._warm_x is not None
            self._warm_x = np.hstack([self._warm_x[:, 1:], self._warm_x[:, -1:]])
            control = np.array([self._warm_u[0, 0] * 1000.0, self._warm_u[1, 0]])
        else:
            control = np.array([max(p.force_bounds[0] * 1000.0 * 0.3, u_prev[0] - p.force_rate * 1000 * p.dt), 0.0])
        inputs = np.tile(control, (p.horizon, 1))
        states = np.tile(np.asarray(state, dtype=np.float64), (p.horizon + 1, 1))
        return PlanResult(control, states, inputs, False, elapsed)
