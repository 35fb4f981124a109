"""Hand-built scenes: every surrounding-vehicle slot, the ghost rule, lane types at the merge,
and feature values against numbers computed by hand."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from povl.data import HighdRoad, read_exid
from povl.features import FEATURE_NAMES, FeatureConfig, build_scenes, compute_features
from povl.road import PATH_SLIP
from tests.scenes import recording_from_vehicles

CONFIG = FeatureConfig()  # perception range 150 m, ghosts at +-400 m and dd 0 / -+3.5 m


def features_of(recording) -> dict[tuple[int, int], np.ndarray]:
    """Features keyed by (direction, track id)."""
    out = {}
    for scene in build_scenes(recording, CONFIG):
        for track_id, row in zip(scene.track_id, compute_features(scene, CONFIG), strict=True):
            out[(scene.direction, int(track_id))] = row
    return out


def test_surrounding_slots_ghosts_and_values_on_a_straight_road() -> None:
    road = HighdRoad({1: np.array([20.0, 23.5, 27.0]), 2: np.array([0.0, 3.5, 7.0, 10.5])})
    v = [
        dict(x=100.0, y=5.0, vx=20.0, vy=0.5, ax=0.3, ay=-0.1),  # 1: the target, middle lane
        dict(x=130.0, y=5.5, vx=20.0, vy=0.0),  # 2: preceding
        dict(x=170.0, y=5.2, vx=20.0, vy=0.0),  # 3: ahead of the preceding: not a surrounding vehicle
        dict(x=80.0, y=4.8, vx=20.0, vy=0.0),  # 4: following
        dict(x=110.0, y=1.5, vx=20.0, vy=0.0),  # 5: right close preceding
        dict(x=140.0, y=2.0, vx=20.0, vy=0.0),  # 6: right far preceding
        dict(x=95.0, y=1.8, vx=20.0, vy=0.0),  # 7: right close following
        dict(x=60.0, y=1.7, vx=20.0, vy=0.0),  # 8: right far following
        dict(x=120.0, y=8.8, vx=20.0, vy=0.0),  # 9: left close preceding
        dict(x=300.0, y=8.5, vx=20.0, vy=0.0),  # 10: left, 200 m ahead: beyond perception, a ghost
        dict(x=101.0, y=21.0, vx=25.0, vy=0.0, direction=1),  # 11: the other carriageway
    ]
    feats = features_of(recording_from_vehicles(v, road))
    expected = [
        1.5, 0.5, 20.0, -0.1, 0.3,  # lateral position from the lane's right boundary, v_d, v_s, a_d, a_s
        30.0, 0.5, -20.0, -0.2,  # preceding, following
        10.0, -3.5, -5.0, -3.2, 40.0, -3.0, -40.0, -3.3,  # right close pre/fol, right far pre/fol
        20.0, 3.8, -400.0, 3.5, 400.0, 3.5, -400.0, 3.5,  # left close pre, then three ghosts
        3.5, 1.0, 1.0,  # lane width, right and left lane type (normal)
        1, 1, 1, 1, 1, 1, 1, 0, 0, 0,  # existence flags: the seven real vehicles, then the three ghosts
    ]
    np.testing.assert_allclose(feats[(2, 1)], expected, atol=1e-5)
    assert len(FEATURE_NAMES) == len(expected) == 38

    rightmost = feats[(2, 5)]  # no lane to its right: type 0 and right ghosts
    np.testing.assert_allclose(rightmost[[26, 27]], [0.0, 1.0])
    np.testing.assert_allclose(rightmost[9:17], [400, -3.5, -400, -3.5, 400, -3.5, -400, -3.5])
    # on its left: 2 and 3 ahead, 1 and 4 behind
    np.testing.assert_allclose(rightmost[17:25], [20.0, 4.0, -10.0, 3.5, 60.0, 3.7, -30.0, 3.3], atol=1e-5)
    np.testing.assert_allclose(feats[(2, 9)][[26, 27]], [1.0, 0.0])  # leftmost lane
    # the other carriageway is its own scene: its only vehicle sees nothing but ghosts
    other = feats[(1, 11)]
    np.testing.assert_allclose(other[5:25:2], [400, -400] * 5)
    np.testing.assert_allclose(other[0], 1.0)


@pytest.fixture(scope="module")
def merge_site(short_dataset: Path):
    """The straight-long site's map and road model, for hand-placed vehicles."""
    recording = read_exid(short_dataset / "data" / "01_tracks.csv")
    from povl.features import road_of

    return recording.road, road_of(recording)[0]


