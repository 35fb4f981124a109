"""The road model of one carriageway: lanes, their types and reference paths, in one Frenet frame.

Lanes are numbered by *slot*, from right to left: slot 0 is the merge (acceleration) lane, which
continues upstream as the slip road, and slots 1..n are the main-carriageway lanes (slot 1 the
rightmost). A road without an on-ramp (highD) has an empty slot 0. Boundaries are sampled on a
common grid of the main path's ``s``; where the merge lane does not exist its right boundary
coincides with slot 1's, so slot 0 has zero width there.

Lane types (the environment features): 0 no lane, 1 normal lane, 2 "expect merging" lane
(crossings are expected into it: the rightmost main lane alongside the slip road and the merge
lane), 3 merge lane (crossings are expected out of it: the acceleration lane and, upstream, the
slip road, which counts as slot 0 while it runs beside the carriageway).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from povl.road.frenet import ReferencePath

LANE_NONE, LANE_NORMAL, LANE_EXPECT_MERGING, LANE_MERGE = 0, 1, 2, 3
MERGE_SLOT = 0
PATH_MAIN, PATH_SLIP = 0, 1


@dataclass
class RoadModel:
    """Lanes of one carriageway in the main path's Frenet frame.

    Attributes:
        main_path: reference along the main carriageway: the right boundary of the rightmost main
            lane, ``s = 0`` [m] level with the start of the merge lane (or the path's start).
        slip_path: reference along the slip road's centre line, continued along the merge lane's
            centre and beyond it parallel to the main carriageway; ``s = 0`` [m] where the slip
            road becomes the merge lane. ``None`` without an on-ramp.
        grid_s: ``(K,)`` main-frame ``s`` [m] at which boundaries are sampled, increasing.
        boundaries: ``(n_slots + 1, K)`` main-frame ``d`` [m] of the slot boundaries, right to left.
        merge_range: ``(s_start, s_end)`` [m] of the merge lane in the main frame, or ``None``.
        ramp_start: main-frame ``s`` [m] where the slip road starts (slot 0 exists from there to
            the end of the merge lane).
        slip_width: lane width [m] of the slip road.
    """

    main_path: ReferencePath
    slip_path: ReferencePath | None
    grid_s: NDArray[np.float64]
    boundaries: NDArray[np.float64]
    merge_range: tuple[float, float] | None
    ramp_start: float = 0.0
    slip_width: float = 3.5

    @property
    def n_slots(self) -> int:
        """Lane slots including the (possibly empty) merge slot 0."""
        return len(self.boundaries) - 1

    def boundary_d(self, index: int, s: NDArray[np.float64]) -> NDArray[np.float64]:
        """Main-frame ``d`` [m] of slot boundary ``index`` (0 = right of slot 0) at ``s`` [m]."""
        return np.interp(s, self.grid_s, self.boundaries[index])

    def slot_of(self, s: NDArray[np.float64], d: NDArray[np.float64]) -> NDArray[np.int64]:
        """Slot of main-frame points ``(s, d)`` [m]; -1 right of the road, ``n_slots`` left of it."""
        slot = np.full(np.shape(s), -1, dtype=np.int64)
        for index in range(self.n_slots + 1):
            slot += d >= self.boundary_d(index, s)
        return slot

    def slot_exists(self, slot: NDArray[np.int64], s: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Whether lane ``slot`` exists at main-frame ``s`` [m] (slot 0: slip road or merge lane)."""
        slot = np.asarray(slot)
        exists = (slot >= 1) & (slot < self.n_slots)
        if self.merge_range is not None:
            exists |= (slot == MERGE_SLOT) & (s >= self.ramp_start) & (s <= self.merge_range[1])
        return exists

    def slot_type(self, slot: NDArray[np.int64], s: NDArray[np.float64]) -> NDArray[np.int8]:
        """Type (0-3) of lane ``slot`` at main-frame ``s`` [m]; 0 where it does not exist."""
        slot = np.asarray(slot)
        out = np.where(self.slot_exists(slot, s), LANE_NORMAL, LANE_NONE).astype(np.int8)
        if self.merge_range is not None:
            beside_ramp = (s >= self.ramp_start) & (s <= self.merge_range[1])
            out[(slot == 1) & beside_ramp] = LANE_EXPECT_MERGING
            out[(slot == MERGE_SLOT) & beside_ramp] = LANE_MERGE
        return out

    def slot_width(self, slot: NDArray[np.int64], s: NDArray[np.float64]) -> NDArray[np.float64]:
        """Width [m] of lane ``slot`` (clipped to the road) at main-frame ``s`` [m]."""
        k = np.clip(slot, 0, self.n_slots - 1)
        return self.slot_right_d(k + 1, s) - self.slot_right_d(k, s)

    def slot_right_d(self, slot: NDArray[np.int64], s: NDArray[np.float64]) -> NDArray[np.float64]:
        """Main-frame ``d`` [m] of the right boundary of ``slot`` (boundary ``slot``) at ``s`` [m]."""
        k = np.clip(np.asarray(slot), 0, self.n_slots)
        out = np.empty(np.shape(s))
        for index in np.unique(k):
            rows = k == index
            out[rows] = self.boundary_d(int(index), np.asarray(s)[rows])
        return out
