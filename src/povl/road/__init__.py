"""Road model of a highway site: carriageways, ramps, reference paths, their Frenet frames, lanes and lane types."""

from povl.road.derive import derive_site_lanelets
from povl.road.frenet import ReferencePath
from povl.road.highd_road import road_from_markings
from povl.road.lanelet_road import road_from_carriageway, road_from_site
from povl.road.model import (
    LANE_EXPECT_MERGING,
    LANE_MERGE,
    LANE_NONE,
    LANE_NORMAL,
    MERGE_SLOT,
    NO_RAMP,
    PATH_MAIN,
    PATH_SLIP,
    Ramp,
    RoadModel,
)
from povl.road.site import (
    CarriagewayLanelets,
    RampLanelets,
    SiteLanelets,
    site_lanelets_from_description,
)

site_lanelets_from_map = derive_site_lanelets

__all__ = [
    "LANE_EXPECT_MERGING",
    "LANE_MERGE",
    "LANE_NONE",
    "LANE_NORMAL",
    "MERGE_SLOT",
    "NO_RAMP",
    "PATH_MAIN",
    "PATH_SLIP",
    "CarriagewayLanelets",
    "Ramp",
    "RampLanelets",
    "ReferencePath",
    "RoadModel",
    "SiteLanelets",
    "derive_site_lanelets",
    "road_from_carriageway",
    "road_from_markings",
    "road_from_site",
    "site_lanelets_from_description",
    "site_lanelets_from_map",
]
