"""Building blocks of the generated lanelet2 maps: ids, cuts, sample grids, lines, lanelets and strips of them.

Adjacent lanelets share their boundary linestring and consecutive lanelets share their end and
start points, so lanelet2's routing graph connects them.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise

import lanelet2
import numpy as np
from lanelet2.core import Lanelet, LaneletMap, LineString3d, Point3d

from povl.road import ReferencePath
from povl.sim.network import SiteNetwork
from povl.sim.site_map import FRAME_MAIN, ROLE_MAIN, LaneletFootprint
from povl.sim.sites import SAMPLE_SPACING_M, AnySite

MAX_LANELET_LENGTH_M = 80.0
MAP_MARGIN_M = 60.0


def map_extent(site: AnySite) -> tuple[float, float]:
    """``(s_min, s_max)`` [m] of a site's map: its view plus ``MAP_MARGIN_M``, within the simulated road."""
    return max(-site.upstream, site.view[0] - MAP_MARGIN_M), min(site.main_end, site.view[1] + MAP_MARGIN_M)


def span_in_view(path: ReferencePath, main: ReferencePath, s_min: float, s_max: float) -> tuple[float, float]:
    """The ``s`` range [m] of ``path`` whose main-frame ``s`` lies within ``[s_min, s_max]``."""
    s_main, _ = main.to_frenet(path.points[:, 0], path.points[:, 1])
    lo = float(np.interp(s_min, s_main, path.s_vertices)) if s_main[0] < s_min else path.s_start
    hi = float(np.interp(s_max, s_main, path.s_vertices)) if s_main[-1] > s_max else path.s_end
    return lo, hi


class IdCounter:
    """Node, way and relation ids, numbered independently (as in real drone-dataset maps)."""

    def __init__(self) -> None:
        self.point = 0
        self.way = 0
        self.relation = 1000

    def next_point(self) -> int:
        """The next node id."""
        self.point += 1
        return self.point

    def next_way(self) -> int:
        """The next way id."""
        self.way += 1
        return self.way

    def next_relation(self) -> int:
        """The next relation (lanelet) id."""
        self.relation += 1
        return self.relation


def section_cuts(s0: float, s1: float, breaks: list[float]) -> np.ndarray:
    """Section boundaries [m] between ``s0`` and ``s1`` at ``breaks``, no piece longer than the maximum."""
    edges = [s0, *(b for b in breaks if s0 < b < s1), s1]
    out = [edges[0]]
    for a, b in pairwise(edges):
        n = max(1, int(np.ceil((b - a) / MAX_LANELET_LENGTH_M)))
        out.extend(np.linspace(a, b, n + 1)[1:])
    return np.asarray(out)


def sample_grid(cuts: np.ndarray) -> np.ndarray:
    """Sample positions [m]: every ``SAMPLE_SPACING_M`` plus every cut."""
    s = np.arange(cuts[0], cuts[-1], SAMPLE_SPACING_M)
    return np.unique(np.concatenate([s, cuts]))


def track_centre(network: SiteNetwork, track: list[str]) -> tuple[np.ndarray, np.ndarray, float]:
    """Main-frame ``(s, d)`` [m] of a lane sequence's centre and its width [m]."""
    s = np.concatenate([network.lanes[lane].s for lane in track])
    d = np.concatenate([network.lanes[lane].d for lane in track])
    order = np.argsort(s, kind="stable")
    return s[order], d[order], network.lanes[track[0]].width


def track_xy(network: SiteNetwork, track: list[str]) -> np.ndarray:
    """``(K, 2)`` vertices [m] of a lane sequence's centre line, in driving order."""
    return np.concatenate(
        [np.stack([network.lanes[lane].x, network.lanes[lane].y], axis=1) for lane in track]
    )


def linestring(ids: IdCounter, points: list[Point3d], subtype: str) -> LineString3d:
    """A thin ``solid`` or ``dashed`` lane marking through ``points``."""
    line = LineString3d(ids.next_way(), points)
    line.attributes["type"] = "line_thin"
    line.attributes["subtype"] = subtype
    return line


