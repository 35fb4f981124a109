"""Vehicles of the weaving and exit sites in their ramps' frames: paths, lanes, lane types, features, futures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from povl.closed_loop.scenarios import find_scenarios, load_scene
from povl.data import read_exid
from povl.features import FeatureConfig, build_scenes, make_batch, open_prepared, prepare
from povl.features.config import FEATURE_NAMES
from povl.features.features import compute_features
from povl.features.samples import sample_index
from povl.road import LANE_EXPECT_MERGING, LANE_MERGE, PATH_MAIN
from povl.road.site import site_lanelets_from_description

CONFIG = FeatureConfig()
NAMES = {n: i for i, n in enumerate(FEATURE_NAMES)}


def _scene_and_roles(dataset: Path, recording_id: int):
    recording = read_exid(dataset / "data" / f"{recording_id:02d}_tracks.csv")
    (scene,) = build_scenes(recording, CONFIG)
    site = site_lanelets_from_description(recording.road.site)
    ramp = site.carriageways[0].ramps[0]
    sampled = recording.tracks[recording.tracks["frame"] % CONFIG.frame_step(recording.frame_rate) == 0]
    lanelet = sampled.set_index(["track_id", "frame"])["lanelet_id"]
    frames = scene.step * CONFIG.frame_step(recording.frame_rate)
    row_lanelet = lanelet.reindex(list(zip(scene.track_id, frames, strict=True))).to_numpy()
    return scene, ramp, row_lanelet


@pytest.mark.parametrize("recording_id", [1, 2], ids=["weaving", "exit"])
def test_ramp_rows_are_in_the_ramps_frame_and_lane(ramp_dataset: Path, recording_id: int) -> None:
    scene, ramp, lanelet = _scene_and_roles(ramp_dataset, recording_id)
    on_exit_road = np.isin(lanelet, ramp.exit_road)
    assert on_exit_road.sum() > 50, "vehicles take the off-ramp"
    # every row on the off-ramp follows the ramp's path, near its centre line, in the auxiliary slot
    assert np.all(scene.path[on_exit_road] == scene.road.leave_path_id(0))
    assert np.all(scene.slot[on_exit_road] == 0)
    assert np.abs(scene.d_slip[on_exit_road]).max() < 1.5
    assert np.all(scene.ramp == 0), "a one-ramp site: every row belongs to its ramp"
    features = compute_features(scene, CONFIG)
    assert np.isfinite(features).all()
    off = on_exit_road & (scene.d_main < scene.road.slot_right_d(np.zeros(len(scene), np.int64), scene.s_main))
    np.testing.assert_allclose(features[off, NAMES["lane_width"]], scene.road.ramps[0].width, atol=1e-6)


def test_exit_lane_types_say_where_crossings_are_expected(ramp_dataset: Path) -> None:
    scene, ramp, lanelet = _scene_and_roles(ramp_dataset, 2)
    features = compute_features(scene, CONFIG)
    on_lane = np.isin(lanelet, ramp.lane) & (scene.slot == 0)
    beside = (scene.slot == 1) & (scene.s_main > scene.road.ramps[0].lane_range[0] + 20.0) & (
        scene.s_main < scene.road.ramps[0].lane_range[1] - 20.0)
    assert on_lane.sum() > 20 and beside.sum() > 20
    # the deceleration lane is entered (type 2), the rightmost main lane beside it is left (type 3)
    assert np.all(features[on_lane, NAMES["left_lane_type"]] == LANE_MERGE)
    assert np.all(features[beside, NAMES["right_lane_type"]] == LANE_EXPECT_MERGING)


def test_weaving_paths_follow_where_vehicles_come_from_and_go(ramp_dataset: Path) -> None:
    scene, ramp, lanelet = _scene_and_roles(ramp_dataset, 1)
    first = np.concatenate([[True], scene.segment[1:] != scene.segment[:-1]])
    starts_on_ramp = np.isin(lanelet[first], ramp.slip_road)
    segment_start_on_ramp = np.repeat(starts_on_ramp, np.bincount(scene.segment))
    main_rows = np.isin(lanelet, [i for lane in scene_main_lanes(ramp_dataset, 1) for i in lane])
    # on-ramp vehicles follow the ramp until they reach a main lane; main-lane rows of vehicles that came
    # from the main road are on the main path
    assert np.all(scene.path[segment_start_on_ramp & np.isin(lanelet, ramp.slip_road)] == 1)
    assert np.all(scene.path[~segment_start_on_ramp & main_rows] == PATH_MAIN)
    came_from_ramp_and_merged = segment_start_on_ramp & main_rows & (scene.slot >= 1)
    assert came_from_ramp_and_merged.any() and np.all(scene.path[came_from_ramp_and_merged] == PATH_MAIN)


def scene_main_lanes(dataset: Path, recording_id: int) -> list[list[int]]:
    recording = read_exid(dataset / "data" / f"{recording_id:02d}_tracks.csv")
    return site_lanelets_from_description(recording.road.site).carriageways[0].main_lanes


@pytest.mark.parametrize("recording_id", [1, 2], ids=["weaving", "exit"])
def test_futures_of_ramp_samples_rebuild_the_recorded_positions(ramp_dataset: Path, recording_id: int) -> None:
    scene, _, _ = _scene_and_roles(ramp_dataset, recording_id)
    rows, lengths = sample_index(scene.segment, CONFIG)
    pick = scene.path[rows] != PATH_MAIN
    assert pick.sum() > 100
    rows, lengths = rows[pick], lengths[pick].astype(np.int64)
    frenet = np.stack([scene.s_main, scene.d_main, scene.s_slip, scene.d_slip], axis=1)
    batch = make_batch(compute_features(scene, CONFIG), frenet, scene.path, rows, lengths, CONFIG)
    s = batch.origin[:, None, 0] + batch.future[..., 0]
    d = batch.origin[:, None, 1] + batch.future[..., 1]
    x, y = np.empty_like(s), np.empty_like(s)
    for path_id in np.unique(batch.path):  # each sample in the frame of its own path at its current step
        own = batch.path == path_id
        x[own], y[own] = scene.road.path(int(path_id)).to_cartesian(s[own], d[own])
    assert len(np.unique(batch.path)) == (2 if recording_id == 1 else 1), "weaving: join and leave paths"
    future = rows[:, None] + np.arange(1, CONFIG.horizon + 1)[None, :]
    np.testing.assert_allclose(x, scene.x[future], atol=1e-3)
    np.testing.assert_allclose(y, scene.y[future], atol=1e-3)


@pytest.fixture(scope="module")
def ramp_prepared(ramp_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ramp_prepared")
    (out / "splits.yaml").write_text("train: [1, 2]\n")
    prepare(ramp_dataset, out / "prepared", splits_file=out / "splits.yaml", workers=1, progress=False)
    return out / "prepared"


def test_weaving_scenarios_are_vehicles_from_the_slip_road_that_merge(ramp_dataset: Path, ramp_prepared: Path) -> None:
    manifest, recordings = open_prepared(ramp_prepared)
    record = next(r for r in manifest["recordings"] if r["recording_id"] == 1)
    scene = load_scene(next(r for r in recordings if r.recording_id == 1), record, 0.2)
    scenarios = find_scenarios(scene, (0, 5))
    assert scenarios and {s.ramp for s in scenarios} == {"weaving-1"}
    recording = read_exid(ramp_dataset / "data" / "01_tracks.csv")
    ramp = site_lanelets_from_description(recording.road.site).carriageways[0].ramps[0]
    first_lanelet = recording.tracks.groupby("track_id")["lanelet_id"].first()
    from_main = set(first_lanelet.index[~first_lanelet.isin(ramp.lanelets)])
    last_lanelet = recording.tracks.groupby("track_id")["lanelet_id"].last()
    exiting = set(last_lanelet.index[last_lanelet.isin(ramp.exit_road)])
    assert from_main & exiting, "main-road vehicles leave by the off-ramp through the weaving lane"
    assert not {s.track_id for s in scenarios} & from_main, "a vehicle that came from the main road is no merge"


def test_prepare_names_each_recordings_ramps(ramp_prepared: Path) -> None:
    manifest, _ = open_prepared(ramp_prepared)
    roads = {r["recording_id"]: r["roads"] for r in manifest["recordings"]}
    assert roads == {1: {"0": {"name": "carriageway-0", "ramps": ["weaving-1"]}},
                     2: {"0": {"name": "carriageway-0", "ramps": ["exit-1"]}}}
    assert all(r["off_road_rows"] == 0 for r in manifest["recordings"])
