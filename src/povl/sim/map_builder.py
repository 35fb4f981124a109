"""A lanelet2 map of an entry (merge) site, made from the SUMO lane shapes.

The lanelets follow the SUMO lanes: every main-carriageway lane, the acceleration (merge) lane and
the slip road, cut into pieces of at most ``MAX_LANELET_LENGTH_M``; the acceleration lane ends in
a taper of ``TAPER_LENGTH_M``. Adjacent lanelets share their boundary linestring and consecutive
lanelets share their end and start points, so lanelet2's routing graph connects them. Line types
decide where lane changes are legal: dashed between main lanes and between the rightmost main lane
and the merge lane, solid elsewhere.

Node, way and relation ids are numbered independently (as in real drone-dataset maps, a node and a
way may carry the same id).
"""

from __future__ import annotations

import numpy as np
from lanelet2.core import LaneletMap

from povl.road import ReferencePath
from povl.sim.lanelet_parts import (
    AuxStrip,
    IdCounter,
    carriageway_lanelets,
    edge_points,
    main_boundaries,
    map_extent,
    points_along,
    ramp_road_lanelets,
    sample_grid,
    section_cuts,
    set_footprint_lengths,
    span_in_view,
    track_centre,
    track_xy,
)
from povl.sim.network import SiteNetwork
from povl.sim.site_map import FRAME_RAMP, ROLE_MERGE, ROLE_SLIP, LaneletFootprint, SiteMap
from povl.sim.sites import Site

TAPER_LENGTH_M = 40.0  # the acceleration lane narrows to nothing over this length after its SUMO end


def build_site_map(site: Site, network: SiteNetwork) -> SiteMap:
    """Build the lanelet2 map of ``site`` from the lane shapes of its SUMO network."""
    main = site.main_path()
    ids = IdCounter()
    lanelet_map = LaneletMap()
    footprints: list[LaneletFootprint] = []
    s_min, s_max = map_extent(site)

    merge_lanes = [lane for lane in network.ramp_track if network.lanes[lane].s[0] >= -1e-6 - 2.0]
    merge_s, merge_d, merge_w = track_centre(network, merge_lanes)
    merge_end = float(network.lanes[network.ramp_track[-1]].s[-1])
    taper_end = merge_end + TAPER_LENGTH_M

    cuts = section_cuts(s_min, s_max, [0.0, merge_end, taper_end])
    grid = sample_grid(cuts)
    bounds = main_boundaries(network, grid)
    in_merge = (grid >= 0.0) & (grid <= taper_end)
    taper = np.clip((grid - merge_end) / TAPER_LENGTH_M, 0.0, 1.0)
    merge_right = np.where(grid <= merge_end, np.interp(grid, merge_s, merge_d) - merge_w / 2.0,
                           bounds[0] - (1.0 - taper) * merge_w)
    merge_right = np.where(in_merge, merge_right, np.nan)

    bound_points = [points_along(ids, main, grid, b) for b in bounds]
    # the taper closes on lane 0
    merge_points = edge_points(ids, main, grid, in_merge, merge_right, bound_points[0], False, True)
    main_lanelets, merge_lanelets = carriageway_lanelets(
        ids, lanelet_map, footprints, grid, cuts, bounds, bound_points,
        AuxStrip(0.0, taper_end, merge_right, merge_points, ROLE_MERGE), site.speed_limit * 3.6,
    )

    ramp_path = ReferencePath(track_xy(network, network.ramp_track))
    start_x, start_y = main.to_cartesian(0.0, site.aux_lane_d)
    sigma_merge, _ = ramp_path.to_frenet(start_x, start_y)
    sigma_start, _ = span_in_view(ramp_path, main, s_min, s_max)
    i_zero = int(np.searchsorted(grid, 0.0))
    slip_lanelets = ramp_road_lanelets(
        ids, lanelet_map, footprints, ramp_path, (sigma_start, float(sigma_merge)),
        network.lanes[network.ramp_track[0]].width, site.ramp_speed * 3.6, ROLE_SLIP, FRAME_RAMP,
        {-1: (bound_points[0][i_zero], merge_points[i_zero])},  # the slip road ends where the merge lane starts
    )
    set_footprint_lengths(lanelet_map, footprints)
    return SiteMap(lanelet_map, footprints, ramp_path, main_lanelets, merge_lanelets, slip_lanelets)
