"""Features and samples: surrounding vehicles, the 38 input features (the paper's 28 and 10
existence flags), sample index, on-disk cache."""

from povl.features.cache import PreparedRecording, assign_splits, open_prepared, prepare
from povl.features.config import (
    EXISTS_COLUMNS,
    FEATURE_NAMES,
    FEATURE_UNITS,
    FEATURE_VERSION,
    N_FEATURES,
    N_PAPER_FEATURES,
    SURROUNDING_COLUMNS,
    SURROUNDING_SLOTS,
    FeatureConfig,
)
from povl.features.features import compute_features
from povl.features.samples import Batch, make_batch, observation_batch, observation_window, sample_index
from povl.features.scene import Scene, build_scenes
from povl.features.surrounding import surrounding_rows
from povl.road.site_roads import SiteRoads, road_of, roads_of_site

__all__ = [
    "EXISTS_COLUMNS",
    "FEATURE_NAMES",
    "FEATURE_UNITS",
    "FEATURE_VERSION",
    "N_FEATURES",
    "N_PAPER_FEATURES",
    "SURROUNDING_COLUMNS",
    "SURROUNDING_SLOTS",
    "Batch",
    "FeatureConfig",
    "PreparedRecording",
    "Scene",
    "SiteRoads",
    "assign_splits",
    "build_scenes",
    "compute_features",
    "make_batch",
    "observation_batch",
    "observation_window",
    "open_prepared",
    "prepare",
    "road_of",
    "roads_of_site",
    "sample_index",
    "surrounding_rows",
]
