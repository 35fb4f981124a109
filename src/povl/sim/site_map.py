"""The data model of a generated map: its lanelets' roles, their footprints and the site description.

A footprint is a lanelet's area in one of the site's Frenet frames (the main carriageway's, the
slip road's or the off-ramp's), so that vehicles are located on lanelets with vectorised
comparisons instead of point-in-polygon tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from lanelet2.core import LaneletMap

from povl.road import ReferencePath
from povl.road.site import CarriagewayLanelets, RampLanelets, SiteLanelets
from povl.sim.sites import AnySite, RampLayout

ROLE_MAIN = "main"
ROLE_MERGE = "merge"  # the acceleration lane of an entry
ROLE_SLIP = "slip"
ROLE_AUX = "auxiliary"  # the weaving lane or the deceleration lane (its taper included)
ROLE_EXIT = "exit"  # the off-ramp

FRAME_MAIN = "main"
FRAME_RAMP = "ramp"  # along the slip road
FRAME_EXIT = "exit"  # along the auxiliary lane and the off-ramp

CARRIAGEWAY_NAME = "carriageway-0"


@dataclass
class LaneletFootprint:
    """A lanelet's area in a Frenet frame: ``right(s) <= d <= left(s)`` for ``s0 <= s <= s1``.

    Attributes:
        lanelet_id: lanelet2 id.
        role: one of the ``ROLE_*`` names.
        lane: lane index within its role (main: 0 = rightmost; others 0).
        frame: ``main`` (main carriageway frame), ``ramp`` (slip road frame) or ``exit`` (off-ramp frame).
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
    """The built map, the footprints that locate vehicles on it, the ramp frames and the lanelet roles.

    Attributes:
        lanelet_map: the lanelet2 map (local metric coordinates).
        footprints: every lanelet's footprint.
        ramp_path: the slip road's frame (``None`` without a slip road).
        main_lanelets: per main lane (0 = rightmost), its lanelet ids in driving order.
        merge_lanelets: the acceleration lane's lanelets (entry).
        slip_lanelets: the slip road's lanelets.
        ramp_kind: ``entry``, ``weaving`` or ``exit``.
        aux_lanelets: the weaving or deceleration lane's lanelets (weaving, exit).
        exit_lanelets: the off-ramp's lanelets (weaving, exit).
        exit_path: the off-ramp's frame, along the auxiliary lane and the off-ramp.
        exit_s: main-frame ``s`` [m] where the off-ramp leaves the auxiliary lane.
    """

    lanelet_map: LaneletMap
    footprints: list[LaneletFootprint]
    ramp_path: ReferencePath | None
    main_lanelets: dict[int, list[int]] = field(default_factory=dict)
    merge_lanelets: list[int] = field(default_factory=list)
    slip_lanelets: list[int] = field(default_factory=list)
    ramp_kind: RampLayout = "entry"
    aux_lanelets: list[int] = field(default_factory=list)
    exit_lanelets: list[int] = field(default_factory=list)
    exit_path: ReferencePath | None = None
    exit_s: float = float("inf")

    def site_lanelets(self) -> SiteLanelets:
        """The lanelet roles: one carriageway, its main lanes rightmost first, one ramp ``<kind>-1``."""
        lane = self.merge_lanelets if self.ramp_kind == "entry" else self.aux_lanelets
        ramp = RampLanelets(
            f"{self.ramp_kind}-1", self.ramp_kind, list(self.slip_lanelets), list(lane), list(self.exit_lanelets)
        )
        lanes = [list(ids) for _, ids in sorted(self.main_lanelets.items())]
        return SiteLanelets([CarriagewayLanelets(CARRIAGEWAY_NAME, lanes, [ramp])])

    def description(self, site: AnySite) -> dict[str, object]:
        """The site description (written as YAML beside the map).

        An entry site is written in schema version 1 (as the default benchmark always was), the
        others in schema version 2 (``docs/site-file.md``), with the informative keys
        ``location_id``, ``name``, ``lane_width`` and the generator's ``geometry``.
        """
        if self.ramp_kind == "entry":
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
        roles = self.site_lanelets().to_json()
        return {
            "schema_version": roles["schema_version"],
            "location_id": site.location_id,
            "name": site.name,
            "lane_width": site.lane_width,
            "carriageways": roles["carriageways"],
            "geometry": site.to_json(),
        }
