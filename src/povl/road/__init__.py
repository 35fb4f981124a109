"""Road model of a merge site: reference paths, their Frenet frames, lanes and lane types."""

from povl.road.frenet import ReferencePath
from povl.road.highd_road import road_from_markings
from povl.road.lanelet_road import (
    SiteLanelets,
    road_from_lanelets,
    site_lanelets_from_description,
    site_lanelets_from_map,
)
from povl.road.model import (
    LANE_EXPECT_MERGING,
    LANE_MERGE,
    LANE_NONE,
    LANE_NORMAL,
    MERGE_SLOT,
    PATH_MAIN,
    PATH_SLIP,
    RoadModel,
)

__all__ = [
    "LANE_EXPECT_MERGING",
    "LANE_MERGE",
    "LANE_NONE",
    "LANE_NORMAL",
    "MERGE_SLOT",
    "PATH_MAIN",
    "PATH_SLIP",
    "ReferencePath",
    "RoadModel",
    "SiteLanelets",
    "road_from_lanelets",
    "road_from_markings",
    "site_lanelets_from_description",
    "site_lanelets_from_map",
]
