"""The online scene: one frame at a time in, every tracked vehicle's observation out.

The incremental form of ``povl prepare``: frames are taken at the sample rate exactly as
:func:`povl.features.scene.build_scenes` takes them (source frames divisible by the frame step),
each vehicle is placed on its road, lane slot and reference path from what it has done so far
(the rules of :mod:`povl.features.placement`, folded over its past), and the
features of every vehicle are computed from the current frame with :func:`compute_features`. A
vehicle keeps its last ``max_observation`` feature rows; an observation restarts after a gap, when
the vehicle moves to another road, and where ``prepare`` cuts one (a second ramp path within one
horizon). A vehicle missing from a frame is dropped, so its id may be used again afterwards.

All work is vectorised over the vehicles of a frame; the state is a handful of arrays per road,
sorted by track id.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from povl.data import Recording
from povl.errors import PovlInputError
from povl.features.config import N_FEATURES, FeatureConfig
from povl.features.features import compute_features
from povl.features.placement import joining_mark, lane_slots, on_main_lane, path_ids, row_ramps, starts_observation
from povl.features.samples import Batch
from povl.features.scene import Scene
from povl.online.frame import Frame
from povl.road import MERGE_SLOT, NO_RAMP, PATH_MAIN, RoadModel
from povl.road.site_roads import ROLE_MAIN, SiteRoads, site_roads

NEVER = np.iinfo(np.int64).min // 2  # the step of something that has not happened


@dataclass
class _RoadState:
    """The vehicles of one road at the last tick, sorted by track id.

    Attributes:
        track_id, last_step: ``(M,)``.
        segment_start: ``(M,)`` first step of the vehicle's run of consecutive steps on this road.
        last_main: ``(M,)`` latest step of that run on a main lane (``NEVER``: none).
        marks: ``(M, R)`` latest step of that run on each joining ramp's slip road (or on its
            auxiliary lane at the run's first step).
        last_ramp_path, last_ramp_step: ``(M,)`` the latest ramp path of the run and its step.
        observed: ``(M,)`` steps in the current observation.
        history: ``(M, T_max, F)`` float32 features of the last ``T_max`` steps, the current one last,
            zero before the observation started.
    """

    track_id: NDArray[np.int64]
    last_step: NDArray[np.int64]
    segment_start: NDArray[np.int64]
    last_main: NDArray[np.int64]
    marks: NDArray[np.int64]
    last_ramp_path: NDArray[np.int64]
    last_ramp_step: NDArray[np.int64]
    observed: NDArray[np.int64]
    history: NDArray[np.float32]

    @classmethod
    def empty(cls, n_ramps: int, t_max: int) -> _RoadState:
        """No vehicles."""
        z = np.zeros(0, np.int64)
        return cls(z, z, z, z, np.zeros((0, n_ramps), np.int64), z, z, z, np.zeros((0, t_max, N_FEATURES), np.float32))


@dataclass
class Observations:
    """Every vehicle of one tick, and the batch of those observed long enough to be predicted.

    Attributes:
        frame: the source frame; step: ``frame // frame_step``.
        track_id: ``(N,)`` vehicles on a modelled road, grouped by road key, ids increasing.
        road_key: ``(N,)`` the road each is on (exiD carriageway, highD driving direction).
        observed: ``(N,)`` steps in each one's current observation (1 at its first frame).
        x, y: ``(N,)`` centre [m].
        features: ``(N, F)`` float32 the current step's features.
        history: ``(N, T_max, F)`` float32 each one's observed features, the current step last, zero
            before its observation started.
        origin: ``(N, 2)`` current ``(s, d)`` [m] in the frame of its path; path: ``(N,)`` int8 that path.
        ready: ``(N,)`` bool, observed for at least ``min_observation`` steps.
        batch: the observations of the ready vehicles (``observation_length`` capped at ``T_max``),
            in the order of ``track_id[ready]``; ``future`` is zero.
    """

    frame: int
    step: int
    track_id: NDArray[np.int64]
    road_key: NDArray[np.int64]
    observed: NDArray[np.int64]
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    features: NDArray[np.float32]
    history: NDArray[np.float32]
    origin: NDArray[np.float64]
    path: NDArray[np.int8]
    ready: NDArray[np.bool_]
    batch: Batch

    def batch_of(self, index: NDArray[np.int64], horizon: int) -> Batch:
        """The observations of vehicles ``index`` (any length, 1 included) as a batch; ``future`` is zero."""
        t_max = self.history.shape[1]
        length = np.minimum(self.observed[index], t_max)
        padding = np.arange(t_max)[None, :] < (t_max - length)[:, None]
        return Batch(observation=self.history[index], padding_mask=padding, observation_length=length,
                     future=np.zeros((len(index), horizon, 2), np.float32), origin=self.origin[index],
                     path=self.path[index])


class OnlineScene:
    """Frames in, observations of every tracked vehicle out; features equal ``povl prepare``'s.

    Args:
        roads: the site's road models (:func:`povl.features.scene.roads_of_site`).
        config: the feature settings the predictor was trained with (a checkpoint's ``features``).
        frame_rate: rate [Hz] of the frames handed to :meth:`update`: the recording's rate (only
            frames divisible by the frame step are used) or the sample rate (every frame is used).
    """

    def __init__(self, roads: SiteRoads, config: FeatureConfig, frame_rate: float) -> None:
        self.roads = roads
        self.config = config
        self.frame_step = config.frame_step(frame_rate)
        self._states = {key: _RoadState.empty(len(road.ramps), config.max_observation)
                        for key, road in roads.roads.items()}
        self._last_step: int | None = None

    @classmethod
    def for_recording(cls, recording: Recording, config: FeatureConfig) -> OnlineScene:
        """A scene on the road of ``recording`` at its frame rate."""
        return cls(site_roads(recording), config, recording.frame_rate)

    def update(self, frame: Frame) -> Observations | None:
        """Take one frame; ``None`` for a frame between sample steps (not divisible by the frame step)."""
        if frame.frame % self.frame_step:
            return None
        step = frame.frame // self.frame_step
        if self._last_step is not None and step <= self._last_step:
            raise PovlInputError(f"frame {frame.frame} does not come after the last sample step's frame")
        self._last_step = step
        if frame.vehicle_class is not None:
            frame = frame.take(np.flatnonzero(np.isin(frame.vehicle_class, self.config.vehicle_classes)))
        key, ramp, role = self._place(frame)
        parts = []
        for road_key, road in self.roads.roads.items():
            mine = np.flatnonzero(key == road_key)
            mine = mine[np.argsort(frame.track_id[mine], kind="stable")]
            self._states[road_key], part = _advance(self._states[road_key], frame.take(mine), ramp[mine],
                                                    role[mine], road, road_key, step, self.config)
            parts.append(part)
        return _observations(frame.frame, step, parts, self.config)

    def _place(self, frame: Frame) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
        """Road key (-1: none modelled), ramp and lanelet role of every vehicle of ``frame``."""
        n = len(frame)
        if self.roads.site is None:
            if frame.direction is None:
                raise PovlInputError(f"frame {frame.frame}: a road without a lanelet map needs the directions")
            return (frame.direction.astype(np.int64), np.full(n, NO_RAMP, np.int64),
                    np.full(n, ROLE_MAIN, np.int64))
        lanelet = np.full(n, -1, np.int64) if frame.lanelet_id is None else frame.lanelet_id
        return self.roads.lookup(self.roads.locate(lanelet, frame.x, frame.y))


def _advance(previous: _RoadState, rows: Frame, lanelet_ramp: NDArray[np.int64], role: NDArray[np.int64],
             road: RoadModel, key: int, step: int, config: FeatureConfig) -> tuple[_RoadState, dict]:
    """One road's vehicles at ``step`` (``rows`` sorted by track id): the new state and their features."""
    n = len(rows)
    t_max = config.max_observation
    pos = np.searchsorted(previous.track_id, rows.track_id)
    if len(previous.track_id):
        pos_c = np.minimum(pos, len(previous.track_id) - 1)
        continuing = (previous.track_id[pos_c] == rows.track_id) & (previous.last_step[pos_c] == step - 1)
    else:
        pos_c, continuing = pos, np.zeros(n, bool)

    def carried(values: np.ndarray, fresh: int) -> np.ndarray:
        if not len(previous.track_id):
            return np.full((n, *values.shape[1:]), fresh, values.dtype)
        keep = continuing.reshape(-1, *([1] * (values.ndim - 1)))
        return np.where(keep, values[pos_c], fresh)

    s_main, d_main = road.main_path.to_frenet(rows.x, rows.y)
    slot_main = road.slot_of(s_main, d_main)
    segment_start = np.where(continuing, carried(previous.segment_start, 0), step)
    is_first = segment_start == step
    last_main = carried(previous.last_main, NEVER)
    last_main = np.where(on_main_lane(road, slot_main), step, last_main)
    marks = carried(previous.marks, NEVER)
    right = slot_main <= MERGE_SLOT
    for r, ramp in enumerate(road.ramps):
        if ramp.joins:
            marks[:, r] = np.where(joining_mark(r, lanelet_ramp, role, is_first, right), step, marks[:, r])
    last_ramp_path = carried(previous.last_ramp_path, PATH_MAIN)
    last_ramp_step = carried(previous.last_ramp_step, NEVER)
    path = np.full(n, PATH_MAIN, np.int64)
    cut = np.zeros(n, bool)
    if road.ramps:
        path = path_ids(road, marks, last_main, NEVER, slot_main, lanelet_ramp, role)
        # the frame that the futures of the previous step needed: the run's latest ramp path if it
        # was at most a horizon before (its own, if it was on one), else the one it uses next: this one
        recent = continuing & ((step - 1) - last_ramp_step <= config.horizon)
        previous_frame = np.where(recent, last_ramp_path, path)
        cut = starts_observation(continuing, path, previous_frame)
        on_ramp = path != PATH_MAIN
        last_ramp_path = np.where(on_ramp, path, last_ramp_path)
        last_ramp_step = np.where(on_ramp, step, last_ramp_step)

    s_slip, d_slip = np.full(n, np.nan), np.full(n, np.nan)
    for index, ramp_path in enumerate(road.paths[1:], start=1):
        need = path == index
        if need.any():
            s_slip[need], d_slip[need] = ramp_path.to_frenet(rows.x[need], rows.y[need])
    slot = lane_slots(road, slot_main, s_main, path)
    ramp = row_ramps(road, lanelet_ramp, s_main) if road.ramps else np.full(n, NO_RAMP, np.int64)
    scene = Scene(
        road=road, direction=key, track_id=rows.track_id, segment=np.arange(n), step=np.full(n, step, np.int64),
        x=rows.x, y=rows.y, heading=rows.heading, vx=rows.vx, vy=rows.vy, ax=rows.ax, ay=rows.ay,
        length=rows.length, width=rows.width, s_main=s_main, d_main=d_main, slot=slot, path=path.astype(np.int8),
        s_slip=s_slip, d_slip=d_slip, ramp=ramp.astype(np.int8),
    )
    features = compute_features(scene, config)

    same_observation = continuing & ~cut
    observed = np.where(same_observation, carried(previous.observed, 0) + 1, 1)
    history = np.zeros((n, t_max, N_FEATURES), np.float32)
    if len(previous.track_id) and same_observation.any():
        history[same_observation, :-1] = previous.history[pos_c[same_observation], 1:]
    history[:, -1] = features
    state = _RoadState(rows.track_id, np.full(n, step, np.int64), segment_start, last_main, marks, last_ramp_path,
                       last_ramp_step, observed, history)
    ramp_frame = path != PATH_MAIN
    origin = np.stack([np.where(ramp_frame, s_slip, s_main), np.where(ramp_frame, d_slip, d_main)], axis=1)
    part = {"track_id": rows.track_id, "road_key": np.full(n, key, np.int64), "observed": observed,
            "x": rows.x, "y": rows.y, "features": features, "history": history, "origin": origin,
            "path": path.astype(np.int8)}
    return state, part


def _observations(frame: int, step: int, parts: list[dict], config: FeatureConfig) -> Observations:
    """Join the roads' parts and batch the vehicles observed for at least ``min_observation`` steps."""
    joined = {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}
    ready = joined["observed"] >= config.min_observation
    observations = Observations(frame, step, joined["track_id"], joined["road_key"], joined["observed"],
                                joined["x"], joined["y"], joined["features"], joined["history"], joined["origin"],
                                joined["path"], ready, batch=None)  # type: ignore[arg-type]
    observations.batch = observations.batch_of(np.flatnonzero(ready), config.horizon)
    return observations
