"""Default locations of the embedded benchmark and its prepared samples (relative to the working directory),
and the committed recipe's tracking-noise augmentation."""

from pathlib import Path

DEFAULT_DATA_DIR = Path("povl_data") / "benchmark"
DEFAULT_PREPARED_DIR = Path("povl_data") / "prepared"
DEFAULT_CHECKPOINT = Path("checkpoints") / "small"
DEFAULT_WIDE_DATA_DIR = Path("povl_data") / "benchmark-wide"  # povl simulate --wide N
DEFAULT_TRAIN_NOISE_M = (0.03, 0.10)  # povl prepare --train-noise of the committed checkpoints [m]
