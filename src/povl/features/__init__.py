"""Features and samples: surrounding vehicles, the 28 input features, sample index, on-disk cache."""

from povl.features.cache import PreparedRecording, assign_splits, open_prepared, prepare
from povl.features.config import FEATURE_NAMES, FEATURE_UNITS, N_FEATURES, SURROUNDING_SLOTS, FeatureConfig
from povl.features.features import compute_features
from povl.features.samples import Batch, make_batch, observation_batch, observation_window, sample_index
from povl.features.scene import Scene, build_scenes, road_of
from povl.features.surrounding import surrounding_rows

__all__ = [
    "FEATURE_NAMES",
    "FEATURE_UNITS",
    "N_FEATURES",
    "SURROUNDING_SLOTS",
    "Batch",
    "FeatureConfig",
    "PreparedRecording",
    "Scene",
    "assign_splits",
    "build_scenes",
    "compute_features",
    "make_batch",
    "observation_batch",
    "observation_window",
    "open_prepared",
    "prepare",
    "road_of",
    "sample_index",
    "surrounding_rows",
]
