"""A lanelet2 map of a merge site, made from the SUMO lane shapes, plus its site description.

The lanelets follow the SUMO lanes: every main-carriageway lane, the acceleration (merge) lane and
the slip road, cut into pieces of at most ``MAX_LANELET_LENGTH_M``. Adjacent lanelets share their
boundary linestring and consecutive lanelets share their end and start points, so lanelet2's
routing graph connects them. Line types decide where lane changes are legal: dashed between main
lanes and between the rightmost main lane and the merge lane, solid elsewhere.

Node, way and relation ids are numbered independently (as in real drone-dataset maps, a node and a
way may carry the same id).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import pairwise

import lanelet2
import numpy as np
from lanelet2.core import Lanelet, LaneletMap, LineString3d, Point3d

from povl.road import ReferencePath
from povl.sim.network import SiteNetwork
from povl.sim.sites import SAMPLE_SPACING_M, Site

MAX_LANELET_LENGTH_M = 80.0
MAP_MARGIN_M = 60.0
TAPER_LENGTH_M = 40.0  # the acceleration lane narrows to nothing over this length after its SUMO end

ROLE_MAIN = "main"
ROLE_MERGE = "merge"
ROLE_SLIP = "slip"


@dataclass
class LaneletFootprint:
    """A lanelet's area in a Frenet frame: ``right(s) <= d <= left(s)`` for ``s0 <= s <= s1``.

    Attributes:
        lanelet_id: lanelet2 id.
        role: ``main``, ``merge`` or ``slip``.
        lane: lane index within its role (main: 0 = rightmost; others 0).
        frame: ``main`` (main carriageway frame) or ``ramp`` (slip road frame).
        s0, s1: longitudinal extent [m] in that frame.
        s_right, d_right, s_left, d_left: boundary polylines [m] in that frame.
        length: centre-line length [m].
    """

    lanelet_id: int
    role: str
    lane: int
    frame: str
    s0: float
    s1: float
    s_right: np.ndarray
    d_right: np.ndarray
    s_left: np.ndarray
    d_left: np.ndarray
    length: float = 0.0


@dataclass
class SiteMap:
    """The built map, the footprints that locate vehicles on it, and the slip road's frame."""

    lanelet_map: LaneletMap
    footprints: list[LaneletFootprint]
    ramp_path: ReferencePath
    main_lanelets: dict[int, list[int]] = field(default_factory=dict)
    merge_lanelets: list[int] = field(default_factory=list)
    slip_lanelets: list[int] = field(default_factory=list)

    def description(self, site: Site) -> dict[str, object]:
        """The site description (written as YAML beside the map)."""
        return {
            "location_id": site.location_id,
            "name": site.name,
            "lane_width": site.lane_width,
            "main_carriageway": {f"lane_{k}": ids for k, ids in sorted(self.main_lanelets.items())},
            "main_lane_order": "lane_0 is the rightmost main lane; lanelet ids run downstream",
            "merge_lane": self.merge_lanelets,
            "slip_road": self.slip_lanelets,
            "geometry": site.to_json(),
        }


class _Ids:
    def __init__(self) -> None:
        self.point = 0
        self.way = 0
        self.relation = 1000

    def next_point(self) -> int:
        self.point += 1
        return self.point

    def next_way(self) -> int:
        self.way += 1
        return self.way

    def next_relation(self) -> int:
        self.relation += 1
        return self.relation


def _cuts(s0: float, s1: float, breaks: list[float]) -> np.ndarray:
    """Section boundaries between ``s0`` and ``s1`` at ``breaks``, no piece longer than the maximum."""
    edges = [s0, *(b for b in breaks if s0 < b < s1), s1]
    out = [edges[0]]
    for a, b in pairwise(edges):
        n = max(1, int(np.ceil((b - a) / MAX_LANELET_LENGTH_M)))
        out.extend(np.linspace(a, b, n + 1)[1:])
    return np.asarray(out)


def _grid(cuts: np.ndarray) -> np.ndarray:
    """Sample positions: every ``SAMPLE_SPACING_M`` plus every cut."""
    s = np.arange(cuts[0], cuts[-1], SAMPLE_SPACING_M)
    return np.unique(np.concatenate([s, cuts]))


