"""Planning scenarios from a prepared recording: the merging vehicles the ego vehicle (EV) replaces.

A recording is held at the prediction rate (5 Hz) in the main carriageway's Frenet frame, which is
also the planning frame (``x = s_main`` along the road, ``y = d_main`` to the left). A scenario is a
vehicle that drives on the acceleration lane and later enters the rightmost main lane, together with
one start step; the EV takes that vehicle's place from the start step on.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from povl.data.road_description import road_of_description
from povl.features.cache import REPLAY_ARRAYS, PreparedRecording, check_source, read_source, recorded_kinematics
from povl.road import MERGE_SLOT, RoadModel
from povl.road.site_roads import SiteRoads, roads_of_site, site_roads
from povl.trackops import gradient, track_bounds


@dataclass
class RecordingScene:
    """One prepared recording, ready for closed-loop replay.

    Attributes:
        recording_id: the recording's id.
        road: its road model (exiD: one carriageway).
        dt: sample step [s].
        arrays: the prepared per-row arrays (memory-mapped), see :mod:`povl.features.cache`; the ones the
            closed loop uses are typed fields below.
        road_key: the carriageway's key (exiD carriageway index, highD driving direction).
        track_id, step: ``(N,)`` each row's track and 5-Hz step; segment: ``(N,)`` its segment (a track's
            run of consecutive steps); path: ``(N,)`` its reference path id; ramp: ``(N,)`` its ramp (-1: none).
        features: ``(N, 38)`` the prepared features (memory-mapped).
        s, d: ``(N,)`` main-frame position [m]; vs, vd: ``(N,)`` main-frame velocity [m/s].
        length, width: ``(N,)`` vehicle size [m].
        segment_position: ``(N,)`` steps since the start of the row's segment (0 at the first row).
        by_step: row indices sorted by step; step_offsets: ``(n_steps + 1,)`` slices of ``by_step``
            per step, from ``first_step``.
        roads: the recording's road models and lanelet roles (for the online scene the EV perceives with).
        kinematics: ``(N, 7)`` the recorded ``x, y`` [m], ``heading`` [rad], ``vx, vy`` [m/s], ``ax, ay``
            [m/s^2] of each row in the recording's frame; lanelet: ``(N,)`` its lanelet (-1: unknown).
    """

    recording_id: int
    road: RoadModel
    dt: float
    arrays: dict[str, np.ndarray]
    s: NDArray[np.float64]
    d: NDArray[np.float64]
    vs: NDArray[np.float64]
    vd: NDArray[np.float64]
    length: NDArray[np.float64]
    width: NDArray[np.float64]
    segment_position: NDArray[np.int64]
    by_step: NDArray[np.int64]
    step_offsets: NDArray[np.int64]
    first_step: int
    roads: SiteRoads
    kinematics: NDArray[np.float64]
    lanelet: NDArray[np.int64]
    road_key: int = 0
    track_id: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    step: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    segment: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    path: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    ramp: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    features: NDArray[np.float32] = field(default_factory=lambda: np.zeros((0, 38), np.float32))

    def rows_at(self, step: int) -> NDArray[np.int64]:
        """Rows of every vehicle present at ``step``."""
        k = step - self.first_step
        if k < 0 or k >= len(self.step_offsets) - 1:
            return np.zeros(0, np.int64)
        return self.by_step[self.step_offsets[k] : self.step_offsets[k + 1]]

    @property
    def last_step(self) -> int:
        return self.first_step + len(self.step_offsets) - 2


@dataclass(frozen=True)
class Scenario:
    """The EV replaces ``track_id`` of recording ``recording_id`` from ``start_step`` (its row ``start_row``
    of the scene of carriageway ``road_key``), merging from on-ramp ``ramp``.

    It runs for at most ``steps`` closed-loop steps, and stops ``after_merge`` steps after the EV has
    entered a main lane where that is set; ``recorded_merge_step`` is the step at which the replaced
    vehicle entered one (-1: not known).
    """

    recording_id: int
    track_id: int
    start_step: int
    start_row: int
    start_offset: int
    road_key: int = 0
    ramp: str = ""
    steps: int = 25
    after_merge: int | None = None
    recorded_merge_step: int = -1


def road_keys(prepared: PreparedRecording) -> list[int]:
    """The keys of the roads (carriageways) that hold rows of a prepared recording."""
    return [int(k) for k in np.unique(np.asarray(prepared.arrays["direction"]))]


def load_scene(prepared: PreparedRecording, record: dict[str, Any], dt: float, road_key: int = 0) -> RecordingScene:
    """A :class:`RecordingScene` of one carriageway of a prepared recording; its rows are that
    carriageway's, numbered from 0. The road is rebuilt from the prepared folder's description and the
    kinematics and sizes come from its replay arrays; a folder prepared before it had them has its
    source recording read instead. Either way the source files must be the ones it was prepared from."""
    direction = np.asarray(prepared.arrays["direction"])
    mine = np.flatnonzero(direction == road_key)
    lo, hi = (int(mine[0]), int(mine[-1]) + 1) if len(mine) else (0, 0)
    a = {name: values[lo:hi] for name, values in prepared.arrays.items() if len(values) == len(direction)}
    track_id = np.asarray(a["track_id"])
    step = np.asarray(a["step"]).astype(np.int64)
    if prepared.road is not None and all(name in a for name in REPLAY_ARRAYS):
        check_source(record)
        roads = roads_of_site(road_of_description(prepared.road))
        kinematics = np.asarray(a["kinematics"], np.float64)
        lanelet = np.asarray(a["lanelet"], np.int64)
        size = np.asarray(a["size"], np.float64)
        length, width = size[:, 0].copy(), size[:, 1].copy()
    else:
        recording = read_source(record)
        roads = site_roads(recording)
        frame = step * round(recording.frame_rate * dt)
        kinematics, lanelet = recorded_kinematics(recording, track_id, frame)
        meta = recording.track_meta.set_index("track_id")
        length = meta["length"].reindex(track_id).to_numpy(np.float64)
        width = meta["width"].reindex(track_id).to_numpy(np.float64)
    road = roads.roads[road_key]
    frenet = np.asarray(a["frenet"])
    s, d = frenet[:, 0].copy(), frenet[:, 1].copy()
    segment = np.asarray(a["segment"]).astype(np.int64)
    n = len(s)
    first_row, last_row = track_bounds(segment)
    segment_position = np.arange(n) - first_row
    vs, vd = gradient(s, first_row, last_row, dt), gradient(d, first_row, last_row, dt)
    by_step = np.argsort(step, kind="stable")
    first = int(step.min()) if n else 0
    last = int(step.max()) if n else -1
    step_offsets = np.searchsorted(step[by_step], np.arange(first, last + 2))
    return RecordingScene(int(prepared.recording_id), road, dt, a, s, d, vs, vd, length, width,
                          segment_position, by_step, step_offsets, first, roads, kinematics, lanelet, road_key,
                          track_id.astype(np.int64), step, segment, np.asarray(a["path"]).astype(np.int64),
                          np.asarray(a["ramp"]).astype(np.int64), a["features"])


def find_scenarios(scene: RecordingScene, start_offsets: tuple[int, ...] = (0, 5, 10),
                   min_lane_left: float = 30.0, road_key: int = 0) -> list[Scenario]:
    """Every vehicle that comes from an on-ramp's slip road, drives on its auxiliary lane and then enters
    a main lane, at each start offset, for every on-ramp (entry or weaving) of the scene's carriageway.

    The first start is the vehicle's first step on the auxiliary lane (``s >= lane_range[0]``, slot 0);
    each offset (in steps) after it is a further scenario, provided the vehicle is then still on the
    lane with at least ``min_lane_left`` [m] of it ahead. Exits are not planned for: the planner merges.
    """
    out: list[Scenario] = []
    if len(scene.s) == 0:
        return out
    ramp_of_row = scene.ramp
    for index, ramp in enumerate(scene.road.ramps):
        if ramp.joins and ramp.lane_range is not None:
            joined = scene.path == index + 1  # came from this ramp's slip road
            on_ramp = (ramp_of_row == index) & joined
            out += _ramp_scenarios(scene, ramp.lane_range, on_ramp, start_offsets, min_lane_left, road_key, ramp.name)
    return out


def _merging_vehicles(scene: RecordingScene, lane_range: tuple[float, float], on_ramp: NDArray[np.bool_],
                      min_lane_left: float) -> tuple[NDArray[np.bool_], list[tuple[int, int]]]:
    """Rows on the acceleration lane (``min_lane_left`` [m] of it ahead), and for every vehicle that
    merges from it: its first row there and its first main-lane row after that."""
    start_s, end_s = lane_range
    slot = scene.road.slot_of(scene.s, scene.d)
    on_lane = on_ramp & (slot == MERGE_SLOT) & (scene.s >= start_s) & (scene.s <= end_s - min_lane_left)
    segment = scene.segment
    rows_of = np.flatnonzero(on_lane)
    firsts = rows_of[np.concatenate([[True], segment[rows_of][1:] != segment[rows_of][:-1]])] if len(rows_of) else []
    main_rows = np.flatnonzero(slot >= 1)
    firsts = np.asarray(firsts, np.int64)
    if not len(main_rows) or not len(firsts):
        return on_lane, []
    # each vehicle's first main-lane row after its first acceleration-lane row, in the same segment
    nxt = main_rows[np.minimum(np.searchsorted(main_rows, firsts, side="right"), len(main_rows) - 1)]
    merges = (nxt > firsts) & (segment[nxt] == segment[firsts])
    return on_lane, [(int(f), int(m)) for f, m in zip(firsts[merges], nxt[merges], strict=True)]


def _ramp_scenarios(scene: RecordingScene, lane_range: tuple[float, float], on_ramp: NDArray[np.bool_],
                    start_offsets: tuple[int, ...], min_lane_left: float, road_key: int, ramp: str
                    ) -> list[Scenario]:
    on_lane, merging = _merging_vehicles(scene, lane_range, on_ramp, min_lane_left)
    segment = scene.segment
    track_id = scene.track_id
    step = scene.step
    out: list[Scenario] = []
    for first, merge_row in merging:
        for offset in start_offsets:
            row = first + int(offset)
            if row < len(segment) and segment[row] == segment[first] and on_lane[row]:
                out.append(Scenario(scene.recording_id, int(track_id[row]), int(step[row]), row, int(offset),
                                    road_key, ramp, recorded_merge_step=int(step[merge_row])))
    return out


def find_merge_scenarios(scene: RecordingScene, before_s: float = 4.0, after_s: float = 5.0, max_s: float = 20.0,
                         road_key: int = 0) -> list[Scenario]:
    """One scenario per vehicle that merges from an on-ramp's acceleration lane, containing its merge.

    It starts ``before_s`` [s] before the recorded merge (the first main-lane step), or at the
    vehicle's first step on the acceleration lane if that is later, and runs until ``after_s`` [s]
    after the EV's own merge, the lane's end, or ``max_s`` [s].
    """
    out: list[Scenario] = []
    if len(scene.s) == 0:
        return out
    ramp_of_row = scene.ramp
    track_id = scene.track_id
    step = scene.step
    before, after, most = (round(v / scene.dt) for v in (before_s, after_s, max_s))
    for index, ramp in enumerate(scene.road.ramps):
        if ramp.joins and ramp.lane_range is not None:
            on_ramp = (ramp_of_row == index) & (scene.path == index + 1)
            _, merging = _merging_vehicles(scene, ramp.lane_range, on_ramp, 0.0)
            for first, merge_row in merging:
                row = max(first, merge_row - before)
                out.append(Scenario(scene.recording_id, int(track_id[row]), int(step[row]), row, row - first,
                                    road_key, ramp.name, steps=most, after_merge=after,
                                    recorded_merge_step=int(step[merge_row])))
    return out
