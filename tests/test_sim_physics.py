"""A real SUMO run, read back with the exiD reader and checked physically on the written map."""

from __future__ import annotations

from pathlib import Path

import lanelet2
import numpy as np
import pandas as pd
import pytest
from lanelet2.core import BasicPoint2d

from povl.data import ExidRoad, read_exid
from povl.sim import SITES
from povl.sim.trajectories import centres_of_fronts
from tests.conftest import SHORT_SPECS

DT = 0.04
# written positions have 4 decimals, so a central difference carries at most 1e-4 / (2 * 0.04) m/s
# of rounding; the velocities themselves are derived from the unrounded positions
FD_TOLERANCE = 0.01  # m/s (and m/s^2 for accelerations from velocities)


def _interior_central_difference(tracks: pd.DataFrame, column: str) -> tuple[np.ndarray, np.ndarray]:
    """Central differences of ``column`` / DT at rows whose neighbours belong to the same track."""
    ids = tracks["track_id"].to_numpy()
    values = tracks[column].to_numpy()
    interior = np.flatnonzero((ids[1:-1] == ids[:-2]) & (ids[1:-1] == ids[2:])) + 1
    return interior, (values[interior + 1] - values[interior - 1]) / (2 * DT)


@pytest.fixture(scope="module", params=[spec.recording_id for spec in SHORT_SPECS], ids=list(SITES))
def recording(request: pytest.FixtureRequest, short_dataset: Path):
    return read_exid(short_dataset / "data" / f"{request.param:02d}_tracks.csv")


def test_centres_lie_in_the_named_lanelet_or_a_neighbour(recording) -> None:
    road: ExidRoad = recording.road
    lmap = road.lanelet_map
    rules = lanelet2.traffic_rules.create(
        lanelet2.traffic_rules.Locations.Germany, lanelet2.traffic_rules.Participants.Vehicle
    )
    graph = lanelet2.routing.RoutingGraph(lmap, rules)
    neighbours: dict[int, list] = {}
    for ll in lmap.laneletLayer:
        near = [graph.left(ll), graph.right(ll), graph.adjacentLeft(ll), graph.adjacentRight(ll)]
        near += list(graph.following(ll)) + list(graph.previous(ll))
        neighbours[ll.id] = [n for n in near if n is not None]
    t = recording.tracks
    named = np.empty(len(t), bool)
    near_ok = np.empty(len(t), bool)
    for i, (lid, x, y) in enumerate(zip(t["lanelet_id"], t["x"], t["y"], strict=True)):
        p = BasicPoint2d(x, y)
        named[i] = lanelet2.geometry.inside(lmap.laneletLayer[int(lid)], p)
        near_ok[i] = named[i] or any(lanelet2.geometry.inside(n, p) for n in neighbours[int(lid)])
    assert named.mean() >= 0.95, f"only {named.mean():.3%} of centres inside their named lanelet"
    assert near_ok.all(), f"{(~near_ok).sum()} centres neither in the named lanelet nor a neighbour"


def test_velocities_and_accelerations_agree_with_finite_differences(recording) -> None:
    t = recording.tracks
    for pos, vel, acc in (("x", "vx", "ax"), ("y", "vy", "ay")):
        rows, fd_vel = _interior_central_difference(t, pos)
        assert np.abs(fd_vel - t[vel].to_numpy()[rows]).max() < FD_TOLERANCE
        rows, fd_acc = _interior_central_difference(t, vel)
        assert np.abs(fd_acc - t[acc].to_numpy()[rows]).max() < FD_TOLERANCE


def test_headings_follow_the_direction_of_motion(recording) -> None:
    t = recording.tracks
    speed = np.hypot(t["vx"], t["vy"]).to_numpy()
    moving = speed > 1.0
    direction = np.arctan2(t["vy"], t["vx"]).to_numpy()[moving]
    diff = np.angle(np.exp(1j * (direction - t["heading"].to_numpy()[moving])))
    assert np.degrees(np.abs(diff)).max() < 1.0
    # lon/lat components are the velocity in the heading frame
    v_lon = (t["vx"] * np.cos(t["heading"]) + t["vy"] * np.sin(t["heading"])).to_numpy()
    assert np.abs(v_lon - t["v_lon"].to_numpy()).max() < 1e-3