def _track_centre(network: SiteNetwork, track: list[str]) -> tuple[np.ndarray, np.ndarray, float]:
    """Main-frame ``(s, d)`` [m] of a lane sequence's centre and its width [m]."""
    s = np.concatenate([network.lanes[lane].s for lane in track])
    d = np.concatenate([network.lanes[lane].d for lane in track])
    order = np.argsort(s, kind="stable")
    return s[order], d[order], network.lanes[track[0]].width


def _track_xy(network: SiteNetwork, track: list[str]) -> np.ndarray:
    return np.concatenate(
        [np.stack([network.lanes[lane].x, network.lanes[lane].y], axis=1) for lane in track]
    )


def _linestring(ids: _Ids, points: list[Point3d], subtype: str) -> LineString3d:
    line = LineString3d(ids.next_way(), points)
    line.attributes["type"] = "line_thin"
    line.attributes["subtype"] = subtype
    return line


def _lanelet(ids: _Ids, left: LineString3d, right: LineString3d, speed_kmh: float) -> Lanelet:
    lanelet = Lanelet(ids.next_relation(), left, right)
    lanelet.attributes["subtype"] = "highway"
    lanelet.attributes["location"] = "nonurban"
    lanelet.attributes["one_way"] = "yes"
    lanelet.attributes["speed_limit"] = f"{speed_kmh:.0f}"
    return lanelet


