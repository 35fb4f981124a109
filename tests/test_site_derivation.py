"""Deriving the lanelet roles of a site from its lanelet2 map, on hand-built maps with known truth.

The maps (``tests/lanelet_maps.py``) follow the habits of real maps: ramps of every kind, two
carriageways, lanes cut at different places, ids shared by a node and a way, exiD line types, a
connector between two ramps, lane drops, an off-ramp that splits into two lanes, a lane gain at an
entry, and a map that cannot be derived. The first tests check the maps themselves (through
lanelet2's routing graph) so that the truth can be trusted.
"""

from __future__ import annotations

from collections.abc import Iterable
from itertools import pairwise
from typing import Any

import lanelet2
import pytest

from povl.errors import PovlInputError
from povl.road.site import SiteLanelets
from tests.lanelet_maps import MAPS, MapCase

DERIVABLE = [name for name in MAPS if name != "ambiguous"]
SEPARATE_BOUNDARIES = {"odd_splits"}  # adjacent lanes share no linestring: no left/right relation
# the two-lane part of this map's off-ramp (after it splits) is deliberately in no role
WITH_LANELETS_IN_NO_ROLE = {"two_lane_exit"}


def build(name: str) -> MapCase:
    """The named map and its truth (built once per test session)."""
    return MAPS[name]()


def truth_of(case: MapCase) -> SiteLanelets:
    """The truth of a derivable map."""
    assert case.truth is not None
    return case.truth


def routing_graph(lanelet_map: Any) -> Any:
    """lanelet2's routing graph for German vehicles."""
    rules = lanelet2.traffic_rules.create(
        lanelet2.traffic_rules.Locations.Germany, lanelet2.traffic_rules.Participants.Vehicle
    )
    return lanelet2.routing.RoutingGraph(lanelet_map, rules)


def ids(lanelets: Iterable[Any]) -> list[int]:
    """Ids of lanelets."""
    return [ll.id for ll in lanelets]


def neighbour(graph: Any, lanelet: Any, side: str) -> int | None:
    """Id of the lanelet reachable by a lane change to ``side`` (``left``/``right``), if any."""
    other = getattr(graph, side)(lanelet)
    return None if other is None else other.id


def assert_chain(graph: Any, layer: Any, chain: list[int]) -> None:
    """Each lanelet of ``chain`` is followed by the next one and by nothing else."""
    for a, b in pairwise(chain):
        assert ids(graph.following(layer[a])) == [b], f"{a} -> {b}"


# --------------------------------------------------------------------------------------------
# The maps themselves


@pytest.mark.parametrize("name", DERIVABLE)
def test_truth_names_every_lanelet_once(name: str) -> None:
    case = build(name)
    named = truth_of(case).to_json()  # plain lists
    listed = [i for c in truth_of(case).carriageways for i in c.lanelets]
    assert len(listed) == len(set(listed)), named
    assert bool(case.no_role) == (name in WITH_LANELETS_IN_NO_ROLE)
    assert not case.no_role & set(listed), named
    assert set(listed) == {ll.id for ll in case.lanelet_map.laneletLayer} - case.no_role


@pytest.mark.parametrize("name", DERIVABLE)
def test_routing_graph_follows_the_truth(name: str) -> None:
    case = build(name)
    graph, layer = routing_graph(case.lanelet_map), case.lanelet_map.laneletLayer
    for carriageway in truth_of(case).carriageways:
        main = {i for lane in carriageway.main_lanes for i in lane}
        # ramps with no auxiliary lane join (leave) a main lane directly
        joins = {r.slip_road[-1] for r in carriageway.ramps if not r.lane and r.slip_road}
        leaves = {r.exit_road[0] for r in carriageway.ramps if not r.lane and r.exit_road}
        for lane in carriageway.main_lanes:
            assert_chain(graph, layer, lane)
            assert set(ids(graph.previous(layer[lane[0]]))) <= joins
            assert set(ids(graph.following(layer[lane[-1]]))) <= leaves
        for ramp in carriageway.ramps:
            chain = [*ramp.slip_road, *ramp.lane, *ramp.exit_road]
            assert_chain(graph, layer, chain)
            if ramp.kind == "entry" and ramp.lane:
                assert not list(graph.following(layer[ramp.lane[-1]])), "an acceleration lane ends"
            if ramp.kind == "exit" and ramp.lane:
                assert not list(graph.previous(layer[ramp.lane[0]])), "a deceleration lane starts"
            if not ramp.lane and ramp.slip_road:
                (joined,) = ids(graph.following(layer[ramp.slip_road[-1]]))
                assert joined in main, ramp.name
            if not ramp.lane and ramp.exit_road:
                (left_from,) = ids(graph.previous(layer[ramp.exit_road[0]]))
                assert left_from in main, ramp.name


@pytest.mark.parametrize("name", sorted(set(DERIVABLE) - SEPARATE_BOUNDARIES))
def test_lane_changes_where_boundaries_are_shared(name: str) -> None:
    case = build(name)
    graph, layer = routing_graph(case.lanelet_map), case.lanelet_map.laneletLayer
    for carriageway in truth_of(case).carriageways:
        lanes = carriageway.main_lanes
        for k, (lane, left_lane) in enumerate(pairwise(lanes)):
            lefts = [neighbour(graph, layer[i], "left") for i in lane]
            assert {n for n in lefts if n is not None} <= set(left_lane), f"lane {k}"
            assert sum(n is not None for n in lefts) == min(len(lane), len(left_lane)), f"lane {k}"
            for i, n in zip(lane, lefts, strict=True):
                assert n is None or neighbour(graph, layer[n], "right") == i
        for ramp in carriageway.ramps:
            for i in ramp.lane:
                left = neighbour(graph, layer[i], "left")
                assert left in lanes[0] and neighbour(graph, layer[left], "right") == i, ramp.name
            for i in [*ramp.slip_road, *ramp.exit_road]:
                assert neighbour(graph, layer[i], "left") is None and neighbour(graph, layer[i], "right") is None


