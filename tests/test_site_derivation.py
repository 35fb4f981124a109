"""Deriving the lanelet roles of a site from its lanelet2 map, on hand-built maps with known truth.

The maps (``tests/lanelet_maps.py``) follow the habits of real maps: ramps of every kind, two
carriageways, lanes cut at different places, ids shared by a node and a way, exiD line types, a
connector between two ramps, lane drops, an off-ramp that splits into two lanes, a lane gain at an
entry, a lane that drops into an exit and comes back at a later entry, and a map that cannot be
derived. The first tests check the maps themselves (through lanelet2's routing graph) so that the
truth can be trusted.
"""

from __future__ import annotations

from collections.abc import Iterable
from itertools import pairwise
from typing import Any

import lanelet2
import numpy as np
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


def chain_pieces(graph: Any, layer: Any, lane: list[int]) -> list[list[int]]:
    """``lane`` split where a lanelet is not followed by the next (a lane with a gap)."""
    pieces = [[lane[0]]]
    for a, b in pairwise(lane):
        if b not in ids(graph.following(layer[a])):
            pieces.append([])
        pieces[-1].append(b)
    return pieces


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
            # a lane may drop into an exit and come back at an entry: a gap between two pieces
            pieces = chain_pieces(graph, layer, lane)
            for k, piece in enumerate(pieces):
                assert_chain(graph, layer, piece)
                before, after = ids(graph.previous(layer[piece[0]])), ids(graph.following(layer[piece[-1]]))
                assert set(before) <= joins and (k == 0 or before), piece
                assert set(after) <= leaves and (k == len(pieces) - 1 or after), piece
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


def lanelet_width(lanelet: Any) -> float:
    """Distance [m] between the middle points of a lanelet's bounds."""
    left, right = lanelet.leftBound, lanelet.rightBound
    a, b = left[len(left) // 2], right[len(right) // 2]
    return float(np.hypot(a.x - b.x, a.y - b.y))


def centre_line(layer: Any, lane: list[int]) -> np.ndarray:
    """``(K, 2)`` centre-line points [m] of a lane's lanelets, in driving order."""
    return np.array([[p.x, p.y] for i in lane for p in layer[i].centerline], dtype=np.float64)


def test_lane_with_a_gap_is_one_slot_absent_between_exit_and_entry() -> None:
    from povl.road import road_from_site

    case = build("lane_drop_exit_then_lane_gain")
    truth = truth_of(case)
    road = road_from_site(case.lanelet_map, truth)[0]
    layer = case.lanelet_map.laneletLayer
    carriageway = truth.carriageways[0]
    exit_ramp, entry_ramp = carriageway.ramps
    width = float(np.median([lanelet_width(layer[i]) for i in carriageway.main_lanes[0]]))

    def s_of(points: np.ndarray) -> np.ndarray:
        s, _ = road.main_path.to_frenet(points[:, 0], points[:, 1])
        return np.asarray(s)

    through = s_of(centre_line(layer, carriageway.main_lanes[1]))
    s_exit = float(s_of(centre_line(layer, exit_ramp.exit_road[:1]))[0])
    s_entry = float(s_of(centre_line(layer, entry_ramp.slip_road[-1:]))[-1])
    first_third = through[0] + (through[-1] - through[0]) / 3.0
    gap = 0.5 * (s_exit + s_entry)
    downstream = 0.5 * (s_entry + through[-1])
    assert first_third < s_exit - 50.0 and s_entry - s_exit > 300.0, (first_third, s_exit, s_entry)

    slot = np.array([1])
    for s in (first_third, downstream):
        assert road.slot_width(slot, np.array([s]))[0] == pytest.approx(width, abs=0.1), s
        assert road.slot_exists(slot, np.array([s]))[0], s
    assert road.slot_width(slot, np.array([gap]))[0] < 0.5
    assert not road.slot_exists(slot, np.array([gap]))[0]

    # the main path follows the through lanes, not a chord across the curve along the gap
    for lane in carriageway.main_lanes[1:]:
        points = centre_line(layer, lane)
        _, d = road.main_path.to_frenet(points[:, 0], points[:, 1])
        assert np.max(np.abs(d)) < 2.0 * width, lane


def test_a_lane_gain_has_no_auxiliary_slot_past_its_junction() -> None:
    from povl.road import LANE_NORMAL, road_from_site
    from povl.road.lanelet_road import bound_points
    from tests.lanelet_maps import lane_gain_entry

    case = lane_gain_entry()
    (road,) = road_from_site(case.lanelet_map, case.truth)
    slip = bound_points(case.lanelet_map, case.truth.carriageways[0].ramps[0].slip_road, "centerline")
    junction, _ = road.main_path.to_frenet(slip[-1, 0], slip[-1, 1])
    assert abs(road.ramps[0].beside_range[1] - float(junction)) < 1.0
    past = np.array([float(junction) + 50.0])
    assert not road.slot_exists(np.array([0]), past)[0]
    assert road.slot_type(np.array([1]), past)[0] == LANE_NORMAL