def build_site_map(site: Site, network: SiteNetwork) -> SiteMap:
    """Build the lanelet2 map of ``site`` from the lane shapes of its SUMO network."""
    main = site.main_path()
    ids = _Ids()
    lanelet_map = LaneletMap()
    footprints: list[LaneletFootprint] = []
    s_min = max(-site.upstream, site.view[0] - MAP_MARGIN_M)
    s_max = min(site.acceleration_length + site.downstream, site.view[1] + MAP_MARGIN_M)

    centres = [_track_centre(network, track) for track in network.main_tracks]
    merge_lanes = [lane for lane in network.ramp_track if network.lanes[lane].s[0] >= -1e-6 - 2.0]
    merge_s, merge_d, merge_w = _track_centre(network, merge_lanes)
    merge_end = float(network.lanes[network.ramp_track[-1]].s[-1])
    taper_end = merge_end + TAPER_LENGTH_M

    cuts = _cuts(s_min, s_max, [0.0, merge_end, taper_end])
    grid = _grid(cuts)
    n = len(centres)
    lane_d = [np.interp(grid, cs, cd) for cs, cd, _ in centres]
    half = [cw / 2.0 for _, _, cw in centres]
    bounds = [lane_d[0] - half[0]]
    bounds += [0.5 * (lane_d[j - 1] + half[j - 1] + lane_d[j] - half[j]) for j in range(1, n)]
    bounds.append(lane_d[-1] + half[-1])
    in_merge = (grid >= 0.0) & (grid <= taper_end)
    taper = np.clip((grid - merge_end) / TAPER_LENGTH_M, 0.0, 1.0)
    merge_right = np.where(grid <= merge_end, np.interp(grid, merge_s, merge_d) - merge_w / 2.0,
                           bounds[0] - (1.0 - taper) * merge_w)
    merge_right = np.where(in_merge, merge_right, np.nan)

    def points_along(d_values: np.ndarray) -> list[Point3d]:
        x, y = main.to_cartesian(grid, d_values)
        return [Point3d(ids.next_point(), float(px), float(py), 0.0) for px, py in zip(x, y, strict=True)]

    bound_points = [points_along(b) for b in bounds]
    merge_grid = np.flatnonzero(in_merge)
    merge_x, merge_y = main.to_cartesian(grid[merge_grid], merge_right[merge_grid])
    merge_points = {
        int(i): Point3d(ids.next_point(), float(px), float(py), 0.0)
        for i, px, py in zip(merge_grid[:-1], merge_x[:-1], merge_y[:-1], strict=True)
    }
    merge_points[int(merge_grid[-1])] = bound_points[0][int(merge_grid[-1])]  # the taper closes on lane 0
    cut_index = np.searchsorted(grid, cuts)
    speed = site.speed_limit * 3.6

    main_lanelets: dict[int, list[int]] = {k: [] for k in range(n)}
    merge_lanelets: list[int] = []
    for i0, i1 in pairwise(cut_index):
        s_mid = 0.5 * (grid[i0] + grid[i1])
        merging = 0.0 <= s_mid <= taper_end
        lines = []
        for j in range(n + 1):
            dashed = 0 < j < n or (j == 0 and merging)
            lines.append(_linestring(ids, bound_points[j][i0 : i1 + 1], "dashed" if dashed else "solid"))
        for k in range(n):
            lanelet = _lanelet(ids, lines[k + 1], lines[k], speed)
            lanelet_map.add(lanelet)
            main_lanelets[k].append(lanelet.id)
            footprints.append(
                LaneletFootprint(
                    lanelet.id, ROLE_MAIN, k, "main", float(grid[i0]), float(grid[i1]),
                    grid[i0 : i1 + 1], bounds[k][i0 : i1 + 1], grid[i0 : i1 + 1], bounds[k + 1][i0 : i1 + 1],
                )
            )
        if merging:
            right = _linestring(ids, [merge_points[i] for i in range(i0, i1 + 1)], "solid")
            lanelet = _lanelet(ids, lines[0], right, speed)
            lanelet_map.add(lanelet)
            merge_lanelets.append(lanelet.id)
            footprints.append(
                LaneletFootprint(
                    lanelet.id, ROLE_MERGE, 0, "main", float(grid[i0]), float(grid[i1]),
                    grid[i0 : i1 + 1], merge_right[i0 : i1 + 1], grid[i0 : i1 + 1], bounds[0][i0 : i1 + 1],
                )
            )

    ramp_path = ReferencePath(_track_xy(network, network.ramp_track))
    start_x, start_y = main.to_cartesian(0.0, site.merge_lane_d)
    sigma_merge, _ = ramp_path.to_frenet(start_x, start_y)
    ramp_s_main, _ = main.to_frenet(ramp_path.points[:, 0], ramp_path.points[:, 1])
    sigma_start = float(np.interp(s_min, ramp_s_main, ramp_path.s_vertices)) if ramp_s_main[0] < s_min else 0.0
    slip_cuts = _cuts(sigma_start, float(sigma_merge), [])
    slip_grid = _grid(slip_cuts)
    width = network.lanes[network.ramp_track[0]].width

    def ramp_points(offset: float) -> list[Point3d]:
        x, y = ramp_path.to_cartesian(slip_grid, offset)
        return [Point3d(ids.next_point(), float(px), float(py), 0.0) for px, py in zip(x, y, strict=True)]

    slip_left, slip_right = ramp_points(width / 2.0), ramp_points(-width / 2.0)
    i_zero = int(np.searchsorted(grid, 0.0))
    slip_left[-1] = bound_points[0][i_zero]  # the slip road ends where the merge lane starts
    slip_right[-1] = merge_points[i_zero]
    slip_lanelets: list[int] = []
    slip_index = np.searchsorted(slip_grid, slip_cuts)
    for i0, i1 in pairwise(slip_index):
        left = _linestring(ids, slip_left[i0 : i1 + 1], "solid")
        right = _linestring(ids, slip_right[i0 : i1 + 1], "solid")
        lanelet = _lanelet(ids, left, right, site.ramp_speed * 3.6)
        lanelet_map.add(lanelet)
        slip_lanelets.append(lanelet.id)
        sg = slip_grid[i0 : i1 + 1]
        footprints.append(
            LaneletFootprint(
                lanelet.id, ROLE_SLIP, 0, "ramp", float(sg[0]), float(sg[-1]),
                sg, np.full(len(sg), -width / 2.0), sg, np.full(len(sg), width / 2.0),
            )
        )
    for footprint in footprints:
        footprint.length = float(lanelet2.geometry.length2d(lanelet_map.laneletLayer[footprint.lanelet_id]))
    return SiteMap(lanelet_map, footprints, ramp_path, main_lanelets, merge_lanelets, slip_lanelets)