def highway_lanelet(ids: IdCounter, left: LineString3d, right: LineString3d, speed_kmh: float) -> Lanelet:
    """A one-way motorway lanelet between ``left`` and ``right`` with a speed limit [km/h]."""
    lanelet = Lanelet(ids.next_relation(), left, right)
    lanelet.attributes["subtype"] = "highway"
    lanelet.attributes["location"] = "nonurban"
    lanelet.attributes["one_way"] = "yes"
    lanelet.attributes["speed_limit"] = f"{speed_kmh:.0f}"
    return lanelet


def main_boundaries(network: SiteNetwork, grid: np.ndarray) -> list[np.ndarray]:
    """Main-frame ``d`` [m] at ``grid`` of the main lanes' boundaries: ``n + 1`` arrays, 0 the right edge.

    Each lane's centre comes from its SUMO lanes; a boundary between two lanes lies halfway
    between their edges.
    """
    centres = [track_centre(network, track) for track in network.main_tracks]
    n = len(centres)
    lane_d = [np.interp(grid, cs, cd) for cs, cd, _ in centres]
    half = [cw / 2.0 for _, _, cw in centres]
    bounds = [lane_d[0] - half[0]]
    bounds += [0.5 * (lane_d[j - 1] + half[j - 1] + lane_d[j] - half[j]) for j in range(1, n)]
    bounds.append(lane_d[-1] + half[-1])
    return bounds


def points_along(ids: IdCounter, path: ReferencePath, s: np.ndarray, d: np.ndarray | float) -> list[Point3d]:
    """New points at Frenet ``(s, d)`` [m] of ``path``, one per ``s``."""
    x, y = path.to_cartesian(s, d)
    return [Point3d(ids.next_point(), float(px), float(py), 0.0) for px, py in zip(x, y, strict=True)]


def edge_points(
    ids: IdCounter,
    path: ReferencePath,
    grid: np.ndarray,
    inside: np.ndarray,
    d: np.ndarray,
    shared: list[Point3d],
    closes_start: bool,
    closes_end: bool,
) -> dict[int, Point3d]:
    """Points of an auxiliary lane's right edge at the grid indices where ``inside``, by index.

    Where the lane has a taper (``closes_start``: at its start, ``closes_end``: at its end) the
    edge meets the line beside it there and takes its point from ``shared`` (points by grid index).
    """
    index = np.flatnonzero(inside)
    x, y = path.to_cartesian(grid[index], d[index])
    own = np.ones(len(index), dtype=bool)
    own[0] &= not closes_start
    own[-1] &= not closes_end
    points = {
        int(i): Point3d(ids.next_point(), float(px), float(py), 0.0)
        for i, px, py in zip(index[own], x[own], y[own], strict=True)
    }
    for closes, i in ((closes_start, int(index[0])), (closes_end, int(index[-1]))):
        if closes:
            points[i] = shared[i]
    return points


@dataclass(frozen=True)
class AuxStrip:
    """An auxiliary lane beside the rightmost main lane, on the main frame's sample grid.

    Attributes:
        s0, s1: its extent [m] (tapers included).
        right: ``(G,)`` main-frame ``d`` [m] of its right edge at the grid (NaN outside it).
        points: its right edge's points by grid index.
        role: footprint role of its lanelets.
    """

    s0: float
    s1: float
    right: np.ndarray
    points: dict[int, Point3d]
    role: str


