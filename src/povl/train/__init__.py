"""Training POVL: loop, checkpoints, resume, distributed data-parallel training."""

from povl.train.data import SplitSamples
from povl.train.loop import TrainResult, train
from povl.train.validation import ValidationSet, validate

__all__ = ["SplitSamples", "TrainResult", "ValidationSet", "train", "validate"]
