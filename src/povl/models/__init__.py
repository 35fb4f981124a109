"""Prediction models: POVL, kinematic baselines, one Predictor interface, checkpoints."""

from povl.models.baselines import constant_acceleration, constant_velocity
from povl.models.checkpoint import load_checkpoint, require_matching_features, save_checkpoint
from povl.models.config import MODEL_PRESETS, TRAIN_PRESETS, ModelConfig, TrainConfig
from povl.models.povl import POVL, bivariate_nll
from povl.models.predictor import (
    KinematicPredictor,
    LinearResidualPredictor,
    NeuralPredictor,
    Prediction,
    Predictor,
)

__all__ = [
    "MODEL_PRESETS",
    "POVL",
    "TRAIN_PRESETS",
    "KinematicPredictor",
    "LinearResidualPredictor",
    "ModelConfig",
    "NeuralPredictor",
    "Prediction",
    "Predictor",
    "TrainConfig",
    "bivariate_nll",
    "constant_acceleration",
    "constant_velocity",
    "load_checkpoint",
    "require_matching_features",
    "save_checkpoint",
]
