"""Prediction models: POVL, kinematic baselines, one Predictor interface, checkpoints, ONNX export.

The ONNX names (``OnnxPredictor``, ``export_onnx``, ``onnx_metadata``) load ``povl.models.export``
and ONNX Runtime on first use only.
"""

from povl.models.baselines import constant_acceleration, constant_velocity
from povl.models.checkpoint import load_checkpoint, require_matching_features, save_checkpoint
from povl.models.config import MODEL_PRESETS, TRAIN_PRESETS, ModelConfig, TrainConfig
from povl.models.fast import FastPOVL
from povl.models.gaussian import bivariate_nll
from povl.models.povl import POVL
from povl.models.predictor import (
    EnsemblePredictor,
    KinematicPredictor,
    LinearResidualPredictor,
    NeuralPredictor,
    Prediction,
    Predictor,
)

_ONNX_NAMES = ("OnnxPredictor", "export_onnx", "onnx_metadata")

__all__ = [
    "MODEL_PRESETS",
    "POVL",
    "TRAIN_PRESETS",
    "EnsemblePredictor",
    "FastPOVL",
    "KinematicPredictor",
    "LinearResidualPredictor",
    "ModelConfig",
    "NeuralPredictor",
    "OnnxPredictor",
    "Prediction",
    "Predictor",
    "TrainConfig",
    "bivariate_nll",
    "constant_acceleration",
    "constant_velocity",
    "export_onnx",
    "load_checkpoint",
    "onnx_metadata",
    "require_matching_features",
    "save_checkpoint",
]


def __getattr__(name: str) -> object:
    if name in _ONNX_NAMES:
        from povl.models import export

        return getattr(export, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
