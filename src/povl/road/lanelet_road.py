"""Building the road model of each carriageway from its lanelet2 map and its lanelet roles.

The roles (:class:`~povl.road.site.SiteLanelets`) come from the site file where one exists,
otherwise from the map itself (:func:`povl.road.derive.derive_site_lanelets`).
"""

from __future__ import annotations

from itertools import pairwise
from typing import Any

import numpy as np

from povl.errors import PovlInputError
from povl.road.frenet import ReferencePath
from povl.road.model import Ramp, RoadModel
from povl.road.polyline import lanelet_width, line_points, polyline_length, resample
from povl.road.site import CarriagewayLanelets, RampLanelets, SiteLanelets, check_lanelets_in_map, continues

GRID_SPACING_M = 1.0
SLIP_CONTINUATION_M = 400.0
BESIDE_MAX_OFFSET_M = 100.0  # a ramp runs beside the carriageway while it is this close to its right edge
LANE_PRESENCE_MARGIN_M = 5.0  # a main lane exists this far beyond the ends of its lanelets' bounds
FULL_LENGTH_SHARE = 0.9  # the reference lane runs at least this share of the longest main lane


def bound_points(lanelet_map: Any, ids: list[int], side: str) -> np.ndarray:
    """Concatenated left/right bound (or centre line) points ``(K, 2)`` [m] of consecutive lanelets."""
    parts = []
    for lanelet_id in ids:
        line = getattr(lanelet_map.laneletLayer[lanelet_id], side)
        pts = line_points(line)
        parts.append(pts if not parts else pts[1:])
    return np.concatenate(parts)


def _sampled(path: ReferencePath, pts: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``d`` [m] of a polyline on ``grid`` (held constant beyond its ends) and where it exists."""
    s, d = path.to_frenet(pts[:, 0], pts[:, 1])
    order = np.argsort(s)
    present = (grid >= s.min() - LANE_PRESENCE_MARGIN_M) & (grid <= s.max() + LANE_PRESENCE_MARGIN_M)
    return np.interp(grid, s[order], d[order]), present


def lane_pieces(lanelet_map: Any, lane: list[int]) -> list[list[int]]:
    """A lane's lanelets split where one does not start where the one before it ends (a lane that
    drops and comes back, e.g. into an exit and out of a later entry, is two pieces)."""
    pieces = [[lane[0]]]
    for a, b in pairwise(lane):
        if not continues(lanelet_map, a, b):
            pieces.append([])
        pieces[-1].append(b)
    return pieces


def _reference_lane(lanelet_map: Any, main_lanes: list[list[int]]) -> int:
    """The rightmost main lane that runs (nearly) the carriageway's whole length without a gap."""
    lengths = [polyline_length(bound_points(lanelet_map, lane, "centerline"))
               if len(lane_pieces(lanelet_map, lane)) == 1 else 0.0 for lane in main_lanes]
    return next(k for k, length in enumerate(lengths) if length >= FULL_LENGTH_SHARE * max(lengths))


