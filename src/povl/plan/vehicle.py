"""Dynamic bicycle model with linear tyres in a curved road's Frenet frame, its Jacobians and its
discretisation (CasADi).

State ``x = [s, u, d, v, psi, r]``: arc length s [m] along the reference path, longitudinal (body)
velocity u [m/s], lateral offset d [m] (left positive), lateral (body) velocity v [m/s], heading psi
[rad] relative to the path's tangent, yaw rate r [rad/s]. Input ``u_c = [F_u, delta_f]``:
longitudinal force F_u [N] and front steering angle delta_f [rad]. Parameter ``kappa`` [1/m]: the
path's curvature at the vehicle (left bends positive), held over a step. With ``kappa = 0`` the frame
is a straight road and the model is the Cartesian bicycle (``s = X``, ``d = Y``)::

    ds/dt   = (u cos psi - v sin psi) / (1 - kappa d)
    dd/dt   =  u sin psi + v cos psi
    dpsi/dt =  r - kappa ds/dt

Slip angles use ``max(u, U_MIN)`` so the model stays defined when the vehicle is slow.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

U_MIN = 1.0  # m/s
TAYLOR_ORDER = 14  # terms of the matrix exponential's series once the scaled matrix has norm <= 1/2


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
    """Continuous-time ``f(x, u_c, kappa) -> dx/dt`` as a CasADi function (see the module's frame)."""
    x = ca.SX.sym("x", 6)
    uc = ca.SX.sym("u", 2)
    kappa = ca.SX.sym("kappa")
    _, u, d, v, psi, r = ca.vertsplit(x)
    force, delta = uc[0], uc[1]
    speed = ca.fmax(u, U_MIN)
    alpha_f = delta - (v + params.l_front * r) / speed
    alpha_r = -(v - params.l_rear * r) / speed
    fy_f = params.c_front * alpha_f
    fy_r = params.c_rear * alpha_r
    ds = (u * ca.cos(psi) - v * ca.sin(psi)) / (1.0 - kappa * d)
    dx = ca.vertcat(
        ds,
        force / params.mass + v * r,
        u * ca.sin(psi) + v * ca.cos(psi),
        (fy_f + fy_r) / params.mass - u * r,
        r - kappa * ds,
        (params.l_front * fy_f - params.l_rear * fy_r) / params.yaw_inertia,
    )
    return ca.Function("bicycle", [x, uc, kappa], [dx], ["x", "u", "kappa"], ["dx"])


def rk4_step(params: VehicleParams, dt: float, substeps: int = 1) -> ca.Function:
    """``x_{k+1} = F(x_k, u_k, kappa)`` over ``dt`` [s] (input and curvature held) by ``substeps``
    Runge-Kutta-4 steps.

    The lateral tyre dynamics are stiff at low speed (eigenvalues near ``-(C_f + C_r) / (m u)``,
    about -107 1/s at 1 m/s), so a closed loop at 0.2 s uses sub-steps of 10 ms.
    """
    f = dynamics(params)
    x = ca.SX.sym("x", 6)
    uc = ca.SX.sym("u", 2)
    kappa = ca.SX.sym("kappa")
    h = dt / substeps
    state = x
    for _ in range(substeps):
        k1 = f(state, uc, kappa)
        k2 = f(state + h / 2 * k1, uc, kappa)
        k3 = f(state + h / 2 * k2, uc, kappa)
        k4 = f(state + h * k3, uc, kappa)
        state = state + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("rk4", [x, uc, kappa], [state])


class Linearisation:
    """``(x0, u0, kappa) -> (A_d, B_d, c_d)``: the model linearised at an operating point and discretised.

    ``x_{k+1} ~= A_d x_k + B_d u_k + c_d`` is the exact zero-order-hold discretisation of the
    affine model ``dx/dt = A x + B u + (f(x0, u0) - A x0 - B u0)`` with the Jacobians ``A = df/dx``,
    ``B = df/du`` (one matrix exponential of the augmented system). Unlike Euler, it stays stable
    at every speed: Euler at 0.2 s diverges below about 11 m/s, where ``dt |lambda| > 2``.
    """

    def __init__(self, params: VehicleParams, dt: float) -> None:
        f = dynamics(params)
        x = ca.SX.sym("x", 6)
        uc = ca.SX.sym("u", 2)
        kappa = ca.SX.sym("kappa")
        fx = f(x, uc, kappa)
        a = ca.jacobian(fx, x)
        b = ca.jacobian(fx, uc)
        self._jacobians = ca.Function("jacobians", [x, uc, kappa], [a, b, fx - a @ x - b @ uc])
        self._many: dict[int, ca.Function] = {}
        self.dt = dt

    def __call__(self, x0: np.ndarray, u0: np.ndarray, kappa: float = 0.0
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a, b, c = self.along(np.asarray(x0, np.float64)[None], np.asarray(u0, np.float64)[None], np.array([kappa]))
        return a[0], b[0], c[0]

    def continuous(self, xs: np.ndarray, us: np.ndarray, kappas: np.ndarray) -> np.ndarray:
        """``(K, 9, 9)`` the affine model's augmented matrices ``[[A, B, c], [0, 0, 0]]`` at ``K`` operating
        points ``xs`` ``(K, 6)``, ``us`` ``(K, 2)``, ``kappas`` ``(K,)`` (continuous time, per second)."""
        k = len(xs)
        if k not in self._many:
            self._many[k] = self._jacobians.map(k)
        a, b, c = (np.asarray(m) for m in self._many[k](xs.T, us.T, np.asarray(kappas, np.float64)[None, :]))
        augmented = np.zeros((k, 9, 9))
        augmented[:, :6, :6] = a.reshape(6, k, 6).transpose(1, 0, 2)
        augmented[:, :6, 6:8] = b.reshape(6, k, 2).transpose(1, 0, 2)
        augmented[:, :6, 8] = c.T
        return augmented

    def along(self, xs: np.ndarray, us: np.ndarray, kappas: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The linearisation at ``K`` operating points at once: ``xs`` ``(K, 6)``, ``us`` ``(K, 2)``,
        ``kappas`` ``(K,)`` -> ``A_d`` ``(K, 6, 6)``, ``B_d`` ``(K, 6, 2)``, ``c_d`` ``(K, 6)``."""
        phi = expm_batch(self.continuous(xs, us, kappas) * self.dt)
        return phi[:, :6, :6], phi[:, :6, 6:8], phi[:, :6, 8]


def expm_batch(m: np.ndarray) -> np.ndarray:
    """``(K, n, n)`` matrix exponentials of ``m`` ``(K, n, n)`` by scaling and squaring.

    ``exp(M) = exp(M / 2^j)^(2^j)`` with ``j`` the smallest that brings every matrix's 1-norm to 1/2
    or below, where the series' terms beyond ``TAYLOR_ORDER`` weigh under 1e-16 of the first. Agrees
    with :func:`scipy.linalg.expm` to 1e-11 or better on the model's linearisations (tests), several
    times faster on the planner's batch of 25 9 x 9 matrices (SciPy treats the batch one matrix at a
    time).
    """
    norm = float(np.abs(m).sum(axis=-2).max()) if m.size else 0.0
    squarings = int(np.ceil(np.log2(norm / 0.5))) if norm > 0.5 else 0
    x = m / 2.0**squarings
    identity = np.eye(m.shape[-1])
    out = identity + x / TAYLOR_ORDER
    for k in range(TAYLOR_ORDER - 1, 0, -1):  # Horner: I + x/1 (I + x/2 (I + ...))
        out = identity + x @ out / k
    for _ in range(squarings):
        out = out @ out
    return out


def linearised(params: VehicleParams, dt: float) -> Linearisation:
    """The adaptive linearisation of the bicycle model with step ``dt`` [s], see :class:`Linearisation`."""
    return Linearisation(params, dt)


def simulate(params: VehicleParams, x0: np.ndarray, inputs: np.ndarray, dt: float, substeps: int = 1,
             kappa: float = 0.0) -> np.ndarray:
    """``(K + 1, 6)`` states from ``x0`` under ``inputs`` ``(K, 2)``, RK4, each input held ``dt`` [s],
    on a path of constant curvature ``kappa`` [1/m]."""
    step = rk4_step(params, dt, substeps)
    states = [np.asarray(x0, dtype=np.float64)]
    for uc in inputs:
        states.append(np.asarray(step(states[-1], uc, kappa)).ravel())
    return np.array(states)
