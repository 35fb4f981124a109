"""Training POVL: loop, checkpoints, resume, distributed data-parallel training."""

from povl.features.split_samples import SplitSamples
from povl.train.loop import TrainResult, train
from povl.train.validation import Validation, ValidationSet, fit_sigma_calibration, validate

__all__ = ["SplitSamples", "TrainResult", "Validation", "ValidationSet", "fit_sigma_calibration", "train", "validate"]
