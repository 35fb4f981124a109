"""Real SUMO runs of the interchange sites (weaving section, exit), read back and checked on their maps."""

from __future__ import annotations

import json
from itertools import pairwise
from pathlib import Path

import lanelet2
import pandas as pd
import pytest
import yaml

from povl.data import read_exid
from povl.road.site import SiteLanelets, site_lanelets_from_description
from povl.sim import INTERCHANGE_SITES, RecordingSpec, TrafficSpec, generate_benchmark, summarise
from povl.sim.benchmark import default_recordings, extended_recordings
from tests import test_sim_physics as physics
from tests.conftest import RAMP_SPECS, run_povl


@pytest.fixture(scope="module", params=RAMP_SPECS, ids=[spec.site for spec in RAMP_SPECS])
def recording(request: pytest.FixtureRequest, ramp_dataset: Path):
    return read_exid(ramp_dataset / "data" / f"{request.param.recording_id:02d}_tracks.csv")


@pytest.fixture(scope="module")
def truth(recording) -> SiteLanelets:
    """The lanelet roles the recording's site file names: the generator's truth, as a user reads it."""
    return site_lanelets_from_description(recording.road.site)


def _track_roles(recording, roles: SiteLanelets) -> pd.DataFrame:
    """Per track: the role of its first and last lanelet, whether it used the auxiliary lane, whether it left."""
    c = roles.carriageways[0]
    ramp = c.ramps[0]
    role = {i: "main" for lane in c.main_lanes for i in lane}
    role.update({i: "slip" for i in ramp.slip_road})
    role.update({i: "lane" for i in ramp.lane})
    role.update({i: "exit" for i in ramp.exit_road})
    t = recording.tracks
    rows = t.assign(role=t["lanelet_id"].map(role), on_lane=t["lanelet_id"].isin(ramp.lane))
    g = rows.groupby("track_id")
    return pd.DataFrame(
        {"first": g["role"].first(), "last": g["role"].last(), "used_lane": g["on_lane"].any(),
         "left_view": g["frame"].last() < t["frame"].max()}
    )


# -- physics, with the checks of the on-ramp sites ------------------------------------------------


def test_centres_lie_in_the_named_lanelet_or_a_neighbour(recording) -> None:
    physics.test_centres_lie_in_the_named_lanelet_or_a_neighbour(recording)


def test_velocities_and_accelerations_agree_with_finite_differences(recording) -> None:
    physics.test_velocities_and_accelerations_agree_with_finite_differences(recording)


def test_headings_follow_the_direction_of_motion(recording) -> None:
    physics.test_headings_follow_the_direction_of_motion(recording)


def test_motion_is_physical(recording) -> None:
    physics.test_motion_is_physical(recording)


# -- traffic: who goes where ----------------------------------------------------------------------


def test_vehicles_take_the_off_ramp_through_the_auxiliary_lane(recording, truth: SiteLanelets) -> None:
    tracks = _track_roles(recording, truth)
    from_main = (tracks["first"] == "main") & (tracks["last"] == "exit")
    assert from_main.sum() >= 3, "some main-carriageway vehicles should leave on the off-ramp"
    # they change lanes physically: into the auxiliary lane, then along it onto the off-ramp (at a
    # weaving site a vehicle that could not change in time may still cut across the tip of the gore)
    assert tracks.loc[from_main, "used_lane"].mean() >= 0.8
    # nobody vanishes on the way (no teleport): a track leaves the view on a main lane or the off-ramp
    assert tracks.loc[tracks["left_view"], "last"].isin(["main", "exit"]).all()


def test_weaving_traffic_crosses_both_ways(ramp_dataset: Path) -> None:
    spec = next(s for s in RAMP_SPECS if s.site == "weaving")
    weaving = read_exid(ramp_dataset / "data" / f"{spec.recording_id:02d}_tracks.csv")
    tracks = _track_roles(weaving, site_lanelets_from_description(weaving.road.site))
    merges = (tracks["first"] == "slip") & (tracks["last"] == "main")
    assert merges.sum() >= 3, "some slip-road vehicles should reach the main lanes"
    assert tracks.loc[merges, "used_lane"].all()
    assert ((tracks["first"] == "slip") & (tracks["last"] == "exit")).sum() >= 1, "slip road to off-ramp"


def test_summary_counts_exits(ramp_dataset: Path) -> None:
    manifest = json.loads((ramp_dataset / "benchmark.json").read_text())
    rows = {row["location"]: row for row in summarise(manifest)}
    assert rows["weaving"]["location_id"] == 4 and rows["exit"]["location_id"] == 5
    assert rows["weaving"]["merges"] >= 3 and rows["exit"]["merges"] == 0
    assert rows["weaving"]["exits"] >= 3 and rows["exit"]["exits"] >= 3


# -- the map and its site file --------------------------------------------------------------------


def test_site_file_names_every_lanelet_of_the_map_once(recording, truth: SiteLanelets) -> None:
    description = recording.road.site
    site = INTERCHANGE_SITES[description["name"]]
    assert description["schema_version"] == 2
    assert (description["location_id"], description["lane_width"]) == (site.location_id, site.lane_width)
    ramp = truth.carriageways[0].ramps[0]
    assert (truth.carriageways[0].name, ramp.name, ramp.kind) == ("carriageway-0", f"{site.kind}-1", site.kind)
    assert bool(ramp.slip_road) == (site.kind == "weaving") and ramp.lane and ramp.exit_road
    assert sorted(truth.carriageways[0].lanelets) == sorted(ll.id for ll in recording.road.lanelet_map.laneletLayer)


