"""One frame of tracked vehicles: what a perception stack hands the online scene at every tick."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from povl.data import Recording
from povl.data.vehicle_states import KINEMATICS, VehicleStates
from povl.errors import PovlInputError

FLOAT_FIELDS = (*KINEMATICS, "length", "width")


@dataclass
class Frame:
    """The tracked vehicles at one frame, in the project's frame (see :class:`povl.data.Recording`).

    Attributes:
        frame: frame index at the scene's frame rate (``frame / frame_rate`` is the time [s]).
        track_id: ``(N,)`` int64 track ids, unique within the frame; an id may be used again by
            another vehicle once its first vehicle has left.
        x, y: ``(N,)`` centre [m]; heading ``(N,)`` [rad], counter-clockwise from +x.
        vx, vy: ``(N,)`` velocity [m/s]; ax, ay: ``(N,)`` acceleration [m/s^2].
        length, width: ``(N,)`` vehicle size [m].
        lanelet_id: ``(N,)`` int64 lanelet of each vehicle where known, -1 where not (exiD maps;
            located from ``x, y`` where unknown). ``None``: all unknown.
        direction: ``(N,)`` int64 highD driving direction (1 upper, 2 lower); unused on lanelet maps.
        vehicle_class: ``(N,)`` lower-case class names; vehicles of classes that the features leave
            out are dropped. ``None``: every vehicle counts.
    """

    frame: int
    track_id: NDArray[np.int64]
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    heading: NDArray[np.float64]
    vx: NDArray[np.float64]
    vy: NDArray[np.float64]
    ax: NDArray[np.float64]
    ay: NDArray[np.float64]
    length: NDArray[np.float64]
    width: NDArray[np.float64]
    lanelet_id: NDArray[np.int64] | None = None
    direction: NDArray[np.int64] | None = None
    vehicle_class: NDArray[np.str_] | None = None

    def __post_init__(self) -> None:
        self.track_id = np.asarray(self.track_id, np.int64).ravel()
        n = len(self.track_id)
        for name in FLOAT_FIELDS:
            values = np.asarray(getattr(self, name), np.float64).ravel()
            if len(values) != n:
                raise PovlInputError(f"frame {self.frame}: {name} has {len(values)} values for {n} vehicles")
            if not np.isfinite(values).all():
                raise PovlInputError(f"frame {self.frame}: {name} is not finite for track "
                                     f"{int(self.track_id[np.argmax(~np.isfinite(values))])}")
            setattr(self, name, values)
        for name, dtype in (("lanelet_id", np.int64), ("direction", np.int64), ("vehicle_class", np.str_)):
            values = getattr(self, name)
            if values is not None:
                values = np.asarray(values, dtype).ravel()
                if len(values) != n:
                    raise PovlInputError(f"frame {self.frame}: {name} has {len(values)} values for {n} vehicles")
                setattr(self, name, values)
        if n and len(np.unique(self.track_id)) != n:
            raise PovlInputError(f"frame {self.frame}: a track id appears twice")

    def __len__(self) -> int:
        return len(self.track_id)

    @classmethod
    def of_states(cls, frame: int, states: VehicleStates, direction: NDArray[np.int64] | None = None,
                  vehicle_class: NDArray[np.str_] | None = None) -> Frame:
        """The frame ``frame`` of the vehicles ``states`` (validated as any frame)."""
        columns = {name: states.kinematics[:, i] for i, name in enumerate(KINEMATICS)}
        return cls(frame, states.track_id, **columns, length=states.length, width=states.width,
                   lanelet_id=states.lanelet_id, direction=direction, vehicle_class=vehicle_class)

    @property
    def states(self) -> VehicleStates:
        """The frame's vehicles as :class:`VehicleStates` (lanelets -1 where unknown)."""
        kinematics = np.stack([getattr(self, name) for name in KINEMATICS], axis=1).reshape(len(self), len(KINEMATICS))
        lanelet = self.lanelet_id if self.lanelet_id is not None else np.full(len(self), -1, np.int64)
        return VehicleStates(self.track_id, kinematics, self.length, self.width, lanelet)

    def take(self, rows: NDArray[np.int64]) -> Frame:
        """The vehicles ``rows`` of this frame."""
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        return Frame(**{k: (v if k == "frame" or v is None else v[rows]) for k, v in values.items()})


def recording_frames(recording: Recording, frame_step: int = 1) -> Iterator[Frame]:
    """The frames of a recording in time order, every ``frame_step``-th (frames divisible by it)."""
    tracks = recording.tracks
    frames = tracks["frame"].to_numpy()
    keep = np.flatnonzero(frames % frame_step == 0)
    order = keep[np.lexsort((tracks["track_id"].to_numpy()[keep], frames[keep]))]
    classes = recording.track_meta.set_index("track_id")["vehicle_class"]
    columns = {name: tracks[name].to_numpy()[order] for name in ("track_id", *FLOAT_FIELDS, "lanelet_id",
                                                                  "direction")}
    columns["vehicle_class"] = classes.reindex(columns["track_id"]).to_numpy().astype(str)
    frame_of = frames[order]
    if not len(order):
        return
    starts = np.flatnonzero(np.concatenate([[True], frame_of[1:] != frame_of[:-1]]))
    ends = np.concatenate([starts[1:], [len(order)]])
    for start, end in zip(starts.tolist(), ends.tolist(), strict=True):
        yield Frame(int(frame_of[start]), **{k: v[start:end] for k, v in columns.items()})
