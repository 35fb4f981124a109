"""A recording's road models and which lanelet belongs to which of them, in which role."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from povl.data import ExidRoad, HighdRoad, Recording
from povl.errors import PovlInputError
from povl.road.derive import derive_site_lanelets
from povl.road.highd_road import road_from_markings
from povl.road.lanelet_road import LaneletLocator, road_from_site
from povl.road.model import NO_RAMP, RoadModel
from povl.road.site import SiteLanelets, site_lanelets_from_description

# a lanelet's role: main lane, slip road, auxiliary lane, off-ramp
ROLE_MAIN, ROLE_SLIP, ROLE_LANE, ROLE_EXIT = 0, 1, 2, 3


@dataclass(frozen=True)
class SiteRoads:
    """The road models of a recording and which lanelet belongs to which of them.

    Attributes:
        roads: road model per key: the carriageway index (exiD) or the driving direction (highD).
        site: the lanelet roles (exiD), else ``None``.
        lanelets: ``(K, 4)`` int64 rows ``(lanelet id, road key, ramp index or -1, role)`` of every
            modelled lanelet, sorted by id; the role is ``ROLE_MAIN``, ``ROLE_SLIP``, ``ROLE_LANE``
            or ``ROLE_EXIT``.
        lanelet_map: the map (exiD), for locating rows whose lanelet is unknown.
    """

    roads: dict[int, RoadModel]
    site: SiteLanelets | None = None
    lanelets: NDArray[np.int64] = field(default_factory=lambda: np.zeros((0, 4), np.int64))
    lanelet_map: Any = None

    def locate(self, lanelet_id: NDArray[np.int64], x: NDArray[np.float64], y: NDArray[np.float64]
               ) -> NDArray[np.int64]:
        """``lanelet_id`` where known (>= 0), else the modelled lanelet that ``(x, y)`` [m] lies on (-1: none)."""
        ids = np.asarray(lanelet_id, np.int64).copy()
        unknown = ids < 0
        if unknown.any() and self.lanelet_map is not None:
            ids[unknown] = self._locator.locate(np.asarray(x)[unknown], np.asarray(y)[unknown])
        return ids

    @cached_property
    def _locator(self) -> LaneletLocator:
        return LaneletLocator(self.lanelet_map, self.lanelets[:, 0].tolist())

    def lookup(self, lanelet_id: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
        """Road key (-1: not modelled), ramp index (-1: main lane) and role of each of ``lanelet_id``."""
        ids = np.asarray(lanelet_id, np.int64)
        table = np.vstack([self.lanelets, [[-1, -1, NO_RAMP, ROLE_MAIN]]])  # the last row answers a miss
        pos = np.searchsorted(self.lanelets[:, 0], ids)
        hit = pos < len(self.lanelets)
        hit[hit] = self.lanelets[pos[hit], 0] == ids[hit]
        row = table[np.where(hit, pos, len(self.lanelets))]
        return row[:, 1], row[:, 2], row[:, 3]


def _lanelet_table(site: SiteLanelets) -> NDArray[np.int64]:
    """The ``SiteRoads.lanelets`` table of a site."""
    rows = []
    for key, carriageway in enumerate(site.carriageways):
        rows += [(i, key, NO_RAMP, ROLE_MAIN) for lane in carriageway.main_lanes for i in lane]
        for index, ramp in enumerate(carriageway.ramps):
            for role, ids in ((ROLE_SLIP, ramp.slip_road), (ROLE_LANE, ramp.lane), (ROLE_EXIT, ramp.exit_road)):
                rows += [(i, key, index, role) for i in ids]
    table = np.array(rows, dtype=np.int64).reshape(-1, 4)
    return table[np.argsort(table[:, 0], kind="stable")]


def site_roads(recording: Recording) -> SiteRoads:
    """The road models of a recording with the lanelets they cover (see :func:`roads_of_site`)."""
    return roads_of_site(recording.road)


def roads_of_site(road: ExidRoad | HighdRoad) -> SiteRoads:
    """The road models of a site with the lanelets they cover.

    exiD: the site file's lanelet roles where one exists (an error in it names the file), else the
    roles derived from the map.
    """
    if isinstance(road, HighdRoad):
        return SiteRoads({direction: road_from_markings(m) for direction, m in sorted(road.lane_markings.items())})
    assert isinstance(road, ExidRoad)
    if road.site is None:
        site = derive_site_lanelets(road.lanelet_map, str(road.map_path))
        roads = road_from_site(road.lanelet_map, site)
    else:
        site_file = Path(road.map_path).parent.parent / "sites" / f"{Path(road.map_path).stem}.yaml"
        try:
            site = site_lanelets_from_description(road.site)
            roads = road_from_site(road.lanelet_map, site)
        except PovlInputError as exc:
            raise PovlInputError(f"{site_file}: {exc}") from None
    return SiteRoads(dict(enumerate(roads)), site, _lanelet_table(site), road.lanelet_map)


def road_of(recording: Recording) -> dict[int, RoadModel]:
    """The road model(s) of a recording: per carriageway (exiD, keys 0..) or driving direction (highD)."""
    return site_roads(recording).roads