def _place(road, s: float, d: float, frame: str = "main") -> dict[str, float]:
    path = road.main_path if frame == "main" else road.ramps[0].path
    x, y = path.to_cartesian(s, d)
    heading = float(path.heading_at(s))
    return dict(x=float(x), y=float(y), vx=25.0 * np.cos(heading), vy=25.0 * np.sin(heading))


def test_lane_types_and_neighbours_at_the_merge(merge_site) -> None:
    exid_road, road = merge_site
    w = 3.75
    merge_end = road.ramps[0].lane_range[1]
    vehicles = [
        _place(road, 50.0, -w / 2),  # 1: merge lane
        _place(road, 49.5, w / 2),  # 2: rightmost main lane, just behind 1
        _place(road, merge_end + 30.0, w / 2),  # 3: rightmost main lane past the merge lane
        _place(road, -150.0, 0.0, frame="slip"),  # 4: on the slip road
        _place(road, 50.0, 1.5 * w),  # 5: left main lane
        _place(road, 80.0, -w / 2),  # 6: merge lane, ahead of 1
    ]
    recording = recording_from_vehicles(vehicles, exid_road, source_format="exid")
    scene = build_scenes(recording, CONFIG)[0]
    feats = dict(zip(scene.track_id.tolist(), compute_features(scene, CONFIG), strict=True))
    path = dict(zip(scene.track_id.tolist(), scene.path.tolist(), strict=True))
    names = {n: i for i, n in enumerate(FEATURE_NAMES)}

    merging = feats[1]
    assert path[1] == PATH_SLIP and path[4] == PATH_SLIP and path[2] != PATH_SLIP
    np.testing.assert_allclose(merging[[names["right_lane_type"], names["left_lane_type"]]], [0, 2])
    np.testing.assert_allclose(merging[names["lateral_position_in_lane"]], w / 2, atol=0.01)
    np.testing.assert_allclose(merging[names["lane_width"]], w, atol=0.01)
    np.testing.assert_allclose(merging[names["longitudinal_velocity"]], 25.0, atol=0.01)
    np.testing.assert_allclose(merging[[names["preceding_ds"], names["preceding_dd"]]], [30.0, 0.0], atol=0.01)
    np.testing.assert_allclose(merging[[names["left_close_following_ds"], names["left_close_following_dd"]]],
                               [-0.5, w], atol=0.01)
    np.testing.assert_allclose(merging[[names["left_far_following_ds"]]], [-400.0])

    beside = feats[2]
    np.testing.assert_allclose(beside[[names["right_lane_type"], names["left_lane_type"]]], [3, 1])
    np.testing.assert_allclose(
        beside[[names["right_close_preceding_ds"], names["right_far_preceding_ds"], names["right_close_following_ds"]]],
        [0.5, 30.5, -400.0], atol=0.01,
    )
    np.testing.assert_allclose(feats[3][[names["right_lane_type"], names["left_lane_type"]]], [0, 1])
    np.testing.assert_allclose(feats[5][[names["right_lane_type"], names["left_lane_type"]]], [2, 0])

    slip = feats[4]
    np.testing.assert_allclose(slip[[names["right_lane_type"], names["left_lane_type"]]], [0, 2])
    np.testing.assert_allclose(slip[names["lateral_position_in_lane"]], road.ramps[0].width / 2, atol=0.01)
    np.testing.assert_allclose(slip[names["lane_width"]], road.ramps[0].width, atol=0.01)
    np.testing.assert_allclose(slip[names["longitudinal_velocity"]], 25.0, atol=0.01)
    np.testing.assert_allclose(slip[names["lateral_velocity"]], 0.0, atol=0.01)
    np.testing.assert_allclose(slip[names["preceding_ds"]], 400.0)  # 1 is 200 m ahead: beyond perception


def test_frame_rate_must_be_a_multiple_of_the_sample_rate() -> None:
    from povl.errors import PovlInputError

    road = HighdRoad({2: np.array([0.0, 3.5])})
    recording = recording_from_vehicles([dict(x=0.0, y=1.0, vx=1.0, vy=0.0)], road, frame_rate=12.0)
    with pytest.raises(PovlInputError, match="not a multiple"):
        build_scenes(recording, CONFIG)
