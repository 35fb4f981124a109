"""Training POVL: loop, checkpoints, resume, distributed data-parallel training."""

from povl.train.data import SplitSamples
from povl.train.loop import TrainResult, evaluate_split, train

__all__ = ["SplitSamples", "TrainResult", "evaluate_split", "train"]
