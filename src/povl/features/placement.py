"""How a vehicle is placed on its road: main-lane steps, joining marks, its reference path, its lane
slot, its ramp, and where an observation is cut. One set of decision functions for both users:
``povl prepare`` (:mod:`povl.features.scene`) scans a whole recording's rows at once, the online scene
(:mod:`povl.online.scene`) folds them one frame at a time; each passes the same quantities (the
latest step or row index of an event within the vehicle's run), so the two cannot drift apart.

Rules (all vectorised over ``N`` rows):

* a row is on a main lane when its main-frame slot is one of the main lanes (not the auxiliary slot 0
  nor left of the road);
* a joining ramp marks a row on its slip road, or a run's first row on its auxiliary lane right of
  the main lanes (a vehicle first seen there came from the ramp);
* a vehicle follows the path of the joining ramp that marked it last, if that was after its last
  main-lane row (and after any other ramp's mark); right of the main lanes, on a leaving ramp's
  off-ramp (or its auxiliary lane, unless it joined there) it follows that ramp's leave path; else
  the main path;
* on a ramp path the lane slot is the merge slot; on the main path the main-frame slot, clipped to
  the road's slots (slot 0 only where an auxiliary lane exists);
* a row's ramp is its lanelet's where that belongs to one, else the ramp whose stretch beside the
  carriageway is nearest;
* an observation is cut where a row on a ramp path follows rows whose coordinates are in another
  ramp path's frame (two ramp paths within one horizon).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from povl.road import MERGE_SLOT, PATH_MAIN, RoadModel
from povl.road.site_roads import ROLE_EXIT, ROLE_LANE, ROLE_SLIP


def on_main_lane(road: RoadModel, slot_main: NDArray[np.int64]) -> NDArray[np.bool_]:
    """``(N,)`` whether each row's main-frame slot is a main lane."""
    return (slot_main >= 1) & (slot_main < road.n_slots)


def joining_mark(ramp: int, lanelet_ramp: NDArray[np.int64], role: NDArray[np.int64], run_start: NDArray[np.bool_],
                 right: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """``(N,)`` whether joining ramp ``ramp`` marks each row: on its slip road, or at the run's first row
    (``run_start``) on its auxiliary lane right of the main lanes (``right``)."""
    return (lanelet_ramp == ramp) & ((role == ROLE_SLIP) | (run_start & right & (role == ROLE_LANE)))


def path_ids(road: RoadModel, latest_marks: NDArray[np.int64], last_main: NDArray[np.int64], none: int,
             slot_main: NDArray[np.int64], lanelet_ramp: NDArray[np.int64], role: NDArray[np.int64]
             ) -> NDArray[np.int64]:
    """``(N,)`` the reference path (id, see :attr:`RoadModel.paths`) each row follows.

    Args:
        latest_marks: ``(N, R)`` the latest step (or row) of the run, up to this row, that each ramp
            marked (:func:`joining_mark`; ``none`` where it never did or does not join).
        last_main: ``(N,)`` the latest step (or row) of the run, up to this row, on a main lane (``none``:
            never); ``none`` is below every real step (or row).
        slot_main, lanelet_ramp, role: each row's main-frame slot, its lanelet's ramp and role.
    """
    out = np.full(len(slot_main), PATH_MAIN, np.int64)
    joined_at = np.full(len(slot_main), none, np.int64)
    for r, ramp in enumerate(road.ramps):
        if ramp.joins:
            latest = latest_marks[:, r]
            joining = (latest > last_main) & (latest > joined_at)
            out[joining] = r + 1
            joined_at = np.where(joining, latest, joined_at)
    right = slot_main <= MERGE_SLOT
    for r, ramp in enumerate(road.ramps):
        if ramp.leaves:
            on_ramp = (lanelet_ramp == r) & right
            leaving = on_ramp & ((role == ROLE_EXIT) | ((role == ROLE_LANE) & (out == PATH_MAIN)))
            out[leaving] = road.leave_path_id(r)
    return out


def lane_slots(road: RoadModel, slot_main: NDArray[np.int64], s_main: NDArray[np.float64],
               path: NDArray[np.integer]) -> NDArray[np.int64]:
    """``(N,)`` each row's lane slot: the merge slot on a ramp path, else its main-frame slot clipped to
    the road (slot 0 only where an auxiliary lane exists at ``s_main``)."""
    lowest = np.where(road.slot_exists(np.zeros_like(slot_main), s_main), 0, 1)
    slot = np.clip(slot_main, lowest, road.n_slots - 1)
    slot[path != PATH_MAIN] = MERGE_SLOT
    return slot


def row_ramps(road: RoadModel, lanelet_ramp: NDArray[np.int64], s_main: NDArray[np.float64]) -> NDArray[np.int64]:
    """``(N,)`` each row's ramp: its lanelet's (>= 0), else the one whose stretch beside the carriageway
    is nearest to ``s_main`` [m] (the road must have ramps)."""
    lo = np.array([ramp.beside_range[0] for ramp in road.ramps])
    hi = np.array([ramp.beside_range[1] for ramp in road.ramps])
    gap = np.maximum(np.maximum(lo[None, :] - s_main[:, None], s_main[:, None] - hi[None, :]), 0.0)
    return np.where(lanelet_ramp >= 0, lanelet_ramp, np.argmin(gap, axis=1)).astype(np.int64)


def starts_observation(continuing: NDArray[np.bool_], path: NDArray[np.integer],
                       previous_frame: NDArray[np.integer]) -> NDArray[np.bool_]:
    """``(N,)`` whether a row of a continuing run cuts its observation: it is on a ramp path while the
    row before was in another ramp path's frame (``previous_frame``; the main path's: no cut)."""
    return continuing & (path != PATH_MAIN) & (previous_frame != PATH_MAIN) & (previous_frame != path)