def test_separately_drawn_lanes_have_no_lane_change_relation() -> None:
    case = build("odd_splits")
    graph = routing_graph(case.lanelet_map)
    for lanelet in case.lanelet_map.laneletLayer:
        for side in ("left", "right", "adjacentLeft", "adjacentRight"):
            assert getattr(graph, side)(lanelet) is None, (lanelet.id, side)


def test_ramp_connector_is_split_by_path_length() -> None:
    case = build("ramp_connector")
    exit_ramp, entry_ramp = truth_of(case).carriageways[0].ramps
    chain = [*exit_ramp.exit_road, *entry_ramp.slip_road]
    layer = case.lanelet_map.laneletLayer
    assert_chain(routing_graph(case.lanelet_map), layer, [exit_ramp.lane[-1], *chain, entry_ramp.lane[0]])
    lengths = [lanelet2.geometry.length2d(layer[i]) for i in chain]
    total, done, nearer_exit = sum(lengths), 0.0, []
    for length in lengths:
        midpoint = done + 0.5 * length
        assert abs(midpoint - 0.5 * total) > 20.0, "a midpoint too close to call"
        nearer_exit.append(midpoint < total - midpoint)
        done += length
    n_exit = len(exit_ramp.exit_road)
    assert nearer_exit == [True] * n_exit + [False] * (len(chain) - n_exit)
    assert n_exit != len(chain) // 2, "the split by length differs from a split by count"


def test_two_lane_exit_splits_into_two_lanes_after_one_lanelet() -> None:
    case = build("two_lane_exit")
    graph, layer = routing_graph(case.lanelet_map), case.lanelet_map.laneletLayer
    carriageway = truth_of(case).carriageways[0]
    (ramp,) = carriageway.ramps
    (single,) = ramp.exit_road
    assert 55.0 < lanelet2.geometry.length2d(layer[single]) < 65.0
    forks = ids(graph.following(layer[single]))
    assert len(forks) == 2 and set(forks) <= case.no_role
    (left_lane,), (right_lane,) = sorted((ids(graph.following(layer[f])) for f in forks),
                                         key=lambda lane: neighbour(graph, layer[lane[0]], "right") is None)
    assert neighbour(graph, layer[left_lane], "right") == right_lane
    assert neighbour(graph, layer[right_lane], "left") == left_lane
    lanes = [left_lane, right_lane]
    while any(graph.following(layer[lanes[-1]])):  # on to the map's edge
        lanes += [ids(graph.following(layer[i]))[0] for i in lanes[-2:]]
    assert set(forks) | set(lanes) == case.no_role
    inner_edge_end = lanelet2.geometry.to2D(layer[lanes[-2]].leftBound[-1])
    carriageway_edge = lanelet2.geometry.to2D(layer[carriageway.main_lanes[0][-1]].rightBound)
    assert 20.0 < lanelet2.geometry.distance(inner_edge_end, carriageway_edge) < 40.0


def test_shared_ids_survive_reading() -> None:
    lanelet_map = build("node_way_shared_ids").lanelet_map
    points = {p.id for p in lanelet_map.pointLayer}
    lines = {ls.id for ls in lanelet_map.lineStringLayer}
    lanelets = {ll.id for ll in lanelet_map.laneletLayer}
    assert points & lines and lines & lanelets and min(lanelets) == 1


def test_exid_tagging_has_the_plain_truth() -> None:
    assert build("exid_line_types").truth == build("entry_exit").truth
    types = {ls.attributes["type"] for ls in build("exid_line_types").lanelet_map.lineStringLayer}
    assert {"line_thin", "line_thick", "road_border", "curbstone", "virtual"} <= types


# --------------------------------------------------------------------------------------------
# The derivation


@pytest.mark.parametrize("name", DERIVABLE)
def test_derived_site_matches_the_truth(name: str) -> None:
    from povl.road import derive_site_lanelets

    case = build(name)
    assert derive_site_lanelets(case.lanelet_map) == case.truth


def test_ambiguous_map_is_refused() -> None:
    from povl.road import derive_site_lanelets

    with pytest.raises(PovlInputError, match="povl sites") as raised:
        derive_site_lanelets(build("ambiguous").lanelet_map)
    assert "\n" not in str(raised.value)


@pytest.mark.parametrize("name", DERIVABLE)
def test_road_model_has_a_slot_per_main_lane_and_one_for_ramps(name: str) -> None:
    from povl.road import road_from_site

    case = build(name)
    truth = truth_of(case)
    roads = road_from_site(case.lanelet_map, truth)
    models = list(roads.values()) if isinstance(roads, dict) else list(roads)
    assert len(models) == len(truth.carriageways)
    for road, carriageway in zip(models, truth.carriageways, strict=True):
        assert road.n_slots == len(carriageway.main_lanes) + 1, carriageway.name
