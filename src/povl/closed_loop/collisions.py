"""Collisions between the EV and the other vehicles as oriented boxes, and whose fault they are.

Boxes live in the road's Frenet frame (``s``, ``d``, heading relative to the road), which is locally
Cartesian to within ``|kappa| * d * length`` (under 1 % of a car's length at a 300-m radius), enough
for an overlap test. The test is the separating-axis theorem on two rectangles, vectorised over the
other vehicles. CommonRoad's drivability checker (2025.4.0) has a wheel for this Python and accepts
numpy 2, but brings commonroad-io, commonroad-vehicle-models, polygon3 and shapely for what is here
a rectangle overlap; it is left for drivable-area checks on real lanelet maps.

The fault rule follows nuPlan's at-fault collisions:

* a stationary EV is never at fault (in replay a recorded car drives on into it, and may end with
  its centre ahead of the EV's);
* a moving EV hits a vehicle whose centre is ahead of its own: the EV's fault;
* a vehicle whose centre is behind the EV's hits it: not the EV's fault when the EV has kept its
  lane for the last ``cut_in_s`` seconds; the EV's fault when it entered that vehicle's lane (the
  vehicle's centre is in the lane the EV's centre is in) within ``cut_in_s`` (it cut in), or when
  that vehicle's centre is beside the EV (not behind its rear bumper) and the EV moves sideways
  towards it (a side swipe). A vehicle behind in another lane — the one the EV is leaving, say,
  that a car following it there drives on into, or that a car weaving out of the EV's new lane
  enters behind it — was not cut in on: nuPlan counts every strike from behind as the other's
  ("active rear"); here only the side swipe remains the EV's;
* a contact keeps the fault of its first step while it lasts (:func:`povl.closed_loop.scoring.trace_of`):
  a replayed car that cannot react drives on through a slower EV and ends beside or ahead of it,
  which read at a later step as the EV's fault.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FAULT_RULE_VERSION = 2  # raised when the rule's logic changes, so that stored study results are redone


def box_corners(s: NDArray[np.float64], d: NDArray[np.float64], heading: NDArray[np.float64],
                length: NDArray[np.float64], width: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(M, 4, 2)`` corners ``(s, d)`` [m] of ``M`` boxes centred at ``(s, d)`` with ``heading`` [rad]."""
    c, si = np.cos(heading), np.sin(heading)
    hl, hw = 0.5 * np.asarray(length, np.float64), 0.5 * np.asarray(width, np.float64)
    local = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])
    ls = local[None, :, 0] * hl[:, None]
    ld = local[None, :, 1] * hw[:, None]
    return np.stack([s[:, None] + ls * c[:, None] - ld * si[:, None],
                     d[:, None] + ls * si[:, None] + ld * c[:, None]], axis=-1)


def boxes_overlap(ego: NDArray[np.float64], others: NDArray[np.float64]) -> NDArray[np.bool_]:
    """``(M,)`` whether the ego box ``(4, 2)`` overlaps each of the boxes ``(M, 4, 2)`` (separating axes)."""
    if len(others) == 0:
        return np.zeros(0, bool)
    ego_axes = np.stack([ego[1] - ego[0], ego[3] - ego[0]])  # (2, 2)
    other_axes = np.stack([others[:, 1] - others[:, 0], others[:, 3] - others[:, 0]], axis=1)  # (M, 2, 2)
    axes = np.concatenate([np.broadcast_to(ego_axes, (len(others), 2, 2)), other_axes], axis=1)  # (M, 4, 2)
    proj_ego = np.einsum("mad,pd->map", axes, ego)  # (M, 4 axes, 4 corners)
    proj_other = np.einsum("mad,mpd->map", axes, others)
    separated = (proj_ego.max(axis=2) < proj_other.min(axis=2)) | (proj_other.max(axis=2) < proj_ego.min(axis=2))
    return ~separated.any(axis=1)


@dataclass(frozen=True)
class FaultRule:
    """Attributes: cut_in_s: [s] after entering a lane during which being struck from behind is the EV's
    fault; stationary_speed: [m/s] below which the EV counts as stationary; sideways_speed: [m/s] of
    lateral motion towards the other vehicle that makes a side contact the EV's."""

    cut_in_s: float = 2.0
    stationary_speed: float = 0.5
    sideways_speed: float = 0.2


def at_fault(rule: FaultRule, ev_s: float, ev_d: float, ev_length: float, ev_speed: float, ev_lateral_speed: float,
             since_lane_change_s: float, other_s: NDArray[np.float64], other_d: NDArray[np.float64],
             in_ev_lane: NDArray[np.bool_]) -> bool:
    """Whether a contact with the vehicles at ``(other_s, other_d)`` [m] (the overlapping ones, ``(C,)``)
    is the EV's fault; ``in_ev_lane`` ``(C,)``: each one's centre is in the lane slot of the EV's centre;
    ``since_lane_change_s`` [s]: since the EV's centre entered its lane."""
    if ev_speed < rule.stationary_speed:  # a replayed car may drive into, even through, a standing EV
        return False
    if (other_s > ev_s).any():
        return True
    beside = other_s >= ev_s - 0.5 * ev_length
    towards = beside & (np.sign(other_d - ev_d) * ev_lateral_speed > rule.sideways_speed)
    cut_in = since_lane_change_s < rule.cut_in_s and bool(np.any(in_ev_lane))
    return cut_in or bool(towards.any())
