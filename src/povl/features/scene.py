"""One road's vehicles at the sample rate, in the road's Frenet frames, each on its lane slot."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from povl.data import Recording
from povl.errors import PovlInputError
from povl.features.config import FeatureConfig
from povl.features.placement import joining_mark, lane_slots, on_main_lane, path_ids, row_ramps, starts_observation
from povl.road import (
    MERGE_SLOT,
    NO_RAMP,
    PATH_MAIN,
    RoadModel,
)
from povl.road.site_roads import ROLE_MAIN, site_roads
from povl.trackops import cumulative_max, track_bounds


@dataclass
class Scene:
    """Vehicles of one carriageway at the sample rate; rows grouped by segment, steps increasing.

    A segment is a run of consecutive sample steps of one track (a track with a gap becomes two).

    Attributes:
        road: the road model.
        direction: the road's key: highD driving direction (1, 2), exiD carriageway index (0..).
        track_id: ``(N,)`` source track id.
        segment: ``(N,)`` segment index (0..).
        step: ``(N,)`` sample step (source frame // frame step).
        x, y: ``(N,)`` centre [m].
        heading: ``(N,)`` [rad].
        vx, vy: ``(N,)`` [m/s]; ax, ay: ``(N,)`` [m/s^2], from the full-rate data.
        length, width: ``(N,)`` vehicle size [m].
        s_main, d_main: ``(N,)`` main-frame coordinates [m].
        slot: ``(N,)`` lane slot (0 merge lane or slip road, 1.. main lanes).
        path: ``(N,)`` associated path (0 main carriageway, ``r + 1`` ramp ``r``'s path).
        s_slip, d_slip: ``(N,)`` coordinates [m] in the frame of the ramp path that the row's segment
            uses (the last one it used, or the first before it used any), NaN for segments that use none.
        ramp: ``(N,)`` the ramp each row belongs to: the ramp of its lanelet, or for main-lane rows
            the ramp whose stretch beside the carriageway is nearest (-1 without ramps).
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
    ramp: NDArray[np.int8]

    def __len__(self) -> int:
        return len(self.step)

    def path_coordinates(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(s, d)`` [m] of every row in its associated path's frame."""
        ramp = self.path != PATH_MAIN
        return np.where(ramp, self.s_slip, self.s_main), np.where(ramp, self.d_slip, self.d_main)


def build_scenes(recording: Recording, config: FeatureConfig, report: dict[str, int] | None = None) -> list[Scene]:
    """Downsample a recording to the sample rate and place every vehicle on its road.

    exiD rows are placed by their lanelet (located from ``x, y`` where the lanelet is unknown, -1);
    rows on a lanelet that no carriageway or ramp models are dropped (neither target nor
    surrounding vehicle); ``report``, where given, receives their count as ``off_road_rows``.
    """
    step_frames = config.frame_step(recording.frame_rate)
    tracks = recording.tracks
    classes = recording.track_meta.set_index("track_id")["vehicle_class"]
    keep_class = classes.reindex(tracks["track_id"].to_numpy()).isin(config.vehicle_classes).to_numpy()
    keep = keep_class & (tracks["frame"].to_numpy() % step_frames == 0)
    sampled = tracks[keep]
    roads = site_roads(recording)
    if roads.site is not None:
        lanelet = roads.locate(sampled["lanelet_id"].to_numpy(), sampled["x"].to_numpy(), sampled["y"].to_numpy())
        key, ramp, role = roads.lookup(lanelet)
    else:
        key = sampled["direction"].to_numpy().astype(np.int64)
        ramp = np.full(len(sampled), NO_RAMP, np.int64)
        role = np.full(len(sampled), ROLE_MAIN, np.int64)
    if report is not None:
        report["off_road_rows"] = int(np.sum(~np.isin(key, list(roads.roads))))
    scenes = []
    for road_key, road in roads.roads.items():
        mine = key == road_key
        if not mine.any():
            continue
        scenes.append(_scene(sampled[mine], ramp[mine], role[mine], road, road_key, step_frames, config.horizon))
    if not scenes:
        raise PovlInputError(f"recording {recording.recording_id}: no vehicles of classes {config.vehicle_classes}"
                             " on a modelled road")
    return scenes


def _segments(track_id: NDArray[np.int64], step: NDArray[np.int64], split: NDArray[np.bool_] | None = None
              ) -> NDArray[np.int64]:
    new_segment = np.concatenate([[True], (track_id[1:] != track_id[:-1]) | (np.diff(step) != 1)])
    if split is not None:
        new_segment |= split
    return np.cumsum(new_segment) - 1


def _latest(mark: NDArray[np.bool_], first: NDArray[np.int64]) -> NDArray[np.int64]:
    """Index of the latest row at or before each row, within its segment, where ``mark`` holds (-1: none)."""
    index = np.where(mark, np.arange(len(mark)), -1).astype(np.float64)
    return cumulative_max(index, first).astype(np.int64)


def _next(mark: NDArray[np.bool_], segment: NDArray[np.int64]) -> NDArray[np.int64]:
    """Index of the next row at or after each row, within its segment, where ``mark`` holds (-1: none)."""
    n = len(mark)
    reversed_segment = segment[::-1]
    first, _ = track_bounds(reversed_segment)
    found = _latest(mark[::-1], first)[::-1]
    return np.where(found >= 0, n - 1 - found, -1)


def _path_ids(road: RoadModel, segment: NDArray[np.int64], slot_main: NDArray[np.int64],
              lanelet_ramp: NDArray[np.int64], lanelet_role: NDArray[np.int64]) -> NDArray[np.int64]:
    """The reference path (id, see :attr:`RoadModel.paths`) each row follows
    (:func:`povl.features.placement.path_ids`, on the latest marks of each row's segment so far)."""
    first, _ = track_bounds(segment)
    is_first = np.arange(len(segment)) == first
    right = slot_main <= MERGE_SLOT
    last_main = _latest(on_main_lane(road, slot_main), first)
    latest_marks = np.full((len(segment), len(road.ramps)), -1, np.int64)
    for r, ramp in enumerate(road.ramps):
        if ramp.joins:
            latest_marks[:, r] = _latest(joining_mark(r, lanelet_ramp, lanelet_role, is_first, right), first)
    return path_ids(road, latest_marks, last_main, -1, slot_main, lanelet_ramp, lanelet_role)


def _frames(path: NDArray[np.int64], segment: NDArray[np.int64], horizon: int) -> NDArray[np.int64]:
    """The ramp path (id, 0: none) whose frame holds each row's ramp coordinates.

    A row on a ramp path is in that frame; a main-path row is in the frame of the ramp path its
    segment used last if that was at most ``horizon`` rows before (the futures of that path's rows
    reach it), else in the frame of the next ramp path it uses, else of the last one.
    """
    first, _ = track_bounds(segment)
    on_ramp = path != PATH_MAIN
    last = _latest(on_ramp, first)
    nxt = _next(on_ramp, segment)
    rows = np.arange(len(path))
    recent = (last >= 0) & (rows - last <= horizon)
    frame = np.where(on_ramp, path, np.where(recent, path[np.maximum(last, 0)],
                                             np.where(nxt >= 0, path[np.maximum(nxt, 0)],
                                                      np.where(last >= 0, path[np.maximum(last, 0)], PATH_MAIN))))
    return frame


def _scene(rows: pd.DataFrame, lanelet_ramp: NDArray[np.int64], lanelet_role: NDArray[np.int64], road: RoadModel,
           key: int, step_frames: int, horizon: int) -> Scene:
    track_id = rows["track_id"].to_numpy()
    step = rows["frame"].to_numpy() // step_frames
    segment = _segments(track_id, step)
    x, y = rows["x"].to_numpy(), rows["y"].to_numpy()
    s_main, d_main = road.main_path.to_frenet(x, y)
    slot_main = road.slot_of(s_main, d_main)
    path = np.full(len(rows), PATH_MAIN, dtype=np.int8)
    s_slip = np.full(len(rows), np.nan)
    d_slip = np.full(len(rows), np.nan)
    ramp = np.full(len(rows), NO_RAMP, dtype=np.int64)
    if road.ramps:
        path_id = _path_ids(road, segment, slot_main, lanelet_ramp, lanelet_role)
        frame = _frames(path_id, segment, horizon)
        # a row whose own ramp path differs from the frame the futures of earlier rows need (two ramp
        # paths within one horizon) starts a new observation
        cut = np.concatenate([[False], starts_observation(segment[1:] == segment[:-1], path_id[1:], frame[:-1])])
        if cut.any():
            segment = _segments(track_id, step, cut)
        path[:] = path_id
        for index, ramp_path in enumerate(road.paths[1:], start=1):
            need = frame == index
            if need.any():
                s_slip[need], d_slip[need] = ramp_path.to_frenet(x[need], y[need])
        ramp = row_ramps(road, lanelet_ramp, s_main)
    slot = lane_slots(road, slot_main, s_main, path)
    return Scene(
        road=road, direction=key, track_id=track_id, segment=segment, step=step, x=x, y=y,
        heading=rows["heading"].to_numpy(), vx=rows["vx"].to_numpy(), vy=rows["vy"].to_numpy(),
        ax=rows["ax"].to_numpy(), ay=rows["ay"].to_numpy(), length=rows["length"].to_numpy(),
        width=rows["width"].to_numpy(), s_main=s_main, d_main=d_main, slot=slot, path=path,
        s_slip=s_slip, d_slip=d_slip, ramp=ramp.astype(np.int8),
    )
