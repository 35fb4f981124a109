"""The EV's motion over one control step: the Frenet-frame bicycle model in 10-ms RK4 sub-steps.

The EV moves on the main carriageway's Frenet frame with the path's curvature at its position; its
brakes hold it at standstill (it never reverses): the tyre model does not hold a car at rest, so a
(nearly) standing EV with the brakes on is held, and one that would stop within a sub-step stays
where it was.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from povl.plan.mpc import MPCParams
from povl.plan.vehicle import rk4_step

SIM_SUBSTEPS = 20  # RK4 sub-steps of 10 ms per 0.2-s control step (stiff tyre dynamics at low speed)
STANDSTILL_SPEED = 0.05  # [m/s] below which a braking EV stands


class EgoMotion:
    """Propagates the EV's state ``[s, u, d, v, psi, psi_dot]`` under the MPC's vehicle and step."""

    def __init__(self, mpc: MPCParams) -> None:
        self.dt = mpc.dt
        self._substep = rk4_step(mpc.vehicle, mpc.dt / SIM_SUBSTEPS)

    def advance(self, x: NDArray[np.float64], control: NDArray[np.float64], kappa: float) -> NDArray[np.float64]:
        """The EV's state ``(6,)`` after one control step under ``control`` ``(2,)`` [N, rad] on a path of
        curvature ``kappa`` [1/m]."""
        return self.path(x, control, kappa, 1)[-1]

    def path(self, x: NDArray[np.float64], control: NDArray[np.float64], kappa: float,
             points: int) -> NDArray[np.float64]:
        """The EV's states ``(points, 6)`` at ``points`` even instants of one control step (the last at
        its end)."""
        out = []
        every = SIM_SUBSTEPS // points
        for i in range(SIM_SUBSTEPS):
            if x[1] < STANDSTILL_SPEED and control[0] <= 0.0:  # (nearly) standing, brakes on: it holds
                x = x.copy()
                x[1] = x[3] = x[5] = 0.0
            else:
                nxt = np.asarray(self._substep(x, control, kappa)).ravel()
                if nxt[1] <= 0.0:  # comes to a stop within the sub-step: it stays where it was
                    nxt = x.copy()
                    nxt[1] = nxt[3] = nxt[5] = 0.0
                x = nxt
            if (i + 1) % every == 0:
                out.append(x)
        return np.array(out)
