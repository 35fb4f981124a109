"""One road's vehicles at the sample rate, in the road's Frenet frames, each on its lane slot."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from povl.data import ExidRoad, HighdRoad, Recording
from povl.errors import PovlInputError
from povl.features.config import FeatureConfig
from povl.road import (
    MERGE_SLOT,
    PATH_MAIN,
    PATH_SLIP,
    RoadModel,
    road_from_lanelets,
    road_from_markings,
    site_lanelets_from_description,
    site_lanelets_from_map,
)
from povl.trackops import cumulative_max, track_bounds


@dataclass
class Scene:
    """Vehicles of one carriageway at the sample rate; rows grouped by segment, steps increasing.

    A segment is a run of consecutive sample steps of one track (a track with a gap becomes two).

    Attributes:
        road: the road model.
        direction: highD driving direction (1, 2) or 0 for exiD.
        track_id: ``(N,)`` source track id.
        segment: ``(N,)`` segment index (0..).
        step: ``(N,)`` sample step (source frame // frame step).
        x, y: ``(N,)`` centre [m].
        heading: ``(N,)`` [rad].
        vx, vy: ``(N,)`` [m/s]; ax, ay: ``(N,)`` [m/s^2], from the full-rate data.
        length, width: ``(N,)`` vehicle size [m].
        s_main, d_main: ``(N,)`` main-frame coordinates [m].
        slot: ``(N,)`` lane slot (0 merge lane or slip road, 1.. main lanes).
        path: ``(N,)`` associated path (0 main, 1 slip road).
        s_slip, d_slip: ``(N,)`` slip-frame coordinates [m] for segments that use the slip path, else NaN.
    """

    road: RoadModel
    direction: int
    track_id: NDArray[np.int64]
    segment: NDArray[np.int64]
    step: NDArray[np.int64]
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    heading: NDArray[np.float64]
    vx: NDArray[np.float64]
    vy: NDArray[np.float64]
    ax: NDArray[np.float64]
    ay: NDArray[np.float64]
    length: NDArray[np.float64]
    width: NDArray[np.float64]
    s_main: NDArray[np.float64]
    d_main: NDArray[np.float64]
    slot: NDArray[np.int64]
    path: NDArray[np.int8]
    s_slip: NDArray[np.float64]
    d_slip: NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.step)

    def path_coordinates(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(s, d)`` [m] of every row in its associated path's frame."""
        slip = self.path == PATH_SLIP
        return np.where(slip, self.s_slip, self.s_main), np.where(slip, self.d_slip, self.d_main)


def road_of(recording: Recording) -> dict[int, RoadModel]:
    """The road model(s) of a recording, keyed by driving direction (exiD: a single key 0)."""
    road = recording.road
    if isinstance(road, HighdRoad):
        return {direction: road_from_markings(m) for direction, m in sorted(road.lane_markings.items())}
    assert isinstance(road, ExidRoad)
    lanelets = (
        site_lanelets_from_description(road.site) if road.site is not None
        else site_lanelets_from_map(road.lanelet_map)
    )
    return {0: road_from_lanelets(road.lanelet_map, lanelets)}


def build_scenes(recording: Recording, config: FeatureConfig) -> list[Scene]:
    """Downsample a recording to the sample rate and place every vehicle on its road."""
    step_frames = config.frame_step(recording.frame_rate)
    tracks = recording.tracks
    classes = recording.track_meta.set_index("track_id")["vehicle_class"]
    keep_class = classes.reindex(tracks["track_id"].to_numpy()).isin(config.vehicle_classes).to_numpy()
    keep = keep_class & (tracks["frame"].to_numpy() % step_frames == 0)
    sampled = tracks[keep]
    scenes = []
    for direction, road in road_of(recording).items():
        rows = sampled[sampled["direction"].to_numpy() == direction] if direction else sampled
        if len(rows) == 0:
            continue
        scenes.append(_scene(rows, road, direction, step_frames))
    if not scenes:
        raise PovlInputError(f"recording {recording.recording_id}: no vehicles of classes {config.vehicle_classes}")
    return scenes


def _scene(rows: pd.DataFrame, road: RoadModel, direction: int, step_frames: int) -> Scene:
    track_id = rows["track_id"].to_numpy()
    step = rows["frame"].to_numpy() // step_frames
    new_segment = np.concatenate([[True], (track_id[1:] != track_id[:-1]) | (np.diff(step) != 1)])
    segment = np.cumsum(new_segment) - 1
    x, y = rows["x"].to_numpy(), rows["y"].to_numpy()
    s_main, d_main = road.main_path.to_frenet(x, y)
    slot_main = road.slot_of(s_main, d_main)
    path = np.full(len(rows), PATH_MAIN, dtype=np.int8)
    s_slip = np.full(len(rows), np.nan)
    d_slip = np.full(len(rows), np.nan)
    if road.slip_path is not None:
        first, _ = track_bounds(segment)
        on_main_lane = ((slot_main >= 1) & (slot_main < road.n_slots)).astype(np.float64)
        crossed = cumulative_max(on_main_lane, first) > 0
        starts_right = slot_main[first] <= MERGE_SLOT
        slip_rows = starts_right & ~crossed
        path[slip_rows] = PATH_SLIP
        uses_slip = np.zeros(segment[-1] + 1, dtype=bool)
        uses_slip[segment[slip_rows]] = True
        need = uses_slip[segment]
        s_slip[need], d_slip[need] = road.slip_path.to_frenet(x[need], y[need])
    lowest = np.where(road.slot_exists(np.zeros_like(slot_main), s_main), 0, 1)
    slot = np.clip(slot_main, lowest, road.n_slots - 1)
    slot[path == PATH_SLIP] = MERGE_SLOT
    return Scene(
        road=road, direction=direction, track_id=track_id, segment=segment, step=step, x=x, y=y,
        heading=rows["heading"].to_numpy(), vx=rows["vx"].to_numpy(), vy=rows["vy"].to_numpy(),
        ax=rows["ax"].to_numpy(), ay=rows["ay"].to_numpy(), length=rows["length"].to_numpy(),
        width=rows["width"].to_numpy(), s_main=s_main, d_main=d_main, slot=slot, path=path,
        s_slip=s_slip, d_slip=d_slip,
    )
