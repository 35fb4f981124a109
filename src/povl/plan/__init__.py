"""Motion planning: bicycle model, potential field, MPC and planning metrics."""

from povl.plan.field import FieldParams, lane_field, road_field, vehicle_field
from povl.plan.metrics import inverse_ttc, jerk
from povl.plan.mpc import MPCParams, MPCPlanner, PlanResult
from povl.plan.vehicle import VehicleParams, dynamics, linearised, rk4_step, simulate

__all__ = [
    "FieldParams",
    "MPCParams",
    "MPCPlanner",
    "PlanResult",
    "VehicleParams",
    "dynamics",
    "inverse_ttc",
    "jerk",
    "lane_field",
    "linearised",
    "rk4_step",
    "road_field",
    "simulate",
    "vehicle_field",
]
