"""The merge planner: bicycle model, potential field, MPC, safety rules and the merge decision.

Usable on its own: :class:`MergePlanner` plans one step from a :class:`PlannerInput`; the simulated
world around it is :mod:`povl.closed_loop`.
"""

from povl.plan.field import FieldParams, lane_field, road_field, vehicle_field
from povl.plan.merge_planner import MergePlanner, MergePlannerParams, PlannerInput, PlannerOutput
from povl.plan.mpc import Branch, BranchPlan, MPCParams, MPCPlanner, PlanResult
from povl.plan.vehicle import VehicleParams, dynamics, linearised, rk4_step, simulate

__all__ = [
    "Branch",
    "BranchPlan",
    "FieldParams",
    "MPCParams",
    "MPCPlanner",
    "MergePlanner",
    "MergePlannerParams",
    "PlanResult",
    "PlannerInput",
    "PlannerOutput",
    "VehicleParams",
    "dynamics",
    "lane_field",
    "linearised",
    "rk4_step",
    "road_field",
    "simulate",
    "vehicle_field",
]