def _lane_bound(lanelet_map: Any, main: ReferencePath, lane: list[int], side: str, grid: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """A main lane's bound on ``grid`` and where the lane exists, piece by piece."""
    value = np.full(len(grid), np.nan)
    present = np.zeros(len(grid), dtype=bool)
    for piece in lane_pieces(lanelet_map, lane):
        piece_value, piece_present = _sampled(main, bound_points(lanelet_map, piece, side), grid)
        value = np.where(np.isnan(value) | piece_present, piece_value, value)
        present |= piece_present
    return value, present


def _main_boundaries(lanelet_map: Any, main: ReferencePath, lanes: list[list[int]], grid: np.ndarray) -> np.ndarray:
    """``(n_lanes + 1, K)`` boundaries of the main lanes; an absent lane collapses onto its right boundary."""
    lower, upper, present = [], [], []
    for lane in lanes:
        right, has = _lane_bound(lanelet_map, main, lane, "rightBound", grid)
        left, _ = _lane_bound(lanelet_map, main, lane, "leftBound", grid)
        lower.append(right)
        upper.append(left)
        present.append(has)
    rows = [np.full(len(grid), np.nan)]
    for k in range(len(lanes)):  # the right edge where no lane to its right is left to define it
        rows[0] = np.where(np.isnan(rows[0]) & present[k], lower[k], rows[0])
    rows[0] = np.where(np.isnan(rows[0]), lower[0], rows[0])
    for k in range(len(lanes)):
        rows.append(np.where(present[k], upper[k], rows[-1]))
    return np.vstack(rows)


def _beside_span(main: ReferencePath, points: np.ndarray, edge_d: np.ndarray, grid: np.ndarray,
                 at_end: bool) -> float:
    """Main-frame ``s`` [m] where a ramp road that meets the carriageway starts running beside it.

    ``points`` is the road's centre line in driving order; it meets the carriageway at its end
    (``at_end``, a slip road) or at its start (an off-ramp). The road runs beside the carriageway
    over its stretch, contiguous with the meeting point, within ``BESIDE_MAX_OFFSET_M`` of the
    carriageway's right edge; the ``s`` of that stretch's far end is returned.
    """
    s, d = main.to_frenet(points[:, 0], points[:, 1])
    far = np.interp(s, grid, edge_d) - d > BESIDE_MAX_OFFSET_M
    if at_end:
        hits = np.flatnonzero(far)
        return float(s[min(int(hits[-1]) + 1, len(s) - 1)] if len(hits) else s[0])
    hits = np.flatnonzero(far)
    return float(s[max(int(hits[0]) - 1, 0)] if len(hits) else s[-1])


def _ramp_model(
    lanelet_map: Any, main: ReferencePath, ramp: RampLanelets, grid: np.ndarray, edge_d: np.ndarray
) -> tuple[Ramp, np.ndarray | None]:
    """The :class:`Ramp` and its auxiliary lane's right boundary on ``grid`` (NaN where absent)."""
    lane_range = None
    lane_right = None
    if ramp.lane:
        right = bound_points(lanelet_map, ramp.lane, "rightBound")
        ms, md = main.to_frenet(right[:, 0], right[:, 1])
        lane_range = (float(ms.min()), float(ms.max()))
        inside = (grid >= lane_range[0]) & (grid <= lane_range[1])
        lane_right = np.where(inside, np.interp(grid, ms, md), np.nan)
    joins = bool(ramp.slip_road)
    centre = bound_points(lanelet_map, [*ramp.slip_road, *ramp.lane] if joins else [*ramp.lane, *ramp.exit_road],
                          "centerline")
    last_point_s = float(main.to_frenet(*centre[-1])[0])  # where the ramp's own lanelets end
    if joins:
        slip = bound_points(lanelet_map, ramp.slip_road, "centerline")
        start = _beside_span(main, slip, edge_d, grid, at_end=True)
        width = _road_width(lanelet_map, ramp.slip_road)
        origin = polyline_length(slip)
        centre = _continued(main, centre)
    else:
        start = lane_range[0] if lane_range is not None else float(main.to_frenet(*centre[0])[0])
        width = _road_width(lanelet_map, ramp.exit_road)
        origin = 0.0
    leave_path = None
    if ramp.exit_road:
        exit_road = bound_points(lanelet_map, ramp.exit_road, "centerline")
        end = _beside_span(main, exit_road, edge_d, grid, at_end=False)
        if joins:  # a weaving section: who leaves by its off-ramp follows the off-ramp
            leave_path = ReferencePath(bound_points(lanelet_map, [*ramp.lane, *ramp.exit_road], "centerline"))
    else:
        end = lane_range[1] if lane_range is not None else last_point_s
    path = ReferencePath(centre, s_origin=origin)
    return Ramp(ramp.name, ramp.kind, path, lane_range, (start, end), width, leave_path), lane_right


def _continued(main: ReferencePath, centre: np.ndarray) -> np.ndarray:
    """A joining ramp's centre line continued beyond its end parallel to the carriageway, so that a
    vehicle that has joined keeps a frame that follows the road it drives on."""
    end_s, end_d = main.to_frenet(centre[-1, 0], centre[-1, 1])
    extra_s = float(end_s) + np.arange(GRID_SPACING_M * 2, SLIP_CONTINUATION_M, GRID_SPACING_M * 2)
    ex, ey = main.to_cartesian(extra_s, float(end_d))
    return np.vstack([centre, np.stack([ex, ey], axis=1)])


def _road_width(lanelet_map: Any, ids: list[int]) -> float:
    """Median width [m] of a single-lane road, from its bounds' distance to its centre line."""
    left = bound_points(lanelet_map, ids, "leftBound")
    right = bound_points(lanelet_map, ids, "rightBound")
    centre = ReferencePath(bound_points(lanelet_map, ids, "centerline"))
    _, dl = centre.to_frenet(left[:, 0], left[:, 1])
    _, dr = centre.to_frenet(right[:, 0], right[:, 1])
    return float(np.median(dl) - np.median(dr))


def road_from_carriageway(lanelet_map: Any, carriageway: CarriagewayLanelets) -> RoadModel:
    """Build the :class:`RoadModel` of one carriageway from the map and its lanelet roles."""
    lanes = carriageway.main_lanes
    reference = bound_points(lanelet_map, lanes[_reference_lane(lanelet_map, lanes)], "rightBound")
    provisional = ReferencePath(reference)
    origin = 0.0
    first = carriageway.ramps[0] if carriageway.ramps else None
    if first is not None:
        anchor = (bound_points(lanelet_map, first.lane[:1], "leftBound")[0] if first.lane
                  else bound_points(lanelet_map, first.slip_road[-1:] or first.exit_road[:1], "centerline")[0])
        s0, _ = provisional.to_frenet(anchor[0], anchor[1])
        origin = float(s0) - provisional.s_start
    main = ReferencePath(reference, s_origin=origin)
    grid = np.arange(main.s_start, main.s_end + GRID_SPACING_M, GRID_SPACING_M)
    rows = _main_boundaries(lanelet_map, main, lanes, grid)
    aux_right = rows[0].copy()
    ramps = []
    for ramp_lanelets in carriageway.ramps:
        ramp, lane_right = _ramp_model(lanelet_map, main, ramp_lanelets, grid, rows[0])
        if lane_right is not None:
            aux_right = np.where(np.isnan(lane_right), aux_right, lane_right)
        ramps.append(ramp)
    boundaries = np.vstack([np.minimum(aux_right, rows[0]), *rows])
    return RoadModel(main, grid, boundaries, ramps, carriageway.name)


def road_from_site(lanelet_map: Any, site: SiteLanelets) -> list[RoadModel]:
    """One :class:`RoadModel` per carriageway of ``site``, in its order.

    Raises:
        PovlInputError: where the site names a lanelet that is not in the map.
    """
    check_lanelets_in_map(site, lanelet_map)
    try:
        return [road_from_carriageway(lanelet_map, c) for c in site.carriageways]
    except (ValueError, IndexError) as exc:
        raise PovlInputError(f"site file: the named lanelets do not form a road ({exc})") from None


class LaneletLocator:
    """Which lanelet a point lies on, vectorised: the nearest centre-line sample of a set of lanelets.

    A point more than half the lanelet's width plus ``margin_m`` from every centre line is on none.
    """

    SPACING_M = 1.0

    def __init__(self, lanelet_map: Any, lanelet_ids: list[int], margin_m: float = 0.5) -> None:
        from scipy.spatial import cKDTree

        samples, owners, reach = [], [], []
        for lanelet_id in lanelet_ids:
            lanelet = lanelet_map.laneletLayer[lanelet_id]
            points = resample(line_points(lanelet.centerline), self.SPACING_M)
            samples.append(points)
            owners.append(np.full(len(points), lanelet_id, np.int64))
            reach.append(np.full(len(points), 0.5 * lanelet_width(lanelet) + margin_m))
        self._tree = cKDTree(np.concatenate(samples)) if samples else None
        self._owner = np.concatenate(owners) if owners else np.zeros(0, np.int64)
        self._reach = np.concatenate(reach) if reach else np.zeros(0)

    def locate(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Lanelet id ``(N,)`` of each point, -1 where it is on none."""
        if self._tree is None or len(x) == 0:
            return np.full(len(x), -1, np.int64)
        dist, nearest = self._tree.query(np.stack([x, y], axis=1), k=1)
        return np.where(dist <= self._reach[nearest], self._owner[nearest], -1)

