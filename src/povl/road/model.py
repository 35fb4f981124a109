"""The road model of one carriageway: lanes, their types, its ramps and reference paths, in one Frenet frame.

Lanes are numbered by *slot*, from right to left: slot 0 is the auxiliary slot beside the rightmost
main lane, which holds every ramp's auxiliary lane (acceleration, weaving or deceleration lane) and
counts a ramp's slip road or off-ramp while it runs beside the carriageway; slots 1..n are the main
lanes (slot 1 the rightmost lane of the widest cross-section). A road without ramps (highD) has an
empty slot 0. Boundaries are sampled on a common grid of the main path's ``s``; where a lane does
not exist its boundaries coincide, so it has zero width there (a lane drop narrows a main slot to
zero width).

Lane types (the environment features): 0 no lane, 1 normal lane, 2 "expect merging" lane (crossings
are expected into it), 3 merge lane (crossings are expected out of it), painted per ramp over the
stretch of the carriageway it runs beside:

| ramp | slot 0 | the rightmost main lane beside it |
|---|---|---|
| entry (acceleration lane; slip road upstream) | 3 | 2 |
| weaving (auxiliary lane from on-ramp to off-ramp) | 3 | 2 |
| exit (deceleration lane; off-ramp downstream) | 2 | 3 |

A weaving section sees crossings both ways; it is typed as an entry because every vehicle that
joined on its on-ramp and does not leave again must cross out of the auxiliary lane. A lane drop
that is not a ramp keeps type 1 until the lane ends.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from povl.road.frenet import ReferencePath

LANE_NONE, LANE_NORMAL, LANE_EXPECT_MERGING, LANE_MERGE = 0, 1, 2, 3
MERGE_SLOT = 0
PATH_MAIN, PATH_SLIP = 0, 1
NO_RAMP = -1
MIN_LANE_WIDTH_M = 0.5  # a main slot narrower than this does not exist there (after a lane drop)


@dataclass(frozen=True)
class Ramp:
    """One ramp of a carriageway and the reference path of the vehicles that use it.

    Attributes:
        name: e.g. ``entry-1``.
        kind: ``entry``, ``weaving`` or ``exit``.
        path: entry and weaving: the slip road's centre line, continued along the auxiliary lane's
            and beyond it parallel to the carriageway, ``s = 0`` [m] where the slip road becomes the
            auxiliary lane; exit: deceleration lane and off-ramp, ``s = 0`` where it starts.
        lane_range: ``(s_start, s_end)`` [m] of the auxiliary lane in the main frame, or ``None``
            where the ramp joins or leaves a main lane directly.
        beside_range: ``(s_start, s_end)`` [m], main frame, over which the ramp (its slip road,
            auxiliary lane and off-ramp) runs beside the carriageway.
        width: lane width [m] of its slip road (entry, weaving) or off-ramp (exit).
        leave_path: weaving only: the auxiliary lane's centre line continued along the off-ramp,
            ``s = 0`` where the auxiliary lane starts, for the vehicles that leave by it.
    """

    name: str
    kind: str
    path: ReferencePath
    lane_range: tuple[float, float] | None
    beside_range: tuple[float, float]
    width: float
    leave_path: ReferencePath | None = None

    @property
    def joins(self) -> bool:
        """Whether vehicles join the carriageway from it (entry, weaving)."""
        return self.kind in ("entry", "weaving")

    @property
    def leaves(self) -> bool:
        """Whether vehicles leave the carriageway onto it (exit, weaving)."""
        return self.kind in ("exit", "weaving")


@dataclass
class RoadModel:
    """Lanes of one carriageway in the main path's Frenet frame, and its ramps.

    Attributes:
        main_path: reference along the carriageway: the right boundary of its rightmost main lane
            that runs its whole length; ``s = 0`` [m] level with the start of its first ramp's
            auxiliary lane (or the path's start).
        grid_s: ``(K,)`` main-frame ``s`` [m] at which boundaries are sampled, increasing.
        boundaries: ``(n_slots + 1, K)`` main-frame ``d`` [m] of the slot boundaries, right to left.
        ramps: the carriageway's ramps in driving order; ramp ``r`` is path ``r + 1`` (see :attr:`paths`).
        name: the carriageway's name.
    """

    main_path: ReferencePath
    grid_s: NDArray[np.float64]
    boundaries: NDArray[np.float64]
    ramps: list[Ramp] = field(default_factory=list)
    name: str = "carriageway-0"

    @property
    def n_slots(self) -> int:
        """Lane slots including the (possibly empty) auxiliary slot 0."""
        return len(self.boundaries) - 1

    @property
    def paths(self) -> list[ReferencePath]:
        """Every reference path by id: 0 the main path, ``r + 1`` ramp ``r``'s path, then the leave
        paths of the weaving ramps in ramp order (see :meth:`leave_path_id`)."""
        return [self.main_path, *(r.path for r in self.ramps),
                *(r.leave_path for r in self.ramps if r.leave_path is not None)]

    def path(self, index: int) -> ReferencePath:
        """Reference path ``index`` (see :attr:`paths`)."""
        return self.main_path if index == PATH_MAIN else self.paths[index]

    def leave_path_id(self, ramp: int) -> int:
        """Path id of those who leave by ramp ``ramp``: its leave path (weaving), else its path."""
        if self.ramps[ramp].leave_path is None:
            return ramp + 1
        return 1 + len(self.ramps) + sum(r.leave_path is not None for r in self.ramps[:ramp])

    def path_width(self) -> NDArray[np.float64]:
        """Lane width [m] of the ramp road of every path id (NaN for the main path)."""
        return np.array([np.nan, *(r.width for r in self.ramps),
                         *(r.width for r in self.ramps if r.leave_path is not None)])

    def boundary_d(self, index: int, s: NDArray[np.float64]) -> NDArray[np.float64]:
        """Main-frame ``d`` [m] of slot boundary ``index`` (0 = right of slot 0) at ``s`` [m]."""
        return np.interp(s, self.grid_s, self.boundaries[index])

    def slot_of(self, s: NDArray[np.float64], d: NDArray[np.float64]) -> NDArray[np.int64]:
        """Slot of main-frame points ``(s, d)`` [m]; -1 right of the road, ``n_slots`` left of it."""
        slot = np.full(np.shape(s), -1, dtype=np.int64)
        for index in range(self.n_slots + 1):
            slot += d >= self.boundary_d(index, s)
        return slot

    def _main_slot_exists(self, slot: int, s: NDArray[np.float64]) -> NDArray[np.bool_]:
        width = self.boundary_d(slot + 1, s) - self.boundary_d(slot, s)
        return width > MIN_LANE_WIDTH_M

    def rightmost_main_slot(self, s: NDArray[np.float64]) -> NDArray[np.int64]:
        """The rightmost main slot that exists at main-frame ``s`` [m] (1 unless a lane has dropped)."""
        s = np.asarray(s, np.float64)
        out = np.full(s.shape, 1, dtype=np.int64)
        found = np.zeros(s.shape, dtype=bool)
        for slot in range(1, self.n_slots):
            here = ~found & self._main_slot_exists(slot, s)
            out[here] = slot
            found |= here
        return out

    def slot_exists(self, slot: NDArray[np.int64], s: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Whether lane ``slot`` exists at main-frame ``s`` [m] (slot 0: beside a ramp)."""
        slot, s = np.broadcast_arrays(np.asarray(slot), np.asarray(s, np.float64))
        exists = np.zeros(slot.shape, dtype=bool)
        for index in range(1, self.n_slots):
            rows = slot == index
            if rows.any():
                exists[rows] = self._main_slot_exists(index, s[rows])
        for ramp in self.ramps:
            exists |= (slot == MERGE_SLOT) & (s >= ramp.beside_range[0]) & (s <= ramp.beside_range[1])
        return exists

    def slot_type(self, slot: NDArray[np.int64], s: NDArray[np.float64]) -> NDArray[np.int8]:
        """Type (0-3) of lane ``slot`` at main-frame ``s`` [m]; 0 where it does not exist."""
        slot, s = np.broadcast_arrays(np.asarray(slot), np.asarray(s, np.float64))
        out = np.where(self.slot_exists(slot, s), LANE_NORMAL, LANE_NONE).astype(np.int8)
        if self.ramps:
            beside_main = self.rightmost_main_slot(s)
            for ramp in self.ramps:
                inside = (s >= ramp.beside_range[0]) & (s <= ramp.beside_range[1])
                aux, main = (LANE_MERGE, LANE_EXPECT_MERGING) if ramp.joins else (LANE_EXPECT_MERGING, LANE_MERGE)
                out[(slot == beside_main) & inside] = main
                out[(slot == MERGE_SLOT) & inside] = aux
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