def test_motion_is_physical(recording) -> None:
    t = recording.tracks
    assert np.abs(t["a_lon"]).max() < 10.0  # no 30 m/s^2 lane-change spikes
    assert np.abs(t["a_lat"]).max() < 4.0
    assert (np.hypot(t["vx"], t["vy"]) < 50.0).all()
    assert (t["v_lon"] > -0.1).all()  # nobody reverses


def test_every_vehicle_from_the_slip_road_ends_on_the_main_carriageway(recording) -> None:
    site = recording.road.site
    slip = set(site["slip_road"])
    main = {i for ids in site["main_carriageway"].values() for i in ids}
    t = recording.tracks
    last_frame = t["frame"].max()
    first = t.groupby("track_id").first()
    last = t.groupby("track_id").last()
    merging = first["lanelet_id"].isin(slip) & (last["frame"] < last_frame)
    assert merging.sum() >= 3, "the heavy slip-road demand should produce several merges"
    assert last.loc[merging, "lanelet_id"].isin(main).all()


def test_written_like_real_exid(short_dataset: Path, recording) -> None:
    nn = f"{recording.recording_id:02d}"
    raw = pd.read_csv(short_dataset / "data" / f"{nn}_tracks.csv")
    meta = pd.read_csv(short_dataset / "data" / f"{nn}_recordingMeta.csv")
    # heading in degrees, lanelet columns multi-valued where a vehicle spans two lanelets
    assert raw["heading"].between(0, 360).all() and raw["heading"].max() > 7.0
    assert raw["laneletId"].astype(str).str.contains(";").any()
    # the location is only near the origin: a projector centred there would be off by ~100 m
    origin = lanelet2.projection.UtmProjector(lanelet2.io.Origin(50.78, 6.08), False, False)
    loc = origin.forward(lanelet2.core.GPSPoint(meta["latLocation"][0], meta["lonLocation"][0], 0.0))
    assert np.hypot(loc.x - meta["xUtmOrigin"][0], loc.y - meta["yUtmOrigin"][0]) > 50.0
    assert set(recording.track_meta["vehicle_class"]) <= {"car", "van", "truck"}
    assert "truck" in set(recording.track_meta["vehicle_class"])


def test_a_centre_is_midway_between_the_front_and_where_the_front_was_one_length_earlier() -> None:
    # a 12-m truck's front on a 50-m circle at 10 m/s, then a car standing still from its first frame
    radius, length, angle = 50.0, 12.0, 10.0 * DT * np.arange(100) / 50.0
    x = np.concatenate([radius * np.sin(angle), np.full(20, 7.0)])
    y = np.concatenate([radius * (1.0 - np.cos(angle)), np.full(20, -3.0)])
    lengths = np.concatenate([np.full(100, length), np.full(20, 4.0)])
    first = np.concatenate([np.zeros(100, int), np.full(20, 100)])
    start_heading = np.concatenate([np.zeros(100), np.full(20, np.pi / 2)])
    cx, cy = centres_of_fronts(x, y, lengths, first, start_heading)
    back_angle = angle - length / radius
    later = back_angle >= 0.0  # the back is on the circle: the chord's midpoint
    np.testing.assert_allclose(cx[:100][later], 0.5 * (x[:100] + radius * np.sin(back_angle))[later], atol=1e-3)
    np.testing.assert_allclose(cy[:100][later], 0.5 * (y[:100] + radius * (1.0 - np.cos(back_angle)))[later],
                               atol=1e-3)
    # before it has travelled its length, the back is behind the start along the start's heading
    np.testing.assert_allclose(cx[0], -0.5 * length)
    np.testing.assert_allclose(cy[0], 0.0)
    np.testing.assert_allclose(cx[100:], 7.0)
    np.testing.assert_allclose(cy[100:], -5.0)
    assert np.allclose(np.hypot(cx[:100] - x[:100], cy[:100] - y[:100]), 0.5 * length, atol=0.4)
