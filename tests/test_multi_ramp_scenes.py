"""Vehicles driven along hand-built interchange maps: which ramp, path and frame every row gets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from povl.data import TRACK_COLUMNS, ExidRoad, Recording
from povl.features import FeatureConfig, build_scenes, make_batch
from povl.features.features import compute_features
from povl.features.samples import sample_index
from povl.road import PATH_MAIN, ReferencePath
from povl.road.lanelet_road import bound_points
from tests.lanelet_maps import MapCase, ramp_connector, weaving_exit_two_entries

CONFIG = FeatureConfig()
SPEED = 20.0  # [m/s]
RATE = 5.0  # [Hz]: one frame per sample step


def _drive(case: MapCase, routes: list[list[int]], gap_s: float = 0.0) -> Recording:
    """A recording of one vehicle per route (a list of consecutive lanelets), driven along its centre
    line at ``SPEED`` from frame 0; its lanelet ids are left unknown (-1): the road model places it."""
    parts = []
    for track_id, route in enumerate(routes, start=1):
        path = ReferencePath(bound_points(case.lanelet_map, route, "centerline"))
        s = np.arange(path.s_start + gap_s, path.s_end, SPEED / RATE)
        x, y = path.to_cartesian(s, np.zeros_like(s))
        heading = path.heading_at(s)
        n = len(s)
        parts.append(pd.DataFrame({
            "track_id": track_id, "frame": np.arange(n), "x": x, "y": y, "heading": heading,
            "vx": SPEED * np.cos(heading), "vy": SPEED * np.sin(heading), "ax": 0.0, "ay": 0.0,
            "v_lon": SPEED, "v_lat": 0.0, "a_lon": 0.0, "a_lat": 0.0, "length": 4.5, "width": 1.8,
            "lanelet_id": -1, "lane_id": -1, "direction": 0,
        }))
    tracks = pd.concat(parts, ignore_index=True)[list(TRACK_COLUMNS)]
    meta = tracks.groupby("track_id").agg(initial_frame=("frame", "min"), final_frame=("frame", "max"),
                                          num_frames=("frame", "size")).reset_index()
    meta = meta.assign(vehicle_class="car", length=4.5, width=1.8, direction=0)
    road = ExidRoad(case.lanelet_map, Path("hand-built.osm"), (0.0, 0.0), None)
    return Recording(1, 1, RATE, tracks, meta, road, "exid")


def _ramp(case: MapCase, name: str):
    ramps = case.truth.carriageways[0].ramps
    index = next(k for k, r in enumerate(ramps) if r.name == name)
    return index, ramps[index]


def test_a_vehicle_first_seen_on_a_deceleration_lane_follows_its_exit() -> None:
    case = weaving_exit_two_entries()
    index, exit_ramp = _ramp(case, "exit-1")
    # from 20 m into the taper, where the vehicle's centre has left the main lane
    (scene,) = build_scenes(_drive(case, [[*exit_ramp.lane, *exit_ramp.exit_road]], gap_s=20.0), CONFIG)
    assert len(scene) > 20
    assert np.all(scene.path == scene.road.leave_path_id(index)), "an exit's rows are never on an on-ramp's path"
    assert np.abs(scene.d_slip).max() < 0.2, "and sit on the exit path's centre line"
    assert np.all(scene.ramp == index)


def test_a_main_lane_vehicle_passes_every_ramp_on_the_main_path_and_belongs_to_each_in_turn() -> None:
    case = weaving_exit_two_entries()
    lane = case.truth.carriageways[0].main_lanes[1]
    (scene,) = build_scenes(_drive(case, [lane]), CONFIG)
    assert np.all(scene.path == PATH_MAIN) and np.all(scene.slot == 2)
    assert np.all(np.diff(scene.ramp.astype(int)) >= 0), "ramps in driving order"
    assert set(scene.ramp.tolist()) == set(range(len(case.truth.carriageways[0].ramps)))


def test_a_vehicle_through_a_connector_changes_from_the_exit_path_to_the_entry_path() -> None:
    case = ramp_connector()
    exit_index, exit_ramp = _ramp(case, "exit-1")
    entry_index, entry_ramp = _ramp(case, "entry-1")
    route = [*exit_ramp.lane, *exit_ramp.exit_road, *entry_ramp.slip_road, *entry_ramp.lane]
    recording = _drive(case, [route], gap_s=20.0)
    (scene,) = build_scenes(recording, CONFIG)
    on_exit = np.isin(scene.ramp, [exit_index])
    on_entry = np.isin(scene.ramp, [entry_index])
    assert on_exit.sum() > 20 and on_entry.sum() > 20
    assert np.all(scene.path[on_exit] == scene.road.leave_path_id(exit_index))
    assert np.all(scene.path[on_entry] == entry_index + 1), "the connector's entry half is on the entry's path"
    # the change of frame starts a new observation, so every sample's future stays in one frame
    assert scene.segment[on_exit].max() < scene.segment[on_entry].min()
    rows, lengths = sample_index(scene.segment, CONFIG)
    frenet = np.stack([scene.s_main, scene.d_main, scene.s_slip, scene.d_slip], axis=1)
    batch = make_batch(compute_features(scene, CONFIG), frenet, scene.path, rows, lengths.astype(np.int64), CONFIG)
    future = rows[:, None] + np.arange(1, CONFIG.horizon + 1)[None, :]
    for path_id in np.unique(batch.path):
        own = batch.path == path_id
        x, y = scene.road.path(int(path_id)).to_cartesian(batch.origin[own, None, 0] + batch.future[own, :, 0],
                                                          batch.origin[own, None, 1] + batch.future[own, :, 1])
        np.testing.assert_allclose(x, scene.x[future[own]], atol=1e-3)
        np.testing.assert_allclose(y, scene.y[future[own]], atol=1e-3)
