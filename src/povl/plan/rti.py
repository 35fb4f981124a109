"""Real-time iteration: one Gauss-Newton QP per plan, along the shifted previous plan.

The MPC's dynamics are already linear in its decision variables (linearised along the shifted
previous plan, :func:`povl.plan.vehicle.linearised`) and every constraint of either mode is linear,
so only the potential field is not quadratic. Written as squared residuals ``r(z)``
(:mod:`povl.plan.field`), the cost is ``q(z) + |r(z)|^2`` with ``q`` quadratic (inputs, their
changes, tracking, slack penalties), and one QP at the initial guess ``z0`` (the previous plan
shifted by one step, as real-time-iteration MPC does, e.g. acados) gives the plan ``z0 + dz``::

    min_dz  1/2 dz' (Q + 2 J'J) dz + (grad q(z0) + 2 J' r(z0))' dz
    s.t.    lbg - g(z0) <= A dz <= ubg - g(z0)

with ``Q`` the Hessian of ``q``, ``J = dr/dz`` at ``z0`` and ``A = dg/dz``. The Gauss-Newton Hessian
``Q + 2 J'J`` is positive semidefinite by construction (the field's own curvature, negative near
an obstacle's peak, is left out), so no convexification is needed. The QP is solved by a solver
CasADi drives (:data:`QP_SOLVER`: PIQP, a sparse interior-point method, so no warm start). A guess
that is not a previous plan (the first plan of a scenario, the plan after a fail-safe, the first of
a contingency plan's branches) gets up to ``COLD_ITERATIONS`` Gauss-Newton steps instead of one.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from numpy.typing import NDArray

QP_SOLVER = "piqp"
COLD_ITERATIONS = 4  # Gauss-Newton steps from a guess that is not the previous plan (first plan, after a fail-safe)
STEP_TOLERANCE = 1e-3  # [m, m/s, rad, kN] a step this small ends the iterations
# the KKT system condensed (a few per cent faster, the same plans); not check_duality_gap off: it
# stopped early on plans a metre off IPOPT's (tests/test_rti.py). The other QP solvers CasADi offers
# were checked on a real QP of a merge (docs/planner.md) and are not used.
QP_OPTIONS = {"error_on_fail": False, "piqp": {"verbose": False, "kkt_solver": "sparse_ldlt_cond"}}


class RealTimeIteration:
    """The QP of one real-time iteration of an NLP whose constraints are linear in its decisions.

    Args:
        decisions: the NLP's decision vector ``z`` (CasADi MX); parameters: its parameter vector.
        quadratic: the quadratic part ``q(z)`` of its cost; residuals: the field's residuals ``r(z)``
            (the cost is ``q + |r|^2``); cost: the cost itself.
        constraints: ``g(z)`` (linear in ``z``), with ``lower <= g(z) <= upper`` (functions of the
            parameters alone).
    """

    def __init__(self, decisions: ca.MX, parameters: ca.MX, quadratic: ca.MX, residuals: ca.MX, cost: ca.MX,
                 constraints: ca.MX, lower: ca.MX, upper: ca.MX) -> None:
        jac = ca.jacobian(residuals, decisions)
        hessian = ca.hessian(quadratic, decisions)[0] + 2 * ca.mtimes(jac.T, jac)
        gradient = ca.gradient(quadratic, decisions) + 2 * ca.mtimes(jac.T, residuals)
        linear = ca.jacobian(constraints, decisions)
        # one call per plan: the QP's data and the cost at the linearisation point
        self._matrices = ca.Function("rti_matrices", [decisions, parameters],
                                     [hessian, gradient, linear, lower - constraints, upper - constraints,
                                      cost]).expand()
        self._qp = ca.conic("rti_qp", QP_SOLVER, {"h": hessian.sparsity(), "a": linear.sparsity()}, QP_OPTIONS)

    def solve(self, guess: NDArray[np.float64], parameters: NDArray[np.float64], iterations: int = 1
              ) -> tuple[NDArray[np.float64], float] | None:
        """The plan ``z0 + dz`` ``(nz,)`` of one QP at ``guess`` = ``z0`` and the Gauss-Newton model's cost
        there (the cost at ``z0`` plus the QP's value), or ``None`` when the QP solver fails. With
        ``iterations`` > 1, up to that many Gauss-Newton steps, each from the last one's plan (for a
        guess that is not a previous plan), stopping once a step moves no variable by ``STEP_TOLERANCE``;
        the cost is then the model's at the last linearisation point."""
        plan = guess
        for _ in range(iterations):
            hessian, gradient, linear, lower, upper, cost = self._matrices(plan, parameters)
            solution = self._qp(h=hessian, g=gradient, a=linear, lba=lower, uba=upper)
            step = np.asarray(solution["x"], dtype=np.float64).ravel()
            if not self._qp.stats().get("success", False) or not np.isfinite(step).all():
                return None
            plan = plan + step
            if np.abs(step).max() < STEP_TOLERANCE:
                break
        return plan, float(cost) + float(solution["cost"])
