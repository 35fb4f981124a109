"""Vehicles at one instant as a struct of arrays: the one vehicle-state type that frames, world
snapshots, perception and the scenario log share."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from povl.errors import PovlInputError

# the columns of ``VehicleStates.kinematics``, in the recording's frame (see :class:`~povl.data.Recording`)
KINEMATICS = ("x", "y", "heading", "vx", "vy", "ax", "ay")


@dataclass(frozen=True)
class VehicleStates:
    """``N`` vehicles at one instant.

    Attributes:
        track_id: ``(N,)`` int64 ids.
        kinematics: ``(N, 7)`` float64 centre ``x, y`` [m], ``heading`` [rad], velocity ``vx, vy`` [m/s] and
            acceleration ``ax, ay`` [m/s^2] (:data:`KINEMATICS`).
        length, width: ``(N,)`` float64 size [m].
        lanelet_id: ``(N,)`` int64 lanelet where known, -1 where not.
    """

    track_id: NDArray[np.int64]
    kinematics: NDArray[np.float64]
    length: NDArray[np.float64]
    width: NDArray[np.float64]
    lanelet_id: NDArray[np.int64]

    def __post_init__(self) -> None:
        n = len(self.track_id)
        if self.kinematics.shape != (n, len(KINEMATICS)):
            raise PovlInputError(f"vehicle states: kinematics of shape {self.kinematics.shape} for {n} vehicles")
        for name in ("length", "width", "lanelet_id"):
            if len(getattr(self, name)) != n:
                raise PovlInputError(f"vehicle states: {len(getattr(self, name))} values of {name} for {n} vehicles")

    @classmethod
    def empty(cls) -> VehicleStates:
        """No vehicles."""
        return cls(np.zeros(0, np.int64), np.zeros((0, len(KINEMATICS))), np.zeros(0), np.zeros(0),
                   np.zeros(0, np.int64))

    def __len__(self) -> int:
        return len(self.track_id)

    def take(self, rows: NDArray[np.int64]) -> VehicleStates:
        """The vehicles at positions ``rows`` ``(K,)``, in that order."""
        return VehicleStates(self.track_id[rows], self.kinematics[rows], self.length[rows], self.width[rows],
                             self.lanelet_id[rows])

    @classmethod
    def concat(cls, parts: Sequence[VehicleStates]) -> VehicleStates:
        """``parts`` one after the other."""
        if not parts:
            return cls.empty()
        return cls(np.concatenate([p.track_id for p in parts]), np.concatenate([p.kinematics for p in parts]),
                   np.concatenate([p.length for p in parts]), np.concatenate([p.width for p in parts]),
                   np.concatenate([p.lanelet_id for p in parts]))

    def column(self, name: str) -> NDArray[np.float64]:
        """``(N,)`` one of the :data:`KINEMATICS` columns."""
        return self.kinematics[:, KINEMATICS.index(name)]
