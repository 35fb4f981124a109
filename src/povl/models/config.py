"""Model and training presets (configuration is data: dataclasses, saved beside every checkpoint)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

from povl.errors import PovlInputError

DECODERS = ("one_pass", "autoregressive")
PRIORS = ("cv", "none")
SCHEDULES = ("warmup_cosine", "constant")
MODE_LOSSES = ("mixture", "wta")
MAX_MODES = 16


@dataclass(frozen=True)
class ModelConfig:
    """POVL's architecture.

    Attributes:
        d_model: width of the transformer.
        n_heads: attention heads.
        encoder_layers, decoder_layers: layer counts.
        feed_forward: hidden width of the feed-forward blocks.
        dropout: dropout probability.
        decoder: ``one_pass`` (25 learned queries, one decoder pass) or ``autoregressive`` (the
            authors' decoder: each step conditioned on the previous displacements; teacher forcing in training).
        n_features: features per step of the prepared samples (38 in feature version 2).
        max_observation: observation window [steps].
        horizon: predicted steps.
        step_s: time between predicted steps [s].
        prior: ``cv``: the mean is constant velocity from the last observed ``(v_s, v_d)`` plus a
            learned residual (an untrained model predicts exactly the prior); ``none``: the
            paper's head, the whole displacement regressed.
        existence_flags: use the 10 existence flags: ghosts' ``(ds, dd)`` enter as 0 (the real
            vehicles' mean) beside a flag; without them the paper's 28 features with ghosts at
            +-400 m, normalised over all rows.
        state_to_head: the current step's normalised features reach the output head directly
            (added to every query's decoder output, then a two-layer head); the decoder queries
            stay input-independent.
        modes: K whole-trajectory modes with probabilities (:mod:`povl.models.mixture`); 1 is the
            unimodal model.
    """

    d_model: int = 512
    n_heads: int = 8
    encoder_layers: int = 2
    decoder_layers: int = 2
    feed_forward: int = 128
    dropout: float = 0.1
    decoder: str = "one_pass"
    n_features: int = 38
    max_observation: int = 15
    horizon: int = 25
    step_s: float = 0.2
    prior: str = "cv"
    existence_flags: bool = True
    state_to_head: bool = True
    modes: int = 1

    def __post_init__(self) -> None:
        if not 1 <= self.modes <= MAX_MODES:
            raise PovlInputError(f"modes must be 1..{MAX_MODES}, got {self.modes}")
        if self.decoder not in DECODERS:
            raise PovlInputError(f"decoder must be one of {DECODERS}, got {self.decoder!r}")
        if self.prior not in PRIORS:
            raise PovlInputError(f"prior must be one of {PRIORS}, got {self.prior!r}")
        if self.d_model % self.n_heads:
            raise PovlInputError("d_model must be a multiple of n_heads")

    def to_json(self) -> dict[str, Any]:
        """Plain-JSON form."""
        return asdict(self)

    @classmethod
    def from_json(cls, payload: dict[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_json` (unknown keys are an error)."""
        known = {f.name for f in fields(cls)}
        unknown = set(payload) - known
        if unknown:
            raise PovlInputError(f"unknown model settings {sorted(unknown)}")
        return cls(**payload)


@dataclass(frozen=True)
class TrainConfig:
    """How a model is trained.

    Attributes:
        batch_size: samples per optimiser step (over all processes).
        learning_rate: Adam's (peak) learning rate.
        schedule: ``warmup_cosine``: linear warm-up over ``warmup_iterations``, then cosine decay
            to ``final_lr_ratio`` x the peak at ``max_iterations``; ``constant``: the paper's.
        warmup_iterations: warm-up length [optimiser steps].
        final_lr_ratio: learning rate at the end of the decay, relative to the peak.
        max_iterations: optimiser steps at most.
        val_every: optimiser steps between validations (and checkpoints).
        val_samples: validation samples (a fixed, seeded subset of the validation split).
        patience: validations without improvement before stopping early.
        fixed_length: train on 15-step observations only (the fixed-length baseline).
        grad_clip: gradient-norm clipping.
        seed: seed of sampling, initialisation and dropout.
        mode_loss: with K > 1 modes, ``mixture`` (the mixture's NLL: modes weighted by their
            posterior) or ``wta`` (winner takes all: the closest mode's NLL and probability), see
            :mod:`povl.models.mixture`; K = 1 trains the same either way.
    """

    batch_size: int = 2000
    learning_rate: float = 1e-4
    schedule: str = "constant"
    warmup_iterations: int = 0
    final_lr_ratio: float = 0.05
    max_iterations: int = 100_000
    val_every: int = 1000
    val_samples: int = 20_000
    patience: int = 10
    fixed_length: bool = False
    grad_clip: float = 1.0
    seed: int = 0
    mode_loss: str = "wta"

    def __post_init__(self) -> None:
        if self.schedule not in SCHEDULES:
            raise PovlInputError(f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if self.mode_loss not in MODE_LOSSES:
            raise PovlInputError(f"mode loss must be one of {MODE_LOSSES}, got {self.mode_loss!r}")

    def learning_rate_at(self, iteration: int) -> float:
        """Learning rate of optimiser step ``iteration`` (0-based); a pure function, so resuming is exact."""
        if self.schedule == "constant":
            return self.learning_rate
        if iteration < self.warmup_iterations:
            return self.learning_rate * (iteration + 1) / self.warmup_iterations
        span = max(self.max_iterations - self.warmup_iterations, 1)
        progress = min((iteration - self.warmup_iterations) / span, 1.0)
        ratio = self.final_lr_ratio + (1.0 - self.final_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))
        return self.learning_rate * ratio

    def to_json(self) -> dict[str, Any]:
        """Plain-JSON form."""
        return asdict(self)


MODEL_PRESETS: dict[str, ModelConfig] = {
    # the paper: 2 + 2 layers, 8 heads, d_model 512, feed-forward 128, dropout 0.1
    "paper": ModelConfig(),
    # sized for a useful model from CPU training in tens of minutes
    "small": ModelConfig(d_model=64, n_heads=4, feed_forward=128, decoder_layers=1),
    # for tests
    "tiny": ModelConfig(d_model=16, n_heads=2, encoder_layers=1, decoder_layers=1, feed_forward=32),
}
TRAIN_PRESETS: dict[str, TrainConfig] = {
    # the paper's optimiser settings: Adam at a constant 1e-4 (--schedule warmup_cosine for ours)
    "paper": TrainConfig(),
    "small": TrainConfig(batch_size=256, learning_rate=1e-3, schedule="warmup_cosine", warmup_iterations=300,
                         max_iterations=8_000, val_every=500, val_samples=4_000, patience=100),
    "tiny": TrainConfig(batch_size=64, learning_rate=1e-3, schedule="warmup_cosine", warmup_iterations=10,
                        max_iterations=60, val_every=20, val_samples=256, patience=100),
}
