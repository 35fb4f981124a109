"""Deriving the road model of a merge site from its lanelet2 map.

The lanelets of each role (main-carriageway lanes right to left, merge lane, slip road) come from
the site description where one exists, otherwise from the map itself through lanelet2's routing
graph: the merge lane is a lane that ends while the lane on its left (reachable across a dashed
line) goes on; the slip road is what leads into it with no neighbour; the main lanes are the
merge lane's left neighbours, followed upstream and downstream.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import lanelet2
import numpy as np

from povl.errors import PovlInputError
from povl.road.frenet import ReferencePath
from povl.road.model import RoadModel

GRID_SPACING_M = 1.0
SLIP_CONTINUATION_M = 400.0


@dataclass(frozen=True)
class SiteLanelets:
    """Lanelet ids of a merge site, each list in driving order.

    Attributes:
        main_lanes: one list per main-carriageway lane, rightmost first.
        merge_lane: the acceleration lane.
        slip_road: the slip road before the merge lane.
    """

    main_lanes: list[list[int]]
    merge_lane: list[int]
    slip_road: list[int]


def site_lanelets_from_description(site: dict[str, Any]) -> SiteLanelets:
    """Lanelet ids from a site description (the YAML written beside generated maps)."""
    try:
        main = site["main_carriageway"]
        lanes = [list(map(int, main[key])) for key in sorted(main, key=lambda k: int(str(k).split("_")[-1]))]
        return SiteLanelets(lanes, list(map(int, site["merge_lane"])), list(map(int, site["slip_road"])))
    except (KeyError, TypeError, ValueError) as exc:
        raise PovlInputError(f"site description lacks main_carriageway/merge_lane/slip_road ({exc})") from None


def _routing_graph(lanelet_map: Any) -> Any:
    rules = lanelet2.traffic_rules.create(
        lanelet2.traffic_rules.Locations.Germany, lanelet2.traffic_rules.Participants.Vehicle
    )
    return lanelet2.routing.RoutingGraph(lanelet_map, rules)


def _chain(graph: Any, start: Any, step: str, limit: int = 1000) -> list[Any]:
    """Lanelets reached from ``start`` through ``graph.following``/``previous`` while unambiguous."""
    out, current = [], start
    for _ in range(limit):
        nxt = list(getattr(graph, step)(current))
        if len(nxt) != 1 or nxt[0].id in {ll.id for ll in out} | {start.id}:
            break
        current = nxt[0]
        out.append(current)
    return out


def site_lanelets_from_map(lanelet_map: Any) -> SiteLanelets:
    """Find the merge lane, slip road and main lanes of a single-on-ramp map by its routing graph."""
    graph = _routing_graph(lanelet_map)
    ends = [
        ll for ll in lanelet_map.laneletLayer
        if not list(graph.following(ll)) and graph.left(ll) is not None and list(graph.following(graph.left(ll)))
    ]
    if len(ends) != 1:
        raise PovlInputError(
            f"cannot derive the merge site from the map: {len(ends)} ending lanes found (write a site file)"
        )
    merge = [ends[0]]
    while True:
        prev = list(graph.previous(merge[0]))
        if len(prev) != 1 or graph.left(prev[0]) is None:
            break
        merge.insert(0, prev[0])
    slip_rev = _chain(graph, merge[0], "previous")
    if not slip_rev:
        raise PovlInputError("cannot derive the merge site from the map: no slip road leads into the merge lane")
    lanes: list[list[Any]] = []
    beside = [graph.left(ll) for ll in merge]
    while all(b is not None for b in beside):
        first, last = beside[0], beside[-1]
        lane = [*reversed(_chain(graph, first, "previous")), *beside, *_chain(graph, last, "following")]
        lanes.append(lane)
        beside = [graph.left(ll) for ll in beside]
    if not lanes:
        raise PovlInputError("cannot derive the merge site from the map: the merge lane has no left neighbour")
    return SiteLanelets(
        [[ll.id for ll in lane] for lane in lanes], [ll.id for ll in merge], [ll.id for ll in reversed(slip_rev)]
    )


def _bound(lanelet_map: Any, ids: list[int], side: str) -> np.ndarray:
    """Concatenated left/right bound (or centre line) points ``(K, 2)`` [m] of consecutive lanelets."""
    parts = []
    for lanelet_id in ids:
        line = getattr(lanelet_map.laneletLayer[lanelet_id], side)
        pts = np.array([[p.x, p.y] for p in line], dtype=np.float64)
        parts.append(pts if not parts else pts[1:])
    return np.concatenate(parts)


def _sampled(path: ReferencePath, pts: np.ndarray, grid: np.ndarray) -> np.ndarray:
    s, d = path.to_frenet(pts[:, 0], pts[:, 1])
    order = np.argsort(s)
    return np.interp(grid, s[order], d[order])


def road_from_lanelets(lanelet_map: Any, lanelets: SiteLanelets) -> RoadModel:
    """Build the :class:`RoadModel` of a merge site from its map and its lanelet roles."""
    try:
        for ids in [*lanelets.main_lanes, lanelets.merge_lane, lanelets.slip_road]:
            for lanelet_id in ids:
                lanelet_map.laneletLayer[lanelet_id]
    except (KeyError, IndexError, RuntimeError) as exc:
        raise PovlInputError(f"the site names a lanelet that is not in the map ({exc})") from None
    reference = _bound(lanelet_map, lanelets.main_lanes[0], "rightBound")
    merge_start = _bound(lanelet_map, lanelets.merge_lane[:1], "leftBound")[0]
    provisional = ReferencePath(reference)
    s0, _ = provisional.to_frenet(merge_start[0], merge_start[1])
    main = ReferencePath(reference, s_origin=float(s0) - provisional.s_start)
    grid = np.arange(main.s_start, main.s_end + GRID_SPACING_M, GRID_SPACING_M)

    rows = [_sampled(main, _bound(lanelet_map, lanelets.main_lanes[0], "rightBound"), grid)]
    for lane in lanelets.main_lanes:
        rows.append(_sampled(main, _bound(lanelet_map, lane, "leftBound"), grid))
    merge_right = _bound(lanelet_map, lanelets.merge_lane, "rightBound")
    ms, md = main.to_frenet(merge_right[:, 0], merge_right[:, 1])
    merge_range = (float(ms.min()), float(ms.max()))
    inside = (grid >= merge_range[0]) & (grid <= merge_range[1])
    merge_row = np.where(inside, np.interp(grid, ms, md), rows[0])
    boundaries = np.vstack([np.minimum(merge_row, rows[0]), *rows])

    slip_centre = _bound(lanelet_map, [*lanelets.slip_road, *lanelets.merge_lane], "centerline")
    end_s, end_d = main.to_frenet(slip_centre[-1, 0], slip_centre[-1, 1])
    extra_s = float(end_s) + np.arange(GRID_SPACING_M * 2, SLIP_CONTINUATION_M, GRID_SPACING_M * 2)
    ex, ey = main.to_cartesian(extra_s, float(end_d))
    slip_pts = np.vstack([slip_centre, np.stack([ex, ey], axis=1)])
    slip_only = _bound(lanelet_map, lanelets.slip_road, "centerline")
    slip_length_before_merge = float(np.sum(np.hypot(*np.diff(slip_only, axis=0).T)))
    slip = ReferencePath(slip_pts, s_origin=slip_length_before_merge)
    ramp_start, _ = main.to_frenet(slip_centre[0, 0], slip_centre[0, 1])
    return RoadModel(main, slip, grid, boundaries, merge_range, float(ramp_start), _slip_width(lanelet_map, lanelets))


def _slip_width(lanelet_map: Any, lanelets: SiteLanelets) -> float:
    """Median width [m] of the slip road, from its bounds' distance to its centre line."""
    left = _bound(lanelet_map, lanelets.slip_road, "leftBound")
    right = _bound(lanelet_map, lanelets.slip_road, "rightBound")
    centre = ReferencePath(_bound(lanelet_map, lanelets.slip_road, "centerline"))
    _, dl = centre.to_frenet(left[:, 0], left[:, 1])
    _, dr = centre.to_frenet(right[:, 0], right[:, 1])
    return float(np.median(dl) - np.median(dr))
