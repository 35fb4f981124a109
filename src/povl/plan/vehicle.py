"""Dynamic bicycle model with linear tyres, its Jacobians and its discretisation (CasADi).

State ``x = [X, u, Y, v, psi, r]``: position X [m], longitudinal (body) velocity u [m/s], position
Y [m], lateral (body) velocity v [m/s], heading psi [rad], yaw rate r [rad/s]. Input
``u_c = [F_u, delta_f]``: longitudinal force F_u [N] and front steering angle delta_f [rad].
Slip angles use ``max(u, U_MIN)`` so the model stays defined when the vehicle is slow.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

U_MIN = 1.0  # m/s


@dataclass(frozen=True)
class VehicleParams:
    """A mid-size passenger car.

    Attributes:
        mass: [kg].
        yaw_inertia: I_z [kg m^2].
        l_front, l_rear: distances from the centre of gravity to the axles [m].
        c_front, c_rear: cornering stiffness per axle [N/rad].
        length, width: body size [m] (for collision checks).
    """

    mass: float = 1500.0
    yaw_inertia: float = 2500.0
    l_front: float = 1.2
    l_rear: float = 1.6
    c_front: float = 80_000.0
    c_rear: float = 80_000.0
    length: float = 4.7
    width: float = 1.85

    @property
    def wheelbase(self) -> float:
        """l_front + l_rear [m]."""
        return self.l_front + self.l_rear

    @property
    def understeer_gradient(self) -> float:
        """K_us [s^2/m] in ``r_ss = u delta / (L + K_us u^2)``."""
        p = self
        return p.mass / p.wheelbase * (p.l_rear / p.c_front - p.l_front / p.c_rear)


def dynamics(params: VehicleParams) -> ca.Function:
    """Continuous-time ``f(x, u_c) -> dx/dt`` as a CasADi function."""
    x = ca.SX.sym("x", 6)
    uc = ca.SX.sym("u", 2)
    _, u, _, v, psi, r = ca.vertsplit(x)
    force, delta = uc[0], uc[1]
    speed = ca.fmax(u, U_MIN)
    alpha_f = delta - (v + params.l_front * r) / speed
    alpha_r = -(v - params.l_rear * r) / speed
    fy_f = params.c_front * alpha_f
    fy_r = params.c_rear * alpha_r
    dx = ca.vertcat(
        u * ca.cos(psi) - v * ca.sin(psi),
        force / params.mass + v * r,
        u * ca.sin(psi) + v * ca.cos(psi),
        (fy_f + fy_r) / params.mass - u * r,
        r,
        (params.l_front * fy_f - params.l_rear * fy_r) / params.yaw_inertia,
    )
    return ca.Function("bicycle", [x, uc], [dx], ["x", "u"], ["dx"])


def rk4_step(params: VehicleParams, dt: float) -> ca.Function:
    """One Runge-Kutta-4 step ``x_{k+1} = F(x_k, u_k)`` of length ``dt`` [s] (input held)."""
    f = dynamics(params)
    x = ca.SX.sym("x", 6)
    uc = ca.SX.sym("u", 2)
    k1 = f(x, uc)
    k2 = f(x + dt / 2 * k1, uc)
    k3 = f(x + dt / 2 * k2, uc)
    k4 = f(x + dt * k3, uc)
    return ca.Function("rk4", [x, uc], [x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])


def linearised(params: VehicleParams, dt: float) -> ca.Function:
    """``(x0, u0) -> (A_d, B_d, c_d)``: the model linearised at an operating point and discretised.

    ``x_{k+1} ~= A_d x_k + B_d u_k + c_d`` with ``A_d = I + A dt``, ``B_d = B dt`` (Euler on the
    Jacobians ``A = df/dx``, ``B = df/du``) and ``c_d = dt (f(x0, u0) - A x0 - B u0)``.
    """
    f = dynamics(params)
    x = ca.SX.sym("x", 6)
    uc = ca.SX.sym("u", 2)
    fx = f(x, uc)
    a = ca.jacobian(fx, x)
    b = ca.jacobian(fx, uc)
    ad = ca.SX.eye(6) + a * dt
    bd = b * dt
    cd = dt * (fx - a @ x - b @ uc)
    return ca.Function("linearised", [x, uc], [ad, bd, cd], ["x0", "u0"], ["A", "B", "c"])


def simulate(params: VehicleParams, x0: np.ndarray, inputs: np.ndarray, dt: float) -> np.ndarray:
    """``(K + 1, 6)`` states from ``x0`` under ``inputs`` ``(K, 2)``, RK4 with step ``dt`` [s]."""
    step = rk4_step(params, dt)
    states = [np.asarray(x0, dtype=np.float64)]
    for uc in inputs:
        states.append(np.asarray(step(states[-1], uc)).ravel())
    return np.array(states)
