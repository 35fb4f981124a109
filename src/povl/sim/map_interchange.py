"""A lanelet2 map of an interchange site (weaving section or exit), made from the SUMO lane shapes.

Lanelets run along every main lane, the auxiliary lane (weaving lane or deceleration lane), the
slip road (weaving) and the off-ramp, cut into pieces of at most ``MAX_LANELET_LENGTH_M``. Lines
are dashed between main lanes and between the rightmost main lane and the auxiliary lane, solid
elsewhere, so lanelet2's routing graph allows exactly the legal lane changes. A deceleration lane
starts with a taper (its right edge leaves the rightmost main lane's edge, in the map only: SUMO's
lane starts at full width at the taper's end). The auxiliary lane's last lanelets are followed by
the off-ramp's first, which diverges from the carriageway's edge.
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
from povl.sim.site_map import FRAME_EXIT, FRAME_RAMP, ROLE_AUX, ROLE_EXIT, ROLE_SLIP, LaneletFootprint, SiteMap
from povl.sim.sites import SAMPLE_SPACING_M, InterchangeSite


def _aux_right(site: InterchangeSite, network: SiteNetwork, grid: np.ndarray, edge: np.ndarray) -> np.ndarray:
    """Main-frame ``d`` [m] of the auxiliary lane's right edge at ``grid`` (NaN outside the lane).

    ``edge``: the rightmost main lane's right edge. Over the taper the lane widens linearly from
    nothing to its full width; from ``s = 0`` on it follows SUMO's lane.
    """
    aux_s, aux_d, aux_w = track_centre(network, network.aux_track[:1])
    start = -site.taper_length
    widening = np.clip((grid - start) / site.taper_length, 0.0, 1.0) if site.taper_length > 0 else 1.0
    right = np.where(grid >= 0.0, np.interp(grid, aux_s, aux_d) - aux_w / 2.0, edge - widening * aux_w)
    return np.where((grid >= start) & (grid <= site.aux_length), right, np.nan)


def _exit_path(site: InterchangeSite) -> ReferencePath:
    """The off-ramp's frame: the auxiliary lane's centre line continued along the off-ramp's centre.

    From the site's own geometry rather than SUMO's lane shapes: the junction where a weaving lane
    leaves is long and netconvert draws its internal lanes as chords, which on a curve would open
    a sliver between the carriageway's edge and the off-ramp.
    """
    main = site.main_path()
    s_exit, d_exit = site.exit_centre_frenet()
    s_aux = np.arange(0.0, site.aux_length, SAMPLE_SPACING_M)
    s = np.concatenate([s_aux, s_exit])
    d = np.concatenate([np.full(len(s_aux), site.aux_lane_d), d_exit])
    return ReferencePath(np.stack(main.to_cartesian(s, d), axis=1))


def build_interchange_map(site: InterchangeSite, network: SiteNetwork) -> SiteMap:
    """Build the lanelet2 map of ``site`` from the lane shapes of its SUMO network."""
    main = site.main_path()
    ids = IdCounter()
    lanelet_map = LaneletMap()
    footprints: list[LaneletFootprint] = []
    s_min, s_max = map_extent(site)
    aux_start, aux_end = -site.taper_length, site.aux_length

    cuts = section_cuts(s_min, s_max, sorted({aux_start, 0.0, aux_end}))
    grid = sample_grid(cuts)
    bounds = main_boundaries(network, grid)
    aux_right = _aux_right(site, network, grid, bounds[0])
    in_aux = np.isfinite(aux_right)
    bound_points = [points_along(ids, main, grid, b) for b in bounds]
    # a deceleration lane's taper starts on the rightmost main lane's edge
    aux_points = edge_points(ids, main, grid, in_aux, aux_right, bound_points[0], site.taper_length > 0, False)
    main_lanelets, aux_lanelets = carriageway_lanelets(
        ids, lanelet_map, footprints, grid, cuts, bounds, bound_points,
        AuxStrip(aux_start, aux_end, aux_right, aux_points, ROLE_AUX), site.speed_limit * 3.6,
    )

    slip_lanelets: list[int] = []
    ramp_path = None
    if site.has_slip_road:
        aux_index = network.ramp_track.index(network.aux_track[0])
        ramp_path = ReferencePath(track_xy(network, network.ramp_track[: aux_index + 1]))
        sigma_join, _ = ramp_path.to_frenet(*main.to_cartesian(0.0, site.aux_lane_d))
        sigma_start, _ = span_in_view(ramp_path, main, s_min, s_max)
        i_join = int(np.searchsorted(grid, 0.0))
        slip_lanelets = ramp_road_lanelets(
            ids, lanelet_map, footprints, ramp_path, (sigma_start, float(sigma_join)),
            network.lanes[network.ramp_track[0]].width, site.ramp_speed * 3.6, ROLE_SLIP, FRAME_RAMP,
            {-1: (bound_points[0][i_join], aux_points[i_join])},  # the slip road ends where the lane starts
        )

    exit_path = _exit_path(site)
    sigma_leave, _ = exit_path.to_frenet(*main.to_cartesian(aux_end, site.aux_lane_d))
    _, sigma_end = span_in_view(exit_path, main, s_min, s_max)
    i_leave = int(np.searchsorted(grid, aux_end))
    exit_lanelets = ramp_road_lanelets(
        ids, lanelet_map, footprints, exit_path, (float(sigma_leave), sigma_end),
        network.lanes[network.aux_track[-1]].width, site.exit_speed * 3.6, ROLE_EXIT, FRAME_EXIT,
        {0: (bound_points[0][i_leave], aux_points[i_leave])},  # the off-ramp starts where the lane ends
    )
    set_footprint_lengths(lanelet_map, footprints)
    return SiteMap(
        lanelet_map, footprints, ramp_path, main_lanelets, slip_lanelets=slip_lanelets, ramp_kind=site.kind,
        aux_lanelets=aux_lanelets, exit_lanelets=exit_lanelets, exit_path=exit_path, exit_s=aux_end,
    )