def test_truth_follows_the_routing_graph(recording, truth: SiteLanelets) -> None:
    lmap = recording.road.lanelet_map
    rules = lanelet2.traffic_rules.create(
        lanelet2.traffic_rules.Locations.Germany, lanelet2.traffic_rules.Participants.Vehicle
    )
    graph = lanelet2.routing.RoutingGraph(lmap, rules)
    layer = lmap.laneletLayer

    def following(a: int, b: int) -> bool:
        return b in {f.id for f in graph.following(layer[a])}

    c = truth.carriageways[0]
    ramp = c.ramps[0]
    chains = [*c.main_lanes, [*ramp.slip_road, *ramp.lane, *ramp.exit_road]]
    for chain in chains:  # in driving order
        assert all(following(a, b) for a, b in pairwise(chain))
    for right, left in zip(c.main_lanes[:-1], c.main_lanes[1:], strict=True):  # rightmost first
        assert all(graph.left(layer[a]).id == b for a, b in zip(right, left, strict=True))
    # a lane change between the rightmost main lane and the auxiliary lane is allowed (dashed line)
    lane_0 = set(c.main_lanes[0])
    assert all(graph.left(layer[i]) is not None and graph.left(layer[i]).id in lane_0 for i in ramp.lane)


def test_line_types_and_taper(recording, truth: SiteLanelets) -> None:
    layer = recording.road.lanelet_map.laneletLayer
    c = truth.carriageways[0]
    ramp = c.ramps[0]

    def subtype(line) -> str:
        return line.attributes["subtype"]

    for lane in c.main_lanes[1:]:
        assert {subtype(layer[i].rightBound) for i in lane} == {"dashed"}
    assert {subtype(layer[i].leftBound) for i in ramp.lane} == {"dashed"}
    assert {subtype(layer[i].rightBound) for i in ramp.lane} == {"solid"}
    for i in [*ramp.slip_road, *ramp.exit_road]:
        assert subtype(layer[i].leftBound) == subtype(layer[i].rightBound) == "solid"
    beside = {layer[i].leftBound.id for i in ramp.lane}
    assert all(subtype(layer[i].rightBound) == "solid" for i in c.main_lanes[0] if layer[i].rightBound.id not in beside)
    first = layer[ramp.lane[0]]
    site = INTERCHANGE_SITES[recording.road.site["name"]]
    if site.kind == "exit":  # the deceleration lane starts with a taper, from nothing to a full lane
        assert first.leftBound[0].id == first.rightBound[0].id
        assert lanelet2.geometry.length2d(first) == pytest.approx(site.taper_length, rel=0.02)  # on a curve
    else:  # the weaving lane starts at full width where the slip road joins
        start_width = lanelet2.geometry.distance(first.leftBound[0], first.rightBound[0])
        assert start_width == pytest.approx(site.lane_width, abs=0.01)
    # the off-ramp leaves at an angle: its far end lies well away from the carriageway
    end = layer[ramp.exit_road[-1]].centerline[-1]
    gap = min(lanelet2.geometry.distance(layer[i], lanelet2.core.BasicPoint2d(end.x, end.y)) for i in c.main_lanes[0])
    assert gap > 15.0


def test_map_derives_with_no_site_file(recording) -> None:
    from povl.road import derive_site_lanelets

    derived = derive_site_lanelets(recording.road.lanelet_map)
    assert derived == site_lanelets_from_description(recording.road.site)


# -- the extended benchmark and the command line ---------------------------------------------------


def test_extended_benchmark_adds_the_interchange_sites() -> None:
    default, extended = default_recordings(), extended_recordings()
    assert extended[: len(default)] == default
    added = extended[len(default) :]
    assert [s.recording_id for s in added] == list(range(16, 26))
    assert [s.site for s in added] == ["weaving"] * 5 + ["exit"] * 5
    assert sorted(s.split for s in added if s.site == "exit") == ["test", "train", "train", "train", "val"]


def test_simulate_one_exit_recording(tmp_path: Path) -> None:
    out = tmp_path / "exit"
    result = run_povl("simulate", "--site", "exit", "--minutes", "0.3", "--out", str(out), "--json")
    assert result.returncode == 0, result.stderr
    (location,) = json.loads(result.stdout)["locations"]
    assert location["location"] == "exit" and location["exits"] is not None
    assert (out / "maps" / "lanelet2" / "5_exit.osm").is_file()
    assert yaml.safe_load((out / "maps" / "sites" / "5_exit.yaml").read_text())["schema_version"] == 2
    assert run_povl("simulate", "--site", "exit", "--extended", "--out", str(out)).returncode == 2


def test_same_seed_same_bytes(tmp_path: Path) -> None:
    spec = RecordingSpec(3, "weaving", TrafficSpec(1200.0, 600.0), duration_s=20.0, seed=5)
    for out in ("a", "b"):
        generate_benchmark(tmp_path / out, [spec], workers=1, progress=False)
    names = ("data/03_tracks.csv", "data/03_tracksMeta.csv", "maps/lanelet2/4_weaving.osm", "maps/sites/4_weaving.yaml")
    for name in names:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