def carriageway_lanelets(
    ids: IdCounter,
    lanelet_map: LaneletMap,
    footprints: list[LaneletFootprint],
    grid: np.ndarray,
    cuts: np.ndarray,
    bounds: list[np.ndarray],
    bound_points: list[list[Point3d]],
    aux: AuxStrip,
    speed_kmh: float,
) -> tuple[dict[int, list[int]], list[int]]:
    """The main lanes' and the auxiliary lane's lanelets, section by section between ``cuts``.

    Lines are dashed between main lanes and between the rightmost main lane and the auxiliary
    lane, solid elsewhere. Returns the main lanes' lanelet ids (by lane, 0 = rightmost) and the
    auxiliary lane's, each in driving order.
    """
    n = len(bounds) - 1
    cut_index = np.searchsorted(grid, cuts)
    main_lanelets: dict[int, list[int]] = {k: [] for k in range(n)}
    aux_lanelets: list[int] = []
    for i0, i1 in pairwise(cut_index):
        s_mid = 0.5 * (grid[i0] + grid[i1])
        beside_aux = aux.s0 <= s_mid <= aux.s1
        lines = []
        for j in range(n + 1):
            dashed = 0 < j < n or (j == 0 and beside_aux)
            lines.append(linestring(ids, bound_points[j][i0 : i1 + 1], "dashed" if dashed else "solid"))
        for k in range(n):
            lanelet = highway_lanelet(ids, lines[k + 1], lines[k], speed_kmh)
            lanelet_map.add(lanelet)
            main_lanelets[k].append(lanelet.id)
            footprints.append(
                LaneletFootprint(
                    lanelet.id, ROLE_MAIN, k, FRAME_MAIN, float(grid[i0]), float(grid[i1]),
                    grid[i0 : i1 + 1], bounds[k][i0 : i1 + 1], grid[i0 : i1 + 1], bounds[k + 1][i0 : i1 + 1],
                )
            )
        if beside_aux:
            right = linestring(ids, [aux.points[i] for i in range(i0, i1 + 1)], "solid")
            lanelet = highway_lanelet(ids, lines[0], right, speed_kmh)
            lanelet_map.add(lanelet)
            aux_lanelets.append(lanelet.id)
            footprints.append(
                LaneletFootprint(
                    lanelet.id, aux.role, 0, FRAME_MAIN, float(grid[i0]), float(grid[i1]),
                    grid[i0 : i1 + 1], aux.right[i0 : i1 + 1], grid[i0 : i1 + 1], bounds[0][i0 : i1 + 1],
                )
            )
    return main_lanelets, aux_lanelets


def ramp_road_lanelets(
    ids: IdCounter,
    lanelet_map: LaneletMap,
    footprints: list[LaneletFootprint],
    path: ReferencePath,
    span: tuple[float, float],
    width: float,
    speed_kmh: float,
    role: str,
    frame: str,
    joins: dict[int, tuple[Point3d, Point3d]],
) -> list[int]:
    """The lanelets of a single-lane ramp road along ``path`` over ``span`` (its ``s`` range [m]).

    Both edges lie ``width / 2`` [m] from the path and are solid. ``joins`` maps an end of the
    road (grid index 0 or -1) to the ``(left, right)`` points it shares with the lane it meets.
    Returns the lanelet ids in driving order.
    """
    cuts = section_cuts(span[0], span[1], [])
    grid = sample_grid(cuts)
    left_points = points_along(ids, path, grid, width / 2.0)
    right_points = points_along(ids, path, grid, -width / 2.0)
    for index, (left, right) in joins.items():
        left_points[index] = left
        right_points[index] = right
    out: list[int] = []
    for i0, i1 in pairwise(np.searchsorted(grid, cuts)):
        left = linestring(ids, left_points[i0 : i1 + 1], "solid")
        right = linestring(ids, right_points[i0 : i1 + 1], "solid")
        lanelet = highway_lanelet(ids, left, right, speed_kmh)
        lanelet_map.add(lanelet)
        out.append(lanelet.id)
        sg = grid[i0 : i1 + 1]
        footprints.append(
            LaneletFootprint(
                lanelet.id, role, 0, frame, float(sg[0]), float(sg[-1]),
                sg, np.full(len(sg), -width / 2.0), sg, np.full(len(sg), width / 2.0),
            )
        )
    return out


def set_footprint_lengths(lanelet_map: LaneletMap, footprints: list[LaneletFootprint]) -> None:
    """Store every footprint's lanelet centre-line length [m]."""
    for footprint in footprints:
        footprint.length = float(lanelet2.geometry.length2d(lanelet_map.laneletLayer[footprint.lanelet_id]))
